"""Host receive-time model: the sensors are not hardware-synchronised (paper 4.1).

Each simulated sensor stamps its data with the time the host would have
received it: true time + a fixed latency + random jitter (+ an optional clock
offset for devices with their own clock). Simulation time t (seconds since the
session start) maps to host clocks through the session's epoch.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from oaworkstation.timebase import SessionEpoch, Stamp


@dataclass
class SensorClock:
    """Receive-time model of one sensor: latency, jitter (std), offset of its own clock."""

    epoch: SessionEpoch
    latency_s: float = 0.0
    jitter_s: float = 0.0
    device_clock_offset_s: float = 0.0
    seed: int = 0
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def receive_time_s(self, t_true_s: float) -> float:
        """Simulation time at which the host receives data sampled at ``t_true_s``."""
        jitter = abs(self._rng.normal(0.0, self.jitter_s)) if self.jitter_s > 0 else 0.0
        return t_true_s + self.latency_s + jitter

    def stamp(self, t_true_s: float) -> Stamp:
        return self.epoch.stamp(self.receive_time_s(t_true_s))

    def device_time_s(self, t_true_s: float) -> float:
        """The device's own clock (e.g. the sonar's pingStartTime since power-up)."""
        return t_true_s + self.device_clock_offset_s
