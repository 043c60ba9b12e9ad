"""Undistorted normalised coordinates of every pixel centre, fast enough for 2K frames.

geometry.camera.image_rays inverts the OpenCV distortion point by point (iteratively);
at 2208 x 1242 that takes seconds per camera. Here the exact inverse is computed on
a coarse grid with geometry.camera.undistort_normalized, interpolated bilinearly (two
small matrix products), then polished with a Newton step on the forward model
(geometry.camera.distort_normalized): Newton converges quadratically, so one step takes
the interpolation's ~1e-2 pixel (8-pixel grid, the pool rig at VGA) to ~2e-7 pixel of the
exact inverse (2e-9 at 2K); VGA in 35 ms, 2K in 0.5 s. Plain numpy on
purpose: scipy's spline would cost the simulated camera's process 0.8 s of imports at
start-up, a sixth of the workstation's 5 s budget for the first frame on screen.
"""

from __future__ import annotations

import numpy as np

from oaworkstation.geometry.camera import CameraIntrinsics, undistort_normalized

_STEP = 8  # coarse grid spacing in pixels


def _distort_with_jacobian(x: np.ndarray, y: np.ndarray, dist) -> tuple[np.ndarray, ...]:
    """OpenCV radial-tangential model and its 2 x 2 Jacobian (element-wise arrays)."""
    k1, k2, p1, p2, k3 = dist
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    drad = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    jxx = radial + 2.0 * x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x
    jxy = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y
    jyx = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y
    jyy = radial + 2.0 * y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x
    return xd, yd, jxx, jxy, jyx, jyy


def _linear_weights(fine: np.ndarray, coarse: np.ndarray) -> np.ndarray:
    """(len(fine), len(coarse)) weights of piecewise-linear interpolation from ``coarse`` nodes."""
    return np.stack([np.interp(fine, coarse, basis) for basis in np.eye(len(coarse))], axis=1)


def undistorted_pixel_grid(intr: CameraIntrinsics, newton_steps: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(xn, yn) float64 (H, W): undistorted normalised coordinates of every pixel centre."""
    w, h = intr.width, intr.height
    gx = np.unique(np.concatenate([np.arange(0, w, _STEP), [w - 1]])).astype(float)
    gy = np.unique(np.concatenate([np.arange(0, h, _STEP), [h - 1]])).astype(float)
    if len(gx) < 4 or len(gy) < 4:
        gx, gy = np.arange(w, dtype=float), np.arange(h, dtype=float)
    u, v = np.meshgrid(gx, gy)
    coarse = undistort_normalized(np.stack([u, v], axis=-1).reshape(-1, 2), intr).reshape(len(gy), len(gx), 2)
    fu, fv = np.arange(w, dtype=float), np.arange(h, dtype=float)
    wy, wx = _linear_weights(fv, gy), _linear_weights(fu, gx)
    xn = wy @ coarse[..., 0] @ wx.T
    yn = wy @ coarse[..., 1] @ wx.T
    if any(intr.distortion):
        # targets: distorted normalised coordinates of the pixel centres
        tx = ((fu - intr.cx) / intr.fx)[None, :]
        ty = ((fv - intr.cy) / intr.fy)[:, None]
        for _ in range(newton_steps):
            xd, yd, jxx, jxy, jyx, jyy = _distort_with_jacobian(xn, yn, intr.distortion)
            ex, ey = xd - tx, yd - ty
            det = jxx * jyy - jxy * jyx
            xn = xn - (jyy * ex - jxy * ey) / det
            yn = yn - (jxx * ey - jyx * ex) / det
    else:
        xn = np.broadcast_to(((fu - intr.cx) / intr.fx)[None, :], (h, w)).copy()
        yn = np.broadcast_to(((fv - intr.cy) / intr.fy)[:, None], (h, w)).copy()
    return xn, yn
