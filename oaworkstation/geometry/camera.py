"""Pinhole camera with OpenCV's 5-parameter distortion (k1, k2, p1, p2, k3).

Camera frame is OpenCV's: x right, y down, z forward. Pixel centres are at
integer coordinates (OpenCV's convention).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class CameraIntrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        d = tuple(float(v) for v in self.distortion)
        if len(d) < 5:
            d = d + (0.0,) * (5 - len(d))
        object.__setattr__(self, "distortion", d[:5])
        if not (self.fx > 0 and self.fy > 0 and self.width > 0 and self.height > 0):
            raise ValueError("focal lengths and image size must be positive")

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        return np.asarray(self.distortion, dtype=float)

    @property
    def size(self) -> tuple[int, int]:
        return (int(self.width), int(self.height))

    def scaled(self, width: int, height: int) -> "CameraIntrinsics":
        """The same optics at another (binned/cropped-free) resolution."""
        sx, sy = width / self.width, height / self.height
        return replace(self, fx=self.fx * sx, fy=self.fy * sy, cx=(self.cx + 0.5) * sx - 0.5,
                       cy=(self.cy + 0.5) * sy - 0.5, width=width, height=height)

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "distortion": list(self.distortion), "image_size": [self.width, self.height]}

    @classmethod
    def from_dict(cls, data: dict, image_size=None) -> "CameraIntrinsics":
        w, h = image_size if image_size is not None else data["image_size"]
        return cls(float(data["fx"]), float(data["fy"]), float(data["cx"]), float(data["cy"]),
                   int(w), int(h), tuple(data.get("distortion", (0, 0, 0, 0, 0))))


def distort_normalized(xy: np.ndarray, distortion) -> np.ndarray:
    """Apply OpenCV's radial-tangential model to normalised coordinates (N, 2)."""
    k1, k2, p1, p2, k3 = distortion
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def project(points_camera: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Project camera-frame points (N, 3) to pixels (N, 2). Points behind get NaN."""
    p = np.asarray(points_camera, dtype=float)
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = p[..., :2] / z[..., None]
    xy = np.where((z > 0)[..., None], xy, np.nan)
    d = distort_normalized(xy, intrinsics.distortion)
    return np.stack([intrinsics.fx * d[..., 0] + intrinsics.cx,
                     intrinsics.fy * d[..., 1] + intrinsics.cy], axis=-1)


def undistort_normalized(pixels: np.ndarray, intrinsics: CameraIntrinsics, iterations: int = 20) -> np.ndarray:
    """Pixels (N, 2) -> normalised undistorted image coordinates (N, 2).

    Newton's method on the distortion model with its analytic 2x2 Jacobian:
    converges to ~1e-12 in a few steps for any realistic lens, where OpenCV's
    fixed-point iteration stalls at strong pincushion (flat ports).
    """
    px = np.asarray(pixels, dtype=np.float64)
    k1, k2, p1, p2, k3 = intrinsics.distortion
    xd = np.stack([(px[..., 0] - intrinsics.cx) / intrinsics.fx, (px[..., 1] - intrinsics.cy) / intrinsics.fy],
                  axis=-1)
    if not any(intrinsics.distortion):
        return xd
    xy = xd.copy()
    for _ in range(iterations):
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
        err = distort_normalized(xy, intrinsics.distortion) - xd
        j00 = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
        j01 = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
        j10 = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
        j11 = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
        det = j00 * j11 - j01 * j10
        dx = (j11 * err[..., 0] - j01 * err[..., 1]) / det
        dy = (-j10 * err[..., 0] + j00 * err[..., 1]) / det
        xy = xy - np.stack([dx, dy], axis=-1)
        if np.nanmax(np.abs(err)) < 1e-14:
            break
    return xy


def pixel_rays(pixels: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Unit ray directions (N, 3) in the camera frame through the given pixels."""
    xy = undistort_normalized(pixels, intrinsics)
    rays = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def image_rays(intrinsics: CameraIntrinsics) -> np.ndarray:
    """Unit rays (H, W, 3) for every pixel centre: the per-resolution cache of a renderer."""
    u, v = np.meshgrid(np.arange(intrinsics.width, dtype=np.float64),
                       np.arange(intrinsics.height, dtype=np.float64))
    px = np.stack([u, v], axis=-1).reshape(-1, 2)
    return pixel_rays(px, intrinsics).reshape(intrinsics.height, intrinsics.width, 3)
