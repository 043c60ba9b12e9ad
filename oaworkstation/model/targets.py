"""Targets placed in the model: posed stereo observations fused into a point with a 3-D covariance.

Each observation is a pixel in a rectified left image (no distortion: a ray
through the pinhole), that camera's pose and the dense stereo depth there. The
target is the information-weighted mean of the observations' points (or, in
:func:`intersect_rays`, the weighted intersection of bare rays); its covariance
is the inverse of the summed information, scaled by max(1, s0^2) (the
a-posteriori variance factor when the views disagree more than their sigmas
say: pose errors, a detector's bias), the conservative convention of the
calibration's adjustment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PlacedTarget:
    label: str
    kind: str  # "coded" or "cylinder"
    xyz: np.ndarray  # (3,) world
    covariance: np.ndarray  # (3, 3) m^2
    views: int
    rms_m: float  # rms ray-to-point distance

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))


def pixel_rays(pixels: np.ndarray, K: np.ndarray, camera_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World origins (n, 3) and unit directions (n, 3) of pixels in pinhole cameras with poses (n, 4, 4)."""
    px = np.asarray(pixels, float).reshape(-1, 2)
    poses = np.asarray(camera_to_world, float).reshape(-1, 4, 4)
    d_cam = np.stack([(px[:, 0] - K[0, 2]) / K[0, 0], (px[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(px))], axis=1)
    d_world = np.einsum("nij,nj->ni", poses[:, :3, :3], d_cam)
    d_world /= np.linalg.norm(d_world, axis=1, keepdims=True)
    return poses[:, :3, 3].copy(), d_world


def intersect_rays(origins: np.ndarray, directions: np.ndarray, sigma_angle: np.ndarray,
                   range_guess: np.ndarray | None = None, iterations: int = 2
                   ) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(xyz, covariance, rms distance) of the point nearest to weighted rays; None when ill-posed."""
    o = np.asarray(origins, float)
    d = np.asarray(directions, float)
    n = len(o)
    if n < 2:
        return None
    ranges = np.ones(n) if range_guess is None else np.asarray(range_guess, float)
    sa = np.asarray(sigma_angle, float) * np.ones(n)
    projectors = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    x = None
    for _ in range(iterations):
        w = 1.0 / (np.maximum(ranges, 0.05) * sa) ** 2
        normal = np.einsum("n,nij->ij", w, projectors)
        rhs = np.einsum("n,nij,nj->i", w, projectors, o)
        if np.linalg.cond(normal) > 1e10:
            return None
        x = np.linalg.solve(normal, rhs)
        ranges = np.einsum("ni,ni->n", x[None] - o, d)
        if np.any(ranges <= 0):
            return None
    assert x is not None
    w = 1.0 / (np.maximum(ranges, 0.05) * sa) ** 2
    normal = np.einsum("n,nij->ij", w, projectors)
    residual = np.einsum("nij,nj->ni", projectors, x[None] - o)
    dist2 = np.einsum("ni,ni->n", residual, residual)
    dof = 2 * n - 3
    s0_sq = float(np.sum(w * dist2) / dof) if dof > 0 else 1.0
    covariance = np.linalg.inv(normal) * max(1.0, s0_sq)
    return x, covariance, float(np.sqrt(np.mean(dist2)))


def fuse_point_observations(points: np.ndarray, directions: np.ndarray, lateral_sigma_m: np.ndarray,
                            range_sigma_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Information-weighted mean of stereo points (n, 3), each with an anisotropic covariance:
    ``lateral_sigma_m`` across its viewing ray, ``range_sigma_m`` along it.

    Returns (xyz, covariance scaled by max(1, s0^2), s0^2, rms distance).
    """
    x_i = np.asarray(points, float).reshape(-1, 3)
    d = np.asarray(directions, float).reshape(-1, 3)
    outer = d[:, :, None] * d[:, None, :]
    info = ((np.eye(3)[None] - outer) / np.asarray(lateral_sigma_m, float)[:, None, None] ** 2
            + outer / np.asarray(range_sigma_m, float)[:, None, None] ** 2)
    normal = info.sum(axis=0)
    x = np.linalg.solve(normal, np.einsum("nij,nj->i", info, x_i))
    r = x_i - x[None]
    chi2 = float(np.einsum("ni,nij,nj->", r, info, r))
    dof = 3 * len(x_i) - 3
    s0_sq = chi2 / dof if dof > 0 else 1.0
    return x, np.linalg.inv(normal) * max(1.0, s0_sq), s0_sq, float(np.sqrt(np.mean(np.sum(r * r, axis=1))))


def place_targets(labels: np.ndarray, pixels: np.ndarray, frame_poses: np.ndarray, K: np.ndarray,
                  sigma_px: np.ndarray | float, depth_m: np.ndarray, depth_sigma_m: np.ndarray, *,
                  kind: str = "coded", min_views: int = 1, reject_sigma: float = 4.0) -> list[PlacedTarget]:
    """Targets from labelled stereo observations: labels (n,), rectified left pixels (n, 2), their
    depth and depth sigma (n,) from the dense stereo, camera_to_world (n, 4, 4).

    Each observation is a 3-D point (the pixel's ray at its depth) with sigma
    ``range * sigma_px / f`` across the ray and the stereo depth sigma along it;
    a target is their information-weighted mean. An observation farther than
    ``reject_sigma`` (Mahalanobis) from the first mean is dropped once (a
    misdecoded id, a wrong association) and the target solved again.
    """
    labels = np.asarray(labels)
    sig = np.broadcast_to(np.asarray(sigma_px, float), labels.shape).astype(float)
    depth = np.asarray(depth_m, float)
    origins, dirs = pixel_rays(pixels, K, frame_poses)
    px = np.asarray(pixels, float).reshape(-1, 2)
    z_axis = np.asarray(frame_poses, float).reshape(-1, 4, 4)[:, :3, 2]
    ranges = depth / np.maximum(np.einsum("ni,ni->n", dirs, z_axis), 1e-6)  # depth is along the optical axis
    points = origins + ranges[:, None] * dirs
    focal = 0.5 * (K[0, 0] + K[1, 1])
    lateral = ranges * sig / focal
    along = np.asarray(depth_sigma_m, float) * ranges / np.maximum(depth, 1e-6)
    ok = np.isfinite(points).all(axis=1) & (depth > 0) & np.isfinite(along) & (along > 0)
    del px
    out: list[PlacedTarget] = []
    for label in np.unique(labels[ok]):
        sel = np.flatnonzero((labels == label) & ok)
        if len(sel) < min_views:
            continue
        x, cov, _, _ = fuse_point_observations(points[sel], dirs[sel], lateral[sel], along[sel])
        if len(sel) >= 3:
            r = points[sel] - x[None]
            outer = dirs[sel][:, :, None] * dirs[sel][:, None, :]
            info = ((np.eye(3)[None] - outer) / lateral[sel][:, None, None] ** 2
                    + outer / along[sel][:, None, None] ** 2)
            maha = np.sqrt(np.einsum("ni,nij,nj->n", r, info, r))
            keep = maha <= max(reject_sigma, 3.0 * float(np.median(maha)))
            if keep.sum() < min_views:
                continue
            sel = sel[keep]
        x, cov, _, rms = fuse_point_observations(points[sel], dirs[sel], lateral[sel], along[sel])
        out.append(PlacedTarget(str(label), kind, x, cov, int(len(sel)), rms))
    return out


def cluster_points(points: np.ndarray, radius_m: float) -> np.ndarray:
    """Greedy labels (n,) grouping points within ``radius_m`` of a group's running mean."""
    pts = np.asarray(points, float).reshape(-1, 3)
    labels = np.full(len(pts), -1, int)
    centres: list[np.ndarray] = []
    counts: list[int] = []
    for i, p in enumerate(pts):
        if centres:
            dist = np.linalg.norm(np.array(centres) - p, axis=1)
            j = int(np.argmin(dist))
            if dist[j] <= radius_m:
                labels[i] = j
                counts[j] += 1
                centres[j] = centres[j] + (p - centres[j]) / counts[j]
                continue
        labels[i] = len(centres)
        centres.append(p.copy())
        counts.append(1)
    return labels
