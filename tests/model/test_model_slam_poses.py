"""`oaw model --poses` on an `oaw slam --global` output: the model in SLAM's plate frame, within the
issue's plate bounds (RMS <= 3 mm, p95 <= 8 mm) and the 2 cm cylinder heights within 2 mm, on SLAM's
poses alone.

A 20 s plate-survey at 15 Hz (constant heading, the plate always in view). Until this stop it was a
20 s pool-survey, which only measured what SLAM tracked before the lawnmower's first turn onto the then
blank tank (about 40 frames): on the textured tank SLAM tracks that whole survey, but at its speed (the
lawnmower's speed scales with 1/duration: 0.7 m/s, a 180 deg turn in 2 s, 5 cm between frames) its
--global ATE is 20 mm and the model's plate RMS 21 mm. That is not a survey anyone flies; the 2-minute
pool-survey (slow tests in test_model.py) is the issue's case. Measured here: plate RMS 1.90 mm, p95
3.17 mm, coverage 99.0 %, heights 19.6 / 20.0 / 20.5 / 20.8 / 19.7 mm; SLAM --global ATE 1.5 mm.

That run (300 frames, the rule's 3 mm voxel, the model built twice: by the command and again here for
the seen cells) took 6-7 minutes on CI, a sixth of the whole suite: it is the slow test. Its twin in the
default suite takes the same survey at 5 Hz (100 frames, 56 SLAM keyframes), builds the model once in
this process at 5 mm and writes it with the command's writer: plate RMS 1.92 mm, p95 3.67 mm, coverage
98.1 %, heights 19.1 / 19.1 / 20.8 / 18.5 / 20.9 mm, about 2 minutes.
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


def _slam_survey(tmp_path: Path, stereo_rate: str) -> tuple[Path, Path, dict]:
    """A 20 s plate-survey (stereo only) and its `oaw slam --global` output in the plate frame."""
    session, slam = tmp_path / "s", tmp_path / "slam"
    r = oaw("simulate", str(session), "--preset", "plate-survey", "--duration", "20", "--stereo-rate", stereo_rate,
            "--sensors", "stereo", "--quiet")
    assert r.returncode == 0, r.stderr
    r = oaw("slam", str(session), "--out", str(slam), "--global", "--quiet")
    assert r.returncode == 0, r.stderr
    slam_summary = json.loads((slam / "slam.json").read_text())
    assert slam_summary["datum"].startswith("coded plate")
    return session, slam, slam_summary


def _check_model_against_truth(session: Path, result, mesh_vertices: np.ndarray) -> None:
    """The issue's plate bounds and cylinder heights, on the plate cells the fused keyframes saw."""
    from oaworkstation.model.metrics import seen_plate_cells, surface_errors
    from oaworkstation.recording.session import Session

    g = Session(session).ground_truth()
    plate = tuple(g["plate_size_m"])
    seen = seen_plate_cells(plate, result.keyframe_poses, result.rectified_K, result.image_size,
                            result.max_depth_m, border_px=result.border_px)
    tops = np.array([c["xyz"] for c in g["cylinders"]])
    errors = surface_errors(mesh_vertices, plate, tops, 0.09, seen)
    assert errors.plate_rms_m <= 0.003 and errors.plate_p95_m <= 0.008, errors.as_dict()
    assert errors.coverage >= 0.9, errors.as_dict()
    assert np.all(np.abs(np.array(errors.cylinder_heights_m) - tops[:, 2]) <= 0.002), errors.as_dict()


@pytest.mark.timeout(900)
def test_model_from_slam_poses_in_the_plate_frame_short(tmp_path):
    """The twin: the survey at 5 Hz, the model at 5 mm built once, written by the command's writer."""
    from oaworkstation.workflows.model_session import ModelOptions, build_model, write_model

    session, slam, slam_summary = _slam_survey(tmp_path, "5")
    result = build_model(session, ModelOptions(poses=slam, voxel_m=0.005, render=False, quiet=True))
    out = tmp_path / "model"
    out.mkdir()
    summary = write_model(result, out, render=False)
    assert summary["pose_source"].startswith("slam") and summary["frame"].startswith("coded plate")
    assert summary["keyframes"] > slam_summary["keyframes"]  # every tracked frame, not only SLAM's keyframes
    assert json.loads((out / "model.json").read_text())["mesh_vertices"] == summary["mesh_vertices"] > 1000
    _check_model_against_truth(session, result, np.asarray(result.mesh.vertices))


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_model_from_slam_poses_in_the_plate_frame(tmp_path):
    import open3d as o3d

    from oaworkstation.workflows.model_session import ModelOptions, build_model

    session, slam, slam_summary = _slam_survey(tmp_path, "15")
    model = tmp_path / "model"
    r = oaw("model", str(session), "--out", str(model), "--poses", str(slam), "--quiet", "--no-render")
    assert r.returncode == 0, r.stderr
    summary = json.loads((model / "model.json").read_text())
    assert summary["pose_source"].startswith("slam") and summary["frame"].startswith("coded plate")
    # every frame SLAM tracked is fused (trajectory.tum), not only its keyframes
    assert summary["keyframes"] > slam_summary["keyframes"]
    mesh = o3d.io.read_triangle_mesh(str(model / "mesh.ply"))
    assert len(mesh.vertices) == summary["mesh_vertices"] > 1000
    result = build_model(session, ModelOptions(poses=slam, render=False, quiet=True))
    _check_model_against_truth(session, result, np.asarray(mesh.vertices))
