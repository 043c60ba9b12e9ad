"""Sonar logs: .oculus write/read with stamps, crash safety, raw streams."""

from __future__ import annotations

import struct
import subprocess
import sys

import numpy as np
import pytest

from oaworkstation.sensors.oculus import log as olog
from oaworkstation.sensors.oculus.codec import FireMessage, SimplePing, StatusMessage
from oaworkstation.timebase import Stamp


def _ping(k: int) -> bytes:
    img = np.full((20, 256), k, np.uint8)
    return SimplePing.build(img, np.linspace(-65, 65, 256), 0.01, FireMessage(), ping_id=k).encode()


def test_round_trip_with_stamps(tmp_path):
    start = Stamp(5_000_000_000, 1_700_000_000_000_000_000)
    path = tmp_path / "s.oculus"
    with olog.OculusLogWriter(path, start=start) as w:
        w.write_message(StatusMessage(device_id=3).encode(), Stamp(start.monotonic_ns + 1000, 0))
        for k in range(10):
            w.write_message(_ping(k), Stamp(start.monotonic_ns + k * 66_666_667, 0))
    assert olog.is_oculus_log(path)
    hdr = olog.read_log_header(path)
    assert hdr.source == "Oculus" and hdr.version == 1 and hdr.monotonic_ns == start.monotonic_ns
    pings = list(olog.read_pings(path))
    assert [p.ping.ping_id for p in pings] == list(range(10))
    for k, p in enumerate(pings):
        assert abs(p.stamp.monotonic_ns - (start.monotonic_ns + k * 66_666_667)) < 1000
        assert abs(p.stamp.wall_ns - (start.wall_ns + k * 66_666_667)) < 1000
        assert p.raw == _ping(k)
    recs = list(olog.iter_records(path))
    assert len(recs) == 11 and all(r.type == 10 for r in recs)
    raw = path.read_bytes()
    assert struct.unpack_from("<I", raw, 0)[0] == 0x11223344 and struct.unpack_from("<I", raw, 48)[0] == 0xAABBCCDD


def test_torn_tail_and_corruption_are_survived(tmp_path, caplog):
    path = tmp_path / "s.oculus"
    with olog.OculusLogWriter(path) as w:
        for k in range(5):
            w.write_message(_ping(k))
    data = path.read_bytes()
    rec = (len(data) - 48) // 5
    (tmp_path / "torn.oculus").write_bytes(data[:-100])
    assert [p.ping.ping_id for p in olog.read_pings(tmp_path / "torn.oculus")] == [0, 1, 2, 3]
    bad = bytearray(data)
    bad[48 + rec:48 + rec + 4] = b"XXXX"  # second LogItem marker destroyed
    (tmp_path / "bad.oculus").write_bytes(bytes(bad))
    assert [p.ping.ping_id for p in olog.read_pings(tmp_path / "bad.oculus")] == [0, 2, 3, 4]


def test_killed_writer_leaves_readable_file(tmp_path):
    path = tmp_path / "k.oculus"
    code = f"""
import os, numpy as np
from oaworkstation.sensors.oculus.log import OculusLogWriter
from oaworkstation.sensors.oculus.codec import SimplePing, FireMessage
w = OculusLogWriter({str(path)!r}, fsync_interval_s=None)
for k in range(7):
    w.write_message(SimplePing.build(np.zeros((10, 256), np.uint8), np.linspace(-65, 65, 256), 0.01,
                                     FireMessage(), ping_id=k).encode())
w._fh.write(b"\\xdd\\xcc\\xbb\\xaa partial")  # a record torn by the kill
w._fh.flush()
os._exit(9)  # no close, no atexit
"""
    subprocess.run([sys.executable, "-c", code], check=False, timeout=60)
    assert [p.ping.ping_id for p in olog.read_pings(path)] == list(range(7))


def test_raw_stream_has_zero_stamps(shared_data):
    pings = list(olog.read_pings(shared_data / "oculus" / "three_pings_8bit.raw"))
    assert [p.ping.ping_id for p in pings] == [415323, 415324, 415325]
    assert all(p.stamp == Stamp(0, 0) for p in pings)


def test_atomic_writer_and_errors(tmp_path):
    path = tmp_path / "a.oculus"
    w = olog.OculusLogWriter(path, atomic=True)
    w.write_message(_ping(1))
    assert not path.exists() and (tmp_path / "a.oculus.part").exists()
    w.close()
    assert path.exists() and not (tmp_path / "a.oculus.part").exists()
    with pytest.raises(olog.LogError, match="no such"):
        list(olog.read_pings(tmp_path / "missing.oculus"))
    (tmp_path / "short.oculus").write_bytes(struct.pack("<I", 0x11223344) + b"xx")
    with pytest.raises(olog.LogError, match="short.oculus"):
        list(olog.read_pings(tmp_path / "short.oculus"))


def test_append_cuts_a_torn_tail_and_refuses_to_clobber(tmp_path):
    path = tmp_path / "a.oculus"
    with olog.OculusLogWriter(path) as w:
        for k in range(3):
            w.write_message(_ping(k))
    with open(path, "ab") as fh:
        fh.write(struct.pack("<I", 0xAABBCCDD) + b"torn by a crash")
    with pytest.raises(FileExistsError, match="a.oculus"):
        olog.OculusLogWriter(path)
    with olog.OculusLogWriter(path, append=True) as w:
        assert w.start.monotonic_ns == olog.read_log_header(path).monotonic_ns
        for k in range(3, 5):
            w.write_message(_ping(k))
    assert [p.ping.ping_id for p in olog.read_pings(path)] == [0, 1, 2, 3, 4]
    (tmp_path / "text.oculus").write_text("not a log at all, just text")
    with pytest.raises(olog.LogError, match="text.oculus"):
        olog.OculusLogWriter(tmp_path / "text.oculus", append=True)
