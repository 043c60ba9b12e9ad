"""`oaw sonar info|listen|serve` as a user runs them: separate processes on loopback."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np

from oaworkstation.sensors.oculus.log import read_pings

KEYS = ["ping_id", "msg_version", "master_mode", "frequency_hz", "range_m", "gain_percent", "speed_of_sound_used",
        "range_resolution_m", "n_ranges", "n_beams", "data_bits", "has_gain", "bearing_first_deg", "bearing_last_deg",
        "image_sha256", "image_mean"]


def oaw(*args, **kw):
    return subprocess.run([sys.executable, "-m", "oaworkstation", *args], capture_output=True, text=True,
                          timeout=kw.pop("timeout", 120), **kw)


def test_info_on_the_real_capture(shared_data):
    out = oaw("sonar", "info", str(shared_data / "oculus" / "three_pings_8bit.raw"))
    assert out.returncode == 0, out.stderr
    rows = [json.loads(line) for line in out.stdout.splitlines()]
    assert [r["ping_id"] for r in rows] == [415323, 415324, 415325]
    assert all(list(r) == KEYS for r in rows)
    r = rows[0]
    assert (r["msg_version"], r["master_mode"], r["n_ranges"], r["n_beams"], r["data_bits"], r["has_gain"]) == \
        (0, 2, 703, 256, 8, False)
    assert r["range_resolution_m"] == 0.0028421889710794315 and r["bearing_first_deg"] == -30.0


def _one_error_line(r, *names: str) -> None:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    for name in names:
        assert name in lines[0], r.stderr


def test_user_errors_exit_2(tmp_path, three_raw):
    _one_error_line(oaw("sonar", "info", str(tmp_path / "missing.oculus")), "missing.oculus")
    bad = tmp_path / "bad.oculus"
    bad.write_bytes(b"\x44\x33\x22\x11 too short")
    _one_error_line(oaw("sonar", "info", str(bad)), "bad.oculus")
    # files without the log magic are read as raw streams: nothing usable in them is exit 2 as well
    (tmp_path / "empty.raw").write_bytes(b"")
    (tmp_path / "random.raw").write_bytes(np.random.default_rng(5).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    (tmp_path / "hundred.raw").write_bytes(three_raw.read_bytes()[:100])
    for name in ("empty.raw", "random.raw", "hundred.raw"):
        _one_error_line(oaw("sonar", "info", str(tmp_path / name)), name)
    _one_error_line(oaw("sonar", "info", str(tmp_path)), "folder")
    assert oaw("sonar", "listen", "--host", "127.0.0.1", "--count", "0").returncode == 2
    assert oaw("sonar", "serve", "--replay", str(tmp_path / "nope.raw")).returncode == 2
    assert oaw("sonar", "listen", "--host", "127.0.0.1", "--port", "70000").returncode == 2
    r = oaw("sonar", "serve", "--sim", "--duration", "0")
    assert r.returncode == 2 and "--duration" in r.stderr
    raw = tmp_path / "x.raw"
    raw.write_bytes(b"")
    r = oaw("sonar", "serve", "--replay", str(raw), "--duration", "30")
    assert r.returncode == 2 and "--duration" in r.stderr


def test_serve_sim_with_a_trajectory_length(tcp_port, udp_port):
    """`--duration` sets the looped trajectory's length, as `oaw vehicle sim --duration` does:
    the workstation passes its sim.duration_s so that every simulated sensor shares one clock."""
    server = _serve(["--sim", "--port", str(tcp_port), "--status-port", str(udp_port), "--duration", "37.5"])
    server.terminate()
    assert server.wait(timeout=30) == 0
    stopped = json.loads(server.stderr.read().strip().splitlines()[-1])["stopped"]
    assert stopped["duration_s"] == 37.5 and stopped["preset"] == "pool-calibration"


def _ignore_sigint() -> None:
    """preexec_fn: start as a background job of a non-interactive shell does (CI), SIGINT ignored."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _serve(args, env=None, preexec_fn=None):
    p = subprocess.Popen([sys.executable, "-m", "oaworkstation", "sonar", "serve", *args], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env, preexec_fn=preexec_fn)
    line = p.stderr.readline()  # {"serving": ...} once listening
    assert "serving" in line, line + p.stderr.read()
    return p


def test_serve_sim_and_listen_in_two_processes(tcp_port, udp_port, tmp_path):
    server = _serve(["--sim", "--port", str(tcp_port), "--status-port", str(udp_port)])
    try:
        rec = tmp_path / "listen.oculus"
        out = oaw("sonar", "listen", "--port", str(tcp_port), "--status-port", str(udp_port), "--count", "30",
                  "--record", str(rec), "--timeout", "90", timeout=120)
        assert out.returncode == 0, out.stderr
        rows = [json.loads(line) for line in out.stdout.splitlines()]
        assert len(rows) == 30 and all(list(r) == KEYS for r in rows)
        ids = [r["ping_id"] for r in rows]
        assert ids == sorted(ids) and len(set(ids)) == 30
        assert {(r["master_mode"], r["n_beams"], r["n_ranges"], r["data_bits"]) for r in rows} == {(1, 512, 500, 8)}
        assert len(set(r["image_sha256"] for r in rows)) == 30  # live, fresh speckle every ping
        logged = list(read_pings(rec))
        assert [x.ping.ping_id for x in logged][:30] == ids
    finally:
        server.send_signal(signal.SIGINT)
        try:
            rc = server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()  # never left running beside the next test
            server.wait()
            raise
    assert rc == 0
    assert "stopped" in server.stderr.read()


def test_sigint_stops_serve_and_listen_started_with_sigint_ignored(tcp_port, udp_port, shared_data):
    """CI starts the suite as a background job: its children inherit SIGINT ignored, and Python then has
    no KeyboardInterrupt handler. Both commands install theirs, so Ctrl-C / SIGINT still ends them."""
    server = _serve(["--replay", str(shared_data / "oculus" / "three_pings_8bit.raw"), "--port", str(tcp_port),
                     "--status-port", str(udp_port)], preexec_fn=_ignore_sigint)
    listener = None
    try:
        listener = subprocess.Popen([sys.executable, "-m", "oaworkstation", "sonar", "listen", "--host", "127.0.0.1",
                                     "--port", str(tcp_port), "--status-port", str(udp_port)],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                    preexec_fn=_ignore_sigint)
        assert listener.stdout is not None
        assert json.loads(listener.stdout.readline())["n_ranges"] == 703  # listening: a ping arrived
        listener.send_signal(signal.SIGINT)
        assert listener.wait(timeout=20) == 0
        assert "pings" in listener.stderr.read()
    finally:
        if listener is not None and listener.poll() is None:
            listener.kill()
        server.send_signal(signal.SIGINT)
        try:
            rc = server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
            raise
    assert rc == 0 and "stopped" in server.stderr.read()


def test_serve_replay_listen_with_times(tcp_port, udp_port, shared_data):
    server = _serve(["--replay", str(shared_data / "oculus" / "three_pings_8bit.raw"), "--port", str(tcp_port),
                     "--status-port", str(udp_port)])
    try:
        out = oaw("sonar", "listen", "--host", "127.0.0.1", "--port", str(tcp_port), "--status-port",
                  str(udp_port), "--count", "4", "--times", "--timeout", "60")
        assert out.returncode == 0, out.stderr
        rows = [json.loads(line) for line in out.stdout.splitlines()]
        assert len(rows) == 4 and rows[0]["n_ranges"] == 703
        assert all(abs(r["host_wall_ns"] * 1e-9 - time.time()) < 60 for r in rows)
        assert all(r["host_monotonic_ns"] > 0 and "ping_start_time" in r for r in rows)
    finally:
        server.terminate()
        assert server.wait(timeout=30) == 0


def test_discover_lists_the_simulated_sonar(tcp_port, udp_port, shared_data):
    server = _serve(["--replay", str(shared_data / "oculus" / "one_ping_8bit.raw"), "--port", str(tcp_port),
                     "--status-port", str(udp_port)])
    try:
        out = oaw("sonar", "discover", "--status-port", str(udp_port), "--timeout", "2.5")
        assert out.returncode == 0, out.stderr
        rows = [json.loads(line) for line in out.stdout.splitlines()]
        assert len(rows) == 1 and rows[0]["ip"] == "127.0.0.1" and rows[0]["model"] == "M750d"
        assert rows[0]["device_id"] == 7892 and rows[0]["part_number"] == 1032
    finally:
        server.terminate()
        assert server.wait(timeout=30) == 0
