"""JPEG + EXIF round trip: the listed standard tags, the versioned UserComment JSON, bad input."""

from __future__ import annotations

import json

import numpy as np
import piexif
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from oaworkstation.sensors.zed.exif import (
    METADATA_SCHEMA_VERSION,
    MetadataError,
    build_metadata,
    decode_jpeg,
    encode_jpeg,
    exif_bytes,
    insert_exif,
    parse_metadata,
    read_exif_tags,
    read_jpeg,
    read_metadata,
)
from oaworkstation.timebase import Stamp

WALL_NS = 1_765_619_873_123_456_789  # 2025-12-13 09:57:53.123456789 UTC


def _image(seed=0, shape=(376, 672, 3)):
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (shape[0] // 8, shape[1] // 8, 3), dtype=np.uint8)
    import cv2

    return cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def _metadata(index=7):
    return build_metadata(
        index, Stamp(987_654_321_000, WALL_NS),
        camera={"make": "Stereolabs", "model": "ZED2", "serial_number": 28145137, "resolution": "VGA", "fps": 15},
        imu={"orientation_xyzw": np.array([0.1, 0.2, 0.3, 0.927]), "linear_acceleration_mps2": [0.1, -9.8, 0.2],
             "angular_velocity_radps": np.zeros(3)},
        temperatures_c={"imu": 21.5, "left": 24.6, "right": 24.9},
        exposure={"exposure_time_s": 1 / 120, "exposure_percent": -1, "gain_percent": 40},
        sdk_pose={"camera_to_world": np.eye(4), "source": "simulated"})


def test_round_trip_tags_and_metadata(tmp_path):
    img, md = _image(), _metadata()
    data = encode_jpeg(img, md, quality=92)
    path = tmp_path / "000007.jpg"
    path.write_bytes(data)
    back_img, back_md = read_jpeg(path)
    assert back_md == json.loads(json.dumps(md))  # exactly the JSON-ready dict
    assert back_md["schema_version"] == METADATA_SCHEMA_VERSION and back_md["frame_index"] == 7
    assert back_md["timestamp_ns"] == {"monotonic": 987_654_321_000, "wall": WALL_NS}
    assert back_md["sdk_pose"]["camera_to_world"] == np.eye(4).tolist()
    assert back_img.shape == img.shape and np.abs(back_img.astype(int) - img).mean() < 4
    assert read_metadata(path) == back_md
    tags = read_exif_tags(data)
    ex, zeroth = tags["Exif"], tags["0th"]
    assert zeroth[piexif.ImageIFD.Make] == b"Stereolabs" and zeroth[piexif.ImageIFD.Model] == b"ZED2"
    assert ex[piexif.ExifIFD.DateTimeOriginal] == b"2025:12:13 09:57:53"
    assert ex[piexif.ExifIFD.SubSecTimeOriginal] == b"123456"
    assert ex[piexif.ExifIFD.OffsetTimeOriginal] == b"+00:00"
    assert ex[piexif.ExifIFD.BodySerialNumber] == b"28145137"
    assert ex[piexif.ExifIFD.ExposureTime] == (1, 120)


def test_quality_changes_size():
    img, md = _image(1), _metadata()
    assert len(encode_jpeg(img, md, quality=40)) < len(encode_jpeg(img, md, quality=95))


def test_missing_exif_is_named(tmp_path):
    import cv2

    path = tmp_path / "plain.jpg"
    cv2.imwrite(str(path), _image())
    with pytest.raises(MetadataError, match=r"plain\.jpg: no EXIF block"):
        read_jpeg(path)
    no_comment = insert_exif(path.read_bytes(), piexif.dump({"0th": {piexif.ImageIFD.Make: b"x"}}))
    path.write_bytes(no_comment)
    with pytest.raises(MetadataError, match=r"plain\.jpg: EXIF has no UserComment"):
        read_metadata(path)


def test_newer_schema_and_bad_json_are_named(tmp_path):
    md = _metadata()
    md["schema_version"] = METADATA_SCHEMA_VERSION + 1
    path = tmp_path / "new.jpg"
    path.write_bytes(encode_jpeg(_image(), md))
    with pytest.raises(MetadataError, match=r"new\.jpg: metadata schema_version 2 is newer"):
        read_jpeg(path)
    bad = {"Exif": {piexif.ExifIFD.UserComment: b"ASCII\x00\x00\x00{not json"}}
    path.write_bytes(insert_exif(encode_jpeg(_image(), _metadata()), piexif.dump(bad)))
    with pytest.raises(MetadataError, match=r"new\.jpg: UserComment is not valid metadata JSON"):
        read_jpeg(path)


def test_corrupt_and_truncated_jpeg(tmp_path):
    data = encode_jpeg(_image(), _metadata())
    path = tmp_path / "cut.jpg"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(MetadataError, match=r"cut\.jpg: corrupt or truncated JPEG"):
        read_jpeg(path)
    path.write_bytes(b"GIF89a" + data[6:])
    with pytest.raises(MetadataError, match=r"cut\.jpg: not a JPEG"):
        read_jpeg(path)
    with pytest.raises(MetadataError, match="decoder failed"):
        decode_jpeg(data[:600] + b"\x00" * 2000 + b"\xff\xd9", "x.jpg")


def test_exif_is_small_and_first():
    data = encode_jpeg(_image(), _metadata())
    assert data[:4] == b"\xff\xd8\xff\xe1" and len(exif_bytes(_metadata())) < 4000



_json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**53, 2**53) | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=20),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=20)


@settings(max_examples=60, deadline=None)
@given(extra=st.dictionaries(st.text(min_size=1, max_size=10).filter(lambda k: k not in _metadata()), _json_values,
                             max_size=5),
       wall_ns=st.integers(0, 4_000_000_000 * 10**9), index=st.integers(0, 10**7))
def test_any_json_metadata_round_trips(extra, wall_ns, index):
    md = build_metadata(index, Stamp(1, wall_ns), camera={"serial_number": "SN-é"}, **extra)
    data = insert_exif(_JPEG, exif_bytes(md))
    assert parse_metadata(data) == json.loads(json.dumps(md))


_JPEG = encode_jpeg(np.zeros((16, 16, 3), np.uint8), build_metadata(0, Stamp(0, 0)))


def test_oversized_metadata_is_refused():
    md = build_metadata(0, Stamp(0, 0), blob="x" * 70000)
    with pytest.raises(MetadataError, match="larger than one APP1 segment"):
        insert_exif(_JPEG, exif_bytes(md))


def test_insert_exif_replaces_an_existing_block():
    first = insert_exif(_JPEG, exif_bytes(build_metadata(1, Stamp(0, 0))))
    second = insert_exif(first, exif_bytes(build_metadata(2, Stamp(0, 0))))
    assert parse_metadata(second)["frame_index"] == 2 and second.count(b"Exif\x00\x00") == 1
    assert decode_jpeg(second).shape == (16, 16, 3)
