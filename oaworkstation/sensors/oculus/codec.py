"""Oculus network protocol: decode and encode every structure we use.

Wire facts (little-endian, packed) are in ../shared/reference/oculus-protocol.md.
Decoding is validation first: every inconsistency raises :class:`ProtocolError`
naming the field, so the stream parser can count a malformed message and go on.
Images are zero-copy views of the received bytes when the layout allows it.
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass, field, replace
from typing import Union

import numpy as np

OCULUS_ID = 0x4F53
MAGIC = b"SO"  # OCULUS_ID as little-endian bytes

MSG_SIMPLE_FIRE = 0x15
MSG_PING_RESULT = 0x22
MSG_SIMPLE_PING_RESULT = 0x23
MSG_USER_CONFIG = 0x55
MSG_LOGS = 0x80
MSG_DUMMY = 0xFF
# The status broadcast's msgId is not documented; we send 0 and accept any on UDP.
MSG_STATUS = 0x00
KNOWN_MSG_IDS = {MSG_SIMPLE_FIRE, MSG_PING_RESULT, MSG_SIMPLE_PING_RESULT, MSG_USER_CONFIG, MSG_LOGS,
                 MSG_DUMMY}

# fire flags
FLAG_RANGE_METRES = 0x01
FLAG_16BIT = 0x02
FLAG_SEND_GAIN = 0x04
FLAG_SIMPLE = 0x08
FLAG_GAIN_ASSIST = 0x10
FLAG_512_BEAMS = 0x40
EXT_FLAG_32BIT = 0x200

PING_RATES = {"normal": 0, "high": 1, "highest": 2, "low": 3, "lowest": 4, "standby": 5}
PING_RATE_HZ = {0: 10.0, 1: 15.0, 2: 40.0, 3: 5.0, 4: 2.0, 5: 0.0}
DATA_SIZE_BITS = {0: 8, 1: 16, 2: 24, 3: 32}
BITS_DATA_SIZE = {v: k for k, v in DATA_SIZE_BITS.items()}
PART_NUMBERS = {1032: "M750d", 2419: "MT750d", 1434: "MD750d"}

HEADER = struct.Struct("<HHHHHIH")  # 16
FIRE_V1 = struct.Struct("<BBBBBdddd")  # 37 -> 53 with header
FIRE_V2_EXT = struct.Struct("<I8I")  # 36 -> 89
PING_V1 = struct.Struct("<IIddddIBdHHIII")  # 69 -> 122
PING_V2 = struct.Struct("<IIddddddddBdHH4IIII")  # 113 -> 202
STATUS = struct.Struct("<IHHI6IIII6B8dd")  # 126 -> 142

HEADER_SIZE = HEADER.size
FIRE_V1_SIZE = HEADER_SIZE + FIRE_V1.size
FIRE_V2_SIZE = FIRE_V1_SIZE + FIRE_V2_EXT.size
PING_V1_SIZE = FIRE_V1_SIZE + PING_V1.size
PING_V2_SIZE = FIRE_V2_SIZE + PING_V2.size
STATUS_SIZE = HEADER_SIZE + STATUS.size
assert (FIRE_V1_SIZE, FIRE_V2_SIZE, PING_V1_SIZE, PING_V2_SIZE, STATUS_SIZE) == (53, 89, 122, 202, 142)

MAX_PAYLOAD = 64 * 1024 * 1024  # 4096 ranges x 1024 beams x 32-bit + gains is < 17 MB


class ProtocolError(ValueError):
    """Bytes that are not a valid Oculus message; the message names the field."""


@dataclass
class Header:
    msg_id: int
    msg_version: int = 0
    payload_size: int = 0
    src_device_id: int = 0
    dst_device_id: int = 0
    spare2: int = 0
    oculus_id: int = OCULUS_ID

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview, offset: int = 0) -> "Header":
        if len(data) - offset < HEADER_SIZE:
            raise ProtocolError(f"header: {len(data) - offset} bytes, need {HEADER_SIZE}")
        oid, src, dst, mid, ver, size, spare = HEADER.unpack_from(data, offset)
        if oid != OCULUS_ID:
            raise ProtocolError(f"header.oculusId: 0x{oid:04X}, expected 0x{OCULUS_ID:04X}")
        return cls(mid, ver, size, src, dst, spare, oid)

    def encode(self) -> bytes:
        return HEADER.pack(self.oculus_id, self.src_device_id, self.dst_device_id, self.msg_id,
                           self.msg_version, self.payload_size, self.spare2)

    @property
    def total_size(self) -> int:
        return HEADER_SIZE + self.payload_size


def _struct_version(msg_version: int) -> int:
    """msgVersion 0 or 1 means version 1 (Blueprint's client sends 0), 2 means version 2."""
    return 2 if msg_version == 2 else 1


@dataclass
class FireMessage:
    """OculusSimpleFireMessage v1/v2 (and the echo inside a ping result)."""

    master_mode: int = 1
    ping_rate: int = 1
    network_speed: int = 0xFF
    gamma: int = 127
    flags: int = FLAG_RANGE_METRES | FLAG_SIMPLE | FLAG_512_BEAMS
    range: float = 2.0
    gain_percent: float = 50.0
    speed_of_sound: float = 0.0
    salinity: float = 0.0
    ext_flags: int = 0
    reserved: tuple[int, ...] = (0,) * 8
    version: int = 2
    header: Header | None = None

    # convenient views of the flags ------------------------------------------
    @property
    def range_in_metres(self) -> bool:
        return bool(self.flags & FLAG_RANGE_METRES)

    @property
    def beams_512(self) -> bool:
        return bool(self.flags & FLAG_512_BEAMS)

    @property
    def send_gain(self) -> bool:
        return bool(self.flags & FLAG_SEND_GAIN)

    @property
    def data_bits(self) -> int:
        """Sample depth this fire message asks for."""
        if self.version == 2 and self.ext_flags & EXT_FLAG_32BIT:
            return 32
        return 16 if self.flags & FLAG_16BIT else 8

    @classmethod
    def decode_body(cls, data: bytes | bytearray | memoryview, version: int, offset: int = HEADER_SIZE,
                    header: Header | None = None) -> "FireMessage":
        need = offset + (FIRE_V2_SIZE if version == 2 else FIRE_V1_SIZE) - HEADER_SIZE
        if len(data) < need:
            raise ProtocolError(f"fire v{version}: {len(data)} bytes, need {need}")
        mm, rate, net, gamma, flags, rng, gain, sos, sal = FIRE_V1.unpack_from(data, offset)
        ext, reserved = 0, (0,) * 8
        if version == 2:
            vals = FIRE_V2_EXT.unpack_from(data, offset + FIRE_V1.size)
            ext, reserved = vals[0], tuple(vals[1:])
        return cls(mm, rate, net, gamma, flags, rng, gain, sos, sal, ext, reserved, version, header)

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview) -> "FireMessage":
        h = Header.decode(data)
        if h.msg_id != MSG_SIMPLE_FIRE:
            raise ProtocolError(f"fire: msgId 0x{h.msg_id:02X} is not SimpleFire (0x15)")
        total = h.total_size
        if total == FIRE_V2_SIZE:
            version = 2
        elif total == FIRE_V1_SIZE:
            version = 1
        else:
            raise ProtocolError(f"fire: payloadSize {h.payload_size} fits neither v1 (37) nor v2 (73)")
        if len(data) < total:
            raise ProtocolError(f"fire: {len(data)} bytes, payloadSize says {total}")
        return cls.decode_body(data, version, HEADER_SIZE, h)

    def encode_body(self) -> bytes:
        body = FIRE_V1.pack(self.master_mode, self.ping_rate, self.network_speed, self.gamma, self.flags,
                            self.range, self.gain_percent, self.speed_of_sound, self.salinity)
        if self.version == 2:
            body += FIRE_V2_EXT.pack(self.ext_flags, *self.reserved)
        return body

    def encode(self, src_device_id: int = 0, dst_device_id: int = 0) -> bytes:
        body = self.encode_body()
        h = self.header
        msg_version = h.msg_version if h is not None else self.version
        if _struct_version(msg_version) != self.version:
            msg_version = self.version
        head = Header(MSG_SIMPLE_FIRE, msg_version, len(body),
                      h.src_device_id if h else src_device_id, h.dst_device_id if h else dst_device_id,
                      h.spare2 if h else 0)
        return head.encode() + body


@dataclass
class StatusMessage:
    """OculusStatusMsg, broadcast by UDP about once a second."""

    device_id: int
    device_type: int = 1
    part_number: int = 1032
    status: int = 0
    version_info: tuple[int, ...] = (0,) * 6
    ip_addr: str = "127.0.0.1"
    ip_mask: str = "255.0.0.0"
    connected_ip_addr: str = "0.0.0.0"
    mac_address: tuple[int, ...] = (0,) * 6
    temperatures: tuple[float, ...] = (0.0,) * 8
    pressure: float = 0.0
    header: Header | None = None

    @property
    def model(self) -> str:
        return PART_NUMBERS.get(self.part_number, f"unknown part {self.part_number}")

    def status_bits(self) -> dict:
        """The decoded status word (master state, pause reason, temperature and transmit alarms)."""
        s = self.status
        return {"master_state": s & 0x7, "pause_reason": (s >> 3) & 0x7,
                "high_temperature": bool(s & (1 << 14)), "over_temperature": bool(s & (1 << 15)),
                "transmit_error": bool(s & (1 << 16))}

    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview) -> "StatusMessage":
        h = Header.decode(data)
        if len(data) < STATUS_SIZE:
            raise ProtocolError(f"status: {len(data)} bytes, need {STATUS_SIZE}")
        v = STATUS.unpack_from(data, HEADER_SIZE)
        dev_id, dev_type, part, status = v[0:4]
        version = tuple(v[4:10])
        ip, mask, conn = (_ip_from_wire(x) for x in v[10:13])
        mac = tuple(v[13:19])
        temps = tuple(v[19:27])
        return cls(dev_id, dev_type, part, status, version, ip, mask, conn, mac, temps, v[27], h)

    def encode(self) -> bytes:
        body = STATUS.pack(self.device_id, self.device_type, self.part_number, self.status,
                           *self.version_info, _ip_to_wire(self.ip_addr), _ip_to_wire(self.ip_mask),
                           _ip_to_wire(self.connected_ip_addr), *self.mac_address, *self.temperatures,
                           self.pressure)
        h = self.header or Header(MSG_STATUS, 0, 0, self.device_id & 0xFFFF)
        return replace(h, payload_size=len(body)).encode() + body


def _ip_from_wire(value: int) -> str:
    """ipAddr is in network byte order inside a little-endian u32: the first byte is the first octet."""
    b = struct.pack("<I", value)
    return ".".join(str(x) for x in b)


def _ip_to_wire(ip: str) -> int:
    parts = [int(p) for p in ip.split(".")]
    if len(parts) != 4 or not all(0 <= p <= 255 for p in parts):
        raise ValueError(f"bad IPv4 address {ip!r}")
    return struct.unpack("<I", bytes(parts))[0]


_DTYPES: dict[int, np.dtype[np.unsignedinteger]] = {1: np.dtype("<u1"), 2: np.dtype("<u2"), 4: np.dtype("<u4")}


@dataclass
class SimplePing:
    """OculusSimplePingResult v1/v2 with its bearing table, image and optional per-row gains.

    ``image`` is (n_ranges, n_beams) in the native sample type (uint8/16/32; 24-bit
    samples widen to uint32), gain words removed. ``gap`` and ``trailer`` keep the
    bytes between the bearing table and imageOffset and after the image, so that
    ``encode()`` reproduces a received message byte for byte.
    """

    fire: FireMessage
    ping_id: int
    status: int
    frequency_hz: float
    temperature_c: float
    pressure_bar: float
    speed_of_sound_used: float
    ping_start_time: float
    data_size: int
    range_resolution_m: float
    n_ranges: int
    n_beams: int
    image_offset: int
    image_size: int
    message_size: int
    bearings_raw: np.ndarray  # int16, 1/100 degree
    image: np.ndarray
    gains: np.ndarray | None = None  # uint32 per row (drivers disagree u32/f32; we keep the raw word)
    heading_deg: float = 0.0
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    spare: tuple[int, ...] = (0, 0, 0, 0)
    gap: bytes = b""
    trailer: bytes = b""
    header: Header = field(default_factory=lambda: Header(MSG_SIMPLE_PING_RESULT, 2))
    _sample_bytes: bytes | None = field(default=None, repr=False)

    # the interface others use -------------------------------------------------
    @property
    def version(self) -> int:
        return self.fire.version

    @property
    def msg_version(self) -> int:
        """The header's msgVersion as sent (0 and 1 both mean version 1)."""
        return self.header.msg_version

    @property
    def master_mode(self) -> int:
        return self.fire.master_mode

    @property
    def range_m(self) -> float:
        return self.fire.range

    @property
    def gain_percent(self) -> float:
        return self.fire.gain_percent

    @property
    def data_bits(self) -> int:
        return DATA_SIZE_BITS[self.data_size]

    @property
    def bytes_per_sample(self) -> int:
        return self.data_bits // 8

    @property
    def has_gain(self) -> bool:
        return self.gains is not None

    @property
    def bearings_deg(self) -> np.ndarray:
        return self.bearings_raw.astype(np.float64) / 100.0

    @property
    def ranges_m(self) -> np.ndarray:
        """Range of each bin centre: (i + 0.5) * rangeResolution (the project's convention)."""
        return (np.arange(self.n_ranges) + 0.5) * self.range_resolution_m

    @property
    def src_device_id(self) -> int:
        return self.header.src_device_id

    def sample_bytes(self) -> bytes:
        """The n_ranges x n_beams samples, row-major, little-endian at their native width."""
        if self._sample_bytes is not None:
            return self._sample_bytes
        if self.data_size == 2:
            u = np.ascontiguousarray(self.image, dtype="<u4").view(np.uint8).reshape(-1, 4)[:, :3]
            return u.tobytes()
        return np.ascontiguousarray(self.image, dtype=_DTYPES[self.bytes_per_sample]).tobytes()

    def image_sha256(self) -> str:
        return hashlib.sha256(self.sample_bytes()).hexdigest()

    # decode -------------------------------------------------------------------
    @classmethod
    def decode(cls, data: bytes | bytearray | memoryview, header: Header | None = None) -> "SimplePing":
        data = memoryview(data).cast("B") if not isinstance(data, (bytes, bytearray)) else data
        h = header or Header.decode(data)
        if h.msg_id != MSG_SIMPLE_PING_RESULT:
            raise ProtocolError(f"ping: msgId 0x{h.msg_id:02X} is not SimplePingResult (0x23)")
        total = h.total_size
        if len(data) < total:
            raise ProtocolError(f"ping: {len(data)} bytes, header.payloadSize needs {total}")
        version = _struct_version(h.msg_version)
        struct_size = PING_V2_SIZE if version == 2 else PING_V1_SIZE
        if total < struct_size:
            raise ProtocolError(f"ping v{version}: payloadSize {h.payload_size} is smaller than the "
                                f"{struct_size - HEADER_SIZE}-byte ping structure")
        fire = FireMessage.decode_body(data, version, HEADER_SIZE, None)
        heading = pitch = roll = 0.0
        spare: tuple[int, ...] = (0, 0, 0, 0)
        if version == 2:
            v = PING_V2.unpack_from(data, FIRE_V2_SIZE)
            (ping_id, status, freq, temp, press, heading, pitch, roll, sos_used, t0, dsize, res,
             n_r, n_b) = v[:14]
            spare = tuple(v[14:18])
            img_off, img_size, msg_size = v[18:21]
        else:
            (ping_id, status, freq, temp, press, sos_used, t0, dsize, res, n_r, n_b, img_off, img_size,
             msg_size) = PING_V1.unpack_from(data, FIRE_V1_SIZE)
        if dsize not in DATA_SIZE_BITS:
            raise ProtocolError(f"ping {ping_id}: dataSize {dsize} is not 0/1/2/3")
        if n_b == 0 or n_r == 0:
            raise ProtocolError(f"ping {ping_id}: empty image (nRanges {n_r}, nBeams {n_b})")
        bear_end = struct_size + 2 * n_b
        if bear_end > img_off:
            raise ProtocolError(f"ping {ping_id}: imageOffset {img_off} overlaps the bearing table "
                                f"(ends at {bear_end})")
        if img_off + img_size > total:
            raise ProtocolError(f"ping {ping_id}: imageOffset {img_off} + imageSize {img_size} exceeds the "
                                f"message ({total} bytes)")
        bps = DATA_SIZE_BITS[dsize] // 8
        row_plain = n_b * bps
        if img_size == n_r * row_plain:
            with_gain = False
        elif img_size == n_r * (row_plain + 4):
            with_gain = True
        else:
            raise ProtocolError(f"ping {ping_id}: imageSize {img_size} is neither nRanges x nBeams x "
                                f"{bps} ({n_r * row_plain}) nor that plus 4 gain bytes per row "
                                f"({n_r * (row_plain + 4)})")
        if not np.isfinite(res) or res <= 0:
            raise ProtocolError(f"ping {ping_id}: rangeResolution {res} is not positive")
        bearings = np.frombuffer(data, dtype="<i2", count=n_b, offset=struct_size)
        gains = None
        sample_bytes = None
        if with_gain:
            rows = np.frombuffer(data, dtype=np.uint8, count=img_size, offset=img_off).reshape(n_r, row_plain + 4)
            gains = np.ascontiguousarray(rows[:, :4]).view("<u4").reshape(n_r)
            body = rows[:, 4:]  # a strided view: rows keep their gain word, no copy
        else:
            body = np.frombuffer(data, dtype=np.uint8, count=img_size, offset=img_off).reshape(n_r, row_plain)
        if bps == 3:
            sample_bytes = body.tobytes()
            wide = np.zeros((n_r, n_b, 4), np.uint8)
            wide[:, :, :3] = body.reshape(n_r, n_b, 3)
            image = wide.view("<u4").reshape(n_r, n_b)
        else:
            image = body.view(_DTYPES[bps])
        # views into the received bytes are read-only, so no consumer can alter what gets recorded
        image.flags.writeable = False
        bearings.flags.writeable = False
        gap = bytes(data[bear_end:img_off])
        trailer = bytes(data[img_off + img_size:total])
        return cls(fire, ping_id, status, freq, temp, press, sos_used, t0, dsize, res, n_r, n_b, img_off,
                   img_size, msg_size, bearings, image, gains, heading, pitch, roll, spare, gap, trailer, h,
                   sample_bytes)

    # encode -------------------------------------------------------------------
    def encode(self) -> bytes:
        """The message bytes; payloadSize/imageOffset/imageSize/messageSize follow the content."""
        version = self.version
        struct_size = PING_V2_SIZE if version == 2 else PING_V1_SIZE
        n_r, n_b = self.image.shape
        bps = self.bytes_per_sample
        samples = self.sample_bytes() if self._sample_bytes is None else self._sample_bytes
        if len(samples) != n_r * n_b * bps:
            raise ValueError("image does not match n_ranges x n_beams x bytes per sample")
        if self.gains is not None:
            rows = np.frombuffer(samples, np.uint8).reshape(n_r, n_b * bps)
            g = np.ascontiguousarray(self.gains, dtype="<u4").view(np.uint8).reshape(n_r, 4)
            image_bytes = np.concatenate([g, rows], axis=1).tobytes()
        else:
            image_bytes = samples
        img_off = struct_size + 2 * n_b + len(self.gap)
        total = img_off + len(image_bytes) + len(self.trailer)
        head = replace(self.header, msg_id=MSG_SIMPLE_PING_RESULT, payload_size=total - HEADER_SIZE)
        if _struct_version(head.msg_version) != version:
            head = replace(head, msg_version=version)
        out = bytearray(head.encode())
        out += self.fire.encode_body()
        common = (self.ping_id, self.status, self.frequency_hz, self.temperature_c, self.pressure_bar)
        if version == 2:
            out += PING_V2.pack(*common, self.heading_deg, self.pitch_deg, self.roll_deg,
                                self.speed_of_sound_used, float(self.ping_start_time), self.data_size,
                                self.range_resolution_m, n_r, n_b, *self.spare, img_off, len(image_bytes),
                                total)
        else:
            out += PING_V1.pack(*common, self.speed_of_sound_used, int(self.ping_start_time) & 0xFFFFFFFF,
                                self.data_size, self.range_resolution_m, n_r, n_b, img_off, len(image_bytes),
                                total)
        out += np.ascontiguousarray(self.bearings_raw, dtype="<i2").tobytes()
        out += self.gap
        out += image_bytes
        out += self.trailer
        return bytes(out)

    @classmethod
    def build(cls, image: np.ndarray, bearings_deg: np.ndarray, range_resolution_m: float,
              fire: FireMessage | None = None, *, data_bits: int | None = None, gains: np.ndarray | None = None,
              ping_id: int = 0, status: int = 0, frequency_hz: float = 750e3, temperature_c: float = 20.0,
              pressure_bar: float = 0.0, speed_of_sound_used: float = 1481.0, ping_start_time: float = 0.0,
              src_device_id: int = 0, msg_version: int | None = None, gap: bytes = b"",
              echo_ping_rate: int | None = None) -> "SimplePing":
        """A ping from an image (n_ranges, n_beams) of unsigned integers; fields are made consistent."""
        fire = replace(fire) if fire is not None else FireMessage()
        image = np.asarray(image)
        if image.ndim != 2:
            raise ValueError(f"image must be 2-D (n_ranges, n_beams), got shape {image.shape}")
        n_r, n_b = image.shape
        bits = data_bits or {1: 8, 2: 16, 4: 32}.get(image.dtype.itemsize, 8)
        if bits not in BITS_DATA_SIZE:
            raise ValueError(f"data_bits must be 8, 16, 24 or 32, got {bits}")
        native = np.uint32 if bits == 24 else _DTYPES[bits // 8].type
        if np.any(image < 0) or (image.size and int(image.max()) >= (1 << bits)):
            raise ValueError(f"image values do not fit in {bits} bits")
        image = np.ascontiguousarray(image.astype(native, copy=False))
        bearings_raw = np.round(np.asarray(bearings_deg, float) * 100.0).astype("<i2")
        if bearings_raw.shape != (n_b,):
            raise ValueError(f"bearings: {bearings_raw.shape[0]} values for {n_b} beams")
        if gains is not None:
            gains = np.asarray(gains, dtype=np.uint32).reshape(n_r)
            fire.flags |= FLAG_SEND_GAIN
        if echo_ping_rate is not None:
            fire.ping_rate = echo_ping_rate
        version = fire.version
        struct_size = PING_V2_SIZE if version == 2 else PING_V1_SIZE
        bps = bits // 8
        img_size = n_r * (n_b * bps + (4 if gains is not None else 0))
        img_off = struct_size + 2 * n_b + len(gap)
        head = Header(MSG_SIMPLE_PING_RESULT, version if msg_version is None else msg_version,
                      img_off + img_size - HEADER_SIZE, src_device_id)
        return cls(fire, ping_id, status, frequency_hz, temperature_c, pressure_bar, speed_of_sound_used,
                   ping_start_time, BITS_DATA_SIZE[bits], float(range_resolution_m), n_r, n_b, img_off, img_size,
                   img_off + img_size, bearings_raw, image, gains, gap=gap, header=head)


Message = Union[FireMessage, SimplePing, StatusMessage, Header]


def decode_message(data: bytes | bytearray | memoryview) -> Message:
    """Decode one whole message; unknown or undocumented messages come back as their Header."""
    h = Header.decode(data)
    if h.msg_id == MSG_SIMPLE_PING_RESULT:
        return SimplePing.decode(data, h)
    if h.msg_id == MSG_SIMPLE_FIRE:
        return FireMessage.decode(data)
    if h.total_size == STATUS_SIZE and h.msg_id not in KNOWN_MSG_IDS:
        return StatusMessage.decode(data)
    return h


def ping_summary(ping: SimplePing) -> dict:
    """The one-line JSON record of `oaw sonar info` and `oaw sonar listen` (its keys are an interface other tools read)."""
    b = ping.bearings_deg
    return {
        "ping_id": int(ping.ping_id),
        "msg_version": int(ping.msg_version),
        "master_mode": int(ping.master_mode),
        "frequency_hz": float(ping.frequency_hz),
        "range_m": float(ping.range_m),
        "gain_percent": float(ping.gain_percent),
        "speed_of_sound_used": float(ping.speed_of_sound_used),
        "range_resolution_m": float(ping.range_resolution_m),
        "n_ranges": int(ping.n_ranges),
        "n_beams": int(ping.n_beams),
        "data_bits": int(ping.data_bits),
        "has_gain": bool(ping.has_gain),
        "bearing_first_deg": float(b[0]),
        "bearing_last_deg": float(b[-1]),
        "image_sha256": ping.image_sha256(),
        "image_mean": float(ping.image.mean(dtype=np.float64)),
    }
