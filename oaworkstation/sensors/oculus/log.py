"""Sonar logs: the `.oculus` container (ViewPoint layout) and raw TCP streams.

`.oculus` layout (natural C alignment, see oculus-protocol.md): a 48-byte LogHeader,
then per record a 40-byte LogItem and its payload; record type 10 holds one network
message verbatim. Times:

- ``LogItem.time`` is the host wall-clock receive time in seconds since the Unix epoch;
- ``LogHeader.time`` is the wall clock when the file was opened and ``LogHeader.key``
  (unused while ``encryption`` is 0) holds the host monotonic clock at that same
  instant, in nanoseconds. A record's monotonic stamp is
  ``key + (item wall ns - header wall ns)``, so receive times keep both clocks.

The writer appends each record with one write and flushes it, so a killed recorder
leaves a file readable up to its last whole record; the reader stops quietly at a
torn tail and resynchronises on the 0xAABBCCDD item marker after corruption.

Raw streams (the bytes as the sonar sent them) carry no receive times: their pings
get ``Stamp(0, 0)``; their order in the file is the only time information.
"""

from __future__ import annotations

import logging
import math
import os
import struct
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Iterator

from oaworkstation.sensors.oculus import codec
from oaworkstation.sensors.oculus.stream import StreamParser
from oaworkstation.sensors.oculus.types import ReceivedPing
from oaworkstation.timebase import Stamp

log = logging.getLogger(__name__)

FILE_MAGIC = 0x11223344
ITEM_MAGIC = 0xAABBCCDD
ITEM_MAGIC_BYTES = struct.pack("<I", ITEM_MAGIC)
LOG_HEADER = struct.Struct("<II16sHH4xqd")  # 48
LOG_ITEM = struct.Struct("<IIHH4xdH2xII4x")  # 40
assert LOG_HEADER.size == 48 and LOG_ITEM.size == 40

RT_SETTINGS = 1
RT_OCULUS_SONAR = 10
RT_VIEW_INFO = 500
MAX_RECORD = codec.MAX_PAYLOAD + 1024

__all__ = ["LogError", "LogHeader", "LogRecord", "OculusLogWriter", "ReadReport", "ReceivedPing", "is_oculus_log",
           "read_log_header", "iter_records", "read_messages", "read_pings"]


class LogError(ValueError):
    """A sonar log that cannot be read; the message names the file and the byte offset."""


@dataclass
class ReadReport:
    """What one read of a log or raw stream found, so a command can say it (counts and offsets).

    Filled in as the reader goes; complete once the iterator is exhausted.
    """

    path: str
    quiet: bool = False        # True: the caller says the damage itself (no log warnings)
    size: int = 0
    messages: int = 0          # whole network messages read
    pings: int = 0             # valid SimplePingResults among them
    skipped: int = 0           # damaged records or messages skipped
    garbage_bytes: int = 0     # bytes that were not part of any message or record
    first_damage_at: int | None = None  # byte offset of the first damage
    stopped_at: int | None = None       # byte offset where a torn tail begins (file cut short)
    torn_bytes: int = 0                 # bytes of that unfinished record or message

    def warn(self, message: str, *args) -> None:
        if not self.quiet:
            log.warning(message, *args)

    def _damage(self, offset: int | None) -> None:
        if offset is not None and self.first_damage_at is None:
            self.first_damage_at = offset

    def damage(self) -> str | None:
        """One sentence on truncation and damage, or None when the file was whole."""
        parts = []
        if self.stopped_at is not None:
            parts.append(f"cut short: the last {self.torn_bytes} bytes (from byte {self.stopped_at}) are an "
                         f"unfinished message")
        if self.skipped:
            parts.append(f"{self.skipped} damaged records skipped")
        if self.garbage_bytes:
            parts.append(f"{self.garbage_bytes} bytes that are no message skipped")
        if not parts:
            return None
        where = f" (first damage at byte {self.first_damage_at})" if self.first_damage_at is not None and (
            self.skipped or self.garbage_bytes) else ""
        return (f"{self.path}: {'; '.join(parts)}{where}; read {self.messages} messages, {self.pings} pings "
                f"of {self.size} bytes")


@dataclass(frozen=True)
class LogHeader:
    size_header: int
    source: str
    version: int
    encryption: int
    monotonic_ns: int
    wall_time_s: float


@dataclass(frozen=True)
class LogRecord:
    type: int
    version: int
    wall_time_s: float
    payload: bytes
    offset: int  # byte offset of the LogItem in the file


def is_oculus_log(path: str | Path) -> bool:
    with open(path, "rb") as fh:
        head = fh.read(4)
    return len(head) == 4 and struct.unpack("<I", head)[0] == FILE_MAGIC


def _plausible_time(t: float) -> bool:
    """A log's wall-clock stamp (seconds since 1970): finite and within +-3000 years."""
    return math.isfinite(t) and abs(t) < 1e11


def _read_header(fh: BinaryIO, path: Path) -> LogHeader:
    raw = fh.read(LOG_HEADER.size)
    if len(raw) < LOG_HEADER.size:
        raise LogError(f"{path}: {len(raw)} bytes, too short for the 48-byte .oculus LogHeader")
    magic, size, source, version, enc, key, t = LOG_HEADER.unpack(raw)
    if magic != FILE_MAGIC:
        raise LogError(f"{path}: fileHeader 0x{magic:08X} is not 0x{FILE_MAGIC:08X} (not an .oculus log)")
    if size < LOG_HEADER.size or size > 4096:
        raise LogError(f"{path}: LogHeader.sizeHeader {size} is implausible")
    if enc != 0:
        raise LogError(f"{path}: encrypted .oculus logs (encryption {enc}) are not supported")
    if not _plausible_time(t):
        raise LogError(f"{path}: LogHeader time {t!r} is not a time (damaged header)")
    fh.seek(size)
    return LogHeader(size, source.split(b"\0", 1)[0].decode("ascii", "replace"), version, enc, key, t)


def read_log_header(path: str | Path) -> LogHeader:
    path = Path(path)
    with open(path, "rb") as fh:
        return _read_header(fh, path)


def iter_records(path: str | Path, report: ReadReport | None = None) -> Iterator[LogRecord]:
    """Every whole record of an .oculus log, in file order (payloads decompressed)."""
    path = Path(path)
    report = report if report is not None else ReadReport(str(path))
    with open(path, "rb") as fh:
        report.size = os.fstat(fh.fileno()).st_size
        _read_header(fh, path)
        while True:
            pos = fh.tell()
            item = fh.read(LOG_ITEM.size)
            if not item:
                return
            if len(item) < LOG_ITEM.size:
                report.warn("%s: torn LogItem at byte %d (recording interrupted); stopping there", path, pos)
                report.stopped_at, report.torn_bytes = pos, len(item)
                return
            magic, size_header, rtype, version, t, compression, orig, psize = LOG_ITEM.unpack(item)
            if magic != ITEM_MAGIC or not LOG_ITEM.size <= size_header <= 4096 or psize > MAX_RECORD:
                nxt = _resync(fh, pos + 1)
                report._damage(pos)
                if nxt is None:
                    report.warn("%s: corrupt LogItem at byte %d and no later record; stopping", path, pos)
                    report.skipped += 1
                    report.garbage_bytes += report.size - pos
                    return
                report.warn("%s: corrupt LogItem at byte %d; resynchronised at byte %d", path, pos, nxt)
                report.skipped += 1
                report.garbage_bytes += nxt - pos
                fh.seek(nxt)
                continue
            if size_header > LOG_ITEM.size:
                fh.seek(pos + size_header)
            payload = fh.read(psize)
            if len(payload) < psize:
                report.warn("%s: torn record at byte %d (recording interrupted); stopping there", path, pos)
                report.stopped_at, report.torn_bytes = pos, report.size - pos
                return
            if compression == 1:
                try:
                    payload = zlib.decompress(payload[4:])  # qCompress: u32 big-endian size + zlib
                except zlib.error as exc:
                    report.warn("%s: record at byte %d: bad qCompress payload (%s); skipped", path, pos, exc)
                    report.skipped += 1
                    report._damage(pos)
                    continue
            elif compression != 0:
                report.warn("%s: record at byte %d: unknown compression %d; skipped", path, pos, compression)
                report.skipped += 1
                report._damage(pos)
                continue
            if not _plausible_time(t):  # a damaged stamp: the record cannot be placed in time
                report.warn("%s: record at byte %d: time %r is not a time; skipped", path, pos, t)
                report.skipped += 1
                report._damage(pos)
                continue
            yield LogRecord(rtype, version, t, payload, pos)


def _resync(fh: BinaryIO, start: int) -> int | None:
    fh.seek(start)
    carry = b""
    base = start
    while True:
        block = fh.read(1 << 20)
        if not block:
            return None
        data = carry + block
        i = data.find(ITEM_MAGIC_BYTES)
        if i >= 0:
            return base - len(carry) + i
        carry = data[-3:]
        base += len(block)


def _whole_records_end(path: Path, size_header: int) -> int:
    """Byte offset just after the last whole record (where an append must start)."""
    end = size_header
    size = path.stat().st_size
    with open(path, "rb") as fh:
        fh.seek(end)
        while True:
            item = fh.read(LOG_ITEM.size)
            if len(item) < LOG_ITEM.size:
                return end
            magic, sh, _t, _v, _time, _c, _o, psize = LOG_ITEM.unpack(item)
            if magic != ITEM_MAGIC or not LOG_ITEM.size <= sh <= 4096 or end + sh + psize > size:
                return end
            end += sh + psize
            fh.seek(end)


def read_messages(path: str | Path,
                  report: ReadReport | None = None) -> Iterator[tuple[bytes | bytearray, Stamp]]:
    """(message bytes, receive stamp) for every network message in a log or raw stream (bytes-like).

    ``report`` (optional) is filled with the counts and where a damaged or cut file stopped.
    """
    path = Path(path)
    report = report if report is not None else ReadReport(str(path))
    if path.is_dir():
        raise LogError(f"{path}: is a folder, not a sonar log")
    if not path.is_file():
        raise LogError(f"{path}: no such sonar log")
    if is_oculus_log(path):
        hdr = read_log_header(path)
        wall0_ns = int(round(hdr.wall_time_s * 1e9))
        for rec in iter_records(path, report):
            if rec.type != RT_OCULUS_SONAR:
                continue
            wall_ns = int(round(rec.wall_time_s * 1e9))
            mono_ns = hdr.monotonic_ns + (wall_ns - wall0_ns) if hdr.monotonic_ns else 0
            report.messages += 1
            yield rec.payload, Stamp(mono_ns, wall_ns)
    else:
        parser = StreamParser()
        zero = Stamp(0, 0)
        with open(path, "rb") as fh:
            while True:
                chunk = fh.read(1 << 20)
                if not chunk:
                    break
                report.size += len(chunk)
                for m in parser.feed(chunk):
                    report.messages += 1
                    yield m.data, zero
        report.skipped += parser.stats.malformed
        report.garbage_bytes += parser.stats.garbage_bytes
        if parser.stats.malformed or parser.stats.garbage_bytes:
            report.warn("%s: %d malformed headers, %d garbage bytes skipped", path, parser.stats.malformed,
                        parser.stats.garbage_bytes)
        if parser.pending_bytes:
            report.stopped_at, report.torn_bytes = report.size - parser.pending_bytes, parser.pending_bytes
            report.warn("%s: cut short: the last %d bytes (from byte %d) are an unfinished message", path,
                        report.torn_bytes, report.stopped_at)


def read_pings(path: str | Path, report: ReadReport | None = None) -> Iterator[ReceivedPing]:
    """Every valid SimplePingResult of an .oculus log or a raw stream, in order, with its stamp.

    ``report`` (optional) is filled with the counts and where a damaged or cut file stopped.
    """
    path = Path(path)
    report = report if report is not None else ReadReport(str(path))
    for data, stamp in read_messages(path, report):
        if len(data) < codec.HEADER_SIZE or data[:2] != codec.MAGIC:
            report.warn("%s: a record that is not an Oculus message; skipped", path)
            report.skipped += 1
            continue
        try:
            h = codec.Header.decode(data)
            if h.msg_id != codec.MSG_SIMPLE_PING_RESULT:
                continue
            ping = codec.SimplePing.decode(data, h)
        except codec.ProtocolError as exc:
            report.warn("%s: malformed ping skipped: %s", path, exc)
            report.skipped += 1
            continue
        report.pings += 1
        yield ReceivedPing(ping, stamp, data)


class OculusLogWriter:
    """Append network messages verbatim with their receive time to an .oculus log.

    Each record goes out in one write followed by a flush, so a killed process leaves
    every whole record readable. ``atomic=True`` (batch writers) writes ``name.part``
    and renames it on :meth:`close`, so an unfinished file never has the final name.
    An existing file is refused unless ``append`` (continue it: a torn tail left by a
    crash is cut first, the file's own start stamp is kept; monotonic stamps are only
    meaningful within one boot of the host) or ``overwrite``.
    """

    def __init__(self, path: str | Path, *, start: Stamp | None = None, atomic: bool = False,
                 fsync_interval_s: float | None = 2.0, append: bool = False, overwrite: bool = False):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.atomic = atomic
        self._target = self.path.with_name(self.path.name + ".part") if atomic else self.path
        self.records = 0
        self.bytes = 0
        self._fsync_interval = fsync_interval_s
        self._last_sync = time.monotonic()
        self._fh: BinaryIO | None = None
        if append and not atomic and self.path.exists() and self.path.stat().st_size > 0:
            hdr = read_log_header(self.path)  # raises LogError naming the file if it is not a log
            self.start = Stamp(hdr.monotonic_ns, int(round(hdr.wall_time_s * 1e9)))
            end = _whole_records_end(self.path, hdr.size_header)
            self._fh = open(self.path, "r+b")
            self._fh.truncate(end)
            self._fh.seek(end)
            return
        if self.path.exists() and not (overwrite or atomic or append):
            raise FileExistsError(f"{self.path}: exists (append to it or choose another name)")
        if start is None:
            start = Stamp(time.monotonic_ns(), time.time_ns())
        self.start = start
        self._fh = open(self._target, "wb")
        header = LOG_HEADER.pack(FILE_MAGIC, LOG_HEADER.size, b"Oculus", 1, 0, start.monotonic_ns,
                                 start.wall_ns * 1e-9)
        self._write(header)

    def _write(self, *parts: bytes | bytearray) -> None:
        if self._fh is None:
            raise ValueError(f"{self.path}: log already closed")
        for data in parts:
            self._fh.write(data)
            self.bytes += len(data)
        self._fh.flush()
        if self._fsync_interval is not None and time.monotonic() - self._last_sync > self._fsync_interval:
            os.fsync(self._fh.fileno())
            self._last_sync = time.monotonic()

    def write_message(self, message: bytes | bytearray, stamp: Stamp | None = None, record_type: int = RT_OCULUS_SONAR) -> None:
        """One network message (or other record payload) with its host receive time."""
        if stamp is None:
            stamp = Stamp(time.monotonic_ns(), time.time_ns())
        # wall time derived from the monotonic stamp keeps both clocks consistent on read-back
        wall_ns = self.start.wall_ns + (stamp.monotonic_ns - self.start.monotonic_ns)
        item = LOG_ITEM.pack(ITEM_MAGIC, LOG_ITEM.size, record_type, 1, wall_ns * 1e-9, 0, len(message),
                             len(message))
        self._write(item, message)
        self.records += 1

    def close(self) -> None:
        if self._fh is None:
            return
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        self._fh = None
        if self.atomic:
            self._target.replace(self.path)

    def abort(self) -> None:
        """Close and remove an atomic writer's unfinished .part file."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None
        if self.atomic:
            self._target.unlink(missing_ok=True)

    def __enter__(self) -> "OculusLogWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None and self.atomic:
            self.abort()
        else:
            self.close()
