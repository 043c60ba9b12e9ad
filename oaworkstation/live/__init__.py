"""The Qt-free acquisition core the GUI drives: device adapters, models, recorder, hand-offs."""
