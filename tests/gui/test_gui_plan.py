"""The calibration planner in the GUI: after a solve the wizard names the next station and the 3D
view draws the next three as ghost vehicles (the scene carries them, the renderer draws them)."""

from __future__ import annotations

import numpy as np
import pytest
from PyQt5.QtCore import QSettings

from oaworkstation.live.models import OrbitCamera, SceneModel
from tests.gui.conftest import look_at_pixels, render_scene


def _replica_plan():
    """A weak replica calibration and the planner's three stations for it (no session needed)."""
    from oaworkstation.calibration.adjustment import solve
    from oaworkstation.calibration.planning import StationGrid, plan_next_stations
    from oaworkstation.calibration.replica import make_replica
    from oaworkstation.sim.rig import Rig
    from oaworkstation.sim.world import make_pool_world
    from oaworkstation.specs import M750D_LF

    world = make_pool_world(0)
    ids, tops = world.cylinder_array()
    rep = make_replica(0, 4, "paper")
    result = solve(rep.observations)
    grid = StationGrid(xy_min_m=tuple(world.tank_min_xy + 0.2), xy_max_m=tuple(world.tank_max_xy - 0.2))
    plan = plan_next_stations(rep.observations, result, {int(i): t for i, t in zip(ids, tops)}, M750D_LF, 2.0,
                              Rig().underwater_intrinsics("VGA")[0], grid=grid, water_surface_z_m=1.2)
    return result, plan


def test_scene_carries_the_ghost_stations():
    scene = SceneModel()
    seen = []
    scene.subscribe(seen.append)
    poses = [np.eye(4), np.eye(4) + np.pad(np.ones((3, 1)), ((0, 1), (3, 0)))]
    fans = [np.zeros((5, 3)), np.ones((5, 3))]
    scene.set_ghost_stations(poses, fans)
    snap = scene.snapshot()
    assert len(snap["ghost_stations"]) == 2 and len(snap["ghost_fans"]) == 2 and seen == [scene.version]
    np.testing.assert_allclose(snap["ghost_stations"][1][:3, 3], [1, 1, 1])
    snap["ghost_stations"][0][0, 0] = 5.0  # a copy: the render thread cannot change the scene
    assert scene.ghost_stations[0][0, 0] == 1.0
    with pytest.raises(ValueError, match="1 fans for 2 stations"):
        scene.set_ghost_stations(poses, fans[:1])
    scene.set_ghost_stations([])
    assert scene.snapshot()["ghost_stations"] == []


def _window(tmp_path):
    from oaworkstation.gui.main_window import MainWindow
    from oaworkstation.settings import Settings

    settings = Settings.load(None, [f"recording.directory={tmp_path}/sessions"])
    qs = QSettings(str(tmp_path / "layout.ini"), QSettings.IniFormat)
    return MainWindow(settings, pool=None, devices={}, qsettings=qs, render3d=False)


def test_wizard_shows_the_next_station_and_puts_ghosts_in_the_scene(qtbot, tmp_path, monkeypatch):
    """The solve worker's path with the session's heavy steps replaced by a replica calibration:
    the planned signal reaches the wizard, which shows the station and fills the window's scene."""
    import oaworkstation.gui.wizard as wizard
    import oaworkstation.workflows.plan_session as plan_session

    result, plan = _replica_plan()
    html = tmp_path / "report.html"
    html.write_text("<!doctype html><p>sigma0</p>")
    monkeypatch.setattr(wizard, "run_calibration", lambda root, settings, out: (result, html, tmp_path / "r.pdf"))
    monkeypatch.setattr(plan_session, "plan_session", lambda root, res: plan)
    win = _window(tmp_path)
    qtbot.addWidget(win)
    wiz = win.open_wizard()
    wiz.session_root = str(tmp_path)  # what open_session sets; the monkeypatched solve never reads it
    wiz.solve()
    qtbot.waitUntil(lambda: wiz.result is not None, timeout=20000)
    assert wiz.plan is plan
    text = wiz.plan_label.text()
    first = plan.suggestions[0]
    assert "Next station" in text and f"heading {first.heading_deg:.0f} deg" in text
    assert first.weakest_parameter in text
    snap = win.scene.snapshot()
    assert len(snap["ghost_stations"]) == 3 and len(snap["ghost_fans"]) == 3
    np.testing.assert_allclose(snap["ghost_stations"][0], first.camera_to_world.matrix)
    # the fan starts at the sonar, behind and above the camera (the estimate's sonar_to_camera)
    sonar_world = (first.camera_to_world @ result.sonar_to_camera_opencv()).translation
    np.testing.assert_allclose(snap["ghost_fans"][0][0], sonar_world, atol=1e-9)
    # a failed plan says why and clears the ghosts
    wiz._planned(None, "PlanningError: no plate frame")
    assert "no plate frame" in wiz.plan_label.text() and win.scene.snapshot()["ghost_stations"] == []
    wiz.done(0)
    win.shutdown()


def test_the_renderer_draws_the_ghost_vehicle(renderer):
    from oaworkstation.gui.render3d_proc import ghost_vehicle_lines
    from oaworkstation.gui.viewer3d import pool_plate_outline
    from oaworkstation.sim.world import make_pool_world

    scene = SceneModel()
    scene.set_static(plate=pool_plate_outline(make_pool_world(0)))
    orbit = OrbitCamera()
    cam = {"fov": orbit.fov_deg, "center": orbit.center, "eye": orbit.eye(), "up": orbit.up()}
    empty = render_scene(renderer, scene.snapshot(), cam)
    h, w = empty.shape[:2]
    from oaworkstation.calibration.planning import station_pose

    pose = station_pose([1.1, 0.2, 0.6], 20.0, 30.0).matrix
    scene.set_ghost_stations([pose])
    img = render_scene(renderer, scene.snapshot(), cam)
    diff = np.abs(img.astype(int) - empty.astype(int)).max(axis=2) > 40
    pts, lines = ghost_vehicle_lines(pose)
    assert len(lines) == 8 + 12  # the frustum and the box
    px = look_at_pixels(pts, cam, w, h)
    assert ((px > 0) & (px < [w, h])).all(), px
    lo, hi = np.floor(px.min(axis=0)).astype(int) - 3, np.ceil(px.max(axis=0)).astype(int) + 3
    inside = diff[lo[1]:hi[1], lo[0]:hi[0]].sum()
    assert inside >= 40, f"only {inside} changed pixels where the ghost projects"
    # its label "next 1" is written beside it
    u, v = look_at_pixels(pose[:3, 3][None], cam, w, h)[0]
    box = diff[max(int(v) - 24, 0):int(v) - 6, int(u) + 8:int(u) + 70]
    assert box.sum() >= 10
    # cleared: the view is as before (antialiasing varies a few pixels)
    scene.set_ghost_stations([])
    again = render_scene(renderer, scene.snapshot(), cam)
    assert np.mean(np.abs(again.astype(int) - empty.astype(int)).max(axis=2) > 30) < 0.002
