"""Per-ping preparation for the sonar pane, run in the sonar's device thread, not the UI's.

Each ping is remapped from polar to the fan raster (one cv2.remap with cached maps,
which releases the interpreter lock) and, about once a second, searched for
cylinder echoes, which become candidate marks; with pilot assist on, every ping
also goes through detection, the obstacle profile and tracking
(live/pilot_assist.py). The UI thread then only colours and
uploads the newest prepared ping.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from oaworkstation.measures.marks import Mark
from oaworkstation.sonar.detect import detect_cylinder_echoes, echo_marks
from oaworkstation.sonar.fan import FanMapper


@dataclass(frozen=True)
class PreparedPing:
    """A ping ready to draw: the raster (flipped for a y-up view), its mapper, candidates or None."""

    received: Any
    mapper: FanMapper
    fan: np.ndarray
    candidates: list[Mark] | None
    assist: Any = None  # live.pilot_assist.AssistFrame of this ping (pilot assist on), else None


class SonarFramePreparer:
    """Polar ping -> PreparedPing; a new fan geometry gets a new mapper (never changed under the UI)."""

    def __init__(self, raster_size: tuple[int, int] = (900, 560), *, detect: bool = True,
                 detect_interval_s: float = 1.0, max_candidates: int = 6) -> None:
        self.raster_size = raster_size
        self.detect = detect
        self.detect_interval_s = detect_interval_s
        self.max_candidates = max_candidates
        self._lock = threading.Lock()
        self._mapper: FanMapper | None = None
        self._mapper_key: tuple | None = None
        self._last_detect = 0.0
        self.gate: Any = None  # a callable: candidates only while it returns True (live.station_hold)
        self.pilot_assist: Any = None  # a live.pilot_assist.LivePilotAssist: run on every ping when set

    def mapper_for(self, ping: Any) -> FanMapper:
        bearings = np.asarray(ping.bearings_deg, float)
        key = (bearings.tobytes(), int(ping.image.shape[0]), float(ping.range_resolution_m), self.raster_size)
        with self._lock:
            if self._mapper is None or self._mapper_key != key:
                self._mapper = FanMapper(bearings, ping.image.shape[0], ping.range_resolution_m, self.raster_size)
                self._mapper_key = key
            return self._mapper

    def prepare(self, received: Any, frame: int = 0) -> PreparedPing:
        ping = received.ping
        mapper = self.mapper_for(ping)
        fan = mapper.remap(FanMapper.to_uint8(np.ascontiguousarray(ping.image)))[::-1]
        candidates = None
        now = time.monotonic()
        if (self.detect and now - self._last_detect >= self.detect_interval_s
                and (self.gate is None or self.gate())):
            self._last_detect = now
            try:
                echoes = detect_cylinder_echoes(ping.image, np.asarray(ping.bearings_deg, float),
                                                ping.range_resolution_m, max_candidates=self.max_candidates)
            except ValueError:  # a ping the detector cannot use (too few ranges, say): no candidates
                echoes = []
            stamp = getattr(getattr(received, "stamp", None), "monotonic_ns", None)
            candidates = echo_marks(echoes, frame=frame, stamp_ns=stamp)
        assist = self.pilot_assist.process(received) if self.pilot_assist is not None else None
        return PreparedPing(received, mapper, fan, candidates, assist)
