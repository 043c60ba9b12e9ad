"""Playback of a recorded session as a camera: at real speed (x speed) or as fast as possible.

Frames keep their recorded stamps and metadata, so a replayed session lines up
with the sonar and telemetry replayed from the same session. Unusable frames
(corrupt JPEG, missing EXIF, newer schema) are skipped and reported by file name
(``skipped``); playback never stops on them.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from oaworkstation.recording.stereo_session import SkippedFrame, StereoSessionReader
from oaworkstation.sensors.zed.camera import StereoCamera
from oaworkstation.sensors.zed.exif import MetadataError
from oaworkstation.sensors.zed.types import CameraError, EndOfStream, StereoFrame
from oaworkstation.specs import resolution_from_size
from oaworkstation.timebase import Stamp


class PlaybackStereoCamera(StereoCamera):
    backend = "playback"
    strict_modes = False

    def __init__(self, session: str | Path, speed: float | None = 1.0, *, loop: bool = False,
                 restamp: bool = False, start: int = 0, resolution: str | None = None, fps: float | None = None,
                 **kwargs: Any):
        if not session:
            raise CameraError("playback needs a session folder (camera.playback_session)")
        if speed is not None and not speed > 0:
            raise CameraError(f"playback speed must be positive or None (as fast as possible), got {speed}")
        try:
            self.reader = StereoSessionReader(session)
        except (MetadataError, OSError) as exc:
            raise CameraError(f"playback: {exc}") from None
        self.session = Path(session)
        if not len(self.reader):
            raise CameraError(f"{self.reader.index_path}: the session has no stereo frames")
        md = self._first_metadata()
        cam = md.get("camera", {})
        res = resolution or cam.get("resolution") or "VGA"
        rate = fps or cam.get("fps") or self._rate_from_stamps()
        kwargs.setdefault("serial_number", cam.get("serial_number"))
        super().__init__(res, rate, **kwargs)
        self.speed, self.loop, self.restamp, self.start = speed, loop, restamp, int(start)
        self.skipped: list[SkippedFrame] = []
        self._pos = self.start
        self._t0_wall = 0.0
        self._t0_rec = 0

    def _first_metadata(self) -> dict:
        for i in range(min(len(self.reader), 10)):
            try:
                return self.reader.metadata(i)
            except MetadataError:
                continue
        return {}

    def _rate_from_stamps(self) -> float:
        mono = self.reader.monotonic_ns
        if len(mono) < 2:
            return 15.0
        dt = (mono[-1] - mono[0]) * 1e-9 / (len(mono) - 1)
        return float(min(100.0, max(0.5, 1.0 / dt))) if dt > 0 else 15.0

    def calibration(self):
        if self._calibration is None:
            try:
                self._calibration = self.reader.calibration(self.resolution)
            except ValueError:
                return None
        return self._calibration

    def _do_open(self) -> None:
        self._pos = self.start
        self._restart_clock()

    def _restart_clock(self) -> None:
        self._t0_wall = time.monotonic()
        self._t0_rec = int(self.reader.entries[self._pos].stamp.monotonic_ns) if self._pos < len(self.reader) else 0

    def _do_close(self) -> None:
        pass

    def _do_grab(self, timeout: float) -> StereoFrame | None:
        deadline = time.monotonic() + timeout
        while True:
            if self._pos >= len(self.reader):
                if not self.loop:
                    raise EndOfStream(f"{self.reader.index_path}: end of the recorded frames")
                self._pos = 0
                self._restart_clock()
            entry = self.reader.entries[self._pos]
            if self.speed is not None:
                due = self._t0_wall + (entry.stamp.monotonic_ns - self._t0_rec) * 1e-9 / self.speed
                wait = due - time.monotonic()
                if wait > deadline - time.monotonic():
                    time.sleep(max(0.0, deadline - time.monotonic()))
                    return None
                if wait > 0:
                    time.sleep(wait)
            self._pos += 1
            try:
                frame = self.reader.load(self._pos - 1)
            except MetadataError as exc:
                self.skipped.append(SkippedFrame(entry.right if str(entry.right) in str(exc) else entry.left,
                                                 str(exc)))
                continue
            with self._lock:
                self._next_index += 1
            if self.restamp:
                frame.metadata["recorded_timestamp_ns"] = dict(frame.metadata.get("timestamp_ns", {}))
                frame.stamp = Stamp(time.monotonic_ns(), time.time_ns())
            return frame

    def seek(self, position: int) -> None:
        if not 0 <= position < len(self.reader):
            raise CameraError(f"seek position {position} outside 0..{len(self.reader) - 1}")
        with self._lock:
            self._pos = int(position)
            self._restart_clock()

    def _do_info(self) -> dict:
        return {"session": str(self.session), "position": self._pos, "frames_total": len(self.reader),
                "skipped": len(self.skipped), "speed": self.speed,
                "image_size_recorded": resolution_from_size(*self.image_size)}
