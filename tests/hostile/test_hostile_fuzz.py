"""Property-based fuzzing of the input readers on mutated real files.

Each reader gets at least 2,000 mutations (bit flips, overwritten bytes, insertions, deletions,
truncations, duplicated blocks) of a real file from ../shared/data, and may only fail with its
own error type: LogError (sonar .oculus and raw), TlogError (MAVLink tlog), BALFormatError (BAL),
MetadataError / CalibrationInputError (stereo JPEG + EXIF, calibration images). Any other
exception is a crash the command line would show as a traceback.

Runs are derandomised (the same inputs every run) so the default suite is repeatable.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

EXAMPLES = 2000
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                suppress_health_check=list(HealthCheck))

# one edit: (kind, where, byte, length); "where" near the start half the time (headers live there)
EDIT = st.tuples(st.sampled_from(("flip", "set", "insert", "delete", "truncate", "duplicate")),
                 st.one_of(st.integers(0, 255), st.floats(0.0, 1.0)), st.integers(0, 255), st.integers(1, 96))
EDITS = st.lists(EDIT, min_size=1, max_size=5)


def mutate(data: bytes, edits: list) -> bytes:
    buf = bytearray(data)
    for kind, where, value, length in edits:
        if not buf:
            break
        i = where if isinstance(where, int) else int(where * (len(buf) - 1))
        i = min(i, len(buf) - 1)
        if kind == "flip":
            buf[i] ^= 1 << (value % 8)
        elif kind == "set":
            buf[i:i + length] = bytes([value]) * len(buf[i:i + length])
        elif kind == "insert":
            buf[i:i] = bytes([value]) * length
        elif kind == "delete":
            del buf[i:i + length]
        elif kind == "truncate":
            del buf[i:]
        else:  # duplicate a block (a resent or replayed chunk)
            buf[i:i] = buf[i:i + length * 16]
    return bytes(buf)


class Counter:
    """Counts the inputs a reader was really given (hypothesis may also shrink or replay)."""

    def __init__(self) -> None:
        self.n = 0


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


def _oculus_log(shared_data: Path, path: Path) -> bytes:
    """A real capture's messages in our .oculus container (as `sonar listen --record` writes it)."""
    from oaworkstation.sensors.oculus.log import OculusLogWriter, read_messages
    from oaworkstation.timebase import Stamp

    with OculusLogWriter(path, start=Stamp(1_000_000_000, 1_700_000_000_000_000_000), fsync_interval_s=None) as w:
        for k, (msg, _) in enumerate(read_messages(shared_data / "oculus" / "one_ping_8bit.raw")):
            w.write_message(msg, Stamp(1_000_000_000 + k * 66_000_000, 1_700_000_000_000_000_000 + k * 66_000_000))
    return path.read_bytes()


def test_sonar_raw_reader(shared_data, fuzz_dir) -> None:
    from oaworkstation.sensors.oculus.log import LogError, ReadReport, read_pings

    base = (shared_data / "oculus" / "one_ping_8bit.raw").read_bytes()
    target = fuzz_dir / "mutated.raw"
    seen = Counter()

    @FUZZ
    @given(EDITS)
    def check(edits):
        target.write_bytes(mutate(base, edits))
        seen.n += 1
        report = ReadReport(str(target), quiet=True)
        try:
            pings = list(read_pings(target, report))
        except LogError:
            return
        assert report.pings == len(pings)

    check()
    assert seen.n >= EXAMPLES


def test_sonar_oculus_log_reader(shared_data, fuzz_dir) -> None:
    from oaworkstation.sensors.oculus.log import LogError, ReadReport, read_pings

    base = _oculus_log(shared_data, fuzz_dir / "real.oculus")
    target = fuzz_dir / "mutated.oculus"
    seen = Counter()

    @FUZZ
    @given(EDITS)
    def check(edits):
        target.write_bytes(mutate(base, edits))
        seen.n += 1
        try:
            list(read_pings(target, ReadReport(str(target), quiet=True)))
        except LogError:
            return

    check()
    assert seen.n >= EXAMPLES


def test_mavlink_tlog_reader(shared_data, fuzz_dir) -> None:
    from oaworkstation.sensors.mavlink.tlog import TlogError, TlogReader, replay_states

    base = (shared_data / "mavlink" / "ardusub_small.tlog").read_bytes()[:8_000]  # ~200 real records
    target = fuzz_dir / "mutated.tlog"
    seen = Counter()

    @FUZZ
    @given(EDITS)
    def check(edits):
        target.write_bytes(mutate(base, edits))
        seen.n += 1
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                list(replay_states(TlogReader(target)))
            except TlogError:
                return

    check()
    assert seen.n >= EXAMPLES


def test_bal_reader(shared_data, fuzz_dir) -> None:
    bal = pytest.importorskip("oaworkstation.slam.bal")
    base = (shared_data / "bal" / "dubrovnik-3-7-pre.txt").read_bytes()
    target = fuzz_dir / "mutated.txt"
    seen = Counter()

    @FUZZ
    @given(EDITS)
    def check(edits):
        target.write_bytes(mutate(base, edits))
        seen.n += 1
        try:
            bal.read_bal(target)
        except bal.BALFormatError:
            return

    check()
    assert seen.n >= EXAMPLES


@pytest.fixture(scope="module")
def stereo_jpeg(shared_data) -> bytes:
    """A real image (KITTI) written as our stereo JPEG with its EXIF metadata."""
    import cv2

    from oaworkstation.sensors.zed.exif import build_metadata, encode_jpeg
    from oaworkstation.timebase import Stamp

    image = cv2.imread(str(sorted((shared_data / "kitti" / "image_l").glob("*.png"))[0]), cv2.IMREAD_COLOR)
    image = cv2.resize(image, (image.shape[1] // 8, image.shape[0] // 8), interpolation=cv2.INTER_AREA)
    return encode_jpeg(image, build_metadata(7, Stamp(123, 456)), quality=85)


def test_stereo_jpeg_reader(stereo_jpeg) -> None:
    from oaworkstation.sensors.zed.exif import MetadataError, decode_jpeg, parse_metadata

    seen = Counter()

    @FUZZ
    @given(EDITS)
    def check(edits):
        data = mutate(stereo_jpeg, edits)
        seen.n += 1
        try:
            parse_metadata(data, "fuzz.jpg")
        except MetadataError:
            pass
        try:
            image = decode_jpeg(data, "fuzz.jpg")
        except MetadataError:
            return
        assert isinstance(image, np.ndarray) and image.ndim == 3

    check()
    assert seen.n >= EXAMPLES


def test_calibration_image_reader(stereo_jpeg, fuzz_dir) -> None:
    from oaworkstation.vision.stereo_calibration import CalibrationInputError, read_gray_image

    target = fuzz_dir / "mutated.jpg"
    seen = Counter()

    @FUZZ
    @given(EDITS)
    def check(edits):
        target.write_bytes(mutate(stereo_jpeg, edits))
        seen.n += 1
        try:
            image = read_gray_image(target)
        except CalibrationInputError:
            return
        assert image.ndim == 2

    check()
    assert seen.n >= EXAMPLES


def test_damaged_exif_count_is_refused_quickly(stereo_jpeg) -> None:
    """Found by the fuzzing above: a value count of ~2^31 made piexif loop for ~100 s per frame."""
    import time

    from oaworkstation.sensors.zed.exif import MetadataError, parse_metadata

    data = bytearray(stereo_jpeg)
    i = data.find(b"\x92\x86\x00\x07")  # the UserComment entry (big-endian TIFF): tag, type UNDEFINED
    assert i > 0
    data[i + 4:i + 8] = (0x7FFFFFFF).to_bytes(4, "big")
    t0 = time.perf_counter()
    with pytest.raises(MetadataError, match="0x9286"):
        parse_metadata(bytes(data), "damaged.jpg")
    assert time.perf_counter() - t0 < 1.0
