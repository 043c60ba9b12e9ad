"""Dense depth for one rectified stereo pair, with a per-pixel confidence and depth sigma.

Semi-global matching (OpenCV StereoSGBM, Hirschmueller 2008) on the rectified
pair; SGBM's own left-right check (``disp12MaxDiff``: a pixel whose disparity
the right-to-left pass does not confirm within 1 px is dropped), its uniqueness
test and its speckle filter (small disconnected disparity blobs are dropped).
Depth z = f B / d; first-order propagation gives sigma_z = z^2 / (f B) * sigma_d,
with sigma_d per pixel from the confidence: a textured pixel whose disparity
agrees with its neighbours has sigma_d near ``base_sigma_disparity_px``.

The disparity search window comes from the scene (``DepthParams.scene_window``):
a quarter-resolution match over a wide range (a few per cent of the full match's
cost) gives each band of image rows the 1st-99th percentile of its disparities,
widened by a margin; each band is then matched over its own window only. A camera
tilted toward the floor sees far floor at the top of the image and near floor at
the bottom: one window for both would cost the sum of the two ranges on every row.
A pixel whose true disparity lies outside the searched window is not merely lost:
SGBM gives it a wrong disparity inside the window, which the fusion takes for surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class DepthParams:
    """Matcher settings (VGA defaults; the disparity window from the scene, see the module docstring)."""

    # the fixed window: searched when ``scene_window`` is off, and where the scene gives no window
    # (the quarter-resolution probe found too few disparities: blank water, a black frame)
    num_disparities: int = 64  # multiple of 16: disparities min .. min + 64 are searched
    min_disparity: int = 16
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
    # --- the window from the scene
    scene_window: bool = True
    window_bands: int = 4  # bands of image rows, each matched over its own window
    probe_scale: float = 0.25  # the probe match's image scale
    probe_max_disparity_fraction: float = 1 / 3  # the probe searches 0 .. this x the image width
    window_percentiles: tuple[float, float] = (1.0, 99.0)  # of a band's probe disparities
    # px each side: the probe's resolution (4 px a probe pixel at quarter scale) and the
    # surfaces its left border hides (it cannot match the first 1/3 of the width)
    window_margin_px: float = 8.0
    band_overlap_px: int = 16  # rows matched above and below a band (SGBM's aggregation context)
    min_probe_fraction: float = 0.02  # of a band's probe pixels with a disparity, for its own window

    def __post_init__(self) -> None:
        if self.num_disparities <= 0 or self.num_disparities % 16:
            raise ValueError(f"num_disparities must be a positive multiple of 16, got {self.num_disparities}")
        if self.window_bands < 1 or not 0 < self.probe_scale <= 1:
            raise ValueError(f"window_bands {self.window_bands} must be >= 1 and probe_scale "
                             f"{self.probe_scale} in (0, 1]")

    def matcher(self, min_disparity: int | None = None, num_disparities: int | None = None,
                speckle_window: int | None = None) -> cv2.StereoSGBM:
        """The SGBM matcher of these settings; the window and speckle size may be overridden (the probe)."""
        channels = 1
        return cv2.StereoSGBM.create(
            minDisparity=self.min_disparity if min_disparity is None else min_disparity,
            numDisparities=self.num_disparities if num_disparities is None else num_disparities,
            blockSize=self.block_size,
            P1=self.p1_per_pixel * channels * self.block_size ** 2,
            P2=self.p2_per_pixel * channels * self.block_size ** 2,
            disp12MaxDiff=self.lr_max_diff, uniquenessRatio=self.uniqueness_ratio,
            speckleWindowSize=self.speckle_window if speckle_window is None else speckle_window,
            speckleRange=self.speckle_range, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)

    def max_depth_m(self, focal_px: float, baseline_m: float) -> float:
        """Range at which a fully confident pixel's sigma reaches ``max_sigma_depth_m``."""
        return float(np.sqrt(self.max_sigma_depth_m * focal_px * baseline_m / self.base_sigma_disparity_px))


@dataclass(frozen=True)
class BandWindow:
    """Rows ``row0 .. row1 - 1`` matched over disparities ``min_disparity .. min_disparity + num_disparities``
    (num 0: the band is not matched, everything in it is beyond the usable range)."""

    row0: int
    row1: int
    min_disparity: int
    num_disparities: int

    @property
    def max_disparity(self) -> int:
        return self.min_disparity + self.num_disparities


def window_for_disparities(disparities_px: np.ndarray, image_width: int, *, floor_px: float = 0.0,
                           percentiles: tuple[float, float] = (1.0, 99.0), margin_px: float = 8.0
                           ) -> tuple[int, int]:
    """(min_disparity, num_disparities) covering the given disparities' percentiles plus a margin.

    ``floor_px``: the least disparity worth a match (f B / the farthest depth that is fused);
    the window starts no lower than ``floor_px - margin_px``, and is (0, 0) when even the
    upper percentile is below that (nothing in view is near enough). num_disparities is the
    next multiple of 16 (SGBM's unit), the slack shared on both sides; the window ends
    before the image's width (a window as wide as the image leaves no column to match).
    """
    d = np.asarray(disparities_px, float)
    d = d[np.isfinite(d)]
    if not d.size:
        raise ValueError("no disparities to choose a window from")
    lo_p, hi_p = np.percentile(d, percentiles)
    hi = float(hi_p) + margin_px
    bottom = max(float(floor_px) - margin_px, 0.0)
    if hi < bottom:
        return 0, 0
    lo = max(float(lo_p) - margin_px, bottom)
    num = int(np.ceil(max(hi - lo, 1.0) / 16.0)) * 16
    low = int(np.floor(max(lo - (num - (hi - lo)) / 2.0, bottom)))  # the slack both sides, none below the floor
    max_window = (int(image_width) - 1) // 16 * 16  # at least one column left to match
    if max_window < 16:
        raise ValueError(f"image width {image_width} px is too narrow for a 16 px disparity window")
    num = min(num, max_window)
    low = min(low, int(image_width) - 1 - num)
    return low, num


def probe_disparities(left_gray: np.ndarray, right_gray: np.ndarray, params: DepthParams) -> np.ndarray:
    """A coarse disparity map (full-resolution pixels, NaN where none) of the pair at ``params.probe_scale``,
    searched from 0 to ``probe_max_disparity_fraction`` of the width; shape of the probe image.

    Cost: the scale squared times the search range, plus the per-pixel work; at quarter scale
    over a third of the VGA width (64 probe px) 3-4 ms CPU, a tenth of a 64 px full match.
    """
    s = params.probe_scale
    h, w = left_gray.shape[:2]
    size = (max(int(round(w * s)), 32), max(int(round(h * s)), 8))
    small_l = cv2.resize(left_gray, size, interpolation=cv2.INTER_AREA)
    small_r = cv2.resize(right_gray, size, interpolation=cv2.INTER_AREA)
    num = int(np.ceil(params.probe_max_disparity_fraction * size[0] / 16.0)) * 16
    num = max(16, min(num, (size[0] - 1) // 16 * 16))
    probe = params.matcher(0, num, max(int(params.speckle_window * s * s), 4))
    raw = probe.compute(small_l, small_r)
    found = raw > 0
    found[:, :num] = False  # the probe's own left border
    disparity = raw.astype(np.float32) / 16.0
    # the full match's confidence test: plain surfaces (a blank floor) give the probe wrong
    # disparities, which would widen the window for nothing
    found &= DenseStereo._confidence(small_l, disparity, found) >= params.min_confidence
    return np.where(found, disparity * (w / size[0]), np.nan).astype(np.float32)


def scene_windows(probe: np.ndarray, image_size: tuple[int, int], params: DepthParams,
                  floor_px: float) -> list[BandWindow]:
    """The bands of rows and their windows from a probe map (:func:`probe_disparities`).

    A band whose probe found fewer than ``min_probe_fraction`` of its pixels takes the whole
    image's window, and the image with too few takes the fixed window of ``params``. Adjacent
    bands with one window are merged (one match).
    """
    w, h = image_size
    ph = probe.shape[0]
    edges = np.linspace(0, h, params.window_bands + 1).round().astype(int)
    found = np.isfinite(probe)
    need = max(params.min_probe_fraction * probe.size, 8)
    if found.sum() >= need:
        whole = window_for_disparities(probe[found], w, floor_px=floor_px, percentiles=params.window_percentiles,
                                       margin_px=params.window_margin_px)
    else:
        whole = (params.min_disparity, params.num_disparities)
    bands: list[BandWindow] = []
    for r0, r1 in zip(edges[:-1], edges[1:]):
        if r1 <= r0:
            continue
        p0, p1 = int(np.floor(r0 * ph / h)), max(int(np.ceil(r1 * ph / h)), int(np.floor(r0 * ph / h)) + 1)
        part = probe[p0:p1]
        ok = np.isfinite(part)
        if ok.sum() >= max(params.min_probe_fraction * part.size, 8):
            window = window_for_disparities(part[ok], w, floor_px=floor_px, percentiles=params.window_percentiles,
                                            margin_px=params.window_margin_px)
        else:
            window = whole
        if bands and (bands[-1].min_disparity, bands[-1].num_disparities) == window:
            bands[-1] = BandWindow(bands[-1].row0, int(r1), *window)
        else:
            bands.append(BandWindow(int(r0), int(r1), *window))
    return bands


@dataclass
class DepthMap:
    """Depth (m, 0 where invalid) in the rectified left camera, its sigma and confidence."""

    depth_m: np.ndarray  # float32 (H, W)
    sigma_m: np.ndarray  # float32 (H, W), inf where invalid
    confidence: np.ndarray  # float32 (H, W) in [0, 1]
    disparity_px: np.ndarray  # float32 (H, W), NaN where invalid
    windows: tuple[BandWindow, ...] = ()  # the rows' disparity windows searched

    @property
    def valid(self) -> np.ndarray:
        return self.depth_m > 0

    @property
    def border_px(self) -> int:
        """The widest left border without disparity (SGBM matches no column before its window's end)."""
        return max((b.max_disparity for b in self.windows), default=0)

    @property
    def searched_disparities_per_row(self) -> float:
        """The windows' width averaged over the rows: the match's cost is in proportion to it."""
        rows = sum(b.row1 - b.row0 for b in self.windows)
        return sum((b.row1 - b.row0) * b.num_disparities for b in self.windows) / rows if rows else 0.0


class DenseStereo:
    """Reusable matcher for one rectified geometry (focal length f px, baseline B m)."""

    def __init__(self, focal_px: float, baseline_m: float, params: DepthParams | None = None) -> None:
        if not focal_px > 0 or not baseline_m > 0:
            raise ValueError(f"focal length {focal_px} px and baseline {baseline_m} m must be positive")
        self.focal_px, self.baseline_m = float(focal_px), float(baseline_m)
        self.params = params or DepthParams()
        self._sgbm = self.params.matcher()
        fb = self.focal_px * self.baseline_m
        # the least disparity a fused pixel can have: f B over the farthest depth whose sigma passes
        self.floor_px = fb / self.params.max_depth_m(self.focal_px, self.baseline_m)

    def windows(self, left_gray: np.ndarray, right_gray: np.ndarray) -> list[BandWindow]:
        """The bands' windows for this pair: from the scene, or the fixed window on every row."""
        h, w = left_gray.shape[:2]
        p = self.params
        if not p.scene_window:
            return [BandWindow(0, h, p.min_disparity, p.num_disparities)]
        return scene_windows(probe_disparities(left_gray, right_gray, p), (w, h), p, self.floor_px)

    def compute(self, left_rectified: np.ndarray, right_rectified: np.ndarray,
                windows: list[BandWindow] | None = None) -> DepthMap:
        """Depth of the pair; ``windows`` (from :meth:`windows`) to match over given windows."""
        p = self.params
        gl = left_rectified if left_rectified.ndim == 2 else cv2.cvtColor(left_rectified, cv2.COLOR_BGR2GRAY)
        gr = right_rectified if right_rectified.ndim == 2 else cv2.cvtColor(right_rectified, cv2.COLOR_BGR2GRAY)
        h, w = gl.shape
        bands = self.windows(gl, gr) if windows is None else list(windows)
        raw = np.full((h, w), -16, np.int16)  # disparity x 16; below the band's window where invalid
        valid = np.zeros((h, w), bool)
        for band in bands:
            if band.num_disparities <= 0:
                continue
            a0, a1 = max(band.row0 - p.band_overlap_px, 0), min(band.row1 + p.band_overlap_px, h)
            self._sgbm.setMinDisparity(band.min_disparity)
            self._sgbm.setNumDisparities(band.num_disparities)
            part = self._sgbm.compute(gl[a0:a1], gr[a0:a1])[band.row0 - a0: band.row1 - a0]
            raw[band.row0:band.row1] = part
            # invalid pixels come back below min_disparity; the matcher's left border (up to the
            # window's end) cannot be matched
            valid[band.row0:band.row1] = part > band.min_disparity * 16
            valid[band.row0:band.row1, : band.max_disparity] = False
        disparity = raw.astype(np.float32) / 16.0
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
        return DepthMap(depth, sigma.astype(np.float32), confidence, disparity, tuple(bands))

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
