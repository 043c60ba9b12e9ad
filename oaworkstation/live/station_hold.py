"""Whether the vehicle holds a station, from its telemetry (Qt-free).

The sonar's automatic echo candidates serve the calibration's marking, which is done at
stations: a sonar mark and a stereo mark pair up only when the scene did not move between the
two sensors' stamps. Proposing them while the vehicle moves costs ~60 ms a second for marks
nobody should take, so the sonar's preparer asks ``holding()`` first (the stereo finder is not
gated: docs/internals.md says why). Without telemetry, or with telemetry that has gone stale,
nothing is known of the motion and the preparer proposes candidates as before (a rig on a
bench, a sonar without a vehicle).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

MAX_SPEED_M_S = 0.05  # a station's drift; the pool surveys move at 0.1-0.3 m/s
MAX_RATE_DEG_S = 3.0  # body rates (a turn between stations is 5-15 deg/s)
HOLD_S = 0.5  # still for this long before it counts as a station
STALE_S = 2.0  # no telemetry for this long: motion unknown


def _get(state: Mapping[str, Any] | Any, key: str) -> Any:
    return state.get(key) if isinstance(state, Mapping) else getattr(state, key, None)


def state_is_moving(state: Mapping[str, Any] | Any, max_speed_m_s: float = MAX_SPEED_M_S,
                    max_rate_deg_s: float = MAX_RATE_DEG_S) -> bool | None:
    """True when one telemetry state shows motion, False when it shows none, None when it has
    neither a velocity nor a body rate to tell by."""
    ned = _get(state, "velocity_ned_m_s")
    speeds = []
    if ned is not None:
        speeds.append(math.sqrt(sum(float(v) ** 2 for v in ned)))
    for key in ("groundspeed_m_s", "climb_m_s"):
        v = _get(state, key)
        if v is not None:
            speeds.append(abs(float(v)))
    rates = [abs(float(v)) for key in ("rollspeed_deg_s", "pitchspeed_deg_s", "yawspeed_deg_s")
             if (v := _get(state, key)) is not None]
    if not (speeds or rates):
        return None
    return any(s > max_speed_m_s for s in speeds) or any(r > max_rate_deg_s for r in rates)


class StationHold:
    """Fed every telemetry state (any thread), asked by the sonar's candidate preparer (any thread).

    Plain float attributes, each written whole, so no lock is needed between the two."""

    def __init__(self, max_speed_m_s: float = MAX_SPEED_M_S, max_rate_deg_s: float = MAX_RATE_DEG_S,
                 hold_s: float = HOLD_S, stale_s: float = STALE_S, enabled: bool = True) -> None:
        self.max_speed_m_s = max_speed_m_s
        self.max_rate_deg_s = max_rate_deg_s
        self.hold_s = hold_s
        self.stale_s = stale_s
        self.enabled = enabled
        self._last_state = -math.inf  # monotonic time of the last state that told the motion
        self._last_moving = -math.inf  # of the last one that showed motion

    def update(self, state: Mapping[str, Any] | Any, now: float | None = None) -> None:
        moving = state_is_moving(state, self.max_speed_m_s, self.max_rate_deg_s)
        if moving is None:
            return
        t = time.monotonic() if now is None else now
        if moving:
            self._last_moving = t
        self._last_state = t

    def holding(self, now: float | None = None) -> bool:
        """True at a station, and whenever the motion is not known (no or stale telemetry, or
        the gate switched off); False while moving and for ``hold_s`` after."""
        if not self.enabled:
            return True
        t = time.monotonic() if now is None else now
        if t - self._last_state > self.stale_s:
            return True
        return t - self._last_moving >= self.hold_s
