"""Stereo VO + sliding-window BA on the real KITTI sequence in shared/data/kitti, checked against evo."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from oaworkstation.slam.calibration import load_stereo_calibration
from oaworkstation.slam.metrics import trajectory_errors
from oaworkstation.slam.system import TRACKING, StereoSLAM
from oaworkstation.slam.trajectory_io import read_kitti_poses, write_tum


@pytest.fixture(scope="module")
def kitti_run(shared_data):
    folder = shared_data / "kitti"
    rect = load_stereo_calibration(folder / "calib.txt")
    lefts = sorted((folder / "image_l").glob("*.png"))
    rights = sorted((folder / "image_r").glob("*.png"))
    first = cv2.imread(str(lefts[0]), cv2.IMREAD_GRAYSCALE)
    rect.intrinsics.height, rect.intrinsics.width = first.shape
    slam = StereoSLAM(rect.intrinsics)
    results = [slam.process(cv2.imread(str(lp), cv2.IMREAD_GRAYSCALE), cv2.imread(str(rp), cv2.IMREAD_GRAYSCALE),
                            k / 10.0) for k, (lp, rp) in enumerate(zip(lefts, rights))]
    truth = read_kitti_poses(folder / "poses.txt")
    return slam, results, truth


def test_every_frame_tracked_and_ate_within_one_percent(kitti_run):
    slam, results, truth = kitti_run
    assert len(results) == 51
    assert all(r.state == TRACKING for r in results)
    times, poses, _ = slam.trajectory()
    assert len(times) == 51
    errors = trajectory_errors(np.arange(51) / 10.0, truth, times, poses)
    assert errors.path_length_m == pytest.approx(59.86, abs=0.01)
    assert errors.ate_rmse_m <= 0.01 * errors.path_length_m
    assert errors.scale_error < 0.02


def _evo_ape(ref: Path, est: Path) -> float:
    exe = Path(sys.executable).with_name("evo_ape")
    cmd = [str(exe)] if exe.exists() else [shutil.which("evo_ape") or "evo_ape"]
    out = subprocess.run(cmd + ["tum", str(ref), str(est), "-a"], capture_output=True, text=True, check=True).stdout
    for line in out.splitlines():
        parts = line.split()
        if parts and parts[0] == "rmse":
            return float(parts[1])
    raise AssertionError(f"no rmse in evo_ape output:\n{out}")


def test_ate_agrees_with_evo_ape(kitti_run, tmp_path):
    pytest.importorskip("evo")
    slam, _, truth = kitti_run
    times, poses, _ = slam.trajectory()
    ref, est = tmp_path / "truth.tum", tmp_path / "estimate.tum"
    write_tum(ref, np.arange(51) / 10.0, truth)
    write_tum(est, times, poses)
    ours = trajectory_errors(np.arange(51) / 10.0, truth, times, poses).ate_rmse_m
    assert abs(_evo_ape(ref, est) - ours) < 1e-3


def test_evo_agreement_on_a_perturbed_trajectory_with_missing_stamps(tmp_path):
    """Association by time (gaps, jitter) and the alignment, on a trajectory with a rotation offset."""
    pytest.importorskip("evo")
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    n = 200
    t = np.arange(n) * 0.1
    truth = np.tile(np.eye(4), (n, 1, 1))
    truth[:, :3, 3] = np.column_stack([np.cos(t / 3) * 2, np.sin(t / 2), 0.1 * t])
    truth[:, :3, :3] = Rotation.from_rotvec(np.column_stack([0 * t, 0 * t, t / 5])).as_matrix()
    offset = np.eye(4)
    offset[:3, :3] = Rotation.from_euler("xyz", [10, -20, 35], degrees=True).as_matrix()
    offset[:3, 3] = [1.0, -2.0, 0.5]
    est = offset @ truth
    est[:, :3, 3] += rng.normal(0, 0.02, (n, 3))
    keep = np.sort(rng.choice(n, 150, replace=False))
    est_t = t[keep] + rng.uniform(-0.004, 0.004, keep.size)
    write_tum(tmp_path / "ref.tum", t, truth)
    write_tum(tmp_path / "est.tum", est_t, est[keep])
    ours = trajectory_errors(t, truth, est_t, est[keep])
    assert ours.matched == 150
    assert abs(_evo_ape(tmp_path / "ref.tum", tmp_path / "est.tum") - ours.ate_rmse_m) < 1e-3
    assert 0.02 < ours.ate_rmse_m < 0.05
