"""The record that crosses package lines: one received sonar ping with its host receive time."""

from __future__ import annotations

from dataclasses import dataclass

from oaworkstation.sensors.oculus.codec import SimplePing
from oaworkstation.timebase import Stamp


@dataclass(frozen=True)
class ReceivedPing:
    """A decoded ping, the host receive time (monotonic + wall clock) and the message bytes verbatim.

    ``ping.ping_start_time`` is the sonar's own clock; ``stamp`` is the host's, which is
    what sensors are synchronised by (they share no hardware clock). ``raw`` is
    bytes-like: large messages arrive as the bytearray they were assembled in
    (``ping.image`` is a read-only view into it); ``bytes(raw)`` if you need bytes.
    """

    ping: SimplePing
    stamp: Stamp
    raw: bytes | bytearray
