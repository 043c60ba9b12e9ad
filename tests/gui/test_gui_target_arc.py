"""The camera hand-off: the guidance target's elevation arc in the left image. With the stereo and
the opto-acoustic calibration known, the arc of the target's (slant range, azimuth) in the sonar
frame passes through the target's true image position and is drawn in its own colour; without
a calibration, a target or an arc in the image, nothing is drawn."""

from __future__ import annotations

import numpy as np
import pytest

from oaworkstation.geometry.camera import project
from oaworkstation.geometry.sonar import sonar_to_polar
from oaworkstation.live.pilot_assist import AssistFrame


def assist_with_target(track_id: int, range_m: float, azimuth_deg: float) -> AssistFrame:
    g = {"track_id": track_id, "range_m": range_m, "bearing_deg": azimuth_deg, "closing_m_s": 0.0,
         "time_to_arrival_s": None, "in_optical_range": True, "sonar_range_m": range_m,
         "sonar_azimuth_deg": azimuth_deg}
    return AssistFrame(0.0, np.zeros((0, 2)), [], np.zeros((0, 2)), False, "", g, 1.0)


def segment_distance(p: np.ndarray, poly: np.ndarray) -> float:
    """Pixels from p to the polyline (its finite segments)."""
    best = np.inf
    for a, b in zip(poly[:-1], poly[1:]):
        if not (np.isfinite(a).all() and np.isfinite(b).all()):
            continue
        d = b - a
        s = np.clip(np.dot(p - a, d) / max(np.dot(d, d), 1e-12), 0, 1)
        best = min(best, float(np.linalg.norm(p - (a + s * d))))
    return best


@pytest.fixture(scope="module")
def pool():
    from oaworkstation.sensors.zed.calibration import calibration_from_rig
    from oaworkstation.sim.scenario import PoolScenario

    sc = PoolScenario.from_preset("pool-calibration")
    return sc, calibration_from_rig(sc.rig, "VGA")


def a_target_seen_by_both(sc, cal):
    """(range, azimuth deg, true left pixel) of a cylinder top inside the fan and the image at a station."""
    _, tops = sc.world.cylinder_array()
    for _, a, b in sc.trajectory.station_intervals():
        t = 0.5 * (a + b)
        rng, az, el = sonar_to_polar(sc.sonar_to_world(t).inverse().apply(tops))
        px = project(sc.camera_to_world(t).inverse().apply(tops), cal.left)
        ok = ((np.abs(np.degrees(el)) < 8) & (np.abs(np.degrees(az)) < 60) & np.isfinite(px).all(axis=1)
              & (px[:, 0] > 20) & (px[:, 0] < cal.left.width - 20) & (px[:, 1] > 20)
              & (px[:, 1] < cal.left.height - 20))
        if ok.any():
            k = int(np.flatnonzero(ok)[0])
            return float(rng[k]), float(np.degrees(az[k])), px[k]
    raise AssertionError("no station sees a cylinder in both the fan and the image")


def test_the_target_arc_passes_through_the_target_in_the_image(qapp, tmp_path, pool):
    from oaworkstation.gui.stereo_pane import MARK_ARC_RGB, TARGET_ARC_RGB, StereoPane
    from oaworkstation.live.marks import LiveMarks
    from tests.gui.conftest import make_settings

    sc, cal = pool
    pane = StereoPane(make_settings(tmp_path), LiveMarks())
    rng, az, true_px = a_target_seen_by_both(sc, cal)
    pane.set_assist(assist_with_target(5, rng, az))
    # no calibration yet: no arc
    assert pane.target_arc_pixels() is None and not pane.target_arc.isVisible()
    pane.set_calibration(cal)
    assert pane.target_arc_pixels() is None  # the stereo calibration alone is not enough
    pane.set_opto_acoustic(sc.rig.sonar_to_camera, 20.0)
    px = pane.target_arc_pixels()
    assert px is not None and pane.target_arc.isVisible()
    # drawn as computed, in its own colour, labelled with the track
    x, y = pane.target_arc.getData()
    np.testing.assert_allclose(np.c_[x, y], px)
    colour = pane.target_arc.opts["pen"].color().getRgb()[:3]
    assert colour == TARGET_ARC_RGB != MARK_ARC_RGB
    assert pane.target_label.isVisible() and pane.target_label.toPlainText() == "target #5"
    # the true top lies on the arc (the sonar lost only its elevation)
    assert segment_distance(true_px, px) < 2.0, (true_px, px[np.isfinite(px[:, 0])][[0, -1]])
    # every drawn point is inside the image
    ok = np.isfinite(px).all(axis=1)
    assert ok.sum() >= 2
    assert ((px[ok] >= 0) & (px[ok] <= [cal.left.width, cal.left.height])).all()
    # a target whose arc misses the image (far off to the side): hidden
    pane.set_assist(assist_with_target(5, rng, 64.0 if az < 0 else -64.0))
    assert pane.target_arc_pixels() is None and not pane.target_arc.isVisible()
    # back on the target, then no guidance at all: hidden
    pane.set_assist(assist_with_target(6, rng, az))
    assert pane.target_arc.isVisible() and pane.target_label.toPlainText() == "target #6"
    pane.set_assist(AssistFrame(0.0, np.zeros((0, 2)), [], np.zeros((0, 2)), False, "", None, 1.0))
    assert pane.target is None and not pane.target_arc.isVisible() and not pane.target_label.isVisible()
    pane.deleteLater()
