"""Progress of `oaw slam` and `oaw calibrate`: plain lines on a non-terminal stderr, none with --quiet.

The plain line format is progress.Progress's: ``oaw CMD: label: n/total (rate/s, ~Ns left)``,
printed every interval and once at the end of each step.
"""

from __future__ import annotations

import io
import re
import subprocess
import sys
from pathlib import Path

import pytest

from oaworkstation.progress import Progress

ROOT = Path(__file__).resolve().parents[2]
LINE = re.compile(r"^oaw (\w+): (.+): (\d+)/(\d+) \(")


def oaw(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """`oaw ...` with stderr a pipe (not a terminal)."""
    return subprocess.run([sys.executable, "-m", "oaworkstation", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def progress_lines(stderr: str, command: str) -> list[re.Match]:
    return [m for m in (LINE.match(line) for line in stderr.splitlines()) if m and m.group(1) == command]


def test_plain_lines_every_interval_and_quiet_silent(monkeypatch):
    clock = [0.0]
    monkeypatch.setattr("oaworkstation.progress.time.monotonic", lambda: clock[0])
    out = io.StringIO()
    with Progress(10, "frames", command="slam", stream=out, interval_s=1.0, unit="frame") as bar:
        for _ in range(10):
            clock[0] += 0.5
            bar.update()
    lines = out.getvalue().splitlines()
    assert len(lines) == 5 + 1  # every second over 5 s, and the last one
    assert lines[0].startswith("oaw slam: frames: 2/10 (2.0 frame/s, ~4 s left)")
    assert lines[-1].startswith("oaw slam: frames: 10/10")
    silent = io.StringIO()
    with Progress(10, "frames", command="slam", stream=silent, interval_s=0.0, quiet=True) as bar:
        for _ in range(10):
            bar.update()
    assert silent.getvalue() == ""


@pytest.fixture(scope="module")
def survey(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("progress") / "s"
    # 2 Hz: 40 frames, a third of the SLAM time of 5 Hz (which cost two minutes on CI for two runs)
    r = oaw("simulate", str(out), "--preset", "pool-survey", "--duration", "20", "--stereo-rate", "2",
            "--sensors", "stereo", "--quiet")
    assert r.returncode == 0, r.stderr
    return out


def test_slam_progress_lines_and_quiet(survey, tmp_path):
    r = oaw("slam", str(survey), "--out", str(tmp_path / "a"))
    assert r.returncode == 0, r.stderr
    lines = progress_lines(r.stderr, "slam")
    assert lines and all(m.group(2) == "SLAM frames" for m in lines)
    assert lines[-1].group(3) == lines[-1].group(4) == "40"  # 20 s at 2 Hz, every frame counted
    r = oaw("slam", str(survey), "--out", str(tmp_path / "b"), "--quiet")
    assert r.returncode == 0 and r.stderr == ""


@pytest.fixture(scope="module")
def calibration_session(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("progress") / "c"
    r = oaw("simulate", str(out), "--preset", "pool-calibration", "--duration", "30", "--quiet")
    assert r.returncode == 0, r.stderr
    return out


def test_calibrate_progress_lines_and_quiet(calibration_session, tmp_path):
    r = oaw("calibrate", "--session", str(calibration_session), "--out", str(tmp_path / "a"))
    assert r.returncode == 0, r.stderr
    lines = progress_lines(r.stderr, "calibrate")
    steps = {m.group(2) for m in lines}
    assert {"frame metadata", "image motion", "cylinder tops in the survey frames"} <= steps
    frames = {m.group(4) for m in lines if m.group(2) in ("frame metadata", "image motion")}
    assert len(frames) == 1  # both count the session's stereo frames
    r = oaw("calibrate", "--session", str(calibration_session), "--out", str(tmp_path / "b"), "--quiet")
    assert r.returncode == 0 and r.stderr == ""
