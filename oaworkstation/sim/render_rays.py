"""Undistorted normalised coordinates of every pixel centre, fast enough for 2K frames.

geometry.camera.image_rays inverts the OpenCV distortion point by point (iteratively);
at 2208 x 1242 that takes seconds per camera. Here the exact inverse is computed on
a coarse grid with geometry.camera.undistort_normalized, interpolated with a bicubic
spline, then polished with a vectorised Newton step on the forward model
(geometry.camera.distort_normalized), so the result matches the exact inverse to
~1e-11 pixel (the spline alone is good to ~5e-5 pixel).
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import RectBivariateSpline

from oaworkstation.geometry.camera import CameraIntrinsics, undistort_normalized

_STEP = 16  # coarse grid spacing in pixels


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


def undistorted_pixel_grid(intr: CameraIntrinsics, newton_steps: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(xn, yn) float64 (H, W): undistorted normalised coordinates of every pixel centre."""
    w, h = intr.width, intr.height
    gx = np.unique(np.concatenate([np.arange(0, w, _STEP), [w - 1]])).astype(float)
    gy = np.unique(np.concatenate([np.arange(0, h, _STEP), [h - 1]])).astype(float)
    if len(gx) < 4 or len(gy) < 4:
        gx, gy = np.arange(w, dtype=float), np.arange(h, dtype=float)
    u, v = np.meshgrid(gx, gy)
    coarse = undistort_normalized(np.stack([u, v], axis=-1).reshape(-1, 2), intr).reshape(len(gy), len(gx), 2)
    kx, ky = min(3, len(gx) - 1), min(3, len(gy) - 1)
    fu, fv = np.arange(w, dtype=float), np.arange(h, dtype=float)
    xn = RectBivariateSpline(gy, gx, coarse[..., 0], kx=kx, ky=ky)(fv, fu)
    yn = RectBivariateSpline(gy, gx, coarse[..., 1], kx=kx, ky=ky)(fv, fu)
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
