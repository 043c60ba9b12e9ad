"""Cylinder tops in rendered stereo images, stereo matching, click refinement, elevation arcs."""

import numpy as np
import pytest

from oaworkstation.geometry.camera import project
from oaworkstation.geometry.sonar import sonar_to_polar
from oaworkstation.geometry.sonar_in_camera import elevation_arc_pixels
from oaworkstation.sensors.zed.calibration import calibration_from_rig
from oaworkstation.sim.scenario import PoolScenario
from oaworkstation.sim.stereo_render import StereoRenderer
from oaworkstation.vision.cylinders import (
    detect_cylinder_tops,
    match_stereo,
    projected_disk_center,
    stereo_mark_refinement,
)


@pytest.fixture(scope="module")
def frames():
    sc = PoolScenario.from_preset("pool-calibration", seed=0, duration_s=60)
    renderer = StereoRenderer(sc.world, sc.rig, "VGA", seed=0)
    out = []
    for _, a, b in sc.trajectory.station_intervals()[:4]:
        c2w = sc.camera_to_world((a + b) / 2)
        out.append((c2w, *renderer.render(c2w)))
    return sc, out


def test_tops_found_and_triangulated(frames):
    sc, views = frames
    cal = calibration_from_rig(sc.rig, "VGA")
    left_intr = cal.left
    _, tops = sc.world.cylinder_array()
    errs, n_found = [], 0
    for c2w, left, right in views:
        truth = np.array([projected_disk_center(t, [0, 0, 1], 0.045, c2w.inverse(), left_intr) for t in tops])
        found = detect_cylinder_tops(left)
        for t in truth:
            d = [np.hypot(*(np.array(e.center) - t)) for e in found]
            if d and min(d) < 1.5:
                n_found += 1
                errs.append(min(d))
        matched = match_stereo(found, detect_cylinder_tops(right), cal)
        xyz_true = c2w.inverse().apply(tops)
        good = [np.min(np.linalg.norm(xyz_true - m.xyz_camera, axis=1)) for m in matched]
        assert sum(g < 0.02 for g in good) >= 4
        assert all(abs(m.diameter_m - 0.09) < 0.03 for m in matched)
    assert n_found >= 18  # of 20
    assert np.median(errs) < 0.4


def test_click_refines_to_the_top_centre(frames):
    sc, views = frames
    c2w, left, _ = views[1]
    intr = sc.rig.underwater_intrinsics("VGA")[0]
    _, tops = sc.world.cylinder_array()
    for t in tops[:3]:
        truth = projected_disk_center(t, [0, 0, 1], 0.045, c2w.inverse(), intr)
        ell = stereo_mark_refinement(left, (truth[0] + 4.0, truth[1] - 2.0))
        assert ell is not None and np.hypot(*(np.array(ell.center) - truth)) < 1.0


def test_disk_centre_shift_and_elevation_arc(frames):
    sc, views = frames
    c2w, _, _ = views[0]
    intr = sc.rig.underwater_intrinsics("VGA")[0]
    top = sc.world.cylinder_array()[1][0]
    ell_centre = projected_disk_center(top, [0, 0, 1], 0.045, c2w.inverse(), intr)
    proj_centre = project(c2w.inverse().apply(top)[None], intr)[0]
    shift = ell_centre - proj_centre
    assert 0.01 < np.hypot(*shift) < 1.5 and shift[1] > 0  # towards the near side (down in the image)
    # the elevation arc of the target's (range, azimuth) passes through its pixel
    s2c = sc.rig.sonar_to_camera
    p_sonar = s2c.inverse().apply(c2w.inverse().apply(top))
    rng, az, el = sonar_to_polar(p_sonar)
    arc = elevation_arc_pixels(float(rng), float(np.degrees(az)), s2c, intr, vertical_aperture_deg=20.0, n=401)
    assert arc.shape == (401, 2)
    assert np.nanmin(np.hypot(*(arc - proj_centre).T)) < 0.5


def test_stereo_mark_from_one_click(frames):
    from oaworkstation.vision.cylinders import stereo_mark_pair

    sc, views = frames
    cal = calibration_from_rig(sc.rig, "VGA")
    c2w, left, right = views[2]
    top = sc.world.cylinder_array()[1][3]
    truth = projected_disk_center(top, [0, 0, 1], 0.045, c2w.inverse(), cal.left)
    got = stereo_mark_pair(left, right, (truth[0] - 3, truth[1] + 1), cal)
    assert got is not None
    ell_l, ell_r, xyz = got
    assert np.hypot(*(np.array(ell_l.center) - truth)) < 1.0
    assert np.linalg.norm(xyz - c2w.inverse().apply(top)) < 0.03  # one stereo view at ~1.3 m
    assert stereo_mark_pair(left, right, (5.0, 5.0), cal) is None


def test_stereo_mark_depth_at_the_far_oblique_station():
    """Station 5 sees the tops at 1.15-1.42 m and ~25 x 8 px: one pixel of disparity is ~5 cm
    of depth there. Two independent ellipse fits gave up to 10 cm; the disparity of the whole
    top by masked correlation must keep every click within 3 cm over several noisy frames."""
    from oaworkstation.vision.cylinders import stereo_mark_pair

    sc = PoolScenario.from_preset("pool-calibration", seed=0, duration_s=60)
    cal = calibration_from_rig(sc.rig, "VGA")
    renderer = StereoRenderer(sc.world, sc.rig, "VGA", seed=0)
    _, a, b = sc.trajectory.station_intervals()[5]
    _, tops = sc.world.cylinder_array()
    errs = []
    for k, t in enumerate(np.linspace(a + 1.0, b - 0.5, 4)):
        c2w = sc.camera_to_world(t)
        left, right = renderer.render(c2w, frame_index=k)
        for top in tops:
            click = projected_disk_center(top, [0, 0, 1], 0.045, c2w.inverse(), cal.left)
            got = stereo_mark_pair(left, right, tuple(click), cal)
            if got is not None and np.hypot(*(np.array(got[0].center) - click)) < 20:
                errs.append(np.linalg.norm(got[2] - c2w.inverse().apply(top)))
    assert len(errs) >= 12, errs
    assert max(errs) < 0.03, np.round(errs, 3)
