"""Sonar tracks in the 3D view: the scene places sonar-plane tracks in world through the camera pose
and the sonar mount, its snapshot carries them, and the renderer process draws each as a point
with its id beside it, the guidance target in its own colour."""

from __future__ import annotations

import numpy as np
import pytest

from oaworkstation.live.models import OrbitCamera, SceneModel
from tests.gui.conftest import look_at_pixels, render_scene


def test_sonar_plane_tracks_are_placed_in_world_through_pose_and_mount():
    from oaworkstation.sim.scenario import PoolScenario

    sc = PoolScenario.from_preset("pool-calibration")
    t = 3.0
    scene = SceneModel()
    xy = np.array([[0.2, 1.4], [-0.3, 1.0]])
    # no pose yet: nothing can be placed
    assert not scene.set_sonar_tracks(xy, [7, 9], 9, sc.rig.sonar_to_camera.matrix)
    assert scene.snapshot()["tracks"].shape == (0, 3)
    scene.set_pose(sc.camera_to_world(t).matrix)
    v = scene.version
    assert scene.set_sonar_tracks(xy, [7, 9], 9, sc.rig.sonar_to_camera.matrix)
    assert scene.version > v
    snap = scene.snapshot()
    want = sc.sonar_to_world(t).apply(np.c_[xy, np.zeros(2)])
    np.testing.assert_allclose(snap["tracks"], want, atol=1e-9)
    assert snap["track_ids"] == [7, 9] and snap["selected_track"] == 9
    # a millimetre of jitter does not re-render; a new target or a moved track does
    v = scene.version
    assert not scene.set_sonar_tracks(xy + 0.001, [7, 9], 9, sc.rig.sonar_to_camera.matrix)
    assert scene.version == v
    assert scene.set_sonar_tracks(xy + 0.001, [7, 9], 7, sc.rig.sonar_to_camera.matrix)
    assert scene.set_sonar_tracks(xy + [0.05, 0], [7, 9], 7, sc.rig.sonar_to_camera.matrix)
    assert scene.set_sonar_tracks(xy[:1], [7], None, sc.rig.sonar_to_camera.matrix)
    with pytest.raises(ValueError, match="2 ids for 1 positions"):
        scene.set_tracks(np.zeros((1, 3)), [1, 2])


def test_the_renderer_draws_tracks_with_ids_and_the_target_highlighted(renderer):
    from oaworkstation.gui.viewer3d import pool_plate_outline
    from oaworkstation.sim.world import make_pool_world

    world = make_pool_world(0)
    scene = SceneModel()
    scene.set_static(plate=pool_plate_outline(world))
    orbit = OrbitCamera()
    cam = {"fov": orbit.fov_deg, "center": orbit.center, "eye": orbit.eye(), "up": orbit.up()}
    empty = render_scene(renderer, scene.snapshot(), cam)
    h, w = empty.shape[:2]
    pts = np.array([[0.6, 0.5, 0.1], [1.5, 1.0, 0.1]])
    scene.set_tracks(pts, [3, 12], selected=12)
    snap = scene.snapshot()
    img = render_scene(renderer, snap, cam)
    assert img.shape == empty.shape
    px = look_at_pixels(pts, cam, w, h)
    assert ((px > 20) & (px < [w - 40, h - 20])).all(), px  # both in the image, room for the ids

    def colour_near(u: float, v: float, kind: str, radius: int = 3, image: np.ndarray = img) -> bool:
        """Green (a track) or magenta (the target) pixels around (u, v); open3d tone-maps the colours."""
        r, g, b = np.moveaxis(image[int(v) - radius:int(v) + radius + 1,
                                  int(u) - radius:int(u) + radius + 1].astype(int), 2, 0)
        hit = (g > r + 60) & (g > b + 60) if kind == "green" else (r > g + 60) & (b > g + 60)
        return int(hit.sum()) >= 9

    # each point at its projection, in its colour (the target's differs from the others')
    assert colour_near(*px[0], "green") and not colour_near(*px[0], "magenta")
    assert colour_near(*px[1], "magenta") and not colour_near(*px[1], "green")
    # the ids: text pixels up and right of each point, where the empty scene had none
    for u, v in px:
        box = (slice(int(v) - 24, int(v) - 6), slice(int(u) + 8, int(u) + 40))
        diff = np.abs(img[box].astype(int) - empty[box].astype(int)).max(axis=2)
        assert (diff > 60).sum() >= 10, f"no id drawn beside the track at {u:.0f}, {v:.0f}"
    # with no tracks in the snapshot they are gone again (open3d's antialiasing varies a few pixels)
    scene.set_tracks(np.zeros((0, 3)), [])
    again = render_scene(renderer, scene.snapshot(), cam)
    assert not colour_near(*px[0], "green", image=again) and not colour_near(*px[1], "magenta", image=again)
    assert np.mean(np.abs(again.astype(int) - empty.astype(int)).max(axis=2) > 30) < 0.002


def test_a_batch_of_scene_changes_notifies_once():
    scene = SceneModel()
    seen = []
    scene.subscribe(seen.append)
    with scene.batch():
        scene.set_pose(np.eye(4))
        scene.set_tracks(np.zeros((1, 3)), [1])
        with scene.batch():
            scene.set_tracks(np.ones((1, 3)), [1])
        assert seen == []
    assert seen == [scene.version] and scene.version == 3
    with scene.batch():  # nothing changed: no notification
        scene.set_tracks(np.ones((1, 3)), [1])
    assert len(seen) == 1
