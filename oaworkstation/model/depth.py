"""Dense depth for one rectified stereo pair, with a per-pixel confidence and depth sigma.

Semi-global matching (OpenCV StereoSGBM, Hirschmueller 2008) on the rectified
pair; SGBM's own left-right check (``disp12MaxDiff``: a pixel whose disparity
the right-to-left pass does not confirm within 1 px is dropped), its uniqueness
test and its speckle filter (small disconnected disparity blobs are dropped).
Depth z = f B / d; first-order propagation gives sigma_z = z^2 / (f B) * sigma_d,
with sigma_d per pixel from the confidence: a textured pixel whose disparity
agrees with its neighbours has sigma_d near ``base_sigma_disparity_px``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class DepthParams:
    """Matcher settings (VGA defaults: depth 0.35 m and beyond at f = 353 px, B = 12 cm)."""

    num_disparities: int = 64  # multiple of 16: disparities min .. min + 64 (0.53 m at VGA) are searched
    min_disparity: int = 16  # farthest depth f B / 16: 2.65 m at VGA, past max_depth_m (1.6 m); the
    # search costs in proportion to the range, and 0-16 px is beyond the usable depth anyway
    block_size: int = 5
    uniqueness_ratio: int = 10
    speckle_window: int = 100  # pixels: blobs smaller than this are dropped
    speckle_range: int = 2  # disparity steps (x16 internally) within one blob
    lr_max_diff: int = 1  # left-right consistency tolerance (px)
    # SGBM's smoothness penalties per window pixel: P1 for a 1 px disparity step between
    # neighbours, P2 for a larger one. OpenCV's customary 8 biases a slanted surface (the
    # plate under a tilted camera) toward its paths' start: 3WAY aggregates along paths
    # from one side only, and the steps a slant needs are penalised. Measured on simulated
    # pool frames against the true plate: median disparity error -0.10 px at 8, -0.02 px
    # at 2 (noise 0.30 -> 0.36 px, which the fusion averages; a bias it cannot).
    p1_per_pixel: int = 2
    p2_per_pixel: int = 32
    base_sigma_disparity_px: float = 0.15
    min_confidence: float = 0.25
    max_sigma_depth_m: float = 0.008  # pixels whose depth is worse than this are not fused

    def matcher(self) -> cv2.StereoSGBM:
        channels = 1
        return cv2.StereoSGBM.create(
            minDisparity=self.min_disparity, numDisparities=self.num_disparities, blockSize=self.block_size,
            P1=self.p1_per_pixel * channels * self.block_size ** 2,
            P2=self.p2_per_pixel * channels * self.block_size ** 2,
            disp12MaxDiff=self.lr_max_diff, uniquenessRatio=self.uniqueness_ratio,
            speckleWindowSize=self.speckle_window, speckleRange=self.speckle_range,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)

    def max_depth_m(self, focal_px: float, baseline_m: float) -> float:
        """Range at which a fully confident pixel's sigma reaches ``max_sigma_depth_m``."""
        return float(np.sqrt(self.max_sigma_depth_m * focal_px * baseline_m / self.base_sigma_disparity_px))


@dataclass
class DepthMap:
    """Depth (m, 0 where invalid) in the rectified left camera, its sigma and confidence."""

    depth_m: np.ndarray  # float32 (H, W)
    sigma_m: np.ndarray  # float32 (H, W), inf where invalid
    confidence: np.ndarray  # float32 (H, W) in [0, 1]
    disparity_px: np.ndarray  # float32 (H, W), NaN where invalid

    @property
    def valid(self) -> np.ndarray:
        return self.depth_m > 0


class DenseStereo:
    """Reusable matcher for one rectified geometry (focal length f px, baseline B m)."""

    def __init__(self, focal_px: float, baseline_m: float, params: DepthParams | None = None) -> None:
        if not focal_px > 0 or not baseline_m > 0:
            raise ValueError(f"focal length {focal_px} px and baseline {baseline_m} m must be positive")
        self.focal_px, self.baseline_m = float(focal_px), float(baseline_m)
        self.params = params or DepthParams()
        self._sgbm = self.params.matcher()

    def compute(self, left_rectified: np.ndarray, right_rectified: np.ndarray) -> DepthMap:
        p = self.params
        gl = left_rectified if left_rectified.ndim == 2 else cv2.cvtColor(left_rectified, cv2.COLOR_BGR2GRAY)
        gr = right_rectified if right_rectified.ndim == 2 else cv2.cvtColor(right_rectified, cv2.COLOR_BGR2GRAY)
        raw = self._sgbm.compute(gl, gr)  # int16, disparity x 16, < min_disparity*16 where invalid
        disparity = raw.astype(np.float32) / 16.0
        valid = raw > (p.min_disparity * 16)
        # the matcher's left border (num_disparities columns) cannot be matched
        valid[:, : p.min_disparity + p.num_disparities] = False
        confidence = self._confidence(gl, disparity, valid)
        valid &= confidence >= p.min_confidence
        fb = self.focal_px * self.baseline_m
        depth = np.zeros_like(disparity)
        depth[valid] = fb / disparity[valid]
        sigma_d = p.base_sigma_disparity_px / np.maximum(confidence, 1e-3)
        sigma = np.full_like(disparity, np.inf)
        sigma[valid] = depth[valid] ** 2 / fb * sigma_d[valid]
        keep = valid & (sigma <= p.max_sigma_depth_m)
        depth[~keep] = 0.0
        sigma[~keep] = np.inf
        disparity[~valid] = np.nan
        return DepthMap(depth, sigma.astype(np.float32), confidence, disparity)

    @staticmethod
    def _confidence(gray: np.ndarray, disparity: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Texture x local disparity agreement, each in [0, 1].

        Texture: the local mean gradient magnitude against 8 grey levels per pixel
        (where matching cost curves are sharp). Agreement: the 5 x 5 standard
        deviation of valid disparities (a pixel on a smooth surface agrees with
        its neighbours within a fraction of a pixel; at depth edges and on
        mismatches it does not).
        """
        g = gray.astype(np.float32)
        gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
        texture = cv2.blur(np.sqrt(gx * gx + gy * gy), (5, 5)) / 8.0
        texture = np.clip(texture, 0.0, 1.0)
        w = valid.astype(np.float32)
        d = np.where(valid, disparity, 0.0).astype(np.float32)
        n = cv2.blur(w, (5, 5))
        mean = cv2.blur(d, (5, 5)) / np.maximum(n, 1e-6)
        mean_sq = cv2.blur(d * d, (5, 5)) / np.maximum(n, 1e-6)
        std = np.sqrt(np.maximum(mean_sq - mean * mean, 0.0))
        agreement = np.clip(1.0 - std / 1.5, 0.0, 1.0) * np.clip(n * 25.0 / 12.0, 0.0, 1.0)
        return (texture * agreement).astype(np.float32)


def fit_disparity_plane(disparity: np.ndarray, mask: np.ndarray, min_pixels: int = 40,
                        max_rms_px: float = 0.5) -> np.ndarray | None:
    """(a, b, c) of d = a u + b v + c over the valid disparities in ``mask``; None when too few or not planar.

    A plane in space is a plane in (u, v, d) for a rectified pair, so the fit is
    linear; one pass drops pixels beyond 3 x the first fit's rms (a neighbour's rim).
    """
    v, u = np.nonzero(mask & np.isfinite(disparity))
    if len(u) < min_pixels:
        return None
    A = np.stack([u, v, np.ones(len(u))], axis=1).astype(float)
    d = disparity[v, u].astype(float)
    coef = np.linalg.lstsq(A, d, rcond=None)[0]
    res = d - A @ coef
    keep = np.abs(res) <= 3 * max(float(np.sqrt(np.mean(res ** 2))), 0.05)
    if keep.sum() < min_pixels:
        return None
    coef = np.linalg.lstsq(A[keep], d[keep], rcond=None)[0]
    rms = float(np.sqrt(np.mean((d[keep] - A[keep] @ coef) ** 2)))
    return coef if rms <= max_rms_px else None


def fill_parallel_plane(dm: DepthMap, patch: np.ndarray, surround_plane: np.ndarray, centre_uv: tuple[float, float],
                        centre_disparity_px: float, focal_px: float, baseline_m: float,
                        sigma_disparity_px: float) -> int:
    """Fill an untextured patch (a cylinder's plain top) with the plane parallel to its surroundings
    through one measured point; returns the number of pixels filled.

    SGBM finds no disparity inside a uniform face, and the fused surface then sags
    to whatever its rim gives. Planes parallel to a plane n.X = h have disparities
    d = fB (n . ray) / h, i.e. the surroundings' (a, b, c) scaled by h_plate / h_patch;
    the scale comes from the patch's own disparity at ``centre_uv`` (measured by the
    caller, e.g. by correlating the whole face with its rim across the pair).
    """
    u0, v0 = centre_uv
    a, b, c = (float(x) for x in surround_plane)
    at_centre = a * u0 + b * v0 + c
    if not (at_centre > 0 and centre_disparity_px > 0):
        return 0
    scale = centre_disparity_px / at_centre
    v, u = np.nonzero(patch)
    d = scale * (a * u + b * v + c)
    ok = d > 0
    v, u, d = v[ok], u[ok], d[ok].astype(np.float32)
    fb = focal_px * baseline_m
    z = fb / d
    dm.disparity_px[v, u] = d
    dm.depth_m[v, u] = z
    dm.sigma_m[v, u] = z * z / fb * sigma_disparity_px
    dm.confidence[v, u] = 1.0
    return int(len(u))
