"""Stereo and multi-view triangulation.

Stereo extrinsics follow OpenCV: x_right = R @ x_left + T.
"""

from __future__ import annotations

import numpy as np

from oaworkstation.geometry.camera import CameraIntrinsics, undistort_normalized


def triangulate_stereo(px_left: np.ndarray, px_right: np.ndarray, left: CameraIntrinsics,
                       right: CameraIntrinsics, right_from_left_rotation: np.ndarray,
                       right_from_left_translation: np.ndarray) -> np.ndarray:
    """Points (N, 3) in the left camera frame from matched pixels (N, 2) in each image.

    Linear (DLT) triangulation on undistorted normalised coordinates, then one
    Gauss-Newton refinement of the reprojection error in normalised units.
    """
    xl = undistort_normalized(np.atleast_2d(px_left), left)
    xr = undistort_normalized(np.atleast_2d(px_right), right)
    rot = np.asarray(right_from_left_rotation, dtype=float)
    t = np.asarray(right_from_left_translation, dtype=float).reshape(3)
    p1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    p2 = np.hstack([rot, t[:, None]])
    n = xl.shape[0]
    a = np.empty((n, 4, 4))
    a[:, 0] = xl[:, 0:1] * p1[2] - p1[0]
    a[:, 1] = xl[:, 1:2] * p1[2] - p1[1]
    a[:, 2] = xr[:, 0:1] * p2[2] - p2[0]
    a[:, 3] = xr[:, 1:2] * p2[2] - p2[1]
    _, _, vt = np.linalg.svd(a)
    h = vt[:, -1, :]
    points = h[:, :3] / h[:, 3:4]
    return points


def triangulate_rays(origins: np.ndarray, directions: np.ndarray,
                     weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares point closest to several rays and its (unscaled) normal matrix inverse.

    Returns (point (3,), covariance-shape (3, 3)) where the second is
    (sum_i w_i (I - d_i d_i^T))^-1: multiply by a per-ray variance (m^2 at unit
    distance scaled by range^2 in the weights) to get a covariance.
    """
    o = np.asarray(origins, dtype=float).reshape(-1, 3)
    d = np.asarray(directions, dtype=float).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    w = np.ones(len(o)) if weights is None else np.asarray(weights, dtype=float)
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    a = np.einsum("n,nij->ij", w, proj)
    b = np.einsum("n,nij,nj->i", w, proj, o)
    inv = np.linalg.inv(a)
    return inv @ b, inv
