"""Rotations in the photogrammetric omega-phi-kappa parametrisation.

The convention is fixed by docs/geometry (shared reference geometry.md):
R = Rx(omega) @ Ry(phi) @ Rz(kappa), right-handed elementary rotations, and
R maps coordinates of the rotated frame (e.g. sonar) into the reference frame
(e.g. camera). Angles are radians unless a name says ``_deg``.
"""

from __future__ import annotations

import numpy as np

# Photogrammetric camera frame (x right, y up, z backward) -> OpenCV (x right, y down, z forward).
OPENCV_FROM_PHOTOGRAMMETRIC = np.diag([1.0, -1.0, -1.0])


def rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def opk_to_matrix(omega: float, phi: float, kappa: float, degrees: bool = False) -> np.ndarray:
    """R = Rx(omega) Ry(phi) Rz(kappa)."""
    if degrees:
        omega, phi, kappa = np.radians([omega, phi, kappa])
    return rot_x(omega) @ rot_y(phi) @ rot_z(kappa)


def matrix_to_opk(rotation: np.ndarray, degrees: bool = False) -> tuple[float, float, float]:
    """Inverse of :func:`opk_to_matrix`; phi in [-pi/2, pi/2].

    At gimbal lock (|phi| = 90 deg) kappa is set to 0 and omega absorbs the rest.
    """
    r = np.asarray(rotation, dtype=float)
    if r.shape != (3, 3):
        raise ValueError(f"rotation must be 3x3, got {r.shape}")
    sin_phi = float(np.clip(r[0, 2], -1.0, 1.0))
    phi = float(np.arcsin(sin_phi))
    if abs(sin_phi) < 1.0 - 1e-12:
        omega = float(np.arctan2(-r[1, 2], r[2, 2]))
        kappa = float(np.arctan2(-r[0, 1], r[0, 0]))
    else:
        kappa = 0.0
        omega = float(np.arctan2(r[2, 1], r[1, 1]))
    if degrees:
        return float(np.degrees(omega)), float(np.degrees(phi)), float(np.degrees(kappa))
    return omega, phi, kappa


def is_rotation(rotation: np.ndarray, tol: float = 1e-9) -> bool:
    r = np.asarray(rotation, dtype=float)
    return r.shape == (3, 3) and np.allclose(r.T @ r, np.eye(3), atol=tol) and np.linalg.det(r) > 0


def nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    """Closest proper rotation in the Frobenius sense (SVD projection)."""
    u, _, vt = np.linalg.svd(np.asarray(matrix, dtype=float))
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def quaternion_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix (3, 3) or a stack (N, 3, 3).

    The same quaternion as scipy's ``Rotation.from_matrix(...).as_quat()``, sign included
    (the branch of the largest of trace and diagonal, that component positive), in numpy:
    the simulated camera's process calls this on its first frame, and importing
    scipy.spatial there costs 0.6-1 s of the first frame's latency."""
    r = np.asarray(rotation, dtype=float)
    m = r.reshape(-1, 3, 3)
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    trace = diag.sum(axis=1)
    choice = np.argmax(np.concatenate([diag, trace[:, None]], axis=1), axis=1)
    q = np.empty((len(m), 4))
    for i in range(3):  # a diagonal element is the largest: that vector component first
        sel = choice == i
        j, k = (i + 1) % 3, (i + 2) % 3
        mi = m[sel]
        q[sel, i] = 1.0 - trace[sel] + 2.0 * mi[:, i, i]
        q[sel, j] = mi[:, j, i] + mi[:, i, j]
        q[sel, k] = mi[:, k, i] + mi[:, i, k]
        q[sel, 3] = mi[:, k, j] - mi[:, j, k]
    sel = choice == 3
    mi = m[sel]
    q[sel, 0] = mi[:, 2, 1] - mi[:, 1, 2]
    q[sel, 1] = mi[:, 0, 2] - mi[:, 2, 0]
    q[sel, 2] = mi[:, 1, 0] - mi[:, 0, 1]
    q[sel, 3] = 1.0 + trace[sel]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(r.shape[:-2] + (4,))


def matrix_from_quaternion(quat_xyzw: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(quat_xyzw).as_matrix()


def angle_between(rotation_a: np.ndarray, rotation_b: np.ndarray) -> float:
    """Geodesic angle (radians) between two rotations."""
    c = (np.trace(np.asarray(rotation_a).T @ np.asarray(rotation_b)) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))
