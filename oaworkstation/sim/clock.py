"""Host receive-time model: the sensors are not hardware-synchronised (paper 4.1).

Each simulated sensor stamps its data with the time the host would have
received it: true time + a fixed latency + random jitter (+ an optional clock
offset for devices with their own clock). Simulation time t (seconds since the
session start) maps to host clocks through the session's epoch.

``stamp_offset_s`` shifts every host stamp of one sensor (it may be negative): a delay that
no latency model accounts for, such as the unknown sonar-camera clock offset the
opto-acoustic calibration estimates from moving segments. Between two sensors a and b,
a's stamp minus b's stamp of one instant is then, on average,
(a.latency_s + a.stamp_offset_s) - (b.latency_s + b.stamp_offset_s): the half-normal
jitter's mean (jitter_s * sqrt(2 / pi)) cancels when both have the same jitter_s
(:meth:`SensorClock.mean_stamp_delay_s`).
"""

from __future__ import annotations

import math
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
    stamp_offset_s: float = 0.0
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def receive_time_s(self, t_true_s: float) -> float:
        """Simulation time at which the host receives data sampled at ``t_true_s``."""
        jitter = abs(self._rng.normal(0.0, self.jitter_s)) if self.jitter_s > 0 else 0.0
        return t_true_s + self.latency_s + self.stamp_offset_s + jitter

    def stamp(self, t_true_s: float) -> Stamp:
        return self.epoch.stamp(self.receive_time_s(t_true_s))

    def mean_stamp_delay_s(self) -> float:
        """Mean of stamp minus true time: latency, stamp offset and the half-normal jitter's mean."""
        return self.latency_s + self.stamp_offset_s + self.jitter_s * math.sqrt(2.0 / math.pi)

    def device_time_s(self, t_true_s: float) -> float:
        """The device's own clock (e.g. the sonar's pingStartTime since power-up)."""
        return t_true_s + self.device_clock_offset_s
