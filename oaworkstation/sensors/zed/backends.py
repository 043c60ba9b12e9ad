"""The ZED2's camera backends by name: the simulated twin, UVC and the ZED SDK.

Each backend module is imported only when asked for, so a missing optional
package (pyzed) takes no other backend down. A recorded session played back as a
camera is recording/playback_camera.py (live/cameras.py knows both).
"""

from __future__ import annotations

from typing import Any

from oaworkstation.sensors.zed.camera import StereoCamera
from oaworkstation.sensors.zed.types import CameraError

BACKENDS = ("sim", "uvc", "zed")


def open_camera(backend: str, **options: Any) -> StereoCamera:
    """Create (not yet opened) a camera of one backend; options go to its constructor."""
    cls: type[StereoCamera]
    if backend in ("sim", "simulated"):
        from oaworkstation.sensors.zed.simulated import SimulatedStereoCamera as cls
    elif backend == "uvc":
        from oaworkstation.sensors.zed.uvc import UvcStereoCamera as cls
    elif backend == "zed":
        from oaworkstation.sensors.zed.sdk import ZedSdkCamera as cls
    else:
        raise CameraError(f"unknown camera backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    try:
        return cls(**options)
    except TypeError as exc:
        raise CameraError(f"{backend} camera: {exc}") from None
