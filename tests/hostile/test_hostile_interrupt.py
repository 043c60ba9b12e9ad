"""Ctrl-C during a long `oaw simulate` leaves a complete session or nothing, and a rerun works.

Issue 15: SIGINT during `oaw simulate --preset pool-survey --duration 900` left 202 frames and a
session.json listing only ground_truth, and the rerun refused the folder as "not empty". Here the
same command is interrupted at three moments of its stereo stage (as a terminal's Ctrl-C does: the
whole process group), each run into its own folder, in parallel.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import os
import signal
import subprocess
import time
from pathlib import Path

from tests.hostile.conftest import OAW, run_oaw

# seconds after the stereo stage starts: before the render workers exist, while they start, while they run
MOMENTS_S = (0.0, 4.0, 10.0)


def _interrupt_at(out: Path, delay_s: float) -> tuple[int, str, float]:
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    proc = subprocess.Popen([*OAW, "simulate", str(out), "--preset", "pool-survey", "--duration", "900"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True, cwd=out.parent)
    stderr = ""
    try:
        deadline = time.monotonic() + 240
        while "stereo at" not in stderr:
            line = proc.stderr.readline()
            assert line or proc.poll() is None, f"simulate ended before its stereo stage:\n{stderr}"
            stderr += line
            assert time.monotonic() < deadline, "the stereo stage never started"
        time.sleep(delay_s)
        assert proc.poll() is None, "simulate finished before it could be interrupted"
        sent = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)
        _, rest = proc.communicate(timeout=120)
        return proc.returncode, stderr + rest, time.monotonic() - sent
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _complete_or_absent(out: Path) -> str:
    """'absent', or 'complete' for a readable session whose manifest says it is shortened."""
    if not out.exists():
        return "absent"
    manifest = json.loads((out / "session.json").read_text())
    assert manifest.get("finished") and manifest.get("interrupted"), f"half-written session: {manifest}"
    for sensor in manifest["sensors"].values():
        for rel in sensor["files"].values():
            assert (out / rel).exists(), f"{rel} listed in the manifest but missing"
    return "complete"


def test_sigint_during_simulate_leaves_a_whole_session_or_none(tmp_path: Path) -> None:
    outs = [tmp_path / f"run{i}" / "session" for i in range(len(MOMENTS_S))]
    for out in outs:
        out.parent.mkdir()
    with cf.ThreadPoolExecutor(len(MOMENTS_S)) as pool:
        results = list(pool.map(_interrupt_at, outs, MOMENTS_S))
    for out, moment, (code, stderr, took) in zip(outs, MOMENTS_S, results):
        where = f"SIGINT {moment:g} s into the stereo stage: exit {code}, {took:.1f} s to stop\n{stderr[-2000:]}"
        assert code == 130, where
        assert "Traceback" not in stderr, where
        assert stderr.strip().splitlines()[-1].startswith("oaw simulate: interrupted"), where
        state = _complete_or_absent(out)
        assert state == "absent", where  # this implementation leaves nothing (the issue allows either)
        assert sorted(p.name for p in out.parent.iterdir()) == [], f"staging left behind\n{where}"
        # the rerun into the same folder works
        rerun = run_oaw(["simulate", str(out), "--duration", "2", "--sensors", "none"], cwd=out.parent)
        assert rerun.returncode == 0, f"rerun after the interrupt failed: {rerun.stderr}"
        assert json.loads((out / "session.json").read_text())["finished"]


def test_sigterm_during_simulate_leaves_nothing(tmp_path: Path) -> None:
    """SIGTERM (a service manager, `kill`) is handled like Ctrl-C, not a kill mid-write."""
    out = tmp_path / "session"
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    proc = subprocess.Popen([*OAW, "simulate", str(out), "--duration", "60", "--sensors", "stereo"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
    try:
        stderr = ""
        while "stereo at" not in stderr:
            line = proc.stderr.readline()
            assert line, f"simulate ended early:\n{stderr}"
            stderr += line
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        _, rest = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 128 + signal.SIGTERM, stderr + rest
    assert "Traceback" not in rest, rest
    assert sorted(p.name for p in tmp_path.iterdir()) == [], "something was left behind"
