"""Bundle adjustment of rectified stereo keyframes on pycolmap's Ceres bundle adjuster.

The stereo pair is a COLMAP rig: the left (rectified) camera is the reference sensor,
the right one sits at sensor_from_rig = [I | (-baseline, 0, 0)], held constant, so each
keyframe has one 6-dof pose and both eyes' observations constrain the metric scale.
Intrinsics are held (the images are rectified with a known calibration). Keyframes
named in ``fixed`` keep their pose: the gauge of a sliding window (the keyframes just
older than it), or the first keyframe of a global adjustment.
Everything inside the solve is compiled (COLMAP's cost functions, Ceres' Schur solver).

Control points (:class:`ControlObservations`: sightings of points whose world position is
known, e.g. the coded plate's targets once the plate is the map's datum) enter as left-eye
reprojection terms with a constant 3D point and their own pixel sigma, whitened, so that
they tie the keyframes to the world without moving. They are the gauge of every part of
the map they reach; ``fixed`` still holds the keyframes named in it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np


@dataclass
class StereoIntrinsics:
    """A rectified stereo pair: one pinhole for both eyes and the baseline (metres)."""

    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float
    width: int
    height: int

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass
class BAObservations:
    """Observations for one adjustment, as flat arrays (one row per keyframe-point sighting)."""

    keyframe: np.ndarray  # (n,) keyframe id
    point: np.ndarray  # (n,) point id
    left_px: np.ndarray  # (n, 2)
    right_x: np.ndarray  # (n,) right-image column; NaN when the point was not matched in the right eye


@dataclass
class ControlObservations:
    """Left-eye sightings of points with a known world position (held constant in the adjustment)."""

    keyframe: np.ndarray  # (n,) keyframe id
    world_xyz: np.ndarray  # (n, 3) the point's known position in the map's world
    left_px: np.ndarray  # (n, 2)
    sigma_px: float = 0.3  # the detector's pixel noise; the map's own sightings count as 1 px
    loss_sigmas: float = 3.0  # Huber threshold, in sigmas

    def __len__(self) -> int:
        return int(np.asarray(self.keyframe).size)


@dataclass
class BAResult:
    world_to_camera: dict[int, np.ndarray]  # keyframe id -> 4x4 (left rectified camera)
    points_world: dict[int, np.ndarray]  # point id -> (3,)
    initial_cost: float
    final_cost: float
    iterations: int
    seconds: float
    residuals: int = 0
    extra: dict = field(default_factory=dict)


def _pycolmap():
    import pycolmap
    return pycolmap


def adjust_stereo_keyframes(intrinsics: StereoIntrinsics, world_to_camera: dict[int, np.ndarray],
                            points_world: dict[int, np.ndarray], observations: BAObservations,
                            fixed: set[int], *, robust_loss: str = "HUBER", loss_scale_px: float = 1.5,
                            max_iterations: int = 10, threads: int = 1, function_tolerance: float = 1e-6,
                            control: ControlObservations | None = None) -> BAResult:
    """Refine the poses of the keyframes not in ``fixed`` and all the points.

    ``world_to_camera`` maps keyframe ids to 4x4 left-camera poses (world -> camera);
    points with fewer than two sightings (counting each eye) are left out. ``control``:
    sightings of known world points (constant), on keyframes of ``world_to_camera``.
    """
    pycolmap = _pycolmap()
    start = time.perf_counter()
    rec = pycolmap.Reconstruction()
    params = [intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy]
    left_cam = pycolmap.Camera(model="PINHOLE", width=intrinsics.width, height=intrinsics.height,
                               params=params, camera_id=1)
    right_cam = pycolmap.Camera(model="PINHOLE", width=intrinsics.width, height=intrinsics.height,
                                params=params, camera_id=2)
    rec.add_camera(left_cam)
    rec.add_camera(right_cam)
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(rec.camera(1).sensor_id)
    right_from_left = pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), np.array([-intrinsics.baseline_m, 0.0, 0.0]))
    rig.add_sensor(rec.camera(2).sensor_id, right_from_left)
    rec.add_rig(rig)

    kf_ids = sorted(world_to_camera)
    has_right = np.isfinite(observations.right_x)
    # order the observations by keyframe to give each image its keypoint list
    order = np.lexsort((observations.point, observations.keyframe))
    kf_sorted = observations.keyframe[order]
    image_of = {}
    local_left = np.empty(order.size, dtype=np.int64)
    local_right = np.full(order.size, -1, dtype=np.int64)
    for n, kf in enumerate(kf_ids):
        lo, hi = np.searchsorted(kf_sorted, [kf, kf + 1]) if kf_sorted.size else (0, 0)
        sel = order[lo:hi]
        left_kp = observations.left_px[sel]
        right_sel = sel[has_right[sel]]
        right_kp = np.column_stack([observations.right_x[right_sel], observations.left_px[right_sel, 1]])
        local_left[lo:hi] = np.arange(sel.size)
        pos = np.cumsum(has_right[sel]) - 1
        local_right[lo:hi] = np.where(has_right[sel], pos, -1)
        frame_id = n + 1
        left_id, right_id = 2 * n + 1, 2 * n + 2
        frame = pycolmap.Frame()
        frame.frame_id = frame_id
        frame.rig_id = 1
        pose = world_to_camera[kf]
        frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(pose[:3, :3]), pose[:3, 3])
        left_img = pycolmap.Image(name=f"kf{kf}_left", keypoints=left_kp.reshape(-1, 2).astype(np.float64),
                                  camera_id=1, image_id=left_id)
        right_img = pycolmap.Image(name=f"kf{kf}_right", keypoints=right_kp.reshape(-1, 2).astype(np.float64),
                                   camera_id=2, image_id=right_id)
        frame.add_data_id(left_img.data_id)
        frame.add_data_id(right_img.data_id)
        rec.add_frame(frame)
        left_img.frame_id = frame_id
        right_img.frame_id = frame_id
        rec.add_image(left_img)
        rec.add_image(right_img)
        rec.register_frame(frame_id)
        image_of[kf] = (left_id, right_id, frame_id)
    # inverse permutation: local index of each original observation
    left_index = np.empty(order.size, dtype=np.int64)
    right_index = np.empty(order.size, dtype=np.int64)
    left_index[order] = local_left
    right_index[order] = local_right

    # tracks, grouped by point: per observation its left (image, keypoint) and, when it has one, its
    # right; plain Python ints (numpy scalars cost ~10 x more per element in this loop)
    obs_order = np.argsort(observations.point, kind="stable")
    pt_sorted = observations.point[obs_order]
    slot = np.minimum(np.searchsorted(kf_ids, observations.keyframe), len(kf_ids) - 1)  # kf_ids is sorted
    if not np.array_equal(np.asarray(kf_ids)[slot], observations.keyframe):
        raise ValueError("observations on keyframes that have no pose in world_to_camera")
    slot = slot[obs_order]
    left_image_id = np.array([image_of[kf][0] for kf in kf_ids])[slot].tolist()
    right_image_id = np.array([image_of[kf][1] for kf in kf_ids])[slot].tolist()
    left_kp_idx = left_index[obs_order].tolist()
    right_kp_idx = right_index[obs_order].tolist()
    n_right = np.cumsum(np.r_[0, has_right[obs_order]])
    uniq, first = np.unique(pt_sorted, return_index=True)
    bounds = np.r_[first, pt_sorted.size]
    sightings = np.diff(bounds) + (n_right[bounds[1:]] - n_right[bounds[:-1]])
    colmap_point = {}
    for pid, lo, hi, seen in zip(uniq.tolist(), bounds[:-1].tolist(), bounds[1:].tolist(), sightings.tolist()):
        if seen < 2 or pid not in points_world:
            continue
        track = pycolmap.Track()
        for o in range(lo, hi):
            track.add_element(left_image_id[o], left_kp_idx[o])
            if right_kp_idx[o] >= 0:
                track.add_element(right_image_id[o], right_kp_idx[o])
        colmap_point[pid] = rec.add_point3D(np.asarray(points_world[pid], dtype=np.float64), track)

    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = False
    options.refine_principal_point = False
    options.refine_extra_params = False
    options.refine_sensor_from_rig = False
    options.print_summary = False
    options.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, robust_loss)
    options.ceres.loss_function_scale = loss_scale_px
    solver = options.ceres.solver_options
    solver.max_num_iterations = max_iterations
    solver.num_threads = threads
    if threads > 1:  # pycolmap runs Ceres on one thread below 50k residuals; a window has ~26k
        options.ceres.min_num_residuals_for_cpu_multi_threading = 1
    solver.function_tolerance = function_tolerance
    solver.gradient_tolerance = 1e-10
    solver.parameter_tolerance = 1e-8
    config = pycolmap.BundleAdjustmentConfig()
    for kf in kf_ids:
        left_id, right_id, frame_id = image_of[kf]
        config.add_image(left_id)
        config.add_image(right_id)
        if kf in fixed:
            config.set_constant_rig_from_world_pose(frame_id)
    config.set_constant_cam_intrinsics(1)
    config.set_constant_cam_intrinsics(2)
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(options, config, rec)
    control_terms: list = []  # the cost and loss objects must outlive the solve (Ceres holds raw pointers)
    if control is not None and len(control):
        control_terms = _add_control_terms(pycolmap, adjuster.problem, rec, image_of, control)
    built = time.perf_counter()
    summary = adjuster.solve()
    solved = time.perf_counter()
    ceres_summary = summary.ceres_summary
    poses = {}
    for kf in kf_ids:
        m = rec.frame(image_of[kf][2]).rig_from_world.matrix()
        pose = np.eye(4)
        pose[:3, :] = m
        poses[kf] = pose
    points = {pid: np.array(rec.point3D(cid).xyz) for pid, cid in colmap_point.items()}
    return BAResult(poses, points, float(ceres_summary.initial_cost), float(ceres_summary.final_cost),
                    int(ceres_summary.num_successful_steps + ceres_summary.num_unsuccessful_steps),
                    time.perf_counter() - start, int(summary.num_residuals),
                    {"build_s": built - start, "solve_s": solved - built, "points": len(colmap_point),
                     "ceres_total_s": float(ceres_summary.total_time_in_seconds), "control": len(control_terms)})


def _add_control_terms(pycolmap, problem, rec, image_of: dict, control: ControlObservations) -> list:
    """One whitened reprojection term per control sighting, on the left camera (the rig's reference
    sensor: its cam_from_world is the frame's rig_from_world). Returns the (cost, loss) pairs added."""
    import pyceres
    import pycolmap.cost_functions  # noqa: F401  (registers the submodule)

    cov = np.eye(2) * float(control.sigma_px) ** 2
    camera_params = rec.camera(1).params
    added = []
    loss = pyceres.HuberLoss(float(control.loss_sigmas))
    for kf, xyz, px in zip(np.asarray(control.keyframe).reshape(-1), np.asarray(control.world_xyz, float).reshape(-1, 3),
                           np.asarray(control.left_px, float).reshape(-1, 2)):
        if int(kf) not in image_of:
            continue
        frame = rec.frame(image_of[int(kf)][2])
        if not problem.has_parameter_block(frame.rig_from_world.params):
            continue  # a keyframe with no sighting of its own in the problem: nothing to tie
        cost = pycolmap.cost_functions.ReprojErrorCost(pycolmap.CameraModelId.PINHOLE, cov, px.reshape(2, 1),
                                                       xyz.reshape(3, 1))
        problem.add_residual_block(cost, loss, [frame.rig_from_world.params, camera_params])
        added.append((cost, loss))
    return added
