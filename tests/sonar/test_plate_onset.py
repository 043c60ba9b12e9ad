"""The plate's echo onset per beam: rendered pings against the simulator's truth, the plane model, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oaworkstation.geometry.rotations import rot_x, rot_y
from oaworkstation.geometry.transforms import Transform
from oaworkstation.sim.sonar_render import SonarRenderConfig, SonarRenderer
from oaworkstation.sim.world import make_pool_world
from oaworkstation.sonar.plate_onset import (
    extract_plate_onsets,
    fit_onset_plane,
    normal_from_tilt,
    onset_ranges,
    plane_from_coefficients,
    plate_end_ranges,
    tilt_from_normal,
)
from oaworkstation.specs import M750D_HF, M750D_LF

LEVEL_ALONG_X = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _pose(height: float, tilt_deg: float, roll_deg: float) -> Transform:
    rot = LEVEL_ALONG_X @ rot_x(-math.radians(tilt_deg)) @ rot_y(math.radians(roll_deg))
    return Transform(rot, np.array([0.25, 0.75, height]))


@pytest.fixture(scope="module")
def renderer() -> SonarRenderer:
    return SonarRenderer(make_pool_world(0), seed=3)


def _truth(pose: Transform) -> tuple[np.ndarray, float]:
    return pose.rotation.T @ np.array([0.0, 0.0, 1.0]), float(pose.translation[2])


@pytest.mark.parametrize("mode,height,tilt,roll", [(M750D_LF, 0.5, 30.0, 4.0), (M750D_LF, 0.8, 22.0, -6.0),
                                                   (M750D_HF, 0.4, 40.0, -5.0), (M750D_HF, 0.7, 25.0, 3.0)])
def test_onsets_of_rendered_pings_match_the_truth(renderer, mode, height, tilt, roll):
    pose = _pose(height, tilt, roll)
    normal, dist = _truth(pose)
    img = renderer.render(pose, SonarRenderConfig(mode=mode, range_m=2.5))
    edge = -mode.vertical_aperture_deg / 2
    hint = (normal_from_tilt(tilt + 0.5, roll - 0.5), dist + 0.01)  # as the camera and a-priori calibration give it
    ends = plate_end_ranges(pose, img.bearings_deg, renderer.world.plate_size_m, mode.vertical_aperture_deg)
    ons = extract_plate_onsets(img.samples(8), img.bearings_deg, img.range_resolution_m,
                               mode.vertical_aperture_deg, min_range_m=0.1, expected_plane=hint, plate_end_m=ends)
    truth = onset_ranges(img.bearings_deg, normal, dist, edge)
    err = (ons.range_m - truth)[ons.valid]
    assert ons.valid.mean() > 0.3, dict(zip(*np.unique(ons.reason, return_counts=True)))
    # measured on these pings: |median| <= 8 mm, robust spread 5-25 mm (texture and speckle)
    assert abs(np.median(err)) < 0.015
    assert 1.4826 * np.median(np.abs(err - np.median(err))) < 0.035
    assert np.mean(np.abs(err) > 0.10) < 0.05
    assert np.all(ons.sigma_m[ons.valid] > 0)
    # the effective edge elevation of this ping (true plane): near -aperture/2
    grid = edge + np.linspace(-2.0, 2.0, 161)
    b, r, s = ons.bearing_deg[ons.valid], ons.range_m[ons.valid], ons.sigma_m[ons.valid]
    cost = [np.sum(((r - onset_ranges(b, normal, dist, d)) / s) ** 2) for d in grid]
    assert abs(grid[int(np.argmin(cost))] - edge) < 1.2


def test_a_cylinder_at_the_edge_does_not_pass_as_an_onset(renderer):
    cylinder = renderer.world.cylinders[0].top_center_world
    height, tilt = 0.5, 25.0
    along = height / math.tan(math.radians(tilt + 10.0))  # the LF edge ray meets the plate at the cylinder
    rot = LEVEL_ALONG_X @ rot_x(-math.radians(tilt))
    pose = Transform(rot, np.array([cylinder[0] - along, cylinder[1], height]))
    normal, dist = _truth(pose)
    img = renderer.render(pose, SonarRenderConfig(mode=M750D_LF, range_m=2.0))
    ends = plate_end_ranges(pose, img.bearings_deg, renderer.world.plate_size_m, 20.0)
    ons = extract_plate_onsets(img.samples(8), img.bearings_deg, img.range_resolution_m, 20.0,
                               (normal, dist), min_range_m=0.1, plate_end_m=ends)
    near = np.abs(img.bearings_deg) < 3.0  # the cylinder (90 mm at 0.87 m) spans +-3 deg
    err = (ons.range_m - onset_ranges(img.bearings_deg, normal, dist, -10.0))
    assert np.count_nonzero(ons.valid & near) < 0.5 * np.count_nonzero(near)
    assert np.all(np.abs(err[ons.valid & near]) < 0.03)
    assert np.count_nonzero(ons.valid & ~near) > 100


def test_a_ping_without_the_plate_has_no_valid_onsets():
    rng = np.random.default_rng(0)
    image = (rng.exponential(0.002, size=(600, 256)) ** 0.5).clip(0, 1).astype(np.float32)
    bearings = np.degrees(np.arcsin(np.linspace(-0.9, 0.9, 256)))
    ons = extract_plate_onsets(image, bearings, 0.004, 20.0, expected_plane=(normal_from_tilt(25.0, 0.0), 0.5))
    assert ons.valid.mean() < 0.1


def test_plane_model_round_trip_and_outliers():
    normal = normal_from_tilt(27.0, -4.0)
    assert np.allclose(tilt_from_normal(normal), (27.0, -4.0))
    bearings = np.linspace(-60.0, 60.0, 200)
    r = onset_ranges(bearings, normal, 0.6, -10.0)
    assert np.all(np.isfinite(r)) and np.all(r > 0.6)
    # the onset model is linear in (sin, cos, 1) of the bearing
    x = np.column_stack([np.sin(np.radians(bearings)), np.cos(np.radians(bearings)), np.ones_like(bearings)])
    coef = np.linalg.lstsq(x, 1.0 / r, rcond=None)[0]
    n2, d2 = plane_from_coefficients(coef, -10.0)
    assert np.allclose(n2, normal, atol=1e-9) and abs(d2 - 0.6) < 1e-9
    noisy = r + np.random.default_rng(1).normal(0.0, 0.002, r.size)
    noisy[[10, 50, 51, 120]] += np.array([0.2, -0.15, 0.3, 0.25])  # a cylinder, a shadow, the wall
    fit = fit_onset_plane(bearings, noisy, np.full(r.size, 0.002), -10.0)
    assert not fit.inliers[[10, 50, 51, 120]].any() and fit.inliers.sum() >= 190
    assert np.allclose(tilt_from_normal(fit.normal_sonar), (27.0, -4.0), atol=0.5)
    assert abs(fit.distance_m - 0.6) < 0.01


def test_plate_end_ranges_follow_the_outline():
    pose = Transform(LEVEL_ALONG_X @ rot_x(-math.radians(30.0)), np.array([1.0, 0.75, 0.5]))
    ends = plate_end_ranges(pose, np.array([-40.0, 0.0, 40.0]), (2.2, 1.5), 20.0)
    assert abs(ends[1] - math.hypot(1.2, 0.5)) < 0.03  # straight ahead: the plate's far edge at x = 2.2
    # 40 deg to either side the beams leave over the long edges (y = 0 or 1.5) first, symmetrically
    assert ends[0] < ends[1] and abs(ends[0] - ends[2]) < 0.01
    up = Transform(LEVEL_ALONG_X @ rot_x(math.radians(30.0)), np.array([1.0, 0.75, 0.5]))
    assert np.all(np.isinf(plate_end_ranges(up, np.array([0.0]), (2.2, 1.5), 20.0)))  # never meets z = 0


def test_bad_input_names_the_argument():
    img = np.zeros((400, 64), dtype=np.uint8)
    bearings = np.linspace(-30.0, 30.0, 64)
    cases = [
        (dict(image=np.zeros(400)), "image"),
        (dict(image=np.zeros((0, 64))), "image"),
        (dict(image=np.zeros((400, 64), dtype=np.int32)), "image"),
        (dict(image=np.full((400, 64), 1.5)), "image"),
        (dict(bearings_deg=bearings[:-1]), "bearings_deg"),
        (dict(bearings_deg=bearings[::-1]), "bearings_deg"),
        (dict(range_resolution_m=-0.004), "range_resolution_m"),
        (dict(vertical_aperture_deg=0.0), "vertical_aperture_deg"),
        (dict(min_range_m=float("nan")), "min_range_m"),
        (dict(expected_plane=((0.0, 0.0, 0.0), 0.5)), "expected_plane"),
        (dict(expected_plane=((0.0, 0.0, 1.0), -1.0)), "expected_plane"),
        (dict(pool_beams=0), "pool_beams"),
        (dict(expected_plane=None), "expected_plane"),
        (dict(gate_m=0.0), "gate_m"),
        (dict(plate_end_m=np.ones(3)), "plate_end_m"),
    ]
    for change, name in cases:
        kw = dict(image=img, bearings_deg=bearings, range_resolution_m=0.004, vertical_aperture_deg=20.0,
                  expected_plane=(normal_from_tilt(25.0, 0.0), 0.5))
        kw.update(change)
        image = kw.pop("image")
        with pytest.raises(ValueError, match=name):
            extract_plate_onsets(image, **kw)
    with pytest.raises(ValueError, match="range_m"):
        fit_onset_plane(bearings, np.ones(10), None, -10.0)
