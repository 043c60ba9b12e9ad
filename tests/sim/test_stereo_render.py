"""Stereo renderer: sub-pixel geometry, both eyes consistent, cylinders, water, reproducibility, modes."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from oaworkstation.geometry.camera import image_rays, project
from oaworkstation.geometry.transforms import Transform
from oaworkstation.sim.render_rays import undistorted_pixel_grid
from oaworkstation.sim.scenario import PoolScenario
from oaworkstation.sim.stereo_render import MotionBlur, StereoRenderer, TexturedPlane
from oaworkstation.specs import ZED_RESOLUTIONS


@pytest.fixture(scope="module")
def scenario() -> PoolScenario:
    return PoolScenario.from_preset("pool-calibration", seed=0)


@pytest.fixture(scope="module")
def clean(scenario) -> StereoRenderer:
    return StereoRenderer(scenario.world, scenario.rig, "VGA", noise=False, backscatter=False)


def _station_poses(scenario, n=3):
    return [scenario.camera_to_world((a + b) / 2) for _, a, b in scenario.trajectory.station_intervals()[:n]]


def dot_centroid(img: np.ndarray, world_xyz: np.ndarray, pose: Transform, intr) -> np.ndarray | None:
    """Intensity centroid of a target's white dot inside the projected black gap (9.5 mm)."""
    w2c = pose.inverse()
    p0 = project(w2c.apply(world_xyz[None]), intr)[0]
    e = 1e-3
    jac = np.column_stack([(project(w2c.apply((world_xyz + d)[None]), intr)[0] - p0) / e
                           for d in (np.array([e, 0, 0]), np.array([0, e, 0]))])  # px per metre
    to_plate = np.linalg.inv(jac)
    a = np.abs(jac).max() * 0.0095
    x0, x1 = int(p0[0] - a - 2), int(p0[0] + a + 3)
    y0, y1 = int(p0[1] - a - 2), int(p0[1] + a + 3)
    h, w = img.shape[:2]
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        return None
    grey = img[y0:y1, x0:x1].astype(float).mean(axis=2)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    off = np.stack([xx - p0[0], yy - p0[1]], axis=-1) @ to_plate.T
    inside = (off ** 2).sum(axis=-1) <= 0.0095 ** 2
    wgt = np.clip(grey - np.percentile(grey[inside], 10), 0, None) * inside
    if wgt.sum() <= 0:
        return None
    return np.array([(wgt * xx).sum(), (wgt * yy).sum()]) / wgt.sum()


def _clear_targets(scenario, pose, intr, max_range=1.1, margin=None):
    """Targets close enough to measure, inside the image, away from the cylinders."""
    margin = 15 * intr.width / 672 if margin is None else margin
    ids, xyz = scenario.world.coded_target_array()
    _, tops = scenario.world.cylinder_array()
    pc = pose.inverse().apply(xyz)
    px = project(pc, intr)
    far_from_cyl = np.min(np.linalg.norm(xyz[:, None, :2] - tops[None, :, :2], axis=2), axis=1) > 0.12
    ok = ((np.linalg.norm(pc, axis=1) < max_range) & (px[:, 0] > margin) & (px[:, 0] < intr.width - margin)
          & (px[:, 1] > margin) & (px[:, 1] < intr.height - margin) & far_from_cyl)
    return np.flatnonzero(ok), xyz, px


def test_fast_pixel_grid_equals_geometry_image_rays(scenario):
    intr = scenario.rig.underwater_intrinsics("VGA")[1]
    rays = image_rays(intr)
    xn, yn = undistorted_pixel_grid(intr)
    assert np.abs(xn - rays[..., 0] / rays[..., 2]).max() * intr.fx < 1e-6
    assert np.abs(yn - rays[..., 1] / rays[..., 2]).max() * intr.fy < 1e-6


def test_fast_pixel_grid_without_distortion_and_for_tiny_images():
    from oaworkstation.geometry.camera import CameraIntrinsics

    for intr in (CameraIntrinsics(300.0, 310.0, 40.2, 30.7, 80, 60),
                 CameraIntrinsics(50.0, 50.0, 10.0, 5.0, 24, 12, (0.1, 0.02, 0.001, -0.001, 0.0))):
        rays = image_rays(intr)
        xn, yn = undistorted_pixel_grid(intr)
        assert np.abs(xn - rays[..., 0] / rays[..., 2]).max() * intr.fx < 1e-6
        assert np.abs(yn - rays[..., 1] / rays[..., 2]).max() * intr.fy < 1e-6


def test_coded_target_centroids_lie_on_their_projections(scenario, clean):
    errors, columns = [], []
    for pose in _station_poses(scenario):
        left, right = clean.render(pose)
        for img, eye_pose, intr in ((left, pose, clean.left_intrinsics),
                                    (right, pose @ scenario.rig.right_from_left.inverse(), clean.right_intrinsics)):
            idx, xyz, px = _clear_targets(scenario, eye_pose, intr)
            for k in idx:
                c = dot_centroid(img, xyz[k], eye_pose, intr)
                assert c is not None
                errors.append(np.linalg.norm(c - px[k]))
                columns.append(px[k, 0])
    errors = np.array(errors)
    assert len(errors) >= 30
    # several targets across the image: left, middle and right thirds
    thirds = np.digitize(columns, [672 / 3, 2 * 672 / 3])
    assert set(thirds) == {0, 1, 2}
    assert errors.max() < 0.5, f"max centroid error {errors.max():.3f} px"
    assert np.median(errors) < 0.15


def test_both_eyes_agree_after_rectification(scenario, clean):
    rig = scenario.rig
    kl, kr = clean.left_intrinsics, clean.right_intrinsics
    r1, r2, p1, p2, *_ = cv2.stereoRectify(kl.matrix, kl.dist_coeffs, kr.matrix, kr.dist_coeffs, kl.size,
                                           np.asarray(rig.stereo_rotation, float),
                                           np.asarray(rig.stereo_translation_m, float).reshape(3, 1), alpha=0)
    dy = []
    for pose in _station_poses(scenario, 2):
        left, right = clean.render(pose)
        pose_r = pose @ rig.right_from_left.inverse()
        idx_l, xyz, _ = _clear_targets(scenario, pose, kl)
        idx_r, _, _ = _clear_targets(scenario, pose_r, kr)
        for k in np.intersect1d(idx_l, idx_r):
            cl = dot_centroid(left, xyz[k], pose, kl)
            cr = dot_centroid(right, xyz[k], pose_r, kr)
            rl = cv2.undistortPoints(cl.reshape(1, 1, 2), kl.matrix, kl.dist_coeffs, R=r1, P=p1).ravel()
            rr = cv2.undistortPoints(cr.reshape(1, 1, 2), kr.matrix, kr.dist_coeffs, R=r2, P=p2).ravel()
            dy.append(rl[1] - rr[1])
            assert rl[0] > rr[0]  # positive disparity: the point is in front of the rig
    assert len(dy) >= 10
    assert np.abs(dy).max() < 0.5


def test_cylinders_appear_where_they_project(scenario, clean):
    bare_world = dataclasses.replace(scenario.world, cylinders=[])
    bare = StereoRenderer(bare_world, scenario.rig, "VGA", noise=False, backscatter=False)
    for pose in _station_poses(scenario, 2):
        with_c, _ = clean.render(pose)
        without, _ = bare.render(pose)
        diff = np.abs(with_c.astype(int) - without.astype(int)).max(axis=2) > 3
        allowed = np.zeros(diff.shape, bool)
        w2c = pose.inverse()
        for cyl in scenario.world.cylinders:
            # outline: points around the top and bottom rims
            a = np.linspace(0, 2 * np.pi, 72, endpoint=False)
            rim = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1) * cyl.radius_m
            pts = np.concatenate([cyl.top_center_world + rim, cyl.base_center_world + rim])
            px = project(w2c.apply(pts), clean.left_intrinsics)
            hull = cv2.convexHull(np.round(px).astype(np.int32))
            mask = np.zeros(diff.shape, np.uint8)
            cv2.fillConvexPoly(mask, hull, 1)
            inner = cv2.erode(mask, np.ones((5, 5), np.uint8)) > 0
            # the cylinder covers its projected silhouette (minus a 2 px rim) ...
            assert inner.sum() > 20
            assert diff[inner].mean() > 0.95
            # ... and the top centre shows the bright top disk
            u, v = np.round(project(w2c.apply(cyl.top_center_world[None]), clean.left_intrinsics)[0]).astype(int)
            assert with_c[v, u].mean() > without[v, u].mean()
            # the faint contact shadow printed around the base (3 cm) may differ too
            shadow = project(w2c.apply(cyl.base_center_world + rim * (1 + 0.03 / cyl.radius_m)),
                             clean.left_intrinsics)
            cv2.fillConvexPoly(mask, cv2.convexHull(np.round(shadow).astype(np.int32)), 1)
            allowed |= cv2.dilate(mask, np.ones((5, 5), np.uint8)) > 0
        # nothing changes outside the silhouettes
        assert not (diff & ~allowed).any()


def test_water_reddens_near_and_veils_far(scenario):
    pose = _station_poses(scenario, 1)[0]
    clean_bs = StereoRenderer(scenario.world, scenario.rig, "VGA", noise=False, backscatter=True)
    no_bs = StereoRenderer(scenario.world, scenario.rig, "VGA", noise=False, backscatter=False)
    img, _ = clean_bs.render(pose)
    img0, _ = no_bs.render(pose)
    near, far = img[-60:].reshape(-1, 3).astype(float), img[130:170].reshape(-1, 3).astype(float)
    # red fades first: the red/blue ratio drops with range
    assert near[:, 2].mean() / near[:, 0].mean() > 1.15 * far[:, 2].mean() / far[:, 0].mean()
    # backscatter adds veiling light, most of it far away, and lowers contrast there
    gain_far = img[130:170].astype(float).mean() - img0[130:170].astype(float).mean()
    gain_near = img[-60:].astype(float).mean() - img0[-60:].astype(float).mean()
    assert gain_far > gain_near > 0
    # blue-green water: the veil is blue/green, not red
    veil = img[130:170].astype(float).mean(axis=(0, 1)) - img0[130:170].astype(float).mean(axis=(0, 1))
    assert veil[0] > veil[2] and veil[1] > veil[2]


def test_reproducible_with_a_seed(scenario):
    poses = _station_poses(scenario, 2)
    a = StereoRenderer(scenario.world, scenario.rig, "VGA", seed=5)
    b = StereoRenderer(scenario.world, scenario.rig, "VGA", seed=5)
    c = StereoRenderer(scenario.world, scenario.rig, "VGA", seed=6)
    for pose in poses:
        la, ra = a.render(pose)
        lb, rb = b.render(pose)
        lc, _ = c.render(pose)
        assert np.array_equal(la, lb) and np.array_equal(ra, rb)
        assert not np.array_equal(la, lc)
    # successive frames have fresh noise; noise is zero-mean, a few DN
    l1, _ = a.render(poses[0])
    l2, _ = a.render(poses[0])
    d = l1.astype(float) - l2.astype(float)
    assert 1.0 < d.std() < 8.0 and abs(d.mean()) < 0.3
    # an explicit frame index reproduces frame k whatever the call order
    k = StereoRenderer(scenario.world, scenario.rig, "VGA", seed=5)
    lk, _ = k.render(poses[0], frame_index=len(poses))
    assert np.array_equal(lk, l1)
    with pytest.raises(ValueError, match="frame_index"):
        k.render(poses[0], frame_index=-1)


def test_motion_blur_smears_along_the_motion(scenario, clean):
    pose = _station_poses(scenario, 1)[0]
    still, _ = clean.render(pose)
    same, _ = clean.render(pose, motion=MotionBlur(exposure_s=0.02))
    assert np.abs(still.astype(int) - same.astype(int)).max() <= 1
    # 0.5 m/s along the camera's x for 20 ms: 10 mm of travel, a few pixels of smear
    v = pose.rotation @ np.array([0.5, 0.0, 0.0])
    moved, _ = clean.render(pose, motion=MotionBlur(linear_velocity_world=tuple(v), exposure_s=0.02))
    end, _ = clean.render(pose, motion=Transform(pose.rotation, pose.translation + v * 0.02))
    g = lambda im, ax: np.abs(np.diff(im.astype(float).mean(axis=2), axis=ax)).mean()
    assert g(moved, 1) < 0.85 * g(still, 1)  # horizontal detail is smeared
    assert g(moved, 0) > 0.9 * g(moved, 1) * g(still, 0) / g(still, 1)  # vertical much less
    assert g(end, 1) < 0.85 * g(still, 1)


def test_extra_plane_occludes_the_plate_and_respects_depth(scenario, clean):
    pose = _station_poses(scenario, 1)[0]
    tex = np.zeros((100, 100, 3), np.uint8)
    tex[:] = (0, 0, 255)  # pure red: unmistakable
    front = Transform(pose.rotation, pose.apply(np.array([-0.1, -0.1, 0.5])))
    behind = Transform(pose.rotation, pose.apply(np.array([-0.1, -0.1, -0.5])))
    base, _ = clean.render(pose)
    shown, _ = clean.render(pose, extra_planes=[TexturedPlane(tex, (0.2, 0.2), front)])
    hidden, _ = clean.render(pose, extra_planes=[TexturedPlane(tex, (0.2, 0.2), behind)])
    centre = shown[clean.left_intrinsics.height // 2 - 5:clean.left_intrinsics.height // 2 + 5,
                   clean.left_intrinsics.width // 2 - 5:clean.left_intrinsics.width // 2 + 5].astype(float)
    assert centre[..., 2].mean() > 2 * centre[..., 0].mean()
    assert np.array_equal(hidden, base)


def test_bad_arguments_are_refused(scenario, clean):
    with pytest.raises(ValueError, match="VGA"):
        StereoRenderer(scenario.world, scenario.rig, "4K")
    pose = _station_poses(scenario, 1)[0]
    with pytest.raises(TypeError, match="TexturedPlane"):
        clean.render(pose, extra_planes=[np.zeros((3, 3))])
    with pytest.raises(TypeError, match="motion"):
        clean.render(pose, motion=0.02)
    with pytest.raises(ValueError, match="uint8"):
        TexturedPlane(np.zeros((4, 4, 3)), (1.0, 1.0), Transform())
    with pytest.raises(ValueError, match="size_m"):
        TexturedPlane(np.zeros((4, 4, 3), np.uint8), (0.0, 1.0), Transform())


def test_every_zed_mode_renders(scenario):
    pose = scenario.camera_to_world(scenario.trajectory.station_intervals()[0][1] + 0.5)
    for mode, (w, h, _) in ZED_RESOLUTIONS.items():
        r = StereoRenderer(scenario.world, scenario.rig, mode, seed=1)
        left, right = r.render(pose)
        for img in (left, right):
            assert img.shape == (h, w, 3) and img.dtype == np.uint8
            assert img.std() > 10
        assert not np.array_equal(left, right)
        # the cylinders project at the same place at every resolution (scaled)
        top = scenario.world.cylinders[0].top_center_world
        u, v = np.round(r.project(top, pose)[0]).astype(int)
        assert left[v, u].mean() > np.median(left)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["VGA", "HD"])
def test_coded_target_centroids_at_every_station(mode):
    """The long version of the centroid test: every station of two seeds, both eyes."""
    for seed in (0, 1):
        sc = PoolScenario.from_preset("pool-calibration", seed=seed)
        r = StereoRenderer(sc.world, sc.rig, mode, noise=False, backscatter=False)
        errors = []
        for pose in _station_poses(sc, n=100):
            left, right = r.render(pose)
            for img, eye_pose, intr in ((left, pose, r.left_intrinsics),
                                        (right, pose @ sc.rig.right_from_left.inverse(), r.right_intrinsics)):
                idx, xyz, px = _clear_targets(sc, eye_pose, intr)
                for k in idx:
                    c = dot_centroid(img, xyz[k], eye_pose, intr)
                    errors.append(np.linalg.norm(c - px[k]))
        assert len(errors) > 100 and max(errors) < 0.5, (seed, max(errors))


def test_renders_in_a_forked_child_after_the_parent_rendered(scenario):
    """The right eye's worker thread does not survive fork; the child must make its own."""
    import multiprocessing

    r = StereoRenderer(scenario.world, scenario.rig, "VGA", seed=2, noise=False)
    pose = _station_poses(scenario, 1)[0]
    left, right = r.render(pose)
    ctx = multiprocessing.get_context("fork")
    with ctx.Pool(1) as pool:
        l2, r2 = pool.apply_async(r.render, (pose,)).get(timeout=60)
    assert np.array_equal(left, l2) and np.array_equal(right, r2)


def test_degenerate_poses_still_render(scenario, clean):
    """Looking up at the surface, level with the bottom, from outside the tank: no crash."""
    from oaworkstation.geometry.rotations import rot_x

    poses = [Transform(np.eye(3), [1.1, 0.75, 0.5]),  # camera z = world z: looking up
             Transform(rot_x(-np.pi / 2), [1.1, 0.75, 0.0]),  # centre in the bottom plane
             Transform(np.diag([1.0, -1.0, -1.0]), [5.0, 5.0, 3.0])]
    for pose in poses:
        left, right = clean.render(pose)
        # both eyes are whole pictures of the scene (walls, surface, floor): not blank, not constant
        for eye in (left, right):
            assert eye.shape == (376, 672, 3) and eye.dtype == np.uint8
            assert eye.std() > 5, (pose.translation, eye.std())
    up, _ = clean.render(poses[0])
    assert up[..., 0].mean() > up[..., 2].mean()  # the lit surface through blue water


def test_plate_texture_supports_automatic_orientation(scenario):
    """The random pattern gives many distinctive features that match left to right on the epipolar rows."""
    rig = scenario.rig
    r = StereoRenderer(scenario.world, rig, "VGA", seed=4)
    kl, kr = r.left_intrinsics, r.right_intrinsics
    r1, r2, p1, p2, *_ = cv2.stereoRectify(kl.matrix, kl.dist_coeffs, kr.matrix, kr.dist_coeffs, kl.size,
                                           np.asarray(rig.stereo_rotation, float),
                                           np.asarray(rig.stereo_translation_m, float).reshape(3, 1), alpha=0)
    left, right = r.render(_station_poses(scenario, 1)[0])
    sift = cv2.SIFT_create(3000)
    ka, da = sift.detectAndCompute(cv2.cvtColor(left, cv2.COLOR_BGR2GRAY), None)
    kb, db = sift.detectAndCompute(cv2.cvtColor(right, cv2.COLOR_BGR2GRAY), None)
    assert len(ka) > 1000 and len(kb) > 1000
    pairs = [m for m, n in cv2.BFMatcher().knnMatch(da, db, k=2) if m.distance < 0.75 * n.distance]
    pa = np.float32([ka[m.queryIdx].pt for m in pairs]).reshape(-1, 1, 2)
    pb = np.float32([kb[m.trainIdx].pt for m in pairs]).reshape(-1, 1, 2)
    ya = cv2.undistortPoints(pa, kl.matrix, kl.dist_coeffs, R=r1, P=p1)[:, 0, 1]
    yb = cv2.undistortPoints(pb, kr.matrix, kr.dist_coeffs, R=r2, P=p2)[:, 0, 1]
    assert np.count_nonzero(np.abs(ya - yb) < 1.0) > 300


def test_visibility_ground_truth_knows_cylinder_occlusion(scenario, clean):
    """A target right behind a cylinder, seen at a grazing angle, is hidden; the others are not."""
    cyl = scenario.world.cylinders[0]
    # camera 5 cm above the plate, 0.5 m in front of the cylinder, looking at it horizontally
    from oaworkstation.geometry.rotations import rot_x

    eye_pos = cyl.base_center_world + np.array([0.0, -0.5, 0.015])
    pose = Transform(rot_x(-np.pi / 2), eye_pos)  # camera z = world +y
    behind = cyl.base_center_world + np.array([0.0, 0.08, 0.0])
    beside = cyl.base_center_world + np.array([0.15, 0.08, 0.0])
    top = cyl.top_center_world + np.array([0.0, -0.045, 0.0])  # front rim of the top disk
    px, vis = clean.visible(np.array([behind, beside, top]), pose)
    assert vis.tolist() == [False, True, True]
    # and the render agrees: the hidden point's pixel shows the cylinder's side, not the plate
    left, _ = clean.render(pose)
    bare = StereoRenderer(dataclasses.replace(scenario.world, cylinders=[]), scenario.rig, "VGA",
                          noise=False, backscatter=False)
    left0, _ = bare.render(pose)
    u, v = np.round(px[0]).astype(int)
    assert np.abs(left[v, u].astype(int) - left0[v, u].astype(int)).max() > 3


def _rectification(renderer, rig):
    kl, kr = renderer.left_intrinsics, renderer.right_intrinsics
    r1, r2, p1, p2, *_ = cv2.stereoRectify(kl.matrix, kl.dist_coeffs, kr.matrix, kr.dist_coeffs, kl.size,
                                           np.asarray(rig.stereo_rotation, float),
                                           np.asarray(rig.stereo_translation_m, float).reshape(3, 1), alpha=0)
    maps = [cv2.initUndistortRectifyMap(k.matrix, k.dist_coeffs, r, p, k.size, cv2.CV_32FC1)
            for k, r, p in ((kl, r1, p1), (kr, r2, p2))]
    return r1, p1, p2, maps


def _stereo_points(renderer, rig, pose, max_corners=400):
    """Corners of the rectified left image matched along rows in the right (KLT both ways), in the world."""
    r1, p1, p2, maps = _rectification(renderer, rig)
    left, right = renderer.render(pose)
    gl, gr = (cv2.cvtColor(cv2.remap(img, mx, my, cv2.INTER_LINEAR), cv2.COLOR_BGR2GRAY)
              for img, (mx, my) in zip((left, right), maps))
    pts = cv2.goodFeaturesToTrack(gl, max_corners, 0.01, 10, blockSize=7).reshape(-1, 1, 2)
    guess = pts.copy()
    guess[:, 0, 0] -= 30.0
    pr, st, _ = cv2.calcOpticalFlowPyrLK(gl, gr, pts, guess, winSize=(21, 21), maxLevel=3,
                                         flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(gr, gl, pr, pts.copy(), winSize=(21, 21), maxLevel=3,
                                            flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    ok = ((st[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm(back - pts, axis=2)[:, 0] < 0.5)
          & (np.abs(pr[:, 0, 1] - pts[:, 0, 1]) < 0.5) & (pts[:, 0, 0] - pr[:, 0, 0] > 1.0))
    xh = cv2.triangulatePoints(p1, p2, pts[ok, 0].T.astype(float), pr[ok, 0].T.astype(float))
    rect = (xh[:3] / xh[3]).T  # rectified left camera
    return pts[ok, 0], pose.apply(rect @ r1)  # r1 takes the left camera to the rectified one


def test_walls_and_floor_are_textured_planes_at_their_true_depth(scenario, clean):
    """Facing a tank corner from 0.7-1 m: corners all over the image, triangulated onto the wall and floor
    planes (the walls are planes in 3-D, both eyes drawn alike), none of them on a blank surface."""
    world = scenario.world
    (_, _), (x1, y1) = world.tank_min_xy, world.tank_max_xy
    origin = np.array([x1 - 0.85, y1 - 0.8, 0.7])
    # camera looking along +x (the wall x = max), 15 degrees down, yawed 40 degrees towards +y
    forward = np.array([np.cos(np.radians(40)), np.sin(np.radians(40)), 0.0])
    forward = forward * np.cos(np.radians(15)) + np.array([0.0, 0.0, -np.sin(np.radians(15))])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = Transform(np.column_stack([right, down, forward]), origin)
    px, xyz = _stereo_points(clean, scenario.rig, pose)
    assert len(px) >= 150, len(px)
    # every face's distance; each point belongs to the nearest
    signed = np.column_stack([xyz[:, 0] - x1, xyz[:, 1] - y1, xyz[:, 2]])  # off the wall x, wall y, floor
    face = np.abs(signed).argmin(axis=1)
    err = signed[np.arange(len(face)), face]
    # KLT's 0.1 px at 35 px of disparity is 3 mm of depth at 1 m: no bias (measured: medians within
    # 1.3 mm, 90 % within 7 mm)
    assert np.percentile(np.abs(err), 90) < 0.012, np.percentile(np.abs(err), 90)
    for f in (0, 1, 2):  # both walls and the floor
        assert np.count_nonzero(face == f) >= 20, np.bincount(face)
        assert abs(np.median(err[face == f])) < 0.003, (f, np.median(err[face == f]))
    cells = {(int(x * 4 // clean.image_size[0]), int(y * 4 // clean.image_size[1])) for x, y in px}
    assert len(cells) >= 14  # spread over a 4 x 4 grid of the image


def test_tank_texture_has_no_coded_target_or_cylinder_lookalikes(scenario):
    """The tank's detail is moderate: the plate's detectors find nothing on the walls and floor."""
    from oaworkstation.vision.coded_plate import detect_coded_targets
    from oaworkstation.vision.cylinders import detect_cylinder_tops

    sc = PoolScenario.from_preset("pool-survey", seed=0, duration_s=120.0)
    r = StereoRenderer(sc.world, sc.rig, "VGA", seed=0)
    plate_ids, plate_xyz = sc.world.coded_target_array()
    for t in (18.0, 22.0, 26.0, 52.0, 86.0):  # facing the walls and the floor beyond the plate
        pose = sc.camera_to_world(t)
        _, seen = r.visible(plate_xyz, pose, margin_px=-50.0)
        assert not seen.any()  # the plate is out of view
        left, _ = r.render(pose, frame_index=int(t * 15))
        assert detect_coded_targets(left) == []
        assert detect_cylinder_tops(left) == []


def test_a_cylinder_across_the_camera_plane_is_cast_over_a_box_not_the_whole_image(scenario, clean):
    """A cylinder whose bounding box crosses the camera plane (beside and behind the lens) is
    cast only over the box of its part in front: the box holds every pixel whose ray hits it,
    and it is far smaller than the image (before, such a cylinder cost 250k rays)."""
    from oaworkstation.sim import stereo_render as sr

    cache = clean._eyes[0]
    h, w = cache.xn.shape
    base, radius, height = clean._cyl_params[0, :3], clean._cyl_params[0, 3], clean._cyl_params[0, 4]
    # the camera a few cm beside the cylinder's top, looking obliquely down past it: part of
    # the bounding box is behind the camera plane
    eye = base + np.array([radius + 0.03, 0.0, height + 0.05])
    forward = np.array([-0.3, 1.0, -0.6])
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    camera_to_world = Transform(np.column_stack([right, down, forward]), eye)
    corners = base + clean._cyl_corner_unit * np.array([radius, radius, height])
    corners_camera = (corners - eye) @ camera_to_world.rotation
    assert (corners_camera[:, 2] > 0.01).any() and not (corners_camera[:, 2] > 0.01).all()
    box = sr._straddling_box(corners_camera, cache)
    dirs = np.stack([cache.xn, cache.yn, np.ones_like(cache.xn)], axis=-1).reshape(-1, 3) @ \
        camera_to_world.rotation.T.astype(np.float32)
    hit = sr._cylinder_hit(eye.astype(np.float32), dirs, base, radius, height)[0].reshape(h, w)
    assert hit.any()
    rows, cols = np.nonzero(hit)
    assert box is not None
    c0, r0, c1, r1 = box
    assert c0 <= cols.min() and cols.max() < c1 and r0 <= rows.min() and rows.max() < r1
    assert (c1 - c0) * (r1 - r0) < 0.6 * w * h
