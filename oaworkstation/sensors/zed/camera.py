"""The stereo camera interface: validating public methods over ``_do_*`` hooks.

Backends (``open_camera(backend, **options)``):
  ``zed``      ZED SDK through pyzed (sensors/zed/sdk.py; only when pyzed is installed)
  ``uvc``      OpenCV VideoCapture of the side-by-side UVC frame (sensors/zed/uvc.py)
  ``sim``      the simulated pool (simulated.py: SimulatedStereoCamera)

Every backend hands back :class:`StereoFrame` with the metadata schema of
sensors/zed/exif.py, so the recorder, the GUI and the pipelines treat them alike.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from oaworkstation.sensors.zed.exif import DEFAULT_MAKE, DEFAULT_MODEL, build_metadata
from oaworkstation.sensors.zed.types import CameraError, EndOfStream, StereoFrame
from oaworkstation.specs import resolution_fps, resolution_size
from oaworkstation.timebase import Stamp

__all__ = ["CameraError", "EndOfStream", "StereoCamera"]

SETTABLE = ("exposure_percent", "gain_percent", "fps")


class StereoCamera(ABC):
    """A ZED2-like stereo camera. Subclasses implement the ``_do_*`` hooks only."""

    backend = "abstract"
    strict_modes = True  # hardware only runs the ZED2 frame rates of each mode

    def __init__(self, resolution: str = "VGA", fps: float = 15, *, serial_number: int | None = None,
                 exposure_percent: int = -1, gain_percent: int = -1, calibration=None,
                 calibration_file: str | None = None):
        resolution_size(resolution)
        if calibration is None and calibration_file:
            from oaworkstation.geometry.stereo import CalibrationError
            from oaworkstation.sensors.zed.calibration import load_calibration

            try:
                calibration = load_calibration(calibration_file, resolution)
            except CalibrationError as exc:
                raise CameraError(f"camera calibration: {exc}") from None
        self.resolution = resolution
        self.fps = self._check_fps(resolution, fps)
        self.serial_number = serial_number
        self.exposure_percent = self._check_percent("exposure_percent", exposure_percent)
        self.gain_percent = self._check_percent("gain_percent", gain_percent)
        self._calibration = calibration
        self._is_open = False
        self._next_index = 0
        self._lock = threading.RLock()

    # validation helpers ----------------------------------------------------------
    def _check_fps(self, resolution: str, fps: float) -> float:
        try:
            f = float(fps)
        except (TypeError, ValueError):
            raise CameraError(f"fps {fps!r} is not a number") from None
        if not 0 < f <= 100:
            raise CameraError(f"fps {fps} is outside 0..100")
        if self.strict_modes and int(f) not in resolution_fps(resolution):
            raise CameraError(f"ZED2 {resolution} runs at {', '.join(map(str, resolution_fps(resolution)))} fps, "
                              f"not {fps:g}")
        return f

    @staticmethod
    def _check_percent(name: str, value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value:
            raise CameraError(f"{name} must be an integer -1..100, got {value!r}")
        if not -1 <= int(value) <= 100:
            raise CameraError(f"{name} must be -1 (automatic) or 0..100, got {value}")
        return int(value)

    # public API --------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._is_open

    @property
    def image_size(self) -> tuple[int, int]:
        return resolution_size(self.resolution)

    def open(self) -> "StereoCamera":
        with self._lock:
            if not self._is_open:
                self._do_open()
                self._is_open = True
        return self

    def close(self) -> None:
        with self._lock:
            if self._is_open:
                try:
                    self._do_close()
                finally:
                    self._is_open = False

    def grab(self, timeout: float = 1.0) -> StereoFrame | None:
        """The next frame, or None when none arrived within ``timeout`` seconds.

        Raises EndOfStream at the end of a finite source, CameraError on failure.
        """
        if not self._is_open:
            raise CameraError(f"{self.backend} camera is not open")
        if not timeout >= 0:
            raise CameraError(f"timeout must be >= 0, got {timeout}")
        frame = self._do_grab(float(timeout))
        if frame is None:
            return None
        try:
            return frame.validate()
        except ValueError as exc:
            raise CameraError(f"{self.backend}: {exc}") from None

    def set(self, **settings: Any) -> dict:
        """Change exposure_percent, gain_percent or fps; returns the applied values."""
        unknown = [k for k in settings if k not in SETTABLE]
        if unknown:
            raise CameraError(f"unknown camera setting(s) {', '.join(unknown)}; settable: {', '.join(SETTABLE)}")
        checked: dict[str, Any] = {}
        for k, v in settings.items():
            checked[k] = self._check_fps(self.resolution, v) if k == "fps" else self._check_percent(k, v)
        with self._lock:
            applied = self._do_set(checked) or checked
            for k, v in applied.items():
                setattr(self, k, v)
        return dict(applied)

    def settings(self) -> dict:
        return {"resolution": self.resolution, "fps": self.fps, "exposure_percent": self.exposure_percent,
                "gain_percent": self.gain_percent}

    def info(self) -> dict:
        w, h = self.image_size
        d = {"backend": self.backend, "model": DEFAULT_MODEL, "serial_number": self.serial_number,
             "resolution": self.resolution, "image_size": [w, h], "fps": self.fps, "open": self._is_open,
             "frames": self._next_index, **self.settings()}
        d.update(self._do_info())
        return d

    def calibration(self):
        """The StereoCalibration this camera's images follow, when known."""
        return self._calibration

    def __enter__(self) -> "StereoCamera":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # helpers for backends ----------------------------------------------------------
    def camera_metadata(self) -> dict:
        return {"make": DEFAULT_MAKE, "model": DEFAULT_MODEL, "serial_number": self.serial_number,
                "resolution": self.resolution, "fps": self.fps, "backend": self.backend}

    def exposure_metadata(self, exposure_time_s: float | None = None) -> dict:
        if exposure_time_s is None:
            exposure_time_s = self.nominal_exposure_s()
        return {"exposure_time_s": exposure_time_s, "exposure_percent": self.exposure_percent,
                "gain_percent": self.gain_percent}

    def nominal_exposure_s(self) -> float:
        """ZED convention: exposure percent of the frame period (automatic: half of it)."""
        pct = 50 if self.exposure_percent < 0 else max(self.exposure_percent, 1)
        return pct / 100.0 / self.fps

    def _make_frame(self, left: np.ndarray, right: np.ndarray, stamp: Stamp, **fields: Any) -> StereoFrame:
        """Number a new frame and build its metadata (schema of sensors/zed/exif.py)."""
        with self._lock:
            index = self._next_index
            self._next_index += 1
        fields.setdefault("exposure", self.exposure_metadata())
        md = build_metadata(index, stamp, camera=self.camera_metadata(), **fields)
        return StereoFrame(index, left, right, stamp, md)

    # hooks ---------------------------------------------------------------------------
    @abstractmethod
    def _do_open(self) -> None: ...

    @abstractmethod
    def _do_close(self) -> None: ...

    @abstractmethod
    def _do_grab(self, timeout: float) -> StereoFrame | None: ...

    def _do_set(self, settings: dict) -> dict | None:
        return settings

    def _do_info(self) -> dict:
        return {}
