"""`oaw vehicle sim/listen/params` as real processes over loopback UDP, and simulated session tlogs."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from oaworkstation.cli import main as oaw_main
from oaworkstation.recording.session import Session, SessionWriter
from oaworkstation.sensors.mavlink.link import VehicleLink
from oaworkstation.sensors.mavlink.state import LISTEN_KEYS
from oaworkstation.sensors.mavlink.tlog import TlogReader
from oaworkstation.sim.clock import SensorClock
from oaworkstation.sim.scenario import PoolScenario
from oaworkstation.timebase import SessionEpoch
from oaworkstation.workflows.simulate_telemetry import record_simulated

OAW = [sys.executable, "-m", "oaworkstation"]
VENV_BIN = Path(sys.executable).parent


def _run(args, timeout=60):
    return subprocess.run(OAW + args, capture_output=True, text=True, timeout=timeout)


def _wait_for(pred, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return bool(pred())


@pytest.fixture
def sim_process():
    """Factory: start `oaw vehicle sim --out OUT` and return (process, its JSON start line)."""
    procs = []

    def start(out: str, *extra: str):
        p = subprocess.Popen(OAW + ["vehicle", "sim", "--out", out, "--run-for", "60", *extra],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(p)
        line = p.stdout.readline()
        assert line, p.stderr.read()
        return p, json.loads(line)

    yield start
    for p in procs:
        p.terminate()
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            p.kill()


def test_listen_real_tlog_first_lines(shared_data):
    path = shared_data / "mavlink" / "ardusub_small.tlog"
    r = _run(["vehicle", "listen", "--connect", str(path), "--count", "3"])
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    assert len(lines) == 3
    assert all(list(d) == list(LISTEN_KEYS) for d in lines)
    first = lines[0]
    assert first["heading_deg"] == 225 and first["battery_v"] == pytest.approx(16.233)
    assert first["roll_deg"] == pytest.approx(math.degrees(-0.02430), abs=1e-3)
    assert first["yaw_deg"] == pytest.approx(math.degrees(-2.34800), abs=1e-3)


def test_listen_real_tlog_to_the_end(shared_data, tmp_path):
    path = shared_data / "mavlink" / "ardusub_small.tlog"
    r = _run(["vehicle", "listen", "--connect", str(path)])
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert len(lines) == 5245
    last = json.loads(lines[-1])
    assert last["mode"] == "MANUAL" and last["vehicle_type"] == "submarine" and last["armed"] is False
    assert "skipped 4 bad packets" in r.stderr
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(path.read_bytes()[:123_457])
    r = _run(["vehicle", "listen", "--connect", str(cut)])
    assert r.returncode == 0
    assert "truncated in the middle of a record" in r.stderr and "cut.tlog" in r.stderr
    assert 100 < len(r.stdout.splitlines()) < 5245


@pytest.mark.parametrize("args", [
    ["vehicle", "listen", "--connect", "/nonexistent/x.tlog"],
    ["vehicle", "listen", "--count", "0", "--connect", "udpin:127.0.0.1:0"],
    ["vehicle", "listen", "--connect", "udpin:127.0.0.1"],
    ["vehicle", "sim", "--loss", "1.5"],
    ["vehicle", "sim", "--out", "tcp:127.0.0.1:5760"],
    ["vehicle", "params", "--connect", "udpin:127.0.0.1:0", "--set", "JS_GAIN_DEFAULT"],
])
def test_usage_errors_exit_2(args, capsys):
    try:
        status = oaw_main(args)
    except SystemExit as exc:  # a value refused by its argument type: the parser exits 2
        status = exc.code
    assert status == 2
    err = capsys.readouterr().err
    assert "error" in err and len(err.strip().splitlines()) == 1


def test_workstation_link_and_sim_process(sim_process):
    """The workstation's VehicleLink in this process, `oaw vehicle sim` in another."""
    link = VehicleLink("udpin:127.0.0.1:0")
    states = []
    link.add_state_callback(states.append)
    link.start()
    try:
        port = link.local_address[1]
        proc, info = sim_process(f"udpout:127.0.0.1:{port}")
        assert info["port"] > 0
        assert _wait_for(lambda: len(states) >= 5, 10), link.health()
        st = link.state
        assert st.mode == "MANUAL" and st.vehicle_type == "submarine" and 0 < st.depth_m < 1.2
        params = link.request_all_params(timeout=20)
        assert len(params) == 887 and params["SYSID_THISMAV"] == 1
        assert link.set_param("JS_GAIN_DEFAULT", 0.75) == pytest.approx(0.75)
        assert link.get_param("JS_GAIN_DEFAULT") == pytest.approx(0.75)
        assert link.health()["state"] == "connected"
        assert proc.poll() is None
    finally:
        link.stop()


def test_listen_and_params_processes_with_sim_process(sim_process):
    """Three processes: `oaw vehicle sim` listening on a free port, `listen` and `params` talking to it."""
    _proc, info = sim_process("udpin:127.0.0.1:0")
    port = info["port"]
    r = _run(["vehicle", "listen", "--connect", f"udpout:127.0.0.1:{port}", "--count", "4", "--timeout", "15"])
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    assert len(lines) == 4 and all(list(d) == list(LISTEN_KEYS) for d in lines)
    assert all(d["mode"] == "MANUAL" and d["vehicle_type"] == "submarine" for d in lines)
    assert all(0 <= d["heading_deg"] < 360 and d["battery_v"] > 15 for d in lines)
    r = _run(["vehicle", "params", "--connect", f"udpout:127.0.0.1:{port}", "--set", "PILOT_SPEED_UP=75",
              "--get", "FRAME_CONFIG", "--timeout", "15"])
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == {"FRAME_CONFIG": 2, "PILOT_SPEED_UP": 75}
    r = _run(["vehicle", "params", "--connect", f"udpout:127.0.0.1:{port}", "--set", "FORMAT_VERSION=3",
              "--timeout", "5"])
    assert r.returncode == 1 and "FORMAT_VERSION: the vehicle did not accept 3" in r.stderr
    r = _run(["vehicle", "params", "--connect", f"udpout:127.0.0.1:{port}", "--timeout", "20"])
    assert r.returncode == 0, r.stderr
    params = json.loads(r.stdout)
    assert len(params) == 887 and params["PILOT_SPEED_UP"] == 75


def test_listen_joining_a_running_vehicle_starts_at_its_heartbeat(sim_process):
    """The usual dive set-up: the vehicle already streams to udpin:14550-style port when
    `listen` starts; ATTITUDEs before the vehicle's first HEARTBEAT are not printed (they
    would carry null mode/armed/type and cannot be told from another system's)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sim_process(f"udpout:127.0.0.1:{port}")
    time.sleep(1.3)  # join mid-stream, between two of the vehicle's 1 Hz heartbeats
    r = _run(["vehicle", "listen", "--connect", f"udpin:127.0.0.1:{port}", "--count", "12", "--timeout", "15"])
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    assert len(lines) == 12
    assert all(d["mode"] == "MANUAL" and d["vehicle_type"] == "submarine" and d["armed"] is not None
               for d in lines), lines[0]


def test_record_simulated_session(tmp_path):
    scenario = PoolScenario.from_preset("pool-calibration", duration_s=8.0)
    epoch = SessionEpoch(monotonic_ns=1_000_000_000, wall_ns=1_800_000_000_000_000_000)
    session = SessionWriter(tmp_path / "s", source="simulated", epoch=epoch)
    clock = SensorClock(epoch, latency_s=0.02, jitter_s=0.003, seed=1)
    record_simulated(scenario, session, rate_hz=10.0, clock=clock, seed=0, resolution="VGA")
    session.finish()
    s = Session(tmp_path / "s")
    assert s.sensors["telemetry"]["files"] == {"tlog": "telemetry/telemetry.tlog"}
    assert s.sensors["telemetry"]["rate_hz"] == 10.0
    assert not list((tmp_path / "s" / "telemetry").glob("*.part"))
    states = list(s.telemetry())
    assert len(states) == 81  # t_k = k / 10 over 8 s, both ends
    # the receive-time model from first principles, not from the SensorClock the writer used:
    # stamp_k = session start (wall) + t_k + latency + jitter, the jitter a delay |N(0, 3 ms)|
    # (half-normal: never early, mean 3 ms x sqrt(2/pi) = 2.4 ms, std 3 ms x sqrt(1 - 2/pi) = 1.8 ms)
    got = np.array(sorted(st.time_unix for st in states))
    nominal = epoch.wall_ns / 1e9 + np.arange(81) / 10 + 0.02
    jitter = got - nominal
    assert jitter.min() > -2e-6 and jitter.max() < 5 * 0.003, jitter  # tlog stamps are whole microseconds
    assert 0.0017 < jitter.mean() < 0.0031 and 0.0012 < jitter.std() < 0.0025, (jitter.mean(), jitter.std())
    for st in states[::7]:
        assert st.mode == "MANUAL" and st.vehicle_type == "submarine" and st.battery_v > 15
        k = int(round((st.time_boot_ms / 1000.0 - 120.0) * 10))
        t = k / 10
        roll, pitch, yaw = np.degrees(scenario.attitude_rpy(t))
        assert st.roll_deg == pytest.approx(roll, abs=1e-4)
        assert st.pitch_deg == pytest.approx(pitch, abs=1e-4)
        assert st.yaw_deg == pytest.approx(yaw, abs=1e-4)
        assert st.depth_m == pytest.approx(scenario.depth_m(t), abs=1e-5)
        assert st.heading_deg == round(yaw) % 360
    out = subprocess.run([sys.executable, str(VENV_BIN / "mavlogdump.py"), "--types", "HEARTBEAT",
                          str(s.file("telemetry", "tlog"))], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and len([x for x in out.stdout.splitlines() if "HEARTBEAT" in x]) == 9  # t = 0..8 s
    reader = TlogReader(s.file("telemetry", "tlog"))
    list(reader.messages())
    assert reader.stats.bad_packets == 0 and not reader.stats.truncated


def test_oaw_simulate_writes_telemetry(tmp_path, capsys):
    rc = oaw_main(["simulate", str(tmp_path / "sess"), "--duration", "5", "--sensors", "telemetry"])
    assert rc == 0
    s = Session(tmp_path / "sess")
    states = list(s.telemetry())
    assert len(states) == 51 and all(st.depth_m > 0 for st in states)
