"""Playback of a recorded session: a timeline of stereo frames, sonar pings and
vehicle states, replayed by a worker in its own thread at a chosen speed.

``SessionTimeline`` (Qt-free) lists every event's time; the worker's clock
advances by wall time x speed and emits, for each stream, the newest event
it passed (display is latest-frame anyway). Seeking jumps the clock.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from PyQt5.QtCore import QObject, QTimer, pyqtSignal, pyqtSlot


class SessionTimeline:
    """Event times (s since the session epoch) of a session's streams, loaded lazily per event."""

    def __init__(self, root: str | Path, max_pings: int = 20000) -> None:
        from oaworkstation.recording.session import Session

        self.session = Session(root)
        self.root = Path(root)
        self.problems: list[str] = []
        self.stereo = None
        self.stereo_t = np.zeros(0)
        if self.session.has("stereo"):
            try:
                self.stereo = self.session.stereo()
                self.stereo_t = self.stereo.times_s(self.session.epoch.monotonic_ns)
            except Exception as exc:
                self.problems.append(f"stereo: {exc}")
        self.pings: list[Any] = []
        self.ping_t = np.zeros(0)
        if self.session.has("sonar"):
            try:
                for i, p in enumerate(self.session.sonar_pings()):
                    if i >= max_pings:
                        self.problems.append(f"sonar: only the first {max_pings} pings loaded")
                        break
                    self.pings.append(p)
                self.ping_t = np.array([self.session.time_s(p.stamp.monotonic_ns) for p in self.pings])
            except Exception as exc:
                self.problems.append(f"sonar: {exc}")
        self.states: list[Any] = []
        self.state_t = np.zeros(0)
        if self.session.has("telemetry"):
            try:
                self.states = list(self.session.telemetry())
                wall0 = self.session.epoch.wall_ns * 1e-9
                self.state_t = np.array([float(getattr(s, "time_unix", 0.0)) - wall0 for s in self.states])
            except Exception as exc:
                self.problems.append(f"telemetry: {exc}")
        ends = [a[-1] for a in (self.stereo_t, self.ping_t, self.state_t) if len(a)]
        starts = [a[0] for a in (self.stereo_t, self.ping_t, self.state_t) if len(a)]
        self.start_s = float(min(starts)) if starts else 0.0
        self.end_s = float(max(ends)) if ends else 0.0

    @property
    def duration_s(self) -> float:
        return max(self.end_s - self.start_s, 0.0)

    @staticmethod
    def index_at(times: np.ndarray, t: float) -> int:
        """The last event at or before t (-1 if none)."""
        return int(np.searchsorted(times, t, side="right")) - 1


class PlaybackWorker(QObject):
    """Replays a SessionTimeline; slots run in the worker's thread."""

    stereoFrame = pyqtSignal(object)
    sonarPing = pyqtSignal(object, int)
    vehicleState = pyqtSignal(object)
    position = pyqtSignal(float, float)  # time since start, duration
    opened = pyqtSignal(str, float)  # root, duration
    failed = pyqtSignal(str)
    finished = pyqtSignal()

    def __init__(self) -> None:
        super().__init__()
        self.timeline: SessionTimeline | None = None
        self.t = 0.0
        self.speed = 1.0
        self.playing = False
        self._last_wall = 0.0
        self._shown = {"stereo": -1, "sonar": -1, "state": -1}
        self._timer: QTimer | None = None

    @pyqtSlot(str)
    def open(self, root: str) -> None:
        try:
            self.timeline = SessionTimeline(root)
        except Exception as exc:
            self.failed.emit(f"cannot open session {root}: {exc}")
            return
        self.t = self.timeline.start_s
        self._shown = {"stereo": -1, "sonar": -1, "state": -1}
        if self._timer is None:
            self._timer = QTimer()
            self._timer.setInterval(33)
            self._timer.timeout.connect(self._tick)
        self.opened.emit(root, self.timeline.duration_s)
        self._emit_at(self.t)

    @pyqtSlot(bool)
    def set_playing(self, on: bool) -> None:
        if self.timeline is None:
            return
        self.playing = on
        self._last_wall = time.monotonic()
        if on:
            self._timer.start()
        elif self._timer is not None:
            self._timer.stop()

    @pyqtSlot(float)
    def set_speed(self, speed: float) -> None:
        self.speed = max(0.01, float(speed))

    @pyqtSlot(float)
    def seek(self, t_from_start: float) -> None:
        if self.timeline is None:
            return
        self.t = self.timeline.start_s + float(np.clip(t_from_start, 0, self.timeline.duration_s))
        self._shown = {"stereo": -1, "sonar": -1, "state": -1}
        self._emit_at(self.t)

    @pyqtSlot(int)
    def seek_frame(self, stereo_frame: int) -> None:
        """Show the moment of one recorded stereo frame (the wizard's station pairs)."""
        tl = self.timeline
        if tl is None or tl.stereo is None:
            return
        frames = tl.stereo.frame_indices
        hits = np.nonzero(frames == int(stereo_frame))[0]
        if len(hits) == 0:
            self.failed.emit(f"stereo frame {stereo_frame} is not in the session")
            return
        self.seek(float(tl.stereo_t[hits[0]] - tl.start_s))

    def _tick(self) -> None:
        now = time.monotonic()
        self.t += (now - self._last_wall) * self.speed
        self._last_wall = now
        if self.t >= self.timeline.end_s:
            self.t = self.timeline.end_s
            self._emit_at(self.t)
            self.set_playing(False)
            self.finished.emit()
            return
        self._emit_at(self.t)

    def _emit_at(self, t: float) -> None:
        tl = self.timeline
        i = tl.index_at(tl.stereo_t, t)
        if i >= 0 and i != self._shown["stereo"] and tl.stereo is not None:
            self._shown["stereo"] = i
            try:
                self.stereoFrame.emit(tl.stereo.load(i))
            except Exception as exc:
                self.failed.emit(f"stereo frame {i}: {exc}")
        j = tl.index_at(tl.ping_t, t)
        if j >= 0 and j != self._shown["sonar"]:
            self._shown["sonar"] = j
            self.sonarPing.emit(tl.pings[j], j)
        k = tl.index_at(tl.state_t, t)
        if k >= 0 and k != self._shown["state"]:
            self._shown["state"] = k
            self.vehicleState.emit(tl.states[k])
        self.position.emit(t - tl.start_s, tl.duration_s)

    @pyqtSlot()
    def stop(self) -> None:
        if self._timer is not None:
            self._timer.stop()
            self._timer = None
        self.playing = False
