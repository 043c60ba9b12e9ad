"""The host time base: when the workstation received a piece of data.

The sensors are not hardware-synchronised (seed 4.1): every record carries the
host's receive time on both the monotonic and the wall clock, in integer
nanoseconds, and a session keeps the host clocks at its start (its epoch).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Stamp:
    """A host receive time on both clocks, in integer nanoseconds."""

    monotonic_ns: int
    wall_ns: int

    @property
    def wall_s(self) -> float:
        return self.wall_ns * 1e-9


@dataclass(frozen=True)
class SessionEpoch:
    """Host clocks at simulation time 0."""

    monotonic_ns: int
    wall_ns: int

    @classmethod
    def now(cls) -> "SessionEpoch":
        import time

        return cls(time.monotonic_ns(), time.time_ns())

    def stamp(self, t_s: float) -> Stamp:
        d = int(round(t_s * 1e9))
        return Stamp(self.monotonic_ns + d, self.wall_ns + d)
