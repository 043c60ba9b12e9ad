"""model/plain_faces: a filled top's disk from its disparities, its pixels in another keyframe, and the
keyframes that did not fill it kept off it."""

from __future__ import annotations

import numpy as np
import pytest

from oaworkstation.model.plain_faces import PlainFaces, clear_unfilled_faces, disk_in_camera, face_mask

F, B, CX, CY, W, H = 400.0, 0.12, 320.0, 180.0, 640, 360
K = np.array([[F, 0, CX], [0, F, CY], [0, 0, 1.0]])


def _look_down(position: np.ndarray, tilt_deg: float) -> np.ndarray:
    """A camera_to_world at ``position`` looking down (-z world), pitched forward (+y) by ``tilt_deg``."""
    t = np.radians(tilt_deg)
    forward = np.array([0.0, np.sin(t), -np.cos(t)])
    right = np.array([1.0, 0.0, 0.0])
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)  # camera x right, y down, z forward
    pose[:3, 3] = position
    return pose


def _project(points_world: np.ndarray, camera_to_world: np.ndarray) -> np.ndarray:
    world_to_camera = np.linalg.inv(camera_to_world)
    pc = points_world @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
    return pc[:, :2] / pc[:, 2:3] * F + [CX, CY]


def test_disk_from_the_surroundings_plane_and_the_tops_disparity():
    # a plate z = 0 and a top 2 cm above it, seen by a camera 1 m up, pitched 25 degrees
    pose = _look_down(np.array([0.3, -0.2, 1.0]), 25.0)
    world_to_camera = np.linalg.inv(pose)
    top_world = np.array([0.32, 0.25, 0.02])
    n_cam = world_to_camera[:3, :3] @ np.array([0.0, 0.0, 1.0])
    c_cam = world_to_camera[:3, :3] @ top_world + world_to_camera[:3, 3]
    # the plate's disparity plane d = a u + b v + c (a plane n.X = h_plate in the camera)
    plate_point = world_to_camera[:3, :3] @ np.array([0.3, 0.3, 0.0]) + world_to_camera[:3, 3]
    h_plate = float(n_cam @ plate_point)
    a, b = F * B * n_cam[0] / (h_plate * F), F * B * n_cam[1] / (h_plate * F)
    c = F * B / h_plate * (n_cam[2] - n_cam[0] * CX / F - n_cam[1] * CY / F)
    u, v = c_cam[:2] / c_cam[2] * F + [CX, CY]
    d_top = F * B / c_cam[2]
    centre, normal, radius = disk_in_camera((u, v), d_top, np.array([a, b, c]), 2 * 0.045 * F / c_cam[2], K, B)
    assert np.allclose(centre, c_cam, atol=1e-9)
    assert abs(float(normal @ n_cam)) == pytest.approx(1.0, abs=1e-9)
    assert radius == pytest.approx(0.045)


def test_face_pixels_cleared_except_where_the_keyframe_filled_it():
    pose = _look_down(np.array([0.0, -0.3, 1.0]), 20.0)
    faces = PlainFaces(min_fills=2)
    for dz in (0.001, -0.001):  # two fills of one top
        faces.add(np.array([0.0, 0.1, 0.02 + dz]), np.array([0.0, 0.0, 1.0]), 0.045)
    assert len(faces.known()) == 1 and faces.known()[0].fills == 2
    faces.add(np.array([0.5, 0.5, 0.0]), np.array([0.0, 0.0, 1.0]), 0.03)  # another blob, filled once
    assert len(faces.faces) == 2 and len(faces.known()) == 1
    face = faces.known()[0]
    found = face_mask(face, np.linalg.inv(pose), K, (W, H))
    assert found is not None
    (ys, xs), mask = found
    t = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    rim = _project(face.centre_world + 0.045 * np.stack([np.cos(t), np.sin(t), 0 * t], 1), pose)
    assert xs.start <= rim[:, 0].min() and rim[:, 0].max() <= xs.stop
    centre_px = _project(face.centre_world[None], pose)[0]
    assert mask[int(round(centre_px[1])) - ys.start, int(round(centre_px[0])) - xs.start]
    # a keyframe that did not fill it: every pixel on the face goes; beyond the rim nothing
    depth = np.ones((H, W), np.float32)
    cleared = clear_unfilled_faces(depth, pose, K, faces.known())
    assert cleared == int(mask.sum()) > 100
    assert depth[ys, xs][mask].max() == 0.0 and depth[ys, xs][~mask].min() == 1.0
    assert depth.sum() == H * W - cleared
    # a keyframe that filled its central part keeps that part
    depth = np.ones((H, W), np.float32)
    own = np.zeros_like(mask)
    own[mask.shape[0] // 4: 3 * mask.shape[0] // 4, mask.shape[1] // 4: 3 * mask.shape[1] // 4] = True
    own &= mask
    kept = clear_unfilled_faces(depth, pose, K, faces.known(), [(face, (ys, xs), own)])
    assert kept == int((mask & ~own).sum())
    assert depth[ys, xs][own].min() == 1.0


def test_two_faces_begun_for_one_top_merge_when_their_means_meet():
    faces = PlainFaces(min_fills=1)
    up = np.array([0.0, 0.0, 1.0])
    faces.add(np.array([0.0, 0.0, 0.02]), up, 0.045)
    faces.add(np.array([0.025, 0.0, 0.02]), up, 0.045)  # 25 mm off: more than half a radius, a second face
    assert len(faces.faces) == 2
    faces.add(np.array([0.012, 0.0, 0.02]), up, 0.045)  # joins the first; its mean comes within 22.5 mm
    assert len(faces.faces) == 1 and faces.faces[0].fills == 3
    assert np.allclose(faces.faces[0].centre_world, [0.037 / 3, 0.0, 0.02])
