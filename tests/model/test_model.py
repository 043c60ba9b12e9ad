"""oaw model / oaw export on a short simulated pool survey (ground-truth poses), and the pieces."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import pytest

from oaworkstation.model.depth import DenseStereo, DepthMap, DepthParams, fill_parallel_plane, fit_disparity_plane
from oaworkstation.model.fusion import voxel_for_range
from oaworkstation.model.targets import fuse_point_observations

if TYPE_CHECKING:  # the slow tests' types; their modules load only when those tests run
    from oaworkstation.model.metrics import SurfaceErrors
    from oaworkstation.workflows.model_session import ModelResult

# 3 sigma two-sided in 3-D: the chi-square (3 dof) quantile at 0.9973 (scipy.stats.chi2.ppf(0.9973, 3))
CHI2_3DOF_3SIGMA = 14.1563


def within_3_sigma(rows: list[dict], truth: dict[str, np.ndarray]) -> np.ndarray:
    """Per targets.csv row: the truth inside the 3-D 3-sigma ellipsoid of its covariance."""
    out = []
    for t in rows:
        c = np.array([[t["sigma_x_m"] ** 2, t["cov_xy_m2"], t["cov_xz_m2"]],
                      [t["cov_xy_m2"], t["sigma_y_m"] ** 2, t["cov_yz_m2"]],
                      [t["cov_xz_m2"], t["cov_yz_m2"], t["sigma_z_m"] ** 2]])
        r = np.array([t["x_m"], t["y_m"], t["z_m"]]) - truth[t["label"]]
        out.append(float(r @ np.linalg.solve(c, r)) <= CHI2_3DOF_3SIGMA)
    return np.array(out)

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


def test_chi2_quantile_is_the_3d_three_sigma_one():
    from scipy.stats import chi2, norm

    assert chi2.ppf(0.9973, 3) == pytest.approx(CHI2_3DOF_3SIGMA, abs=1e-3)
    assert 2 * norm.cdf(3) - 1 == pytest.approx(0.9973, abs=1e-4)


def test_plain_face_filled_as_the_plane_parallel_to_its_surroundings():
    # a tilted plane n.X = h seen by f = 400 px, B = 0.12 m; a plain disk 2 cm nearer, parallel to it
    f, b, cx, cy, w, h = 400.0, 0.12, 320.0, 180.0, 640, 360
    n = np.array([0.0, -0.5, 1.0]) / np.linalg.norm([0.0, -0.5, 1.0])
    h_plate, h_top = 1.2, 1.18
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    n_dot_ray = n[0] * (uu - cx) / f + n[1] * (vv - cy) / f + n[2]
    plate_d = (f * b * n_dot_ray / h_plate).astype(np.float32)
    top_d = f * b * n_dot_ray / h_top
    disk = (uu - 300) ** 2 + (vv - 200) ** 2 < 25 ** 2
    ring = ((uu - 300) ** 2 + (vv - 200) ** 2 > 40 ** 2) & ((uu - 300) ** 2 + (vv - 200) ** 2 < 65 ** 2)
    noisy = plate_d + np.random.default_rng(0).normal(0, 0.1, plate_d.shape).astype(np.float32)
    disparity = np.where(disk, np.nan, noisy).astype(np.float32)
    depth = np.where(disk, 0.0, f * b / noisy).astype(np.float32)
    dm = DepthMap(depth, np.full_like(depth, 0.004), np.ones_like(depth), disparity)
    plane = fit_disparity_plane(dm.disparity_px, ring)
    assert plane is not None
    filled = fill_parallel_plane(dm, disk, plane, (300.0, 200.0), float(top_d[200, 300]), f, b, 0.15)
    assert filled == disk.sum()
    assert np.max(np.abs(dm.depth_m[disk] - f * b / top_d[disk])) < 1e-3  # the top's plane, not the plate's
    assert np.all(np.isfinite(dm.sigma_m[disk]))


def test_voxel_from_the_range():
    assert voxel_for_range(1.25, 353.0, 0.12, 0.15) == pytest.approx(0.006)  # sigma 5.5 mm -> 6 mm
    assert voxel_for_range(1.05, 401.6, 0.12, 0.15) == pytest.approx(0.004)  # sigma 3.4 mm -> 4 mm
    assert voxel_for_range(0.2, 401.6, 0.12, 0.15) == pytest.approx(0.002)  # the floor
    assert voxel_for_range(20.0, 401.6, 0.12, 0.15) == pytest.approx(0.05)  # the ceiling


def test_voxel_from_the_fused_pixels_depth_sigmas():
    from oaworkstation.model.fusion import blocks_for_keyframes, voxel_for_depth_sigmas

    sigmas = np.array([0.003, 0.0042, 0.0045, np.inf, 0.007])  # inf: a pixel that is not fused
    assert voxel_for_depth_sigmas(sigmas) == pytest.approx(0.005)  # median 4.35 mm -> 5 mm
    assert voxel_for_depth_sigmas(np.array([1e-4])) == pytest.approx(0.002)  # the floor
    with pytest.raises(ValueError, match="no finite"):
        voxel_for_depth_sigmas(np.array([np.inf]))
    assert blocks_for_keyframes(577, 0.005, block_resolution=8) == 115_400
    assert blocks_for_keyframes(577, 0.005) == round(115_400 * (8 / 5) ** 2)  # 5^3 blocks
    assert blocks_for_keyframes(10, 0.005, block_resolution=8) == 10_000
    assert blocks_for_keyframes(100_000, 0.002, block_resolution=8) == int(4.1e9 / (8 ** 3 * 20))  # 4 GB


def test_fused_sigma_limit_from_the_first_keyframes_sigmas():
    from oaworkstation.model.fusion import sigma_limit_for_depth_sigmas

    assert sigma_limit_for_depth_sigmas(np.array([0.002, 0.0022, 0.0025, np.inf]), 0.008) == pytest.approx(0.0044)
    assert sigma_limit_for_depth_sigmas(np.array([0.004, 0.0045, 0.005]), 0.008) == pytest.approx(0.008)  # the ceiling
    assert sigma_limit_for_depth_sigmas(np.array([np.inf]), 0.008) == pytest.approx(0.008)
    assert sigma_limit_for_depth_sigmas(np.array([0.002]), 0.008, times_median=0.0) == pytest.approx(0.008)


def test_cloud_from_the_mesh_vertices_with_normals():
    from oaworkstation.model.fusion import FusionParams, TsdfModel

    f, w, h = 300.0, 160, 120
    model = TsdfModel(w, h, f, f, w / 2, h / 2, FusionParams(voxel_m=0.01, min_weight=1.0))
    colour = np.full((h, w, 3), 128, np.uint8)
    for dx in (-0.02, 0.0, 0.02):  # a wall 1 m ahead, seen from three places
        pose = np.eye(4)
        pose[0, 3] = dx
        model.integrate(colour, np.ones((h, w), np.float32), pose)
    mesh = model.mesh()
    from_mesh = model.cloud(mesh)
    assert len(from_mesh.points) == len(mesh.vertices) > 100 and from_mesh.has_normals()
    assert from_mesh.has_colors()
    assert np.allclose(np.median(np.asarray(from_mesh.points)[:, 2]), 1.0, atol=0.01)
    assert abs(np.median(np.asarray(from_mesh.normals)[:, 2])) > 0.9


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
    assert np.mean(within_3_sigma(rows, truth)) >= 0.9  # the issue's 98 %: the full survey (slow test)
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


@dataclass
class SurveyModel:
    """A 2-minute survey's model (ground-truth poses) and its figures against the session's truth."""

    result: ModelResult
    truth: dict  # the session's ground truth
    tops: np.ndarray  # cylinder top centres, world frame (m)
    errors: SurfaceErrors  # on the plate cells the keyframes saw
    wall_s: float  # build_model alone: wall clock and this process's CPU time
    cpu_s: float
    load_before: float  # 1-minute load average just before build_model


def model_a_2_minute_survey(tmp_path: Path, preset: str, seed: int) -> SurveyModel:
    """Simulate ``preset`` for 120 s (stereo only) and build its model in this process (timed), the slow
    tests' shared setup: the simulation runs as ``oaw simulate``, the model through the workflow."""
    import os
    import time

    from oaworkstation.model.metrics import seen_plate_cells, surface_errors
    from oaworkstation.recording.session import Session
    from oaworkstation.workflows.model_session import ModelOptions, build_model

    session = tmp_path / "s"
    r = oaw("simulate", str(session), "--preset", preset, "--duration", "120", "--seed", str(seed),
            "--sensors", "stereo", "--quiet", timeout=1200)
    assert r.returncode == 0, r.stderr
    load = os.getloadavg()[0]
    t0, cpu0 = time.monotonic(), time.process_time()
    result = build_model(session, ModelOptions(render=False, quiet=True))
    wall, cpu = time.monotonic() - t0, time.process_time() - cpu0
    g = Session(session).ground_truth()
    plate = tuple(g["plate_size_m"])
    seen = seen_plate_cells(plate, result.keyframe_poses, result.rectified_K, result.image_size,
                            result.max_depth_m, border_px=result.border_px)
    tops = np.array([c["xyz"] for c in g["cylinders"]])
    e = surface_errors(np.asarray(result.mesh.vertices), plate, tops, 0.09, seen)
    return SurveyModel(result, g, tops, e, wall, cpu, load)


@pytest.mark.slow
@pytest.mark.timeout(1800)  # a 2-minute simulation and its model on a shared 2-core machine
def test_full_pool_survey_meets_the_issue(tmp_path):
    """The issue's done-when figures on the 2-minute pool-survey, ground-truth poses."""
    import os

    from oaworkstation.workflows.model_session import read_targets_csv, targets_csv

    m = model_a_2_minute_survey(tmp_path, "pool-survey", 0)
    e, tops, wall, cpu = m.errors, m.tops, m.wall_s, m.cpu_s
    (tmp_path / "targets.csv").write_text(targets_csv(m.result.targets))
    rows = [t for t in read_targets_csv(tmp_path / "targets.csv") if t["kind"] == "coded"]
    truth = {f"T{t['id']}": np.array(t["xyz"]) for t in m.truth["coded_targets"]}
    figures = {**e.as_dict(), "coded": len(rows), "wall_s": wall, "cpu_s": cpu, "load_before": m.load_before}
    assert e.plate_rms_m <= 0.003 and e.plate_p95_m <= 0.008, figures
    heights = np.array(e.cylinder_heights_m)
    assert np.all(np.abs(heights - tops[:, 2]) <= 0.002), figures
    assert e.coverage >= 0.95, figures
    assert len(rows) >= 20 and np.mean(within_3_sigma(rows, truth)) >= 0.98, figures
    # the survey's full model within its own duration: in CPU time always; in wall time when the
    # machine was not already busier than its cores (then the wall clock measures others' work too)
    assert cpu <= 120.0, figures
    if m.load_before <= (os.cpu_count() or 1):
        assert wall <= 120.0, figures


@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("preset, seed", [("plate-survey", 0), ("pool-survey", 1)])
def test_full_survey_cylinder_heights(tmp_path, preset, seed):
    """The 2 cm cylinder heights within 2 mm on the other 2-minute surveys (ground-truth poses): the
    plate-survey's 3 mm voxels put the tops beyond the TSDF band (12 mm), where the smear of an
    unfilled face once made a false surface under them (model/plain_faces.py)."""
    m = model_a_2_minute_survey(tmp_path, preset, seed)
    e, tops = m.errors, m.tops
    figures = {**e.as_dict(), "plain_faces": m.result.summary["plain_faces"]}
    assert np.all(np.abs(np.array(e.cylinder_heights_m) - tops[:, 2]) <= 0.002), figures
    assert e.plate_rms_m <= 0.003 and e.plate_p95_m <= 0.008 and e.coverage >= 0.95, figures
