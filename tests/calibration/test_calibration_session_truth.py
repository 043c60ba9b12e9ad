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


@pytest.fixture(scope="module")
def gt_calibration(pool_session, tmp_path_factory):
    """`oaw calibrate --install` on a copy of the session with its ground-truth poses, run once for the
    tests of this module: (session copy, report folder, install folder)."""
    root = tmp_path_factory.mktemp("gt-calibration")
    session, out = root / "sess", root / "R"
    shutil.copytree(pool_session[0], session)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("OAW_CALIB_DIR", str(root / "calib"))
        assert main(["calibrate", "--session", str(session), "--out", str(out), "--install"]) == 0
    return session, out, root / "calib"


def test_simulated_session_calibrates_within_three_sigma(pool_session, gt_calibration):
    session, out, calib_dir = gt_calibration
    before = pool_session[1]  # the checkout's state before `oaw simulate`
    js = json.loads((out / "calibration.json").read_text())
    s2c = Rig().sonar_to_camera
    truth = np.array([*s2c.translation, *s2c.opk(degrees=True), s2c.scale])
    values = np.array([p["value"] for p in js["parameters"].values()])
    stds = np.array([p["std"] for p in js["parameters"].values()])
    assert np.all(np.abs(values - truth) <= 3 * stds), (values - truth) / stds
    assert (out / "report.pdf").stat().st_size > 0 and "Sonar views" in (out / "report.html").read_text()
    # the README demo: the global test passes with the a-priori sigmas, and the estimated range and
    # azimuth sigmas lie within 30 % of the marks' true errors (std against the truth)
    assert js["chi2_test_passed"] is True and js["variance_components_used"] is True
    vc = js["variance_components"]
    d_range, d_az = _true_mark_errors(session)
    true_range, true_az = float(np.std(d_range, ddof=1)), float(np.std(d_az, ddof=1))
    assert abs(vc["range"]["estimated"] / true_range - 1) <= 0.3, (vc["range"], true_range)
    assert abs(vc["azimuth"]["estimated"] / true_az - 1) <= 0.3, (vc["azimuth"], true_az)
    assert "Variance components" in (out / "report.html").read_text()
    assert _git_status() == before  # simulate and calibrate wrote nothing into the source tree
    installed = json.loads((calib_dir / "opto_acoustic.json").read_text())
    assert installed["parameters"] == js["parameters"] and "installed_utc" in installed


def test_calibration_on_the_workstations_own_slam_poses(pool_session, gt_calibration, tmp_path, monkeypatch):
    """--poses slam (no ground truth, no ZED SDK): every parameter within 3 sigma of the truth,
    stds within 1.5 x those from the ground-truth poses."""
    monkeypatch.setenv("OAW_CALIB_DIR", str(tmp_path / "calib"))
    shutil.copytree(pool_session[0], tmp_path / "slam")
    assert main(["calibrate", "--session", str(tmp_path / "slam"), "--out", str(tmp_path / "R-slam"),
                 "--poses", "slam"]) == 0
    truth = _truth()
    v_slam, s_slam = _estimates(tmp_path / "R-slam")
    _, s_gt = _estimates(gt_calibration[1])
    assert np.all(np.abs(v_slam - truth) <= 3 * s_slam), (v_slam - truth) / s_slam
    assert np.all(s_slam <= 1.5 * s_gt), s_slam / s_gt
    assert "poses: visual SLAM" in (tmp_path / "R-slam" / "report.html").read_text()


def _true_mark_errors(session: Path) -> tuple[np.ndarray, np.ndarray]:
    """Range (m) and azimuth (deg) errors of the session's sonar marks against the simulator's truth."""
    from oaworkstation.geometry.sonar import sonar_to_polar
    from oaworkstation.geometry.transforms import Transform
    from oaworkstation.sim.world import make_pool_world
    from oaworkstation.workflows.calibrate_session import SessionCalibrationOptions, session_observations

    obs = session_observations(session, SessionCalibrationOptions())
    camera_to_sonar = Rig().sonar_to_camera.inverse()
    _, tops = make_pool_world(0).cylinder_array()
    d_range, d_az = [], []
    for o in obs.observations:
        tops_c = Transform.from_matrix(np.array(obs.frames[o.frame]["camera_to_world"])).inverse().apply(tops)
        j = int(np.argmin(np.linalg.norm(tops_c - np.array(o.xyz_m), axis=1)))
        rng, az, _ = sonar_to_polar(camera_to_sonar.apply(tops_c[j]))
        d_range.append(o.range_m - rng)
        d_az.append(o.azimuth_deg - np.degrees(az))
    return np.array(d_range), np.array(d_az)


def test_plate_echo_on_the_demo_session(pool_session, tmp_path):
    """--plate-echo: the onsets of every station's ping join; omega and phi tighten, the truth stays inside."""
    from oaworkstation.calibration.adjustment import solve
    from oaworkstation.workflows.calibrate_session import SessionCalibrationOptions, session_observations

    session = tmp_path / "sess"
    shutil.copytree(pool_session[0], session)
    assert main(["calibrate", "--session", str(session), "--out", str(tmp_path / "plate"), "--plate-echo"]) == 0
    js = json.loads((tmp_path / "plate" / "calibration.json").read_text())
    assert js["plate_onsets"]["used"] >= 20 and js["plate_onsets"]["frames"] >= 5
    values, stds = _estimates(tmp_path / "plate")
    options = SessionCalibrationOptions()  # the marks alone (the session now has its marks.json)
    obs = session_observations(session, options)
    stds_marks = solve(obs, options.calibration_options(obs)).stds
    assert np.all(np.abs(values - _truth()) <= 3 * stds), (values - _truth()) / stds
    assert stds[3] < stds_marks[3] / 2 and stds[4] < stds_marks[4]  # omega, phi
    assert "plate echo onsets" in (tmp_path / "plate" / "report.html").read_text()
