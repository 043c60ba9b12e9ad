"""JPEG + EXIF for stereo frames: standard tags and a versioned JSON UserComment.

Each stereo JPEG carries (piexif):
  0th IFD  Make, Model
  Exif IFD DateTimeOriginal, SubSecTimeOriginal, OffsetTimeOriginal (UTC host wall
           time of reception), BodySerialNumber, ExposureTime, UserComment.
The UserComment is ASCII JSON (schema ``METADATA_SCHEMA_VERSION``)::

  {"schema_version": 1, "frame_index": 17,
   "timestamp_ns": {"monotonic": ..., "wall": ...},      # host receive time
   "camera": {"make", "model", "serial_number", "resolution", "fps", "backend"},
   "imu": {"orientation_xyzw": [4], "linear_acceleration_mps2": [3],
           "angular_velocity_radps": [3]} | null,
   "temperatures_c": {"imu": .., "left": .., "right": ..} | {},
   "exposure": {"exposure_time_s", "exposure_percent", "gain_percent"},
   "sdk_pose": {"camera_to_world": 4x4, "source": ..} | null,
   "slam_pose": {...} | null, ...}

A reader returns the image and this dict; every failure names the file.
"""

from __future__ import annotations

import json
import struct
from datetime import datetime, timezone
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import piexif
import piexif.helper

from oaworkstation.timebase import Stamp

METADATA_SCHEMA_VERSION = 1
DEFAULT_MAKE = "Stereolabs"
DEFAULT_MODEL = "ZED2"
_ASCII_PREFIX = b"ASCII\x00\x00\x00"


class MetadataError(ValueError):
    """A stereo JPEG whose image or metadata cannot be used; the message names the file."""


def _list(v: Any) -> Any:
    if v is None:
        return None
    return np.asarray(v, dtype=float).tolist()


def build_metadata(frame_index: int, stamp: Stamp, *, camera: dict | None = None, imu: dict | None = None,
                   temperatures_c: dict | None = None, exposure: dict | None = None,
                   sdk_pose: dict | None = None, slam_pose: dict | None = None, **extra: Any) -> dict:
    """The UserComment dict of one frame (JSON-ready: numpy values become lists)."""
    md: dict[str, Any] = {
        "schema_version": METADATA_SCHEMA_VERSION,
        "frame_index": int(frame_index),
        "timestamp_ns": {"monotonic": int(stamp.monotonic_ns), "wall": int(stamp.wall_ns)},
        "camera": dict(camera or {}),
        "imu": None,
        "temperatures_c": {k: float(v) for k, v in (temperatures_c or {}).items()},
        "exposure": dict(exposure or {}),
        "sdk_pose": None,
        "slam_pose": None,
    }
    if imu is not None:
        md["imu"] = {k: (_list(v) if not isinstance(v, (int, float, str)) else v) for k, v in imu.items()}
    for name, pose in (("sdk_pose", sdk_pose), ("slam_pose", slam_pose)):
        if pose is not None:
            md[name] = {k: (_list(v) if isinstance(v, (np.ndarray, list, tuple)) else v) for k, v in pose.items()}
    md.update(extra)
    return md


def stamp_of(metadata: dict, source: str = "<metadata>") -> Stamp:
    try:
        ts = metadata["timestamp_ns"]
        return Stamp(int(ts["monotonic"]), int(ts["wall"]))
    except (KeyError, TypeError, ValueError):
        raise MetadataError(f"{source}: metadata has no timestamp_ns.monotonic/wall") from None


def _rational(value_s: float) -> tuple[int, int]:
    f = Fraction(float(value_s)).limit_denominator(1_000_000)
    return (f.numerator, f.denominator) if f.numerator > 0 else (0, 1)


def exif_bytes(metadata: dict) -> bytes:
    """The APP1 EXIF payload for a frame's metadata (standard tags + JSON UserComment)."""
    ts = metadata.get("timestamp_ns") or {}
    wall_ns = int(ts.get("wall", 0))
    dt = datetime.fromtimestamp(wall_ns // 1_000_000_000, timezone.utc)
    cam = metadata.get("camera") or {}
    exif: dict[int, Any] = {
        piexif.ExifIFD.DateTimeOriginal: dt.strftime("%Y:%m:%d %H:%M:%S").encode(),
        piexif.ExifIFD.SubSecTimeOriginal: f"{(wall_ns % 1_000_000_000) // 1000:06d}".encode(),
        piexif.ExifIFD.OffsetTimeOriginal: b"+00:00",
        piexif.ExifIFD.BodySerialNumber: str(cam.get("serial_number", "")).encode(),
        piexif.ExifIFD.UserComment: _ASCII_PREFIX + json.dumps(metadata, separators=(",", ":")).encode("ascii"),
    }
    exposure = (metadata.get("exposure") or {}).get("exposure_time_s")
    if exposure is not None and float(exposure) > 0:
        exif[piexif.ExifIFD.ExposureTime] = _rational(float(exposure))
    zeroth = {piexif.ImageIFD.Make: str(cam.get("make", DEFAULT_MAKE)).encode(),
              piexif.ImageIFD.Model: str(cam.get("model", DEFAULT_MODEL)).encode()}
    return piexif.dump({"0th": zeroth, "Exif": exif})


def insert_exif(jpeg: bytes, exif: bytes) -> bytes:
    """Put an EXIF APP1 segment right after SOI, replacing a leading JFIF APP0 (EXIF and JFIF
    are exclusive, as in camera files) and any EXIF block already there."""
    if jpeg[:2] != b"\xff\xd8":
        raise MetadataError("not a JPEG stream (no SOI marker)")
    if len(exif) + 2 > 0xFFFF:
        raise MetadataError(f"EXIF block of {len(exif)} bytes is larger than one APP1 segment")
    app1 = b"\xff\xe1" + (len(exif) + 2).to_bytes(2, "big") + exif
    rest = jpeg[2:]
    while rest[:2] == b"\xff\xe0" or (rest[:2] == b"\xff\xe1" and rest[4:10] == b"Exif\x00\x00"):
        rest = rest[2 + int.from_bytes(rest[2:4], "big"):]
    return b"\xff\xd8" + app1 + rest


def encode_jpeg(image: np.ndarray, metadata: dict, quality: int = 90) -> bytes:
    """BGR uint8 image -> JPEG bytes with the frame's EXIF (cv2.imencode releases the GIL)."""
    import cv2

    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise MetadataError("JPEG encoding failed")
    # piexif.dump builds the tags; we splice its payload in (piexif.insert would re-parse the JPEG).
    return insert_exif(buf.tobytes(), exif_bytes(metadata))


def _app1_exif(data: bytes) -> bytes | None:
    """The raw EXIF payload of the first APP1 'Exif' segment (walks markers up to SOS)."""
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xDA:  # start of scan: no more headers
            return None
        seg_len = int.from_bytes(data[i + 2:i + 4], "big")
        if marker == 0xE1 and data[i + 4:i + 10] == b"Exif\x00\x00":
            return data[i + 4:i + 2 + seg_len]
        i += 2 + seg_len
    return None


# TIFF field types -> bytes per value (TIFF 6.0, section 2; EXIF 2.3 adds none of its own)
_TIFF_TYPE_SIZE = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 6: 1, 7: 1, 8: 2, 9: 4, 10: 8, 11: 4, 12: 8}
_IFD_POINTERS = (0x8769, 0x8825, 0xA005)  # Exif, GPS and Interoperability sub-IFDs


def _check_tiff_bounds(tiff: bytes, source: str) -> None:
    """Refuse an EXIF block whose IFD entries point or reach past its end.

    piexif trusts the counts: a damaged count (billions of values) makes it loop
    for minutes. Walking the IFDs first bounds the work by the block's size
    (struct reads: this runs on every frame a session reader opens).
    """
    if len(tiff) < 8 or tiff[:2] not in (b"II", b"MM"):
        raise MetadataError(f"{source}: EXIF block has no TIFF header")
    e = "<" if tiff[:2] == b"II" else ">"
    u16, u32, entry_fmt = struct.Struct(e + "H"), struct.Struct(e + "I"), struct.Struct(e + "HHII")
    end = len(tiff)

    def past(at: int) -> MetadataError:
        return MetadataError(f"{source}: EXIF block damaged (offset {at} past its {end} bytes)")

    try:
        pending, seen = [(u32.unpack_from(tiff, 4)[0], True)], set()  # (IFD offset, in the IFD0 -> IFD1 chain)
        while pending:
            ifd, chained = pending.pop()
            if ifd == 0 or ifd in seen:
                continue
            seen.add(ifd)
            if ifd + 2 > end:
                raise past(ifd)
            n = u16.unpack_from(tiff, ifd)[0]
            if ifd + 2 + 12 * n > end:
                raise past(ifd + 2 + 12 * n)
            for tag, kind, count, value in entry_fmt.iter_unpack(tiff[ifd + 2:ifd + 2 + 12 * n]):
                size = count * _TIFF_TYPE_SIZE.get(kind, 1)
                if size > 4 and value + size > end:
                    raise MetadataError(f"{source}: EXIF tag 0x{tag:04X} claims {count} values past the block's end")
                if tag in _IFD_POINTERS:
                    pending.append((value, False))
            if chained:  # only IFD0 links to a next IFD (IFD1, the thumbnail's); sub-IFDs need not end in 0
                if ifd + 6 + 12 * n > end:
                    raise past(ifd + 2 + 12 * n)
                pending.append((u32.unpack_from(tiff, ifd + 2 + 12 * n)[0], True))
    except struct.error:
        raise past(end) from None


def read_exif_tags(data: bytes, source: str = "<jpeg>") -> dict:
    """All EXIF IFDs as piexif gives them (for tests and tools)."""
    raw = _app1_exif(data) if data[:2] == b"\xff\xd8" else None
    if raw is None:
        raise MetadataError(f"{source}: no EXIF block")
    _check_tiff_bounds(raw[6:], source)  # after the "Exif\0\0" identifier
    try:
        return piexif.load(raw)
    except Exception as exc:  # piexif raises bare ValueError/struct.error on garbage
        raise MetadataError(f"{source}: unreadable EXIF block: {exc}") from None


def parse_metadata(data: bytes, source: str = "<jpeg>") -> dict:
    """The UserComment JSON of a stereo JPEG; raises MetadataError naming ``source``."""
    if data[:2] != b"\xff\xd8":
        raise MetadataError(f"{source}: not a JPEG file")
    tags = read_exif_tags(data, source)
    comment = tags.get("Exif", {}).get(piexif.ExifIFD.UserComment)
    if not comment:
        raise MetadataError(f"{source}: EXIF has no UserComment metadata")
    try:
        text = piexif.helper.UserComment.load(comment)
        md = json.loads(text)
    except (ValueError, UnicodeDecodeError) as exc:
        raise MetadataError(f"{source}: UserComment is not valid metadata JSON: {exc}") from None
    if not isinstance(md, dict):
        raise MetadataError(f"{source}: UserComment JSON is not an object")
    version = md.get("schema_version")
    if not isinstance(version, int):
        raise MetadataError(f"{source}: metadata has no integer schema_version")
    if version > METADATA_SCHEMA_VERSION:
        raise MetadataError(f"{source}: metadata schema_version {version} is newer than this software "
                            f"reads ({METADATA_SCHEMA_VERSION}); upgrade oaworkstation")
    return md


def decode_jpeg(data: bytes, source: str = "<jpeg>") -> np.ndarray:
    """JPEG bytes -> BGR image; a truncated or corrupt stream raises MetadataError."""
    import cv2

    if data[:2] != b"\xff\xd8" or data.rstrip(b"\x00")[-2:] != b"\xff\xd9":
        raise MetadataError(f"{source}: corrupt or truncated JPEG (missing start/end marker)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise MetadataError(f"{source}: corrupt JPEG (decoder failed)")
    return img


def read_jpeg(path: str | Path, *, image: bool = True) -> tuple[np.ndarray | None, dict]:
    """(BGR image or None, metadata) of a stereo JPEG file."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise MetadataError(f"{path}: cannot read: {exc}") from None
    md = parse_metadata(data, str(path))
    return (decode_jpeg(data, str(path)) if image else None), md


def read_metadata(path: str | Path) -> dict:
    """Only the metadata: reads the file head (the EXIF sits at the start)."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(65536 + 16)
    except OSError as exc:
        raise MetadataError(f"{path}: cannot read: {exc}") from None
    return parse_metadata(head, str(path))
