"""A capture thread that owns a stereo camera and hands every frame to callbacks.

The recorder gets every frame (its own bounded queue decides about drops); the
GUI wraps this in a QThread worker and keeps only the latest frame for display.
A slow or failing callback is counted, never allowed to stop capture.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Callable

from oaworkstation.sensors.zed.camera import StereoCamera
from oaworkstation.sensors.zed.types import CameraError, EndOfStream, StereoFrame

log = logging.getLogger(__name__)


class CaptureThread:
    """``CaptureThread(camera, callback).start()``; ``stop()``; ``counters()``."""

    def __init__(self, camera: StereoCamera, callback: Callable[[StereoFrame], object] | None = None, *,
                 grab_timeout_s: float = 0.5, max_consecutive_errors: int = 50, close_on_stop: bool = True,
                 on_end: Callable[[], None] | None = None, name: str = "stereo-capture"):
        self.camera = camera
        self._callbacks: list[Callable[[StereoFrame], object]] = [callback] if callback else []
        self.grab_timeout_s = grab_timeout_s
        self.max_consecutive_errors = max_consecutive_errors
        self.close_on_stop = close_on_stop
        self.on_end = on_end
        self.name = name
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.frames = self.timeouts = self.errors = self.callback_errors = 0
        self.last_error: str | None = None
        self.ended = False  # a finite source ran out
        self.latest: StereoFrame | None = None
        self._arrivals: deque[float] = deque(maxlen=64)

    def add_callback(self, cb: Callable[[StereoFrame], object]) -> None:
        with self._lock:
            self._callbacks.append(cb)

    def remove_callback(self, cb: Callable[[StereoFrame], object]) -> None:
        with self._lock:
            self._callbacks = [c for c in self._callbacks if c is not cb]

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> "CaptureThread":
        """Open the camera here (errors reach the caller), then capture in the thread."""
        if self.running:
            return self
        self.camera.open()
        self._stop.clear()
        self.ended = False
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        if self.close_on_stop:
            self.camera.close()

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    def counters(self) -> dict:
        with self._lock:
            arr = list(self._arrivals)
        rate = (len(arr) - 1) / (arr[-1] - arr[0]) if len(arr) > 1 and arr[-1] > arr[0] else 0.0
        return {"frames": self.frames, "timeouts": self.timeouts, "errors": self.errors,
                "callback_errors": self.callback_errors, "fps": round(rate, 3), "running": self.running,
                "ended": self.ended, "last_error": self.last_error}

    def _run(self) -> None:
        consecutive = 0
        while not self._stop.is_set():
            try:
                frame = self.camera.grab(self.grab_timeout_s)
            except EndOfStream:
                self.ended = True
                break
            except CameraError as exc:
                self.errors += 1
                consecutive += 1
                self.last_error = str(exc)
                log.warning("stereo capture: %s", exc)
                if consecutive >= self.max_consecutive_errors:
                    log.error("stereo capture stopped after %d consecutive errors", consecutive)
                    break
                time.sleep(0.05)
                continue
            if frame is None:
                self.timeouts += 1
                continue
            consecutive = 0
            self.frames += 1
            self.latest = frame
            with self._lock:
                self._arrivals.append(time.monotonic())
                callbacks = list(self._callbacks)
            for cb in callbacks:
                try:
                    cb(frame)
                except Exception as exc:  # a consumer's bug must not stop the camera
                    self.callback_errors += 1
                    self.last_error = f"callback: {type(exc).__name__}: {exc}"
                    log.exception("stereo capture callback failed")
        if self.ended and self.on_end is not None:
            self.on_end()
