"""Solve a BAL problem with COLMAP's Ceres bundle adjuster (pycolmap): no Python in the inner loop.

Why this stack (measured on this 2-core machine, one solver thread, shared/data/bal):
pycolmap's CeresBundleAdjuster reaches Ceres' reference cost exactly (Ladybug-49
1.334432e4 in 32 iterations, 3.8 s; Trafalgar-21 3.037865e4 in 8, 1.1 s), while
GTSAM's LM with GeneralSFMFactor<Cal3Bundler> took 24 s / 23 s (Ladybug stopped at
1.4669e4 after 50 iterations). The residuals and their Jacobians are COLMAP's compiled
cost functions; Python only builds the problem.

BAL's camera looks down -z (p = -P / P.z). COLMAP's looks down +z, so each camera's
cam_from_world is turned 180 deg about x (diag(1, -1, -1)) and the observation's y
negated: the same squared residuals. COLMAP's camera model returns a zero residual for
a point behind the camera, BAL's does not (31 observations of Ladybug-49 start behind
their camera); those are added to the same Ceres problem through pycolmap's rig cost
with a constant 180 deg turn about y as cam_from_rig, which puts them in front of that
virtual camera and gives exactly BAL's projection (no y flip then).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from oaworkstation.slam.bal import BALProblem

# BAL camera (looks down -z) -> COLMAP camera (looks down +z): 180 deg about x.
COLMAP_FROM_BAL_CAMERA = np.diag([1.0, -1.0, -1.0])
# For points behind a BAL camera: 180 deg about y maps diag(1,-1,-1) onto diag(-1,-1,1).
BEHIND_FROM_COLMAP_CAMERA = np.diag([-1.0, 1.0, -1.0])


@dataclass
class BALSolution:
    cameras: np.ndarray  # (n, 9) BAL camera parameters after the solve
    points: np.ndarray  # (m, 3)
    initial_cost: float
    final_cost: float
    iterations: int
    seconds: float  # problem building + solving
    termination: str


def _import_pycolmap():
    import pycolmap
    import pycolmap.cost_functions  # noqa: F401  (registers the submodule)
    return pycolmap


def solve_bal(problem: BALProblem, *, max_iterations: int = 50, threads: int = 1,
              function_tolerance: float = 1e-6, gradient_tolerance: float = 1e-10,
              parameter_tolerance: float = 1e-8) -> BALSolution:
    """Levenberg-Marquardt on the BAL problem, no robust loss, Ceres' default tolerances.

    The tolerances and iteration cap default to Ceres' own defaults, which the reference
    costs in shared/data/bal/README.md were run with.
    """
    pycolmap = _import_pycolmap()
    start = time.perf_counter()
    cam_params = problem.cameras
    rotations = Rotation.from_rotvec(cam_params[:, :3]).as_matrix()
    point_in_camera = (np.einsum("nij,nj->ni", rotations[problem.camera_index], problem.points[problem.point_index])
                       + cam_params[problem.camera_index, 3:6])
    behind = point_in_camera[:, 2] > 0.0  # BAL's camera looks down -z

    rec = pycolmap.Reconstruction()
    order_by_camera = np.argsort(problem.camera_index, kind="stable")
    cam_bounds = np.searchsorted(problem.camera_index[order_by_camera], np.arange(problem.n_cameras + 1))
    index_in_image = np.empty(problem.n_observations, dtype=np.int64)
    flip_y = np.array([1.0, -1.0])
    for c in range(problem.n_cameras):
        f, k1, k2 = cam_params[c, 6:9]
        camera = pycolmap.Camera(model="RADIAL", width=1, height=1, params=[f, 0.0, 0.0, k1, k2], camera_id=c + 1)
        rec.add_camera_with_trivial_rig(camera)
        sel = order_by_camera[cam_bounds[c]:cam_bounds[c + 1]]
        index_in_image[sel] = np.arange(sel.size)
        image = pycolmap.Image(name=f"camera_{c}", keypoints=problem.observations[sel] * flip_y,
                               camera_id=c + 1, image_id=c + 1)
        image.frame_id = c + 1
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(COLMAP_FROM_BAL_CAMERA @ rotations[c]),
                                          COLMAP_FROM_BAL_CAMERA @ cam_params[c, 3:6])
        rec.add_image_with_trivial_frame(image, cam_from_world)

    order_by_point = np.argsort(problem.point_index, kind="stable")
    pt_bounds = np.searchsorted(problem.point_index[order_by_point], np.arange(problem.n_points + 1))
    point_ids = np.empty(problem.n_points, dtype=np.int64)
    # per observation in point order, as plain ints (numpy scalars cost ~10 x more in this loop)
    image_of_obs = (problem.camera_index[order_by_point] + 1).tolist()
    index_of_obs = index_in_image[order_by_point].tolist()
    bounds = pt_bounds.tolist()
    for j in range(problem.n_points):
        track = pycolmap.Track()
        for k in range(bounds[j], bounds[j + 1]):
            track.add_element(image_of_obs[k], index_of_obs[k])
        point_ids[j] = rec.add_point3D(problem.points[j], track)

    options = pycolmap.BundleAdjustmentOptions()
    options.refine_principal_point = False  # BAL has no principal point: cx = cy = 0 held
    options.refine_focal_length = True
    options.refine_extra_params = True
    options.print_summary = False
    options.ceres.loss_function_type = pycolmap.LossFunctionType.TRIVIAL
    solver = options.ceres.solver_options
    solver.max_num_iterations = max_iterations
    solver.function_tolerance = function_tolerance
    solver.gradient_tolerance = gradient_tolerance
    solver.parameter_tolerance = parameter_tolerance
    solver.num_threads = threads
    config = pycolmap.BundleAdjustmentConfig()
    for c in range(problem.n_cameras):
        config.add_image(c + 1)
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(options, config, rec)
    ceres_problem = adjuster.problem
    n_blocks = ceres_problem.num_parameter_blocks()
    behind_camera = pycolmap.Rigid3d(pycolmap.Rotation3d(BEHIND_FROM_COLMAP_CAMERA), np.zeros(3))
    for o in np.flatnonzero(behind):
        c = int(problem.camera_index[o])
        cost = pycolmap.cost_functions.RigReprojErrorCost(
            pycolmap.CameraModelId.RADIAL, problem.observations[o].astype(np.float64), behind_camera)
        ceres_problem.add_residual_block(cost, None, [
            rec.point3D(int(point_ids[problem.point_index[o]])).xyz,
            rec.frame(c + 1).rig_from_world.params,
            rec.camera(c + 1).params])
    if ceres_problem.num_parameter_blocks() != n_blocks:
        raise RuntimeError("pycolmap did not expose its own parameter memory: behind-camera terms would be detached")
    summary = adjuster.solve()
    seconds = time.perf_counter() - start
    ceres_summary = summary.ceres_summary

    cameras = cam_params.copy()
    for c in range(problem.n_cameras):
        matrix = rec.image(c + 1).cam_from_world().matrix()
        cameras[c, :3] = Rotation.from_matrix(COLMAP_FROM_BAL_CAMERA @ matrix[:, :3]).as_rotvec()
        cameras[c, 3:6] = COLMAP_FROM_BAL_CAMERA @ matrix[:, 3]
        params = rec.camera(c + 1).params
        cameras[c, 6] = params[0]
        cameras[c, 7:9] = params[3:5]
    points = np.array([rec.point3D(int(i)).xyz for i in point_ids])
    return BALSolution(
        cameras=cameras, points=points,
        initial_cost=float(ceres_summary.initial_cost), final_cost=float(ceres_summary.final_cost),
        iterations=int(ceres_summary.num_successful_steps + ceres_summary.num_unsuccessful_steps),
        seconds=seconds, termination=str(ceres_summary.termination_type).rsplit(".", 1)[-1])
