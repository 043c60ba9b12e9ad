"""Stereo session writer/reader: round trip, drops, torn index, rebuild, kill -9, bad frames skipped by name."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from oaworkstation.recording.stereo_session import StereoSessionReader, StereoSessionWriter, read_index, rebuild_index
from oaworkstation.sensors.zed.exif import MetadataError, build_metadata, encode_jpeg
from oaworkstation.sensors.zed.types import StereoFrame
from oaworkstation.timebase import SessionEpoch

EPOCH = SessionEpoch(5_000_000_000, 1_765_600_000_000_000_000)


def _frame(i: int, shape=(376, 672, 3)) -> StereoFrame:
    rng = np.random.default_rng(i)
    import cv2

    small = rng.integers(0, 255, (shape[0] // 8, shape[1] // 8, 3), np.uint8)
    left = cv2.resize(small, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)  # smooth, like a scene
    right = np.roll(left, -12, axis=1)
    stamp = EPOCH.stamp(i / 15.0 + 0.045)
    md = build_metadata(i, stamp, camera={"serial_number": 1, "resolution": "VGA"},
                        imu={"orientation_xyzw": [0, 0, 0, 1], "linear_acceleration_mps2": [0, 0, 9.81],
                             "angular_velocity_radps": [0.01 * i, 0, 0]},
                        sdk_pose={"camera_to_world": np.eye(4).tolist()})
    return StereoFrame(i, left, right, stamp, md)


def _record(root: Path, n: int, **kw) -> dict:
    with StereoSessionWriter(root, **kw) as w:
        for i in range(n):
            assert w.write(_frame(i))
    return w.stats()


def test_round_trip_listing_and_metadata(tmp_path):
    stats = _record(tmp_path, 12, jpeg_quality=85)
    assert stats["written"] == 12 and stats["dropped"] == 0
    reader = StereoSessionReader(tmp_path)
    assert len(reader) == 12 and reader.frame_indices.tolist() == list(range(12))
    assert reader.monotonic_ns[3] == _frame(3).stamp.monotonic_ns
    np.testing.assert_allclose(reader.times_s(EPOCH.monotonic_ns), np.arange(12) / 15 + 0.045, atol=1e-9)
    for i, frame in enumerate(reader):
        ref = _frame(i)
        assert frame.index == i and frame.stamp == ref.stamp and frame.metadata == ref.metadata
        assert frame.left.shape == (376, 672, 3) and np.abs(frame.left.astype(int) - ref.left).mean() < 5
    assert reader.metadata(5)["imu"]["angular_velocity_radps"][0] == pytest.approx(0.05)
    assert reader.frame(7).index == 7 and not reader.skipped and not reader.problems
    lines = (tmp_path / "stereo" / "index.csv").read_text().splitlines()
    assert lines[0] == "frame_index,monotonic_ns,wall_ns,left,right" and lines[1].endswith("left/000000.jpg,right/000000.jpg")
    assert not list((tmp_path / "stereo").rglob("*.part"))


def test_drops_are_counted_and_listed(tmp_path):
    import threading

    w = StereoSessionWriter(tmp_path, threads=1, queue_frames=8, policy="drop-newest")
    gate = threading.Event()
    orig = w._write_pair
    w._write_pair = lambda f: (gate.wait(5), orig(f))[1]  # a stalled disk
    w._pool._work = w._write_pair
    accepted = [w.write(_frame(i)) for i in range(20)]
    gate.set()
    stats = w.close()
    assert stats["dropped"] == accepted.count(False) >= 11
    assert stats["written"] + stats["dropped"] == 20
    assert sorted(stats["dropped_indices"]) == [i for i, ok in enumerate(accepted) if not ok]
    assert len(StereoSessionReader(tmp_path)) == stats["written"]


def test_torn_index_and_rebuild(tmp_path):
    _record(tmp_path, 6)
    index = tmp_path / "stereo" / "index.csv"
    text = index.read_text()
    index.write_text(text[: text.rindex("\n", 0, len(text) - 1) + 9])  # last row cut mid-field
    entries, problems = read_index(index, tmp_path / "stereo")
    assert len(entries) == 5 and "row 7" in problems[0]
    index.unlink()
    reader = StereoSessionReader(tmp_path)  # no index: listed from the files
    assert len(reader) == 6 and "missing" in reader.problems[0]
    (tmp_path / "stereo" / "left" / "000099.jpg.part").write_bytes(b"\xff\xd8half")
    n, problems = rebuild_index(tmp_path)
    assert n == 6 and not problems and index.is_file()
    assert not list((tmp_path / "stereo").rglob("*.part"))
    assert [e.stamp for e in StereoSessionReader(tmp_path).entries] == [_frame(i).stamp for i in range(6)]


def test_bad_frames_are_reported_by_name_and_skipped(tmp_path):
    _record(tmp_path, 8)
    stereo = tmp_path / "stereo"
    data = (stereo / "left" / "000002.jpg").read_bytes()
    (stereo / "left" / "000002.jpg").write_bytes(data[: len(data) // 2])  # corrupt
    import cv2

    cv2.imwrite(str(stereo / "right" / "000004.jpg"), _frame(4).right)  # no EXIF
    md = dict(_frame(6).metadata, schema_version=99)
    (stereo / "left" / "000006.jpg").write_bytes(encode_jpeg(_frame(6).left, md))  # newer schema
    seen = []
    reader = StereoSessionReader(tmp_path, on_skip=seen.append)
    frames = list(reader)
    assert [f.index for f in frames] == [0, 1, 3, 5, 7]
    assert [s.path.name for s in seen] == ["000002.jpg", "000004.jpg", "000006.jpg"]
    assert seen[0].path.parent.name == "left" and seen[1].path.parent.name == "right"
    assert "truncated" in seen[0].reason and "no EXIF" in seen[1].reason and "newer" in seen[2].reason
    with pytest.raises(MetadataError, match="000002.jpg"):
        reader.load(2)
    n, problems = rebuild_index(tmp_path)
    assert n == 6 and any("000004.jpg" in p for p in problems)  # the truncated image keeps its EXIF head


def test_reader_lists_finished_frames_missing_from_the_index(tmp_path):
    _record(tmp_path, 6)
    index = tmp_path / "stereo" / "index.csv"
    index.write_text("".join(index.read_text().splitlines(keepends=True)[:4]))  # rows of frames 0..2 only
    reader = StereoSessionReader(tmp_path)
    assert reader.frame_indices.tolist() == list(range(6)) and "3 finished frames are not in the index" in \
        reader.problems[0]
    assert [e.stamp for e in reader.entries] == [_frame(i).stamp for i in range(6)]


def test_reader_errors(tmp_path):
    with pytest.raises(MetadataError, match="no stereo folder"):
        StereoSessionReader(tmp_path)
    _record(tmp_path, 2)
    (tmp_path / "stereo" / "index.csv").write_text("a,b\n1,2\n")
    with pytest.raises(MetadataError, match=r"index.csv: row 1: header"):
        StereoSessionReader(tmp_path)
    (tmp_path / "stereo" / "index.csv").write_text(
        "frame_index,monotonic_ns,wall_ns,left,right\nx,1,2,left/000000.jpg,right/000000.jpg\n"
        "1,1,2,left/000001.jpg,right/000001.jpg\n")
    r = StereoSessionReader(tmp_path)
    assert "row 2" in r.problems[0]
    assert len(r) == 2 and "1 finished frames are not in the index" in r.problems[1]  # frame 0 from its EXIF


CRASH_SCRIPT = r"""
import sys, time
import numpy as np
sys.path.insert(0, {tests!r})
from test_recording_stereo_session import _frame
from oaworkstation.recording.stereo_session import StereoSessionWriter
w = StereoSessionWriter({root!r}, threads=2, queue_frames=64)
frames = [_frame(i) for i in range(8)]
i = 0
while True:
    f = frames[i % 8]
    f = type(f)(i, f.left, f.right, f.stamp, dict(f.metadata, frame_index=i))
    w.write(f)
    i += 1
    time.sleep(0.004)
"""


def test_kill_9_during_recording_leaves_finished_frames_readable(tmp_path):
    root = tmp_path / "crash"
    script = CRASH_SCRIPT.format(tests=str(Path(__file__).parent), root=str(root))
    proc = subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if len(list((root / "stereo" / "left").glob("*.jpg"))) >= 40:
                break
            if proc.poll() is not None:
                pytest.fail(proc.stderr.read().decode())
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(10)
    stereo = root / "stereo"
    left = sorted(stereo.glob("left/*.jpg"))
    assert len(left) >= 40
    from oaworkstation.sensors.zed.exif import read_jpeg

    pairs = [p for p in left if (stereo / "right" / p.name).is_file()]
    assert len(pairs) >= len(left) - 1  # the right eye is written first: at most one unpaired
    for p in pairs:  # every finished frame is complete and readable
        read_jpeg(p)
        read_jpeg(stereo / "right" / p.name)
    indexed, _ = read_index(stereo / "index.csv", stereo)  # the live index: whole rows (maybe one torn)
    assert {e.left.name for e in indexed} <= {p.name for p in pairs}
    before = StereoSessionReader(root)  # without a rebuild: unindexed finished frames are listed too
    assert {e.left.name for e in before.entries} == {p.name for p in pairs}
    n, problems = rebuild_index(root)
    assert n == len(pairs) and not problems
    reader = StereoSessionReader(root)
    assert len(list(reader)) == n and not reader.skipped
