"""Pilot assist on every live ping, in the sonar's device thread (Qt-free).

The sonar pane's ``SonarFramePreparer`` calls ``LivePilotAssist.process`` on each
received ping, next to the fan remap, so the UI thread only draws the result:
detections, tracks (ids, short tails and 1-sigma radii, in the fan's metres),
the obstacle profile, the collision warning and the guidance to the selected
track. The processing itself is ``oaworkstation.tracking.pipeline.PilotAssist``,
the same object `oaw track` runs on a session.

Pose: the latest vehicle state (``update_vehicle``, fed from the telemetry model
in the UI thread) gives roll, pitch, heading and depth; the horizontal position
is dead-reckoned from the reported velocity (none: held still), as the session
workflow does. Without any vehicle state the sonar is taken as stationary.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from oaworkstation.geometry.transforms import Transform
from oaworkstation.tracking.params import configs_from_settings
from oaworkstation.tracking.pipeline import PilotAssist

TAIL_POINTS = 20  # track history kept for the tails on the fan


@dataclass(frozen=True)
class TrackView:
    """One track as the fan draws it: sonar-plane metres (x right, y forward)."""

    track_id: int
    status: str
    x_m: float
    y_m: float
    sigma_m: float
    tail_xy: np.ndarray          # (n, 2) past positions, oldest first, in the current sonar plane


@dataclass(frozen=True)
class AssistFrame:
    """The display-ready result of one ping."""

    time_s: float
    detections_xy: np.ndarray    # (D, 2) fan-plane metres
    tracks: list[TrackView]
    profile_xy: np.ndarray       # (B, 2) nearest obstacle per beam (NaN where clear)
    warning: bool
    warning_text: str
    guidance: dict | None        # tracking.guidance.Guidance.to_dict(), or None without a confirmed track
    process_ms: float
    extra: dict = field(default_factory=dict)


def _plane_xy(range_m: np.ndarray, bearing_deg: np.ndarray) -> np.ndarray:
    a = np.radians(np.asarray(bearing_deg, dtype=float))
    r = np.asarray(range_m, dtype=float)
    return np.stack([r * np.sin(a), r * np.cos(a)], axis=-1).reshape(-1, 2)


class LivePilotAssist:
    """Thread-safe wrapper: ``update_vehicle`` from the UI thread, ``process`` from the device thread."""

    def __init__(self, settings: Mapping[str, Any] | None = None, sonar_to_body: Transform | None = None):
        det, prof, warn, trk = configs_from_settings(settings)
        optical = 2.0
        if settings is not None:
            try:
                optical = float(settings["tracking.optical_range_m"])
            except KeyError:
                pass
        self.assist = PilotAssist(det, prof, warn, trk, optical_range_m=optical)
        if sonar_to_body is None:
            from oaworkstation.sim.rig import Rig

            sonar_to_body = Rig().sonar_to_body
        self.sonar_to_body = sonar_to_body
        self._lock = threading.Lock()
        self._vehicle: dict[str, Any] | None = None
        self._xy = np.zeros(2)
        self._last_dr: float | None = None
        self._tails: dict[int, deque] = {}
        self.last: AssistFrame | None = None
        self.failures = 0

    def update_vehicle(self, state: Mapping[str, Any] | Any) -> None:
        """The latest telemetry (a VehicleState or its dict); cheap, any thread."""
        if not isinstance(state, Mapping):
            state = {k: getattr(state, k, None) for k in ("roll_deg", "pitch_deg", "yaw_deg", "heading_deg",
                                                          "depth_m", "velocity_ned_m_s")}
        with self._lock:
            self._vehicle = dict(state)

    def select(self, track_id: int | None) -> None:
        """The pilot's choice of target (None: the nearest confirmed track)."""
        with self._lock:
            self.assist.select(track_id)

    def _pose(self, now: float) -> tuple[Transform, float | None, np.ndarray | None]:
        with self._lock:
            v = self._vehicle
        if not v or v.get("roll_deg") is None or v.get("pitch_deg") is None:
            return Transform.identity(), None, None
        heading = v.get("heading_deg") if v.get("heading_deg") is not None else v.get("yaw_deg")
        if heading is None:
            return Transform.identity(), None, None
        ned = v.get("velocity_ned_m_s") or (0.0, 0.0, 0.0)
        vel = np.array([float(ned[1]), float(ned[0]), 0.0])  # ENU from NED
        if self._last_dr is not None:
            self._xy = self._xy + vel[:2] * min(max(now - self._last_dr, 0.0), 1.0)
        self._last_dr = now
        from oaworkstation.sim.trajectory import body_rotation_world

        rot = body_rotation_world(math.radians(float(v["roll_deg"])), math.radians(float(v["pitch_deg"])),
                                  math.radians(float(heading)))[0]
        depth = float(v.get("depth_m") or 0.0)
        body_to_world = Transform(rot, np.r_[self._xy, -depth])
        return body_to_world @ self.sonar_to_body, float(heading) % 360.0, vel

    def process(self, received: Any) -> AssistFrame | None:
        """One received ping -> AssistFrame (None when the ping cannot be processed)."""
        ping = received.ping
        t0 = time.perf_counter()
        stamp = getattr(received, "stamp", None)
        mono = getattr(stamp, "monotonic_ns", None)
        now = mono * 1e-9 if mono else time.monotonic()
        sonar_to_world, heading, vel = self._pose(now)
        try:
            res = self.assist.process(now, np.asarray(ping.image), np.asarray(ping.bearings_deg, dtype=float),
                                      float(ping.range_resolution_m), sonar_to_world, heading, vel)
        except ValueError:  # a ping the detector cannot use (too few ranges, pings out of order)
            self.failures += 1
            return None
        world_to_sonar = sonar_to_world.inverse()
        views = []
        alive = set()
        for tr in res.tracks:
            alive.add(tr.id)
            tail = self._tails.setdefault(tr.id, deque(maxlen=TAIL_POINTS))
            tail.append(tr.position_world.copy())
            q = world_to_sonar.apply(np.asarray(tail))
            views.append(TrackView(tr.id, tr.status, float(q[-1, 0]), float(q[-1, 1]), tr.sigma_xy_m, q[:, :2]))
        for tid in [k for k in self._tails if k not in alive]:
            del self._tails[tid]
        bearings = np.asarray(ping.bearings_deg, dtype=float)
        c = res.collision
        text = ""
        if c.warning:
            text = (f"OBSTACLE {c.nearest_m:.1f} m at {c.bearing_deg:+.0f}\N{DEGREE SIGN}"
                    + (f", contact in {c.time_to_contact_s:.1f} s" if math.isfinite(c.time_to_contact_s) else ""))
        frame = AssistFrame(now, _plane_xy(res.detections.range_m, res.detections.bearing_deg), views,
                            _plane_xy(res.profile_m, bearings), bool(c.warning), text,
                            res.guidance.to_dict() if res.guidance is not None else None,
                            (time.perf_counter() - t0) * 1e3, {"thread": threading.get_ident()})
        self.last = frame
        return frame
