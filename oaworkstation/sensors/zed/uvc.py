"""ZED2 without the SDK: the UVC side-by-side frame through OpenCV VideoCapture.

Over plain UVC the ZED2 delivers both eyes in one frame, left half then right
half (1344 x 376 for VGA). The source is a device index (/dev/videoN) or any
path/URL VideoCapture opens (e.g. a recorded side-by-side .avi, used by the
tests). No IMU or temperature over UVC: those metadata fields stay empty.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from oaworkstation.sensors.zed.camera import StereoCamera
from oaworkstation.sensors.zed.types import CameraError, EndOfStream, StereoFrame
from oaworkstation.specs import resolution_from_size
from oaworkstation.timebase import Stamp

if TYPE_CHECKING:
    import cv2


def split_side_by_side(frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One side-by-side frame -> (left, right) views (no copy)."""
    if frame.ndim != 3 or frame.shape[1] % 2:
        raise CameraError(f"side-by-side frame must be H x 2W x 3, got {frame.shape}")
    w = frame.shape[1] // 2
    return frame[:, :w], frame[:, w:]


class UvcStereoCamera(StereoCamera):
    backend = "uvc"

    def __init__(self, source: int | str | Path = 0, resolution: str | None = "VGA", fps: float = 15, *,
                 realtime: bool | None = None, loop: bool = False, api_preference: int | None = None,
                 device_index: int | None = None, **kwargs: Any):
        if device_index is not None:  # the settings' name for a /dev/videoN source
            source = int(device_index)
        self.source: int | str = source if isinstance(source, int) else str(source)
        self._is_file = not isinstance(source, int)
        if isinstance(self.source, str) and not Path(self.source).exists() and "://" not in self.source:
            raise CameraError(f"{self.source}: no such video file")
        self._auto_resolution = resolution is None
        self.strict_modes = not self._is_file  # a file may have been recorded at any rate
        super().__init__(resolution or "VGA", fps, **kwargs)
        self.realtime = (not self._is_file) if realtime is None else realtime
        self.loop = loop
        self.api_preference = api_preference
        self._cap: cv2.VideoCapture | None = None  # opened by _do_open
        self._next_t = 0.0
        self.read_failures = 0

    def _do_open(self) -> None:
        import cv2

        if self.api_preference is not None:
            cap = cv2.VideoCapture(self.source, self.api_preference)
        elif self._is_file:
            cap = cv2.VideoCapture(self.source)
        else:
            cap = cv2.VideoCapture(self.source, cv2.CAP_V4L2)
        if not cap.isOpened():
            raise CameraError(f"UVC source {self.source!r} cannot be opened")
        w, h = self.image_size
        if not self._is_file:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, 2 * w)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, h)
            cap.set(cv2.CAP_PROP_FPS, self.fps)
            cap.set(cv2.CAP_PROP_CONVERT_RGB, 1)
        got_w, got_h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if self._is_file and self._auto_resolution:
            res = resolution_from_size(got_w // 2, got_h)
            if res is None:
                cap.release()
                raise CameraError(f"{self.source}: {got_w}x{got_h} is not a ZED2 side-by-side mode")
            self.resolution = res
        elif (got_w, got_h) != (2 * w, h):
            cap.release()
            raise CameraError(f"UVC source {self.source!r} delivers {got_w}x{got_h}, not the side-by-side "
                              f"{2 * w}x{h} of ZED2 {self.resolution}")
        if self._is_file:
            file_fps = cap.get(cv2.CAP_PROP_FPS)
            if file_fps and file_fps > 0 and self.realtime:
                self.fps = float(file_fps)
        self._cap = cap
        self._next_t = time.monotonic()

    def _do_close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def _do_set(self, settings: dict) -> dict:
        import cv2

        if self._cap is not None and not self._is_file:
            if "exposure_percent" in settings:
                v = settings["exposure_percent"]
                self._cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 3 if v < 0 else 1)  # V4L2: 3 auto, 1 manual
                if v >= 0:
                    self._cap.set(cv2.CAP_PROP_EXPOSURE, v)
            if "gain_percent" in settings and settings["gain_percent"] >= 0:
                self._cap.set(cv2.CAP_PROP_GAIN, settings["gain_percent"])
            if "fps" in settings:
                self._cap.set(cv2.CAP_PROP_FPS, settings["fps"])
        return settings

    def _do_grab(self, timeout: float) -> StereoFrame | None:
        import cv2

        if self.realtime and self._is_file:  # pace a file like the live camera
            wait = self._next_t - time.monotonic()
            if wait > timeout:
                time.sleep(timeout)
                return None
            if wait > 0:
                time.sleep(wait)
            self._next_t = max(self._next_t + 1.0 / self.fps, time.monotonic() - 1.0 / self.fps)
        assert self._cap is not None  # grab() runs only while open
        ok, frame = self._cap.read()
        if not ok and self._is_file and self.loop:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, frame = self._cap.read()
        stamp = Stamp(time.monotonic_ns(), time.time_ns())
        if not ok or frame is None:
            if self._is_file:
                raise EndOfStream(f"{self.source}: end of video")
            self.read_failures += 1
            return None
        if frame.ndim == 2:
            frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        left, right = split_side_by_side(frame)
        if left.shape[1::-1] != self.image_size:
            raise CameraError(f"UVC frame {frame.shape[1]}x{frame.shape[0]} is not ZED2 {self.resolution}")
        return self._make_frame(np.ascontiguousarray(left), np.ascontiguousarray(right), stamp)

    def _do_info(self) -> dict:
        return {"source": self.source, "read_failures": self.read_failures, "realtime": self.realtime}
