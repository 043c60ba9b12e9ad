"""The dense matcher's disparity window from the scene: the rule, the probe, and a simulated plate survey
flown low (the camera nearer than the fixed 16-80 px window reaches), modelled with ground-truth poses."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from oaworkstation.model.depth import (
    BandWindow,
    DenseStereo,
    DepthParams,
    probe_disparities,
    scene_windows,
    window_for_disparities,
)


def test_window_covers_the_percentiles_with_the_margin_in_steps_of_16():
    d = np.linspace(40.0, 120.0, 10_001)
    low, num = window_for_disparities(d, 672, margin_px=8.0)
    assert num % 16 == 0
    assert low <= np.percentile(d, 1) - 8 and low + num >= np.percentile(d, 99) + 8
    assert num - (np.percentile(d, 99) - np.percentile(d, 1) + 16) < 16  # no wider than the rounding


def test_window_starts_no_lower_than_the_farthest_fused_depth():
    d = np.concatenate([np.full(500, 3.0), np.linspace(60.0, 100.0, 5000)])  # far floor and a near plate
    low, num = window_for_disparities(d, 672, floor_px=30.0, margin_px=8.0)
    assert low == 22 and low + num >= 108
    assert window_for_disparities(np.full(100, 10.0), 672, floor_px=30.0, margin_px=8.0) == (0, 0)
    with pytest.raises(ValueError, match="no disparities"):
        window_for_disparities(np.array([np.nan]), 672)


def test_window_ends_inside_the_image():
    low, num = window_for_disparities(np.linspace(150.0, 300.0, 100), 200, margin_px=8.0)
    assert num % 16 == 0 and low + num <= 199 and num >= 16
    with pytest.raises(ValueError, match="too narrow"):
        window_for_disparities(np.array([5.0]), 16)


def _shifted_pair(shift: int, width: int = 400, height: int = 240) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    texture = cv2.GaussianBlur((rng.random((height, width + shift + 40)) * 255).astype(np.uint8), (3, 3), 0)
    return texture[:, :width], texture[:, shift:shift + width]  # left pixel u is right pixel u - shift


def test_probe_finds_a_disparity_beyond_the_fixed_window_and_the_depth_is_right():
    f, b, shift = 400.0, 0.12, 100  # 0.48 m: nearer than the fixed window's 80 px reach
    left, right = _shifted_pair(shift)
    params = DepthParams(max_sigma_depth_m=1.0)
    probe = probe_disparities(left, right, params)
    assert np.nanmedian(probe) == pytest.approx(shift, abs=2.0)
    stereo = DenseStereo(f, b, params)
    dm = stereo.compute(left, right)
    assert dm.windows and all(w.min_disparity < shift < w.max_disparity for w in dm.windows)
    assert dm.valid.mean() > 0.4
    assert np.median(np.abs(dm.depth_m[dm.valid] - f * b / shift)) < 0.002
    fixed = DenseStereo(f, b, DepthParams(max_sigma_depth_m=1.0, scene_window=False)).compute(left, right)
    assert fixed.windows == (BandWindow(0, left.shape[0], 16, 64),)
    good = fixed.valid & (np.abs(fixed.depth_m - f * b / shift) < 0.01)
    assert good.mean() < 0.05  # the fixed window cannot see it


def test_a_blank_pair_falls_back_to_the_fixed_window():
    blank = np.full((120, 320), 90, np.uint8)
    params = DepthParams()
    bands = scene_windows(probe_disparities(blank, blank, params), (320, 120), params, floor_px=30.0)
    assert bands == [BandWindow(0, 120, params.min_disparity, params.num_disparities)]


# ---------------------------------------------------------------- the simulated plate survey, flown low
FRAMES_FROM_S, FRAMES_TO_S, RATE_HZ = 76.0, 84.0, 5.0  # the survey's lowest pass: camera 0.40 m over the plate


def _true_plate_disparity(rect_to_world: np.ndarray, K: np.ndarray, fb: float, size: tuple[int, int],
                          plate_size: tuple[float, float]) -> np.ndarray:
    """Disparity of the plate's top (z = 0) at every rectified pixel, NaN off the plate (cylinders ignored)."""
    w, h = size
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], axis=-1)
    dirs = rays @ rect_to_world[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = -rect_to_world[2, 3] / dirs[..., 2]
    xy = rect_to_world[:2, 3] + depth[..., None] * dirs[..., :2]
    on = ((depth > 0) & (xy[..., 0] >= 0) & (xy[..., 0] <= plate_size[0]) & (xy[..., 1] >= 0)
          & (xy[..., 1] <= plate_size[1]))
    return np.where(on, fb / np.where(on, depth, 1.0), np.nan)


@pytest.fixture(scope="module")
def low_pass():
    """Rectified pairs, their rectified-left poses and the true plate disparities of the low pass."""
    from oaworkstation.sensors.zed.calibration import calibration_from_rig
    from oaworkstation.sim.scenario import plate_survey_scenario
    from oaworkstation.sim.stereo_render import StereoRenderer

    scenario = plate_survey_scenario(seed=0, duration_s=120.0)
    maps = calibration_from_rig(scenario.rig, "VGA").rectification_maps()
    renderer = StereoRenderer(scenario.world, scenario.rig, "VGA", seed=0)
    times = np.arange(FRAMES_FROM_S, FRAMES_TO_S, 1.0 / RATE_HZ)
    left_to_rect = np.eye(4)
    left_to_rect[:3, :3] = maps.rectify_left
    rect_to_world = scenario.camera_to_world_matrices(times) @ np.linalg.inv(left_to_rect)
    pairs = [maps.rectify(*renderer.render(scenario.camera_to_world(float(t)), frame_index=k))
             for k, t in enumerate(times)]
    K = maps.projection_left[:3, :3]
    fb = float(K[0, 0]) * maps.baseline_m
    plate = tuple(scenario.world.plate_size_m)
    truth = [_true_plate_disparity(p, K, fb, maps.image_size, plate) for p in rect_to_world]
    tops = np.array([c.top_center_world for c in scenario.world.cylinders])
    return {"pairs": pairs, "rect_to_world": rect_to_world, "K": K, "baseline": maps.baseline_m,
            "size": maps.image_size, "truth": truth, "plate": plate, "tops": tops,
            "diameter": scenario.world.cylinders[0].diameter_m}


def _model(low_pass, params: DepthParams):
    from oaworkstation.model.fusion import FusionParams, TsdfModel, sigma_limit_for_depth_sigmas, voxel_for_depth_sigmas
    from oaworkstation.model.metrics import seen_plate_cells, surface_errors

    K, (w, h) = low_pass["K"], low_pass["size"]
    stereo = DenseStereo(float(K[0, 0]), low_pass["baseline"], params)
    maps = [stereo.compute(left, right) for left, right in low_pass["pairs"]]
    first = np.concatenate([m.sigma_m[m.valid] for m in maps[:5]])  # as oaw model sizes its voxels
    voxel = voxel_for_depth_sigmas(first)
    limit = sigma_limit_for_depth_sigmas(first, params.max_sigma_depth_m)
    max_depth = params.max_depth_m(float(K[0, 0]), low_pass["baseline"])
    tsdf = TsdfModel(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2], FusionParams(voxel_m=voxel, max_depth_m=max_depth))
    for (left, _), dm, pose in zip(low_pass["pairs"], maps, low_pass["rect_to_world"]):
        tsdf.integrate(left, np.where(dm.sigma_m <= limit, dm.depth_m, 0.0), pose)
    seen = seen_plate_cells(low_pass["plate"], low_pass["rect_to_world"], K, (w, h), max_depth,
                            border_px=int(np.median([m.border_px for m in maps])))
    errors = surface_errors(np.asarray(tsdf.mesh().vertices), low_pass["plate"], low_pass["tops"],
                            low_pass["diameter"], seen)
    return maps, errors


@pytest.mark.timeout(120)
def test_low_pass_windows_cover_the_true_disparities_and_the_plate_is_within_3_mm(low_pass):
    params = DepthParams()
    maps, errors = _model(low_pass, params)
    K = low_pass["K"]
    floor = float(K[0, 0]) * low_pass["baseline"] / params.max_depth_m(float(K[0, 0]), low_pass["baseline"])
    covered, total = 0, 0
    for dm, truth in zip(maps, low_pass["truth"]):
        for band in dm.windows:
            d = truth[band.row0:band.row1]
            d = d[np.isfinite(d) & (d >= floor)]  # the plate the depth maps could fuse
            covered += int(np.sum((d > band.min_disparity) & (d < band.max_disparity)))
            total += d.size
    assert total > 100_000 and covered / total >= 0.99, covered / total
    assert max(dm.border_px for dm in maps) < 160  # the windows end well inside the 672 px width
    figures = errors.as_dict()
    assert errors.plate_rms_m <= 0.003 and errors.plate_p95_m <= 0.008, figures
    assert errors.coverage >= 0.9, figures
