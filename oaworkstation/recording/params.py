"""Settings of session recording."""

from oaworkstation.settings.schema import Param, declare

SECTION = declare("recording", "Recording", [
    Param("directory", str, "sessions", "where new sessions are created"),
    Param("jpeg_quality", int, 90, "JPEG quality of stereo images", minimum=10, maximum=100),
    Param("writer_threads", int, 2, "JPEG writer pool size", minimum=1, maximum=16),
    Param("queue_frames", int, 256, "frames buffered before the drop policy applies", minimum=8,
          maximum=100000),
    Param("queue_mb", float, 1024.0, "memory the queued images may take before the drop policy applies", "MB",
          16.0, 65536.0),
    Param("drop_policy", str, "drop-newest", "what to do when the writer queue is full (every drop is counted)",
          choices=("drop-newest", "drop-oldest", "block")),
    Param("fsync", bool, False, "fsync every image (survives power loss, not only a crash; slower)"),
    Param("low_disk_mb", float, 2000.0, "warn below this free space", "MB", 0.0, 1e7),
])
