"""Qt-free logic of the workstation: models, parameter validation, fan geometry, echo snapping."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from oaworkstation.geometry.outlines import frustum_lines
from oaworkstation.geometry.sonar import oculus_like_bearings, polar_to_sonar
from oaworkstation.geometry.sonar_in_camera import elevation_arc_pixels
from oaworkstation.live.marks import LiveMarks
from oaworkstation.live.models import LatestSlot, OrbitCamera, ParameterModel, SceneModel
from oaworkstation.settings import Settings, SettingsError
from oaworkstation.sonar.colormaps import sonar_lut
from oaworkstation.sonar.fan import FanMapper


def test_latest_slot_wakes_once_and_counts_skips():
    slot = LatestSlot()
    assert slot.put(1) is True
    assert slot.put(2) is False and slot.put(3) is False
    assert slot.take() == 3 and slot.take() is None
    assert (slot.received, slot.skipped, slot.taken) == (3, 2, 1)
    # many producers: every put is counted, the consumer sees the newest
    def produce(k):
        for i in range(500):
            slot.put((k, i))
    ts = [threading.Thread(target=produce, args=(k,)) for k in range(4)]
    [t.start() for t in ts]
    [t.join() for t in ts]
    assert slot.received == 3 + 2000
    assert slot.take()[1] == 499


def test_parameter_model_generated_from_schema_validates_and_confirms():
    settings = Settings()
    model = ParameterModel(settings)
    assert "sonar.range_m" in model.rows and "camera.fps" in model.rows and "display.sonar_gain" in model.rows
    with pytest.raises(SettingsError, match="sonar.range_m"):
        model.edit("sonar.range_m", "abc")
    assert model.rows["sonar.range_m"].status == "error"
    with pytest.raises(SettingsError, match="above the maximum"):
        model.edit("sonar.range_m", "500")
    with pytest.raises(SettingsError, match="not one of"):
        model.edit("sonar.mode", "XF")
    assert model.edit("sonar.range_m", " 3.5 ") == 3.5
    assert model.pending() == {"sonar.range_m": 3.5}
    model.result("sonar.range_m", False, "sonar said no")
    assert model.rows["sonar.range_m"].status == "error" and model.pending() == {"sonar.range_m": 3.5}
    model.result("sonar.range_m", True, "ok", 3.5)
    row = model.rows["sonar.range_m"]
    assert row.status == "confirmed" and row.device_value == 3.5 and not model.pending()


def test_parameter_model_adds_vehicle_parameters_from_read_back():
    model = ParameterModel(Settings())
    events = []
    model.subscribe(lambda *a: events.append(a))
    model.read_back({"ardusub.PILOT_SPEED": 200.0, "sonar.range_m": 2.0, "nonsense.key": 1})
    assert model.rows["ardusub.PILOT_SPEED"].device_value == 200.0
    assert model.rows["sonar.range_m"].device_value == 2.0
    assert "nonsense.key" not in model.rows
    assert () in events  # structural change: the table rebuilds
    assert model.edit("ardusub.PILOT_SPEED", "150") == 150.0


def test_orbit_camera_orbit_pan_zoom():
    cam = OrbitCamera(center=np.zeros(3), azimuth_deg=0, elevation_deg=0, distance_m=2)
    assert np.allclose(cam.eye(), [2, 0, 0])
    cam.orbit(0, 100, deg_per_px=0.9)
    assert cam.elevation_deg == pytest.approx(89.0)  # clamped below the pole
    cam.elevation_deg = 0
    cam.zoom(1)
    assert cam.distance_m == pytest.approx(1.8)
    before = cam.center.copy()
    cam.pan(10, 0, 100)
    moved = cam.center - before
    assert abs(moved[2]) < 1e-9 and np.linalg.norm(moved) > 0  # moved sideways in the view plane


def test_scene_pose_rerenders_only_when_moved():
    scene = SceneModel()
    pose = np.eye(4)
    assert scene.set_pose(pose)
    v = scene.version
    assert not scene.set_pose(pose)  # unchanged: no new render
    pose2 = pose.copy()
    pose2[0, 3] = 0.05
    assert scene.set_pose(pose2) and scene.version == v + 1
    pts, lines = frustum_lines(pose2, 0.1)
    assert np.allclose(pts[0], [0.05, 0, 0]) and np.all(pts[1:, 2] == pytest.approx(0.1))


def test_sonar_lut_gain_contrast_and_depths():
    lut = sonar_lut("gray", 1.0, 1.0)
    assert lut.shape == (256, 3) and lut[0].tolist() == [0, 0, 0] and lut[255].tolist() == [255, 255, 255]
    assert sonar_lut("gray", 2.0, 1.0)[128, 0] == 255  # gain saturates
    assert sonar_lut("gray", 1.0, 2.0)[128, 0] < lut[128, 0]  # contrast (gamma) darkens mid-tones
    assert sonar_lut("viridis").shape == (256, 3) and sonar_lut("oculus").shape == (256, 3)
    with pytest.raises(SettingsError):
        sonar_lut("nope")
    assert FanMapper.to_uint8(np.array([[65535]], np.uint16))[0, 0] == 255


def test_fan_view_coordinates_are_exact():
    """The pane draws the FanMapper raster flipped in metres: pixel centres land on their polar position."""
    from oaworkstation.gui.sonar_pane import fan_view_rect, metres_to_pixel, pixel_to_metres, polar_of
    from oaworkstation.sonar.fan import FanMapper

    bearings = oculus_like_bearings(512, 130.0)
    m = FanMapper(bearings, 500, 0.004, (900, 560))
    x0, y0, w, h = fan_view_rect(m)
    s = m.metres_per_px
    for rng, az in [(0.4, -50.0), (1.0, 0.0), (1.93, 33.3)]:
        u, v = m.polar_to_pixel(rng, az)
        x, y = pixel_to_metres(m, u, v)
        assert polar_of(float(x), float(y)) == pytest.approx((rng, az), abs=1e-9)
        assert np.allclose(metres_to_pixel(m, x, y), (u, v))
        # the flipped raster's row k = mapper row h-1-k is drawn at y0 + (k + 0.5) s
        k = m.size[1] - 1 - v
        assert y0 + (k + 0.5) * s == pytest.approx(float(y), abs=1e-9)
        assert x0 + (u + 0.5) * s == pytest.approx(float(x), abs=1e-9)


def test_fan_raster_shows_an_echo_at_its_range_and_azimuth():
    from oaworkstation.gui.sonar_pane import pixel_to_metres, polar_of
    from oaworkstation.sonar.fan import FanMapper

    bearings = oculus_like_bearings(512, 130.0)
    m = FanMapper(bearings, 500, 0.004, (900, 560))
    img = np.zeros((500, 512), np.uint8)
    img[299:302, 99:102] = 255  # echo at bin 300, beam 100
    fan = m.remap(img)
    v, u = np.unravel_index(np.argmax(fan), fan.shape)
    rng, az = polar_of(*map(float, pixel_to_metres(m, u, v)))
    assert rng == pytest.approx(300.5 * 0.004, abs=1.5 * m.metres_per_px)
    assert az == pytest.approx(bearings[100], abs=math.degrees(1.5 * m.metres_per_px / rng) + 0.3)


def test_elevation_arc_contains_the_true_point():
    from oaworkstation.geometry.camera import project
    from oaworkstation.sim.rig import Rig

    rig = Rig()
    left, _ = rig.underwater_intrinsics("VGA")
    sonar_to_camera = rig.sonar_to_camera
    p_sonar = polar_to_sonar(1.5, math.radians(10), math.radians(4))
    px_true = project(sonar_to_camera.apply(p_sonar[None]), left)[0]
    arc = elevation_arc_pixels(1.5, 10.0, sonar_to_camera, left, 20.0, n=201)
    assert np.isfinite(arc).all(axis=1).sum() > 10
    assert np.nanmin(np.linalg.norm(arc - px_true, axis=1)) < 1.0


def test_live_marks_candidates_confirm():
    from oaworkstation.measures.marks import Mark

    marks = LiveMarks()
    seen = []
    marks.subscribe(lambda s: seen.append(s))
    marks.set_candidates("sonar", [Mark(3, 0, "sonar", (1.2, 5.0), source="detected", score=0.8)])
    assert marks.candidates("sonar") and not marks.marks("sonar")
    m = marks.confirm_candidate("sonar", 0)
    assert m.confirmed and marks.marks("sonar")[0].target == 3 and not marks.candidates("sonar")
    assert marks.next_target("sonar") == 4 and "sonar" in seen


def test_stereo_depth_sigma_matches_the_triangulation():
    """The read-out's depth uncertainty is what half a pixel of disparity does to the triangulated depth."""
    from oaworkstation.geometry.camera import project
    from oaworkstation.geometry.triangulation import triangulate_stereo
    from oaworkstation.live.marks import stereo_depth_sigma_m
    from oaworkstation.sensors.zed.calibration import calibration_from_rig
    from oaworkstation.sim.scenario import PoolScenario

    cal = calibration_from_rig(PoolScenario.from_preset("pool-calibration").rig, "VGA")
    rot, t = np.asarray(cal.rotation), np.asarray(cal.translation_m)
    for z in (0.7, 1.4, 2.5):
        p = np.array([[0.05, -0.1, z]])
        pl, pr = project(p, cal.left), project(p @ rot.T + t, cal.right)
        z_shifted = triangulate_stereo(pl, pr + [0.5, 0.0], cal.left, cal.right, rot, t)[0, 2]
        assert stereo_depth_sigma_m(z, cal) == pytest.approx(abs(z_shifted - z), rel=0.1), z
    assert 0.015 < stereo_depth_sigma_m(1.4, cal) < 0.03  # ~2 cm at the far station (VGA, 12 cm baseline)
