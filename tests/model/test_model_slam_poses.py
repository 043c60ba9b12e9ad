"""`oaw model --poses` on an `oaw slam --global` output: the model in SLAM's plate frame, within the
issue's plate bounds (RMS <= 3 mm, p95 <= 8 mm) on SLAM's poses alone.

A 20 s pool survey at 15 Hz (the lawnmower's speed scales with 1/duration: 5 cm between
frames, what the visual odometry tracks); SLAM keeps the plate until the survey turns off it
onto blank floor (about the first 40 frames here), so the model covers that part. The offline
pass holds the coded targets as control points: measured plate RMS 1.84 mm and p95 3.63 mm
(ground-truth poses: 2.31 / 3.97 mm; the live pass alone: 5.77 / 10.0 mm).

The 2 cm cylinder heights: measured 18.8 / 19.5 / 20.3 / 20.4 / 17.7 mm (before the tops were kept
out of the keyframes that did not fill them, model/plain_faces.py: 18.1 / 19.2 / 19.8 / 20.1 /
17.5 mm). The issue's 2 mm is the 2-minute survey's (slow tests in test_model.py); here each top
is filled on 15-25 keyframes, each fill's disparity good to ~0.25 px (~5 mm at 1 m), so the bound
is 3 mm: it catches a top fused on the smear (the 2-minute plate-survey's were 7-8 mm low).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def oaw(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "oaworkstation", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.timeout(1200)
def test_model_from_slam_poses_in_the_plate_frame(tmp_path):
    import open3d as o3d

    from oaworkstation.model.metrics import seen_plate_cells, surface_errors
    from oaworkstation.recording.session import Session
    from oaworkstation.workflows.model_session import ModelOptions, build_model

    session, slam, model = tmp_path / "s", tmp_path / "slam", tmp_path / "model"
    r = oaw("simulate", str(session), "--preset", "pool-survey", "--duration", "20", "--stereo-rate", "15",
            "--sensors", "stereo", "--quiet")
    assert r.returncode == 0, r.stderr
    r = oaw("slam", str(session), "--out", str(slam), "--global", "--quiet")
    assert r.returncode == 0, r.stderr
    slam_summary = json.loads((slam / "slam.json").read_text())
    assert slam_summary["datum"].startswith("coded plate")
    r = oaw("model", str(session), "--out", str(model), "--poses", str(slam), "--quiet", "--no-render")
    assert r.returncode == 0, r.stderr
    summary = json.loads((model / "model.json").read_text())
    assert summary["pose_source"].startswith("slam") and summary["frame"].startswith("coded plate")
    # every frame SLAM tracked is fused (trajectory.tum), not only its keyframes
    assert summary["keyframes"] > slam_summary["keyframes"]
    mesh = o3d.io.read_triangle_mesh(str(model / "mesh.ply"))
    assert len(mesh.vertices) == summary["mesh_vertices"] > 1000
    g = Session(session).ground_truth()
    plate = tuple(g["plate_size_m"])
    result = build_model(session, ModelOptions(poses=slam, render=False, quiet=True))
    seen = seen_plate_cells(plate, result.keyframe_poses, result.rectified_K, result.image_size,
                            result.max_depth_m, border_px=result.border_px)
    errors = surface_errors(np.asarray(mesh.vertices), plate, np.array([c["xyz"] for c in g["cylinders"]]), 0.09,
                            seen)
    assert errors.plate_rms_m <= 0.003 and errors.plate_p95_m <= 0.008, errors.as_dict()
    assert errors.coverage >= 0.9, errors.as_dict()
    tops = np.array([c["xyz"] for c in g["cylinders"]])
    assert np.all(np.abs(np.array(errors.cylinder_heights_m) - tops[:, 2]) <= 0.003), errors.as_dict()
