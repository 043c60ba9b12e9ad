"""sensors/zed."""
