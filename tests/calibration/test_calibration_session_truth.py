"""`oaw simulate OUT --preset pool-calibration` then `oaw calibrate --session OUT --out R --install`
gives estimates that contain the simulator's true sonar_to_camera within 3 sigma, and installs them.

In the default suite: the calibration's end-to-end acceptance run, about 30 s on two cores."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import oaworkstation
from oaworkstation.cli import main
from oaworkstation.sim.rig import Rig

REPO = Path(oaworkstation.__file__).resolve().parents[1]


def _git_status() -> set[str] | None:
    """The files `git status` shows as new in the checkout (what a run could leave behind), or None
    when the package is not in a git checkout."""
    if shutil.which("git") is None or not (REPO / ".git").exists():
        return None
    out = subprocess.run(["git", "status", "--porcelain", "--untracked-files=all"], cwd=REPO,
                         capture_output=True, text=True)
    if out.returncode != 0:
        return None
    return {line[3:] for line in out.stdout.splitlines() if line.startswith("??")}


@pytest.fixture(scope="module")
def pool_session(tmp_path_factory):
    """The pool-calibration preset as `oaw simulate` writes it (before any marks are saved)."""
    session = tmp_path_factory.mktemp("pool") / "sess"
    before = _git_status()
    assert main(["simulate", str(session), "--preset", "pool-calibration"]) == 0
    return session, before


def _estimates(out: Path) -> tuple[np.ndarray, np.ndarray]:
    js = json.loads((out / "calibration.json").read_text())
    values = np.array([p["value"] for p in js["parameters"].values()])
    stds = np.array([p["std"] for p in js["parameters"].values()])
    return values, stds


def _truth() -> np.ndarray:
    s2c = Rig().sonar_to_camera
    return np.array([*s2c.translation, *s2c.opk(degrees=True), s2c.scale])


def test_simulated_session_calibrates_within_three_sigma(pool_session, tmp_path, monkeypatch):
    monkeypatch.setenv("OAW_CALIB_DIR", str(tmp_path / "calib"))
    session, out = tmp_path / "sess", tmp_path / "R"
    shutil.copytree(pool_session[0], session)
    before = pool_session[1]  # the checkout's state before `oaw simulate`
    assert main(["calibrate", "--session", str(session), "--out", str(out), "--install"]) == 0
    js = json.loads((out / "calibration.json").read_text())
    s2c = Rig().sonar_to_camera
    truth = np.array([*s2c.translation, *s2c.opk(degrees=True), s2c.scale])
    values = np.array([p["value"] for p in js["parameters"].values()])
    stds = np.array([p["std"] for p in js["parameters"].values()])
    assert np.all(np.abs(values - truth) <= 3 * stds), (values - truth) / stds
    assert (out / "report.pdf").stat().st_size > 0 and "Sonar views" in (out / "report.html").read_text()
    assert _git_status() == before  # simulate and calibrate wrote nothing into the source tree
    installed = json.loads((tmp_path / "calib" / "opto_acoustic.json").read_text())
    assert installed["parameters"] == js["parameters"] and "installed_utc" in installed


def test_calibration_on_the_workstations_own_slam_poses(pool_session, tmp_path, monkeypatch):
    """--poses slam (no ground truth, no ZED SDK): every parameter within 3 sigma of the truth,
    stds within 1.5 x those from the ground-truth poses."""
    monkeypatch.setenv("OAW_CALIB_DIR", str(tmp_path / "calib"))
    for name in ("gt", "slam"):
        shutil.copytree(pool_session[0], tmp_path / name)
    assert main(["calibrate", "--session", str(tmp_path / "gt"), "--out", str(tmp_path / "R-gt")]) == 0
    assert main(["calibrate", "--session", str(tmp_path / "slam"), "--out", str(tmp_path / "R-slam"),
                 "--poses", "slam"]) == 0
    truth = _truth()
    v_slam, s_slam = _estimates(tmp_path / "R-slam")
    _, s_gt = _estimates(tmp_path / "R-gt")
    assert np.all(np.abs(v_slam - truth) <= 3 * s_slam), (v_slam - truth) / s_slam
    assert np.all(s_slam <= 1.5 * s_gt), s_slam / s_gt
    assert "poses: visual SLAM" in (tmp_path / "R-slam" / "report.html").read_text()
