"""Session pipelines: simulate, record, calibrate, SLAM, track and model a session."""
