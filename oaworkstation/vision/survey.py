"""Target world coordinates from the photogrammetric survey, with covariance (paper 5.3).

Each target (a cylinder's top-face centre) is marked in the left and right
images of many stereo frames whose camera poses are known (simulator ground
truth, the ZED SDK pose, or SLAM/SfM). Its world position is the point whose
predicted image measurements best fit all marks: least squares over every
view and eye, with the measurement modelled as the detector sees it, the
centre of the ellipse the top disk projects to (not the projection of the
disk's centre, which perspective shifts by up to a pixel close by).
The covariance is the inverse normal matrix times the pixel variance (scaled
up by the a-posteriori variance factor when the fit is worse than assumed);
views that do not fit are rejected. Then every synchronised frame gets the
target in its camera frame: X_C = inverse(camera_to_world) X_W with the
covariance rotated alike.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from oaworkstation.geometry.camera import CameraIntrinsics, pixel_rays, project
from oaworkstation.geometry.transforms import Transform
from oaworkstation.geometry.triangulation import triangulate_rays
from oaworkstation.vision.cylinders import CYLINDER_DIAMETER_M, projected_disk_center


class SurveyError(ValueError):
    """A target that cannot be positioned; the message names it and why."""


@dataclass(frozen=True)
class TargetObservation:
    """One image measurement of a target: which frame and eye, where, how well."""

    frame: int
    eye: str  # "left" or "right"
    pixel: tuple[float, float]
    camera_to_world: Transform  # pose of the left camera at that frame
    sigma_px: float = 0.3


@dataclass
class TargetEstimate:
    """A target's world position with its 3 x 3 covariance and how it was obtained."""

    target: int
    xyz_world: np.ndarray
    cov_world: np.ndarray
    n_views: int  # frames used
    n_rejected: int
    rms_px: float
    sigma0: float  # a-posteriori / a-priori pixel error ratio
    frames: list[int] = field(default_factory=list)

    @property
    def sigma_xyz_m(self) -> np.ndarray:
        return np.sqrt(np.diag(self.cov_world))

    def in_camera(self, camera_to_world: Transform) -> tuple[np.ndarray, np.ndarray]:
        """(xyz (3,), cov (3, 3)) in the camera frame of one pose."""
        return camera_frame_coordinates(self.xyz_world, self.cov_world, camera_to_world)

    def to_dict(self) -> dict:
        return {"target": self.target, "xyz_world_m": self.xyz_world.tolist(), "cov_world_m2": self.cov_world.tolist(),
                "sigma_xyz_m": self.sigma_xyz_m.tolist(), "n_views": self.n_views, "n_rejected": self.n_rejected,
                "rms_px": self.rms_px, "sigma0": self.sigma0, "frames": self.frames}


def camera_frame_coordinates(xyz_world: np.ndarray, cov_world: np.ndarray,
                             camera_to_world: Transform) -> tuple[np.ndarray, np.ndarray]:
    """X_C = inverse(camera_to_world) X_W and its covariance R^T C R."""
    world_to_camera = camera_to_world.inverse()
    xyz = world_to_camera.apply(np.asarray(xyz_world, float))
    r = world_to_camera.rotation * world_to_camera.scale
    return xyz, r @ np.asarray(cov_world, float) @ r.T


def _eye_pose(camera_to_world: Transform, eye: str, right_from_left: Transform) -> Transform:
    """world_to_eye for the left or right camera."""
    w2l = camera_to_world.inverse()
    return w2l if eye == "left" else right_from_left @ w2l


def triangulate_target(target: int, observations: list[TargetObservation], left: CameraIntrinsics,
                       right: CameraIntrinsics, right_from_left: Transform, *,
                       radius_m: float = CYLINDER_DIAMETER_M / 2, normal_world=(0.0, 0.0, 1.0),
                       model_disk: bool = True, reject_k: float = 3.5, max_reject_fraction: float = 0.4,
                       max_iterations: int = 8) -> TargetEstimate:
    """Least-squares world point of one target from all its image marks."""
    if len(observations) < 2:
        raise SurveyError(f"target {target}: {len(observations)} image mark(s); at least 2 are needed")
    intr = {"left": left, "right": right}
    poses = [_eye_pose(o.camera_to_world, o.eye, right_from_left) for o in observations]
    obs_px = np.array([o.pixel for o in observations], dtype=float)
    sig = np.array([o.sigma_px for o in observations], dtype=float)
    # start: rays through all marks
    origins, dirs, weights = [], [], []
    for o, w2e, px in zip(observations, poses, obs_px):
        e2w = w2e.inverse()
        ray_c = pixel_rays(px[None], intr[o.eye])[0]
        origins.append(e2w.translation)
        dirs.append(e2w.apply_vector(ray_c))
        weights.append(1.0)
    x, _ = triangulate_rays(np.array(origins), np.array(dirs), np.array(weights))
    if not np.all(np.isfinite(x)):
        raise SurveyError(f"target {target}: the rays do not intersect (all views alike?)")

    offsets = np.zeros((len(observations), 2))

    def update_offsets(point: np.ndarray) -> None:
        """Ellipse centre minus projected disk centre per view: varies slowly with the point,
        so it is refreshed between Gauss-Newton rounds, not inside them."""
        if not model_disk:
            return
        for i, o in enumerate(observations):
            ell = projected_disk_center(point, normal_world, radius_m, poses[i], intr[o.eye])
            ctr = project(poses[i].apply(point)[None], intr[o.eye])[0]
            offsets[i] = ell - ctr if np.all(np.isfinite(ell)) else 0.0

    def predict(point: np.ndarray, idx: np.ndarray) -> np.ndarray:
        out = np.empty((len(idx), 2))
        for k, i in enumerate(idx):
            o = observations[i]
            out[k] = project(poses[i].apply(point)[None], intr[o.eye])[0] + offsets[i]
        return out

    active = np.ones(len(observations), dtype=bool)
    n_rej = 0
    jac = np.zeros((0, 3))
    res = np.zeros(0)
    for outer in range(len(observations)):
        idx = np.flatnonzero(active)
        if len({observations[i].frame for i in idx}) < 1 or len(idx) < 2:
            raise SurveyError(f"target {target}: too few consistent image marks")
        for it in range(max_iterations):
            if it < 3:
                update_offsets(x)
            p0 = predict(x, idx)
            r = ((obs_px[idx] - p0) / sig[idx, None]).reshape(-1)
            jac = np.empty((len(r), 3))
            h = 1e-5
            for a in range(3):
                dx = np.zeros(3)
                dx[a] = h
                jac[:, a] = ((predict(x + dx, idx) - p0) / sig[idx, None]).reshape(-1) / h
            step, *_ = np.linalg.lstsq(jac, r, rcond=None)
            x = x + step
            res = r
            if np.linalg.norm(step) < 1e-7:
                break
        p0 = predict(x, idx)
        res2 = (obs_px[idx] - p0) / sig[idx, None]
        res = res2.reshape(-1)
        per = np.hypot(res2[:, 0], res2[:, 1])
        dof = max(len(res) - 3, 1)
        s0 = float(np.sqrt(res @ res / dof))
        # reject the worst view while it is far outside its a-priori sigma (not scaled by s0:
        # a biased group of views must not inflate the threshold that would catch it)
        worst = int(np.argmax(per))
        min_keep = max(2, int(np.ceil((1.0 - max_reject_fraction) * len(active))))
        if per[worst] > reject_k and active.sum() - 1 >= min_keep:
            active[idx[worst]] = False
            n_rej += 1
            continue
        break
    idx = np.flatnonzero(active)
    dof = max(len(res) - 3, 1)
    s0 = float(np.sqrt(res @ res / dof))
    n_mat = jac.T @ jac
    try:
        cov = np.linalg.inv(n_mat) * max(s0, 1.0) ** 2
    except np.linalg.LinAlgError:
        raise SurveyError(f"target {target}: the views do not fix its position (singular geometry)") from None
    resid_px = (obs_px[idx] - predict(x, idx))
    rms = float(np.sqrt(np.mean(np.sum(resid_px ** 2, axis=1))))
    frames = sorted({observations[i].frame for i in idx})
    return TargetEstimate(int(target), x, 0.5 * (cov + cov.T), len(frames), n_rej, rms, s0, frames)


def cluster_points(points: np.ndarray, radius_m: float) -> np.ndarray:
    """Greedy clustering of 3D points (N, 3): label per point, densest clusters first."""
    p = np.asarray(points, float).reshape(-1, 3)
    labels = np.full(len(p), -1, dtype=int)
    if len(p) == 0:
        return labels
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    k = 0
    while np.any(labels < 0):
        free = labels < 0
        counts = ((d < radius_m) & free[None, :] & free[:, None]).sum(axis=1)
        counts[~free] = -1
        seed = int(np.argmax(counts))
        members = free & (d[seed] < radius_m)
        centre = np.median(p[members], axis=0)
        members = free & (np.linalg.norm(p - centre, axis=1) < radius_m)
        if not members.any():
            members = np.zeros(len(p), bool)
            members[seed] = True
        labels[members] = k
        k += 1
    return labels
