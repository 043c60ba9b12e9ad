"""`oaw slam` on image folders: every output file, and its bad-input behaviour (exit 2, nothing written)."""

from __future__ import annotations

import json
import re
import shutil

import cv2
import numpy as np
import pytest

from oaworkstation.slam.trajectory_io import read_kitti_poses, read_tum

SLAM = "oaworkstation.commands.slam"
KEYS = {"frames", "keyframes", "tracked_fraction", "lost_events", "relocalisations", "loop_closures",
        "ms_per_frame_median", "ms_per_frame_p95", "ate_rmse_m", "path_length_m", "rpe_trans_m_per_m",
        "rpe_rot_deg_per_m", "scale_error"}


@pytest.fixture
def kitti12(shared_data, tmp_path):
    """The first 12 KITTI pairs copied (colour for the left eye: png in both flavours), their truth as KITTI poses."""
    src = shared_data / "kitti"
    (tmp_path / "l").mkdir()
    (tmp_path / "r").mkdir()
    for k in range(12):
        name = f"{k:06d}.png"
        left = cv2.imread(str(src / "image_l" / name), cv2.IMREAD_GRAYSCALE)
        cv2.imwrite(str(tmp_path / "l" / name), cv2.cvtColor(left, cv2.COLOR_GRAY2BGR))
        shutil.copy(src / "image_r" / name, tmp_path / "r" / name)
    lines = (src / "poses.txt").read_text().splitlines()[:12]
    (tmp_path / "poses.txt").write_text("\n".join(lines) + "\n")
    labelled = [f"P{i}: {line}" for i, line in enumerate((src / "calib.txt").read_text().split("\n")[:2])]
    (tmp_path / "calib_labelled.txt").write_text("\n".join(labelled) + "\n")
    shutil.copy(src / "calib.txt", tmp_path / "calib.txt")
    return tmp_path


def _args(d, out, calib="calib.txt", extra=()):
    return ["slam", "--left", str(d / "l" / "*.png"), "--right", str(d / "r" / "*.png"), "--calibration",
            str(d / calib), "--out", str(out), *extra]


def test_folder_run_writes_every_output(kitti12, oaw, capsys):
    out = kitti12 / "out"
    assert oaw(SLAM, _args(kitti12, out, "calib_labelled.txt", ["--fps", "10", "--ground-truth",
                                                               str(kitti12 / "poses.txt")])) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    summary = json.loads((out / "slam.json").read_text())
    assert printed == summary
    assert KEYS <= set(summary)
    assert summary["frames"] == 12 and summary["tracked_fraction"] == 1.0
    assert summary["ate_rmse_m"] < 0.01 * summary["path_length_m"]
    times, poses = read_tum(out / "trajectory.tum")
    assert len(times) == 12 and np.allclose(times, np.arange(12) / 10)
    assert np.allclose(poses[0], np.eye(4), atol=1e-9)  # world = the first keyframe's left camera
    truth = read_kitti_poses(kitti12 / "poses.txt")
    assert np.linalg.norm(poses[-1][:3, 3] - truth[-1][:3, 3]) < 0.3
    header = (out / "keyframes.csv").read_text().splitlines()
    assert header[0].startswith("keyframe,frame,time_s") and len(header) - 1 == summary["keyframes"]
    import open3d as o3d
    cloud = o3d.io.read_point_cloud(str(out / "sparse.ply"))
    assert len(cloud.points) > 500 and cloud.has_colors()
    import pycolmap
    model = pycolmap.Reconstruction(str(out / "colmap"))
    assert model.num_images() == summary["keyframes"] and model.num_points3D() == len(cloud.points)
    model.update_point_3d_errors()
    assert model.compute_mean_reprojection_error() < 1.5
    assert not list(kitti12.glob(".out.*"))  # no temporary folder left


def _check_fails(oaw, capsys, argv, out, *fragments):
    assert oaw(SLAM, argv) == 2
    # the error is one line; progress lines before it (every 5 s on a slow machine) are not part of it
    err = [line for line in capsys.readouterr().err.strip().splitlines()
           if not re.match(r"^oaw slam: SLAM frames: \d+", line)]
    assert len(err) == 1, err
    for f in fragments:
        assert f in err[0], err[0]
    assert not out.exists()
    assert not list(out.parent.glob(f".{out.name}.*"))


def test_counts_differ(kitti12, oaw, capsys):
    (kitti12 / "r" / "000011.png").unlink()
    out = kitti12 / "out"
    _check_fails(oaw, capsys, _args(kitti12, out), out, "12 files", "11", "counts")


def test_unreadable_image(kitti12, oaw, capsys):
    (kitti12 / "l" / "000005.png").write_bytes(b"not a png")
    out = kitti12 / "out"
    _check_fails(oaw, capsys, _args(kitti12, out), out, "000005.png", "cannot read")


def test_mismatched_pair(kitti12, oaw, capsys):
    right = cv2.imread(str(kitti12 / "r" / "000003.png"), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(kitti12 / "r" / "000003.png"), right[:, :600])
    out = kitti12 / "out"
    _check_fails(oaw, capsys, _args(kitti12, out), out, "000003.png", "differ in size")


def test_calibration_for_another_image_size(kitti12, oaw, capsys):
    rows = [np.array(line.split(), float) for line in (kitti12 / "calib.txt").read_text().split("\n")[:2]]
    big = [r.reshape(3, 4) * np.array([[3.0], [3.0], [1.0]]) for r in rows]
    (kitti12 / "calib_big.txt").write_text("\n".join(" ".join(f"{v:.6e}" for v in m.reshape(-1)) for m in big))
    out = kitti12 / "out"
    _check_fails(oaw, capsys, _args(kitti12, out, "calib_big.txt"), out, "calib_big.txt", "another image size")


def test_json_calibration_for_another_image_size(kitti12, oaw, capsys):
    from oaworkstation.sensors.zed.calibration import calibration_from_rig
    from oaworkstation.sim.rig import Rig

    calibration_from_rig(Rig(), "VGA").save(kitti12 / "vga.json")
    out = kitti12 / "out"
    _check_fails(oaw, capsys, _args(kitti12, out, "vga.json"), out, "672 x 376", "1226 x 370")


def test_bad_ground_truth_and_times(kitti12, oaw, capsys):
    out = kitti12 / "out"
    (kitti12 / "gt_bad.txt").write_text("1 2 3\n")
    _check_fails(oaw, capsys, _args(kitti12, out, extra=["--ground-truth", str(kitti12 / "gt_bad.txt")]), out,
                 "gt_bad.txt", "neither TUM")
    (kitti12 / "times.txt").write_text("\n".join(str(k * 0.1) for k in range(5)))
    _check_fails(oaw, capsys, _args(kitti12, out, extra=["--times", str(kitti12 / "times.txt")]), out,
                 "5 times for 12")
    _check_fails(oaw, capsys, ["slam", "--left", str(kitti12 / "nothing*.png"), "--right", str(kitti12 / "r/*.png"),
                               "--calibration", str(kitti12 / "calib.txt"), "--out", str(out)], out, "matches no file")


def test_existing_output_is_replaced_whole(kitti12, oaw, capsys):
    out = kitti12 / "out"
    out.mkdir()
    (out / "stale.txt").write_text("old")
    for k in range(6, 12):
        (kitti12 / "l" / f"{k:06d}.png").unlink()
        (kitti12 / "r" / f"{k:06d}.png").unlink()
    assert oaw(SLAM, _args(kitti12, out)) == 0
    assert not (out / "stale.txt").exists() and (out / "slam.json").exists()


def test_too_short_to_score_writes_outputs_and_says_why(tmp_path):
    """A session whose tracked poses are too few to compare with its truth: outputs, a note, no traceback.
    The camera goes dark after its first two frames (a blackout to the end), so SLAM is lost from then on."""
    import subprocess
    import sys

    session, out = tmp_path / "s", tmp_path / "o"
    run = [sys.executable, "-m", "oaworkstation"]
    subprocess.run([*run, "simulate", str(session), "--preset", "pool-survey", "--duration", "3", "--sensors",
                    "stereo", "--stereo-rate", "15", "--blackout", "0.1", "--blackout-duration", "2.9", "--quiet"],
                   check=True, capture_output=True, timeout=300)
    r = subprocess.run([*run, "slam", str(session), "--out", str(out), "--quiet"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["ground_truth_note"].startswith("no trajectory errors: only") and "ate_rmse_m" not in summary
    assert (out / "trajectory.tum").is_file() and json.loads((out / "slam.json").read_text()) == summary
