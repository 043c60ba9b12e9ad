"""Target world coordinates with covariance from many posed stereo views."""

import numpy as np
import pytest

from oaworkstation.geometry.transforms import Transform
from oaworkstation.sim.rig import Rig
from oaworkstation.sim.trajectory import body_rotation_world
from oaworkstation.vision.cylinders import projected_disk_center
from oaworkstation.vision.survey import (
    SurveyError,
    TargetObservation,
    camera_frame_coordinates,
    cluster_points,
    triangulate_target,
)


def _views(n, seed):
    rig = Rig()
    rng = np.random.default_rng(seed)
    target = np.array([1.1, 0.7, 0.02])
    poses = []
    for _ in range(n):
        beta = rng.uniform(-np.pi, np.pi)
        xy = target[:2] - rng.uniform(0.8, 1.3) * np.array([np.cos(beta), np.sin(beta)])
        yaw = np.arctan2(target[0] - xy[0], target[1] - xy[1])
        body = Transform(body_rotation_world(0.0, rng.uniform(-0.1, 0.1), yaw)[0],
                         [xy[0], xy[1], rng.uniform(0.5, 0.8)])
        poses.append(body @ rig.camera_to_body)
    return rig, target, poses


def _observe(rig, target, poses, noise, seed):
    left, right = rig.underwater_intrinsics("VGA")
    rng = np.random.default_rng(seed)
    obs = []
    for k, c2w in enumerate(poses):
        for eye, intr, w2e in (("left", left, c2w.inverse()), ("right", right, rig.right_from_left @ c2w.inverse())):
            px = projected_disk_center(target, [0, 0, 1], 0.045, w2e, intr) + rng.normal(0, noise, 2)
            obs.append(TargetObservation(k, eye, tuple(px), c2w, sigma_px=max(noise, 0.05)))
    return obs


def test_recovers_the_point_with_an_honest_covariance():
    rig, target, poses = _views(12, 0)
    left, right = rig.underwater_intrinsics("VGA")
    z = []
    for seed in range(12):
        obs = _observe(rig, target, poses, 0.3, seed)
        est = triangulate_target(1, obs, left, right, rig.right_from_left)
        err = est.xyz_world - target
        assert np.linalg.norm(err) < 0.003 and est.n_views == 12 and est.n_rejected == 0
        z.append(err @ np.linalg.solve(est.cov_world, err))
    assert 0.5 < np.mean(z) / 3 < 2.0  # Mahalanobis^2 averages 3 when the covariance is right
    # a plain point projection misses the disk's perspective shift: biased at this accuracy
    obs = _observe(rig, target, poses, 0.0, 0)
    exact = triangulate_target(1, obs, left, right, rig.right_from_left)
    plain = triangulate_target(1, obs, left, right, rig.right_from_left, model_disk=False)
    assert np.linalg.norm(exact.xyz_world - target) < 1e-4 < np.linalg.norm(plain.xyz_world - target)


def test_gross_mark_is_rejected_and_frames_are_transformed():
    rig, target, poses = _views(10, 1)
    left, right = rig.underwater_intrinsics("VGA")
    obs = _observe(rig, target, poses, 0.3, 5)
    obs[4] = TargetObservation(obs[4].frame, obs[4].eye, (obs[4].pixel[0] + 15, obs[4].pixel[1]), obs[4].camera_to_world)
    est = triangulate_target(2, obs, left, right, rig.right_from_left)
    assert est.n_rejected >= 1 and np.linalg.norm(est.xyz_world - target) < 0.003
    xyz_c, cov_c = camera_frame_coordinates(est.xyz_world, est.cov_world, poses[3])
    assert np.allclose(xyz_c, poses[3].inverse().apply(est.xyz_world))
    assert np.isclose(np.trace(cov_c), np.trace(est.cov_world))
    x2, c2 = est.in_camera(poses[3])
    assert np.allclose(x2, xyz_c) and np.allclose(c2, cov_c)
    with pytest.raises(SurveyError, match="at least 2"):
        triangulate_target(3, obs[:1], left, right, rig.right_from_left)


def test_clustering_separates_targets():
    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.0, 0.3, 0.0]])
    pts = np.concatenate([c + rng.normal(0, 0.005, (20, 3)) for c in centres] + [[[1.0, 1.0, 0.0]]])
    labels = cluster_points(pts, 0.045)
    assert len(set(labels[:20])) == 1 and len(set(labels[20:40])) == 1 and labels[0] != labels[20]
    assert len(set(labels)) == 4
