"""Every stereo source the workstation can run on, by backend name.

The devices (simulated, UVC, ZED SDK) come from sensors/zed; a recorded session
played back as a camera comes from recording/. This is the one place that knows
both, so neither package needs to import the other.
"""

from __future__ import annotations

from typing import Any

from oaworkstation.recording.playback_camera import PlaybackStereoCamera
from oaworkstation.sensors.zed.backends import BACKENDS as DEVICE_BACKENDS
from oaworkstation.sensors.zed.backends import open_camera as open_device_camera
from oaworkstation.sensors.zed.camera import StereoCamera
from oaworkstation.sensors.zed.types import CameraError

BACKENDS: tuple[str, ...] = (*DEVICE_BACKENDS, "playback")


def open_camera(backend: str, **options: Any) -> StereoCamera:
    """Create (not yet opened) a camera of one backend; options go to its constructor."""
    if backend != "playback":
        return open_device_camera(backend, **options)
    try:
        return PlaybackStereoCamera(**options)
    except TypeError as exc:
        raise CameraError(f"playback camera: {exc}") from None


def open_camera_from_settings(settings: Any, scenario: Any = None) -> StereoCamera:
    """The camera the settings describe (``camera.*`` keys of sensors/zed/params.py)."""
    from oaworkstation.sensors.zed.calibration import load_calibration

    backend = settings["camera.backend"]
    common = {"resolution": settings["camera.resolution"], "fps": settings["camera.fps"]}
    if backend == "playback":
        speed = settings["camera.playback_speed"]
        return open_camera("playback", session=settings["camera.playback_session"], speed=speed or None,
                           loop=settings["camera.playback_loop"])
    if backend == "sim":
        return open_camera("sim", scenario=scenario, **common)
    cal_file = settings["camera.calibration_file"]
    cal = load_calibration(cal_file, common["resolution"]) if cal_file else None
    opts = dict(common, exposure_percent=settings["camera.exposure_percent"],
                gain_percent=settings["camera.gain_percent"], calibration=cal)
    if backend == "uvc":
        opts["source"] = settings["camera.device_index"]
    return open_camera(backend, **opts)
