"""Telemetry logs (.tlog): read, replay into vehicle states, and write crash-safe.

A .tlog (QGroundControl, MAVProxy, pymavlink's mavlogdump) is a sequence of
records: an 8-byte big-endian timestamp in microseconds since the Unix epoch,
then one raw MAVLink packet (v1 0xFE or v2 0xFD framing). Framing the records
here and calling pymavlink's ``decode`` on each packet is several times faster
than feeding the bytes through pymavlink's byte-wise parser, and lets a bad
record be skipped by its length instead of by a byte-wise resync.

Bad input: a packet with a wrong checksum or an unknown id is counted
(``bad_packets``) and skipped; bytes that are not a record are skipped up to
the next plausible record (``skipped_bytes``); a file that ends in the middle
of a record is read up to the last whole record and the reader says so
(``truncated``, a :class:`TlogTruncatedWarning` naming the file and offset).
"""

from __future__ import annotations

import os
import struct
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Iterator

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from oaworkstation.sensors.mavlink.state import StateDecoder, VehicleState

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
_TS = struct.Struct(">Q")
# plausible record timestamps (us since the epoch): 2000-01-01 .. 2100-01-01
_TS_MIN_US = 946_684_800_000_000
_TS_MAX_US = 4_102_444_800_000_000
_RESYNC_WINDOW_US = 86_400_000_000  # a resynced record must be within a day of the last one


class TlogError(Exception):
    """A tlog that cannot be read at all; the message names the file."""


class TlogTruncatedWarning(UserWarning):
    """The tlog ends in the middle of a record (a recording cut short)."""


def packet_length(buf: bytes | bytearray | memoryview, pos: int) -> int:
    """Total length of the MAVLink packet starting at ``buf[pos]`` (magic byte), or 0 if not a packet."""
    magic = buf[pos]
    if magic == MAGIC_V2:
        return 12 + buf[pos + 1] + (13 if buf[pos + 2] & 0x01 else 0)
    if magic == MAGIC_V1:
        return 8 + buf[pos + 1]
    return 0


@dataclass
class TlogStats:
    records: int = 0          # whole records framed (good + bad packets)
    messages: int = 0         # decoded messages
    bad_packets: int = 0      # bad checksum / unknown id / undecodable
    skipped_bytes: int = 0    # bytes between records that were not a record
    truncated: bool = False
    truncated_at: int | None = None   # byte offset of the cut record
    size: int = 0


def new_decoder() -> Any:
    """A pymavlink MAVLink object that only decodes (ardupilotmega dialect, v1 and v2)."""
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    return mav


class TlogReader:
    """Reads one tlog; iterate ``messages()`` for (time_unix, message); ``stats`` after."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.stats = TlogStats()
        self._mav = new_decoder()

    def _read(self) -> bytes:
        try:
            return self.path.read_bytes()
        except FileNotFoundError:
            raise TlogError(f"{self.path}: no such tlog") from None
        except IsADirectoryError:
            raise TlogError(f"{self.path}: is a folder, not a tlog") from None
        except OSError as exc:
            raise TlogError(f"{self.path}: cannot read: {exc}") from None

    def _resync(self, data: bytes, start: int, last_us: int | None) -> int:
        """Offset of the next plausible record at or after ``start`` (len(data) if none)."""
        n = len(data)
        rec = start
        while True:
            cands = [j for j in (data.find(b"\xfd", rec + 8), data.find(b"\xfe", rec + 8)) if j >= 0]
            if not cands:
                return n
            j = min(cands)
            rec = j - 8
            if j + 3 <= n:
                (us,) = _TS.unpack_from(data, rec)
                if _TS_MIN_US <= us <= _TS_MAX_US and (last_us is None or abs(us - last_us) <= _RESYNC_WINDOW_US):
                    return rec
            rec += 1

    def raw_records(self) -> Iterator[tuple[int, bytes]]:
        """(timestamp_us, raw packet bytes) of every whole record, checksum not yet checked."""
        data = self._read()
        st = self.stats
        n = st.size = len(data)
        if n == 0:
            raise TlogError(f"{self.path}: empty file (0 bytes), no tlog record in it")
        pos = 0
        last_us: int | None = None
        while pos < n:
            if pos + 8 + 3 > n:  # not even a header left
                st.truncated, st.truncated_at = True, pos
                break
            (us,) = _TS.unpack_from(data, pos)
            p = pos + 8
            length = packet_length(data, p)
            plausible = length and _TS_MIN_US <= us <= _TS_MAX_US and (
                last_us is None or abs(us - last_us) <= _RESYNC_WINDOW_US)
            if not plausible:
                nxt = self._resync(data, pos + 1, last_us)
                st.skipped_bytes += nxt - pos
                if nxt >= n and st.records == 0:
                    break
                pos = nxt
                continue
            if p + length > n:
                st.truncated, st.truncated_at = True, pos
                break
            st.records += 1
            last_us = us
            yield us, data[p:p + length]
            pos = p + length
        if st.records == 0 and n > 0:
            raise TlogError(f"{self.path}: no MAVLink tlog record found in {n} bytes (not a .tlog?)")

    def messages(self) -> Iterator[tuple[float, Any]]:
        """(time_unix, decoded pymavlink message) for every good packet; bad ones are counted."""
        decode = self._mav.decode
        st = self.stats
        for us, raw in self.raw_records():
            try:
                msg = decode(bytearray(raw))
            except Exception:  # MAVError: bad CRC, unknown id, bad length
                st.bad_packets += 1
                continue
            st.messages += 1
            t = us * 1e-6
            msg._timestamp = t
            yield t, msg
        self.warn_if_truncated()

    def warn_if_truncated(self) -> None:
        if self.stats.truncated:
            warnings.warn(TlogTruncatedWarning(self.truncation_message()), stacklevel=3)

    def truncation_message(self) -> str:
        st = self.stats
        return (f"{self.path}: truncated in the middle of a record at byte {st.truncated_at} of {st.size}; "
                f"read the {st.records} whole records before it")


def iter_messages(path: str | os.PathLike) -> Iterator[tuple[float, Any]]:
    """(time_unix, message) of every good packet of a tlog (see :class:`TlogReader`)."""
    return TlogReader(path).messages()


def replay_states(path: str | os.PathLike | TlogReader, *, vehicle_system: int | None = None
                  ) -> Iterator[VehicleState]:
    """The vehicle state after each of the vehicle's ATTITUDE messages, stamped with the tlog time.

    Pass a :class:`TlogReader` instead of a path to read its ``stats`` afterwards.
    """
    reader = path if isinstance(path, TlogReader) else TlogReader(path)
    decoder = StateDecoder(vehicle_system=vehicle_system)
    feed = decoder.feed
    for t, msg in reader.messages():
        state = feed(msg, t)
        if state is not None:
            yield state


def read_params(path: str | os.PathLike, *, vehicle_system: int | None = None,
                vehicle_component: int = 1) -> dict[str, tuple[float, int, int]]:
    """Parameters seen in a tlog: name -> (value, param_type, param_index), last value wins."""
    out: dict[str, tuple[float, int, int]] = {}
    for _t, msg in iter_messages(path):
        if msg.get_type() != "PARAM_VALUE" or msg.get_srcComponent() != vehicle_component:
            continue
        if vehicle_system is not None and msg.get_srcSystem() != vehicle_system:
            continue
        out[msg.param_id] = (float(msg.param_value), int(msg.param_type), int(msg.param_index))
    return out


class TlogWriter:
    """Appends (timestamp, packet) records; every record goes out in one write.

    Live recording (``atomic=False``): the file is the final name from the start
    and is flushed every ``flush_interval_s``, so a crash loses at most that much
    and leaves at worst one cut record at the end, which the reader reports and
    which the next ``TlogWriter(path, append=True)`` trims before appending.
    Batch writing (``atomic=True``): the records go to ``path.part``, renamed on
    ``close()``; an exception inside ``with`` removes the part file.
    """

    def __init__(self, path: str | os.PathLike, *, append: bool = False, atomic: bool = False,
                 flush_interval_s: float = 0.5):
        self.path = Path(path)
        self.atomic = atomic
        self.flush_interval_s = flush_interval_s
        self.records = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if atomic and append:
            raise ValueError("TlogWriter: atomic and append exclude each other")
        target = self.path.with_name(self.path.name + ".part") if atomic else self.path
        self._target = target
        if append and target.exists() and target.stat().st_size > 0:
            self._trim_cut_record(target)
            self._fh: BinaryIO = open(target, "ab")
        else:
            self._fh = open(target, "wb")
        self._last_flush = time.monotonic()
        self._closed = False

    @staticmethod
    def _trim_cut_record(path: Path) -> None:
        reader = TlogReader(path)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", TlogTruncatedWarning)
            try:
                for _ in reader.raw_records():
                    pass
            except TlogError as exc:
                raise TlogError(f"{path}: cannot append: {exc}") from None
        if reader.stats.truncated and reader.stats.truncated_at is not None:
            with open(path, "r+b") as fh:
                fh.truncate(reader.stats.truncated_at)

    def write(self, raw: bytes | bytearray, time_unix: float | None = None, *, time_us: int | None = None) -> None:
        """Append one packet, stamped ``time_us`` (or ``time_unix`` seconds, or now)."""
        if self._closed:
            raise ValueError(f"{self.path}: TlogWriter is closed")
        if not raw or raw[0] not in (MAGIC_V1, MAGIC_V2):
            raise ValueError(f"{self.path}: not a MAVLink packet ({bytes(raw[:4])!r}...)")
        if time_us is None:
            time_us = int(round((time.time() if time_unix is None else time_unix) * 1e6))
        self._fh.write(_TS.pack(time_us) + bytes(raw))
        self.records += 1
        if not self.atomic:
            now = time.monotonic()
            if now - self._last_flush >= self.flush_interval_s:
                self._fh.flush()
                self._last_flush = now

    def write_message(self, msg: Any, time_unix: float | None = None) -> None:
        """Append a message that was sent or received (so pymavlink holds its packed bytes)."""
        raw = msg.get_msgbuf()
        if not raw:
            raise ValueError(f"{self.path}: {msg.get_type()} was never packed; write(msg.pack(mav)) instead")
        self.write(raw, time_unix)

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        if self.atomic:
            self._target.replace(self.path)

    def abort(self) -> None:
        """Close without publishing (atomic mode: the part file is removed)."""
        if self._closed:
            return
        self._closed = True
        self._fh.close()
        if self.atomic:
            self._target.unlink(missing_ok=True)

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None and self.atomic:
            self.abort()
        else:
            self.close()
