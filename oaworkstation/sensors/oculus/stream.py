"""Byte-stream parser: arbitrary chunks in, whole Oculus messages out, never an exception.

TCP delivers the sonar's messages back to back in chunks of any size. The parser
scans for the 0x4F53 magic, checks that the header is plausible (known msgId,
bounded payloadSize, the right size for fixed-size messages, a consistent ping
structure as soon as it has arrived) before waiting for a payload, so garbage
that happens to contain "SO" cannot make it wait for (or allocate) gigabytes.
Malformed input is counted in :class:`ParserStats`, never raised.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Iterable, Iterator

from oaworkstation.sensors.oculus import codec
from oaworkstation.sensors.oculus.codec import (
    FIRE_V1_SIZE,
    FIRE_V2_SIZE,
    HEADER,
    HEADER_SIZE,
    MAGIC,
    MSG_DUMMY,
    MSG_SIMPLE_FIRE,
    MSG_SIMPLE_PING_RESULT,
    PING_V1,
    PING_V1_SIZE,
    PING_V2,
    PING_V2_SIZE,
    Header,
)

# Largest payload we accept for messages we do not decode (logs, user config, the full ping).
MAX_OTHER_PAYLOAD = 4 * 1024 * 1024
MAX_DUMMY_PAYLOAD = 64 * 1024
# Messages at least this big are filled in place (one copy) instead of through the buffer.
LARGE_MESSAGE = 128 * 1024


@dataclass
class ParserStats:
    messages: int = 0  # whole messages yielded
    bytes_in: int = 0
    garbage_bytes: int = 0  # bytes skipped while resynchronising
    malformed: int = 0  # headers or bodies rejected
    dummy: int = 0
    unknown: int = 0
    pings: int = 0

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class RawMessage:
    """One whole message as received: its header and its exact bytes."""

    header: Header
    data: bytes | bytearray  # large messages come as the bytearray they were assembled in
    decoded: codec.Message | None = None  # set by the parser for pings (it validated them)

    def decode(self) -> codec.Message:
        if self.decoded is None:
            self.decoded = codec.decode_message(self.data)
        return self.decoded


class StreamParser:
    """Feed bytes with :meth:`feed`; get whole messages; dummy and unknown ones are skipped."""

    def __init__(self, max_payload: int = codec.MAX_PAYLOAD, keep_dummy: bool = False):
        self.max_payload = max_payload
        self.keep_dummy = keep_dummy
        self.stats = ParserStats()
        self._buf = bytearray()
        self._msg: bytearray | None = None  # a large message being filled in place
        self._msg_view = memoryview(b"")
        self._msg_header: Header | None = None
        self._fill = 0

    @property
    def pending_bytes(self) -> int:
        """Bytes held while waiting for the rest of a message (bounded by max_payload + a chunk)."""
        return len(self._buf) + (self._fill if self._msg is not None else 0)

    def reset(self) -> None:
        """Forget partial data (after a reconnect the new stream starts at a message boundary)."""
        self._buf.clear()
        self._msg = None

    def feed(self, chunk: bytes | bytearray | memoryview) -> list[RawMessage]:
        """Take any number of bytes; return the messages they complete (never raises on content)."""
        mv = memoryview(chunk).cast("B") if not isinstance(chunk, (bytes, bytearray)) else memoryview(chunk)
        self.stats.bytes_in += len(mv)
        out: list[RawMessage] = []
        if self._msg is not None:
            # a large message is being filled in place: one copy of its bytes, no regrowing buffer
            take = min(len(self._msg) - self._fill, len(mv))
            self._msg_view[self._fill:self._fill + take] = mv[:take]
            self._fill += take
            if self._fill < len(self._msg):
                return out
            data, h = self._msg, self._msg_header
            assert h is not None  # set together with self._msg when the large message began
            self._msg = None
            self._msg_view.release()
            out.extend(self._finish(h, data))
            mv = mv[take:]
        self._buf += mv
        out.extend(self._drain())
        return out

    def feed_all(self, chunks: Iterable[bytes]) -> Iterator[RawMessage]:
        for c in chunks:
            yield from self.feed(c)

    # -------------------------------------------------------------------------
    def _check(self, buf: bytearray, h: Header) -> str | None:
        """Why this header cannot start a message (None: plausible so far)."""
        total = h.total_size
        mid = h.msg_id
        if mid == MSG_SIMPLE_PING_RESULT:
            if h.payload_size > self.max_payload:
                return f"payloadSize {h.payload_size} above the limit {self.max_payload}"
            v2 = h.msg_version == 2
            size = PING_V2_SIZE if v2 else PING_V1_SIZE
            if total < size:
                return f"ping payloadSize {h.payload_size} smaller than its structure"
            if len(buf) >= size:  # the ping structure has arrived: cross-check it
                if v2:
                    vals = PING_V2.unpack_from(buf, FIRE_V2_SIZE)
                    dsize, n_r, n_b, off, isz, _msz = vals[10], vals[12], vals[13], vals[18], vals[19], vals[20]
                else:
                    vals = PING_V1.unpack_from(buf, FIRE_V1_SIZE)
                    dsize, n_r, n_b, off, isz, _msz = vals[7], vals[9], vals[10], vals[11], vals[12], vals[13]
                if dsize > 3:
                    return f"dataSize {dsize}"
                # Blueprint's own check: payloadSize + 16 == imageOffset + imageSize
                if off + isz != total or n_r * n_b == 0 or size + 2 * n_b > off:
                    return "ping layout inconsistent with payloadSize"
                row = n_b * (dsize + 1)
                if isz != n_r * row and isz != n_r * (row + 4):
                    return "ping imageSize inconsistent with nRanges x nBeams"
        elif mid == MSG_SIMPLE_FIRE:
            if total not in (FIRE_V1_SIZE, FIRE_V2_SIZE):
                return f"fire payloadSize {h.payload_size}"
        elif mid == MSG_DUMMY:
            if h.payload_size > MAX_DUMMY_PAYLOAD:
                return f"dummy payloadSize {h.payload_size}"
        elif mid in codec.KNOWN_MSG_IDS:
            if h.payload_size > MAX_OTHER_PAYLOAD:
                return f"payloadSize {h.payload_size} of msgId 0x{mid:02X}"
        else:
            return f"unknown msgId 0x{mid:02X}"
        return None

    def _drain(self) -> Iterator[RawMessage]:
        buf = self._buf
        st = self.stats
        while True:
            if len(buf) < 2:
                return
            if buf[0] != MAGIC[0] or buf[1] != MAGIC[1]:
                i = buf.find(MAGIC, 1)
                drop = (len(buf) - 1) if i < 0 else i
                if drop <= 0:
                    return
                st.garbage_bytes += drop
                del buf[:drop]
                continue
            if len(buf) < HEADER_SIZE:
                return
            oid, src, dst, mid, ver, size, spare = HEADER.unpack_from(buf, 0)
            h = Header(mid, ver, size, src, dst, spare, oid)
            why = self._check(buf, h)
            if why is not None and why.startswith("unknown msgId") and size <= MAX_DUMMY_PAYLOAD:
                # maybe a small message of a type we do not know: skip it whole if it is well framed
                end = h.total_size
                if len(buf) < end + 2:
                    return  # bounded wait (<= 64 KB) for the rest and the next header's magic
                if buf[end:end + 2] == MAGIC:
                    st.unknown += 1
                    del buf[:end]
                    continue
            if why is not None:
                st.malformed += 1
                st.garbage_bytes += 2
                del buf[:2]
                continue
            total = h.total_size
            if len(buf) < total:
                struct_seen = mid != MSG_SIMPLE_PING_RESULT or len(buf) >= (PING_V2_SIZE if ver == 2 else PING_V1_SIZE)
                if total >= LARGE_MESSAGE and struct_seen:  # commit only after the ping structure checked out
                    self._msg = bytearray(total)
                    self._msg_view = memoryview(self._msg)
                    self._msg_view[:len(buf)] = buf
                    self._fill = len(buf)
                    self._msg_header = h
                    buf.clear()
                return
            data = buf[:total] if total >= LARGE_MESSAGE else bytes(buf[:total])
            del buf[:total]
            yield from self._finish(h, data)

    def _finish(self, h: Header, data: bytes | bytearray) -> list[RawMessage]:
        """Account for one whole framed message; a ping that does not decode is rescanned."""
        st = self.stats
        if h.msg_id == MSG_DUMMY:
            st.dummy += 1
            if not self.keep_dummy:
                return []
        decoded = None
        if h.msg_id == MSG_SIMPLE_PING_RESULT:
            try:
                decoded = codec.SimplePing.decode(data, h)
            except codec.ProtocolError:
                st.malformed += 1
                # the header lied: rescan inside what we took for its body
                self._buf[:0] = memoryview(data)[2:]
                st.garbage_bytes += 2
                return []
            st.pings += 1
        st.messages += 1
        return [RawMessage(h, data, decoded)]


def iter_raw_messages(data: bytes, chunk: int = 1 << 20) -> Iterator[RawMessage]:
    """Every whole message of a raw byte stream held in memory."""
    parser = StreamParser()
    mv = memoryview(data)
    for i in range(0, len(mv), chunk):
        yield from parser.feed(mv[i:i + chunk])


