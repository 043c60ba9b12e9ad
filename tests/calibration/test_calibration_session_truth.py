"""`oaw simulate OUT --preset pool-calibration` then `oaw calibrate --session OUT --out R --install`
gives estimates that contain the simulator's true sonar_to_camera within 3 sigma, and installs them.

In the default suite: the calibration's end-to-end acceptance run, about 30 s on two cores."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np

import oaworkstation
from oaworkstation.cli import main
from oaworkstation.sim.rig import Rig

REPO = Path(oaworkstation.__file__).resolve().parents[1]


def _git_status() -> str | None:
    """`git status --porcelain` of the checkout, or None when the package is not in one."""
    if shutil.which("git") is None or not (REPO / ".git").exists():
        return None
    out = subprocess.run(["git", "status", "--porcelain", "--untracked-files=all"], cwd=REPO,
                         capture_output=True, text=True)
    return out.stdout if out.returncode == 0 else None


def test_simulated_session_calibrates_within_three_sigma(tmp_path, monkeypatch):
    monkeypatch.setenv("OAW_CALIB_DIR", str(tmp_path / "calib"))
    session, out = tmp_path / "sess", tmp_path / "R"
    before = _git_status()
    assert main(["simulate", str(session), "--preset", "pool-calibration"]) == 0
    assert main(["calibrate", "--session", str(session), "--out", str(out), "--install"]) == 0
    js = json.loads((out / "calibration.json").read_text())
    s2c = Rig().sonar_to_camera
    truth = np.array([*s2c.translation, *s2c.opk(degrees=True), s2c.scale])
    values = np.array([p["value"] for p in js["parameters"].values()])
    stds = np.array([p["std"] for p in js["parameters"].values()])
    assert np.all(np.abs(values - truth) <= 3 * stds), (values - truth) / stds
    assert (out / "report.pdf").stat().st_size > 0 and "Sonar views" in (out / "report.html").read_text()
    assert _git_status() == before  # nothing written into the source tree
    installed = json.loads((tmp_path / "calib" / "opto_acoustic.json").read_text())
    assert installed["parameters"] == js["parameters"] and "installed_utc" in installed
