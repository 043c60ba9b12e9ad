"""oaw model / oaw export on a short simulated pool survey (ground-truth poses), and the pieces."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from oaworkstation.model.depth import DenseStereo, DepthParams
from oaworkstation.model.targets import fuse_point_observations

ROOT = Path(__file__).resolve().parents[2]


def oaw(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "oaworkstation", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def survey(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("survey") / "s"
    r = oaw("simulate", str(out), "--preset", "pool-survey", "--duration", "4", "--sensors", "stereo,sonar,telemetry")
    assert r.returncode == 0, r.stderr
    return out


def test_depth_of_a_textured_plane_and_its_sigma():
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur((rng.random((300, 500)) * 255).astype(np.uint8), (3, 3), 0)
    shift = 40  # disparity in px: the right image is the left shifted left
    left = texture[:, 60:460]
    right = texture[:, 60 + shift:460 + shift]
    f, b = 400.0, 0.12
    dm = DenseStereo(f, b, DepthParams(num_disparities=64, max_sigma_depth_m=1.0)).compute(left, right)
    z = f * b / shift
    assert dm.valid.mean() > 0.5
    assert np.median(np.abs(dm.depth_m[dm.valid] - z)) < 0.005
    expected = z ** 2 / (f * b) * 0.15
    assert np.median(dm.sigma_m[dm.valid]) == pytest.approx(expected, rel=1.0)


def test_point_fusion_covariance_shrinks_with_views():
    x = np.array([1.0, 2.0, 0.0])
    d = np.tile([0.0, 0.0, 1.0], (4, 1))
    _, cov1, _, _ = fuse_point_observations(x[None], d[:1], np.array([1e-3]), np.array([4e-3]))
    _, cov4, _, _ = fuse_point_observations(np.tile(x, (4, 1)), d, np.full(4, 1e-3), np.full(4, 4e-3))
    assert cov1[2, 2] == pytest.approx(16e-6)
    assert cov4[2, 2] == pytest.approx(4e-6)


def test_model_on_simulated_survey(survey, tmp_path):
    import json

    import open3d as o3d

    from oaworkstation.model.metrics import seen_plate_cells, surface_errors
    from oaworkstation.recording.session import Session
    from oaworkstation.workflows.model_session import build_model, read_targets_csv

    out = tmp_path / "model"
    r = oaw("model", str(survey), "--out", str(out), "--quiet", "--no-render")
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "model.json").read_text())
    assert summary["pose_source"].startswith("ground truth")
    mesh = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    cloud = o3d.io.read_point_cloud(str(out / "cloud.ply"))
    assert len(mesh.vertices) == summary["mesh_vertices"] > 1000
    assert len(mesh.triangles) == summary["mesh_triangles"]
    assert len(cloud.points) == summary["cloud_points"] and cloud.has_normals()
    truth = {f"T{t['id']}": np.array(t["xyz"]) for t in Session(survey).ground_truth()["coded_targets"]}
    rows = [t for t in read_targets_csv(out / "targets.csv") if t["kind"] == "coded"]
    assert len(rows) == summary["coded_targets"] >= 5
    within = [all(abs(t[f"{a}_m"] - truth[t["label"]][i]) <= 3 * t[f"sigma_{a}_m"] for i, a in enumerate("xyz"))
              for t in rows]
    assert np.mean(within) >= 0.9  # the 98 % is checked on the full survey (slow test)
    g = Session(survey).ground_truth()
    vertices = np.asarray(mesh.vertices)
    errors = surface_errors(vertices, tuple(g["plate_size_m"]), np.array([c["xyz"] for c in g["cylinders"]]), 0.09)
    assert errors.plate_rms_m <= 0.006 and errors.plate_p95_m <= 0.012  # short survey; full figures: slow test
    del build_model, seen_plate_cells


def test_export_video_and_subtitles(survey, tmp_path):
    video = tmp_path / "v.mp4"
    r = oaw("export", str(survey), "--video", str(video), "--from", "1", "--to", "3", "--quiet")
    assert r.returncode == 0, r.stderr
    cap = cv2.VideoCapture(str(video))
    n = 0
    while cap.read()[0]:
        n += 1
    from oaworkstation.recording.session import Session

    t = Session(survey).stereo().times_s()
    rel = t - t[0]
    expected = int(np.sum((rel >= 1 - 1e-9) & (rel <= 3 + 1e-9)))
    assert n == expected > 0
    events = [line for line in video.with_suffix(".ass").read_text().splitlines() if line.startswith("Dialogue:")]
    assert len(events) == expected
    assert "depth" in events[0] and "heading" in events[0]


@pytest.mark.parametrize("args, needle", [
    (["--voxel", "nan"], "finite"), (["--voxel", "0"], "> 0"), (["--voxel", "-1"], "> 0")])
def test_bad_voxel(survey, tmp_path, args, needle):
    out = tmp_path / "m"
    r = oaw("model", str(survey), "--out", str(out), *args)
    assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_unwritable_output_and_session_without_stereo(survey, tmp_path):
    r = oaw("model", str(survey), "--out", "/proc/no/such/m")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    bare = tmp_path / "bare"
    assert oaw("simulate", str(bare), "--preset", "pool-survey", "--duration", "1", "--sensors", "telemetry").returncode == 0
    out = tmp_path / "m"
    r = oaw("model", str(bare), "--out", str(out))
    assert r.returncode == 2 and "stereo" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".m")]
    r = oaw("export", str(bare), "--video", str(tmp_path / "v.mp4"))
    assert r.returncode == 2 and not (tmp_path / "v.mp4").exists()
