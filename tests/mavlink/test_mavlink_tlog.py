"""tlog reading/replay on the real ArduSub log, bad input, writing readable by mavlogdump."""

from __future__ import annotations

import math
import struct
import subprocess
import sys
import warnings
from collections import Counter
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from oaworkstation.sensors.mavlink.state import LISTEN_KEYS, StateDecoder
from oaworkstation.sensors.mavlink.tlog import (
    TlogError,
    TlogReader,
    TlogTruncatedWarning,
    TlogWriter,
    iter_messages,
    read_params,
    replay_states,
)

VENV_BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def real_tlog(shared_data) -> Path:
    p = shared_data / "mavlink" / "ardusub_small.tlog"
    assert p.is_file(), p
    return p


@pytest.fixture(scope="module")
def real_states(real_tlog):
    reader = TlogReader(real_tlog)
    states = list(replay_states(reader))
    return reader, states


def test_real_tlog_counts_match_readme(real_states):
    reader, states = real_states
    st = reader.stats
    # README: 35,916 records of which 4 are bad packets (pymavlink says the same: 35,912 + 4 BAD_DATA)
    assert st.records == 35916
    assert st.bad_packets == 4
    assert st.messages == 35912
    assert not st.truncated and st.skipped_bytes == 0 and st.size == 1_510_263
    assert len(states) == 5245  # one per vehicle ATTITUDE


def test_real_tlog_message_types(real_tlog):
    counts = Counter(msg.get_type() for _t, msg in iter_messages(real_tlog))
    assert len(counts) == 46  # + the BAD_DATA pseudo-type pymavlink lists: the README's 47
    for name, n in {"ATTITUDE": 5245, "AHRS2": 5245, "NAMED_VALUE_FLOAT": 4224, "VFR_HUD": 3060,
                    "HEARTBEAT": 1056, "PARAM_VALUE": 888, "GLOBAL_POSITION_INT": 792,
                    "BATTERY_STATUS": 792, "SCALED_PRESSURE2": 635, "SYS_STATUS": 528}.items():
        assert counts[name] == n, name


def test_real_tlog_values_from_readme(real_states):
    _, states = real_states
    first = states[0]
    assert set(first.listen_dict()) == set(LISTEN_KEYS)
    assert first.time_boot_ms == 689235
    assert first.roll_deg == pytest.approx(math.degrees(-0.02430), abs=1e-3)
    assert first.pitch_deg == pytest.approx(math.degrees(0.02469), abs=1e-3)
    assert first.yaw_deg == pytest.approx(math.degrees(-2.34800), abs=1e-3)
    assert first.heading_deg == 225.0                     # first VFR_HUD
    assert first.altitude_m == pytest.approx(0.03, abs=1e-6)
    assert first.depth_m == pytest.approx(-0.03, abs=1e-6)  # ArduSub: depth = -alt
    assert first.battery_v == pytest.approx(16.233, abs=1e-9)
    assert first.pressure2_hpa == pytest.approx(1015.8, abs=1e-3)
    assert first.temperature2_c == pytest.approx(12.45, abs=1e-9)
    assert first.named_values["CamTilt"] == 0.5
    assert set(first.named_values) >= {"CamTilt", "Lights1", "PilotGain"}
    assert 1683220541.055 <= first.time_unix < 1683220541.055 + 1.0
    # the vehicle's HEARTBEAT comes after the first attitudes (QGroundControl's came first)
    with_mode = [s for s in states if s.mode is not None]
    assert with_mode and all(s.mode == "MANUAL" for s in with_mode)
    assert all(s.vehicle_type == "submarine" for s in with_mode)
    assert all(s.system_id == 1 and s.component_id == 1 for s in states)
    times = [s.time_unix for s in states]
    assert times == sorted(times)
    assert times[-1] - times[0] == pytest.approx(263, abs=2)


def test_state_never_from_ground_station(real_tlog):
    """QGroundControl (255/190), the camera (1/100) etc. never become the vehicle."""
    dec = StateDecoder()
    for t, msg in iter_messages(real_tlog):
        dec.feed(msg, t)
    assert dec.locked and dec.vehicle_system == 1
    assert dec.state.vehicle_type == "submarine"
    assert dec.ignored > 0  # 1/100, 1/194 and 255/190 HEARTBEATs


def test_real_tlog_params(real_tlog):
    params = read_params(real_tlog, vehicle_system=1)
    assert len(params) == 887
    assert params["SURFACE_DEPTH"][0] == -10.0
    assert params["SYSID_MYGCS"][0] == 255.0


def test_truncated_tlog_reads_up_to_last_record(real_tlog, tmp_path):
    data = real_tlog.read_bytes()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[:200_003])
    reader = TlogReader(cut)
    with pytest.warns(TlogTruncatedWarning, match=r"cut\.tlog: truncated in the middle of a record at byte"):
        states = list(replay_states(reader))
    st = reader.stats
    assert st.truncated and st.truncated_at is not None and 200_003 - 300 < st.truncated_at < 200_003
    # every whole record before the cut is read: same states as the full file up to that time
    full = [s for s in replay_states(real_tlog) if s.time_unix <= states[-1].time_unix]
    assert len(states) == len(full) > 100
    assert states[-1].roll_deg == full[-1].roll_deg


def test_cut_inside_timestamp_is_truncation(tmp_path):
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    raw = mav.attitude_encode(1, 0.1, 0.2, 0.3, 0, 0, 0).pack(mav)
    p = tmp_path / "a.tlog"
    p.write_bytes(struct.pack(">Q", 1_700_000_000_000_000) + raw + b"\x00\x00\x01")
    reader = TlogReader(p)
    with pytest.warns(TlogTruncatedWarning):
        states = list(replay_states(reader))
    assert len(states) == 1 and reader.stats.truncated_at == 8 + len(raw)


def test_malformed_packets_are_counted_and_skipped(real_tlog, tmp_path):
    data = bytearray(real_tlog.read_bytes()[:300_000])
    # corrupt one packet's payload (bad CRC) and insert 37 bytes of garbage between two records
    rec = [(us, raw) for us, raw in TlogReader(real_tlog).raw_records()][:3000]
    offsets = []
    pos = 0
    for _us, raw in rec:
        offsets.append(pos)
        pos += 8 + len(raw)
    bad_at = offsets[1000] + 8 + 12
    data[bad_at] ^= 0x5A
    junk_at = offsets[2000]
    data[junk_at:junk_at] = bytes(range(37))
    p = tmp_path / "bad.tlog"
    p.write_bytes(bytes(data))
    reader = TlogReader(p)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TlogTruncatedWarning)
        msgs = list(reader.messages())
    clean = TlogReader(real_tlog)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TlogTruncatedWarning)
        n_clean = sum(1 for us, _ in clean.raw_records() if us)  # whole file
    assert reader.stats.skipped_bytes == 37
    assert reader.stats.bad_packets >= 1
    assert reader.stats.records > 2900 and len(msgs) == reader.stats.messages
    assert n_clean == 35916


def test_not_a_tlog_and_missing_file(tmp_path):
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(b"this is not a telemetry log\n" * 100)
    with pytest.raises(TlogError, match="junk.tlog: no MAVLink tlog record"):
        list(replay_states(junk))
    with pytest.raises(TlogError, match="missing.tlog: no such tlog"):
        list(replay_states(tmp_path / "missing.tlog"))


def test_writer_roundtrip_and_mavlogdump(tmp_path):
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    p = tmp_path / "w.tlog"
    t0 = 1_700_000_000.0
    with TlogWriter(p, atomic=True) as w:
        for k in range(50):
            if k % 10 == 0:
                w.write(mav.heartbeat_encode(12, 3, 81, 19, 3).pack(mav), t0 + k * 0.1)
            w.write(mav.vfr_hud_encode(0, 0, 90, 0, -1.5, 0).pack(mav), t0 + k * 0.1)
            w.write(mav.attitude_encode(k, 0.01 * k, 0, 0.5, 0, 0, 0).pack(mav), t0 + k * 0.1)
    assert not (tmp_path / "w.tlog.part").exists()
    states = list(replay_states(p))
    assert len(states) == 50
    assert states[0].mode == "MANUAL" and states[0].depth_m == 1.5 and states[0].heading_deg == 90
    assert states[7].time_unix == pytest.approx(t0 + 0.7, abs=1e-6)
    assert states[7].roll_deg == pytest.approx(math.degrees(0.07), abs=1e-4)
    out = subprocess.run([sys.executable, str(VENV_BIN / "mavlogdump.py"), "--types", "ATTITUDE", str(p)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stdout.splitlines() if "ATTITUDE" in ln]
    assert len(lines) == 50


def test_writer_refuses_non_packets(tmp_path):
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    with TlogWriter(tmp_path / "r.tlog") as w:
        with pytest.raises(ValueError, match="not a MAVLink packet"):
            w.write(b"hello", 1.7e9)
        with pytest.raises(ValueError, match="never packed"):
            w.write_message(mav.heartbeat_encode(12, 3, 81, 19, 3), 1.7e9)


def test_writer_abort_leaves_nothing(tmp_path):
    p = tmp_path / "x.tlog"
    with pytest.raises(RuntimeError):
        with TlogWriter(p, atomic=True) as w:
            w.write(b"\xfd\x00\x00\x00\x00\x01\x01\x00\x00\x00\x00\x00", 1.7e9)
            raise RuntimeError("boom")
    assert not p.exists() and not (tmp_path / "x.tlog.part").exists()


def test_append_trims_a_cut_record(tmp_path):
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    p = tmp_path / "live.tlog"
    with TlogWriter(p) as w:
        for k in range(5):
            w.write(mav.attitude_encode(k, 0, 0, 0, 0, 0, 0).pack(mav), 1.7e9 + k)
    whole = p.stat().st_size
    with open(p, "ab") as fh:  # a crash in the middle of the sixth record
        fh.write(struct.pack(">Q", int(1.7e15 + 5e6)) + bytes(mav.attitude_encode(5, 0, 0, 0, 0, 0, 0).pack(mav))[:9])
    with TlogWriter(p, append=True) as w:
        w.write(mav.attitude_encode(6, 0, 0, 0, 0, 0, 0).pack(mav), 1.7e9 + 6)
    assert p.stat().st_size > whole
    reader = TlogReader(p)
    states = list(replay_states(reader))
    assert not reader.stats.truncated
    assert [s.time_boot_ms for s in states] == [0, 1, 2, 3, 4, 6]


def test_set_recorder_appends_without_taking_ownership(tmp_path):
    """The GUI's recorder hands the link a writer it owns: the link writes, never closes it."""
    from oaworkstation.sensors.mavlink.link import VehicleLink
    from oaworkstation.sensors.mavlink.tlog import TlogWriter

    link = VehicleLink("udpin:127.0.0.1:0")
    writer = TlogWriter(tmp_path / "t.tlog")
    link.set_recorder(writer)
    link._record(b"\xfd\x01", 1.5)
    link.set_recorder(None)
    link._record(b"\xfd\x02", 2.5)
    writer.write(b"\xfd\x03", 3.5)  # still open: the link did not close it
    writer.close()
    data = (tmp_path / "t.tlog").read_bytes()
    assert b"\xfd\x01" in data and b"\xfd\x02" not in data and b"\xfd\x03" in data
