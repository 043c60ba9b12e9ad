"""sensors/mavlink."""
