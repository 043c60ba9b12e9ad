"""Automatic candidates for the cylinder echoes in a sonar ping (the paper's manual step).

A 90 mm aluminium cylinder gives a compact, strong echo about its diameter
across, with a shadow behind it. In the polar image its size in beams changes
with range, so candidates are found on a metric Cartesian resampling of the
fan (constant blob size) with a disk-minus-ring matched filter normalised by
the local spread, then kept by the metric size and roundness of the blob
under each peak (the tank walls and the plate's edge are long, thin lines).
Each candidate is then refined in the polar image (sonar/refine.py) so its
(range, azimuth) is measured on the real beam geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oaworkstation.measures.marks import CANDIDATE_TARGET_BASE, Mark
from oaworkstation.sonar.refine import as_float_image, refine_echo

CYLINDER_DIAMETER_M = 0.090


@dataclass(frozen=True)
class EchoCandidate:
    """A target-like echo: refined (range, azimuth), uncertainty, and how target-like it is."""

    range_m: float
    azimuth_deg: float
    sigma_range_m: float
    sigma_azimuth_deg: float
    score: float  # 0..1: contrast and shape
    contrast: float  # peak above background in background spreads
    size_m: float  # equivalent diameter of the blob in the fan plane
    elongation: float  # major / minor axis

    @property
    def fan_xy(self) -> tuple[float, float]:
        a = np.radians(self.azimuth_deg)
        return (self.range_m * np.sin(a), self.range_m * np.cos(a))


@dataclass
class _CartesianGrid:
    """Metric fan grid (x right, y forward) and its polar sampling maps for cv2.remap."""

    pixel_m: float
    x0: float
    map_col: np.ndarray
    map_row: np.ndarray
    inside: np.ndarray


_GRID_CACHE: dict[tuple, _CartesianGrid] = {}


def _grid(n_ranges: int, bearings_deg: np.ndarray, range_resolution_m: float, pixel_m: float) -> _CartesianGrid:
    key = (n_ranges, len(bearings_deg), float(bearings_deg[0]), float(bearings_deg[-1]),
           round(float(np.sum(bearings_deg)), 6), float(range_resolution_m), float(pixel_m))
    g = _GRID_CACHE.get(key)
    if g is not None:
        return g
    rmax = n_ranges * range_resolution_m
    half = np.radians(float(np.max(np.abs(bearings_deg))))
    x_half = rmax * np.sin(half)
    nx = int(np.ceil(2 * x_half / pixel_m))
    ny = int(np.ceil(rmax / pixel_m))
    xs = -x_half + (np.arange(nx) + 0.5) * pixel_m
    ys = (np.arange(ny) + 0.5) * pixel_m
    xg, yg = np.meshgrid(xs, ys)
    r = np.hypot(xg, yg)
    az: np.ndarray = np.degrees(np.arctan2(xg, yg))
    col = np.interp(az, bearings_deg, np.arange(len(bearings_deg)), left=-1, right=-1)
    row = r / range_resolution_m - 0.5
    inside = (col >= 0) & (row >= 0) & (row <= n_ranges - 1)
    g = _CartesianGrid(pixel_m, -x_half, col.astype(np.float32), row.astype(np.float32), inside)
    if len(_GRID_CACHE) > 16:
        _GRID_CACHE.clear()
    _GRID_CACHE[key] = g
    return g


def _disk_kernel(radius_px: float, inner_px: float = 0.0) -> np.ndarray:
    n = int(np.ceil(radius_px))
    yy, xx = np.mgrid[-n:n + 1, -n:n + 1]
    r = np.hypot(xx, yy)
    k = ((r <= radius_px) & (r >= inner_px)).astype(np.float32)
    return k / k.sum()


def detect_cylinder_echoes(image: np.ndarray, bearings_deg: np.ndarray, range_resolution_m: float, *,
                           diameter_m: float = CYLINDER_DIAMETER_M, min_contrast: float = 3.0,
                           max_candidates: int = 12, min_range_m: float = 0.2,
                           pixel_m: float | None = None) -> list[EchoCandidate]:
    """Cylinder-like echoes in one polar image, best first.

    Matched filter on the metric fan: mean over the target's central disk minus the
    mean of the ring around it, over the ring's spread; local maxima above
    ``min_contrast`` are kept if the bright blob under them has the target's
    size and is round (walls and the plate edge are long lines).
    """
    import cv2
    import scipy.ndimage as ndi

    img = as_float_image(image)
    b = np.asarray(bearings_deg, dtype=float)
    if img.ndim != 2 or img.shape[1] != len(b):
        raise ValueError(f"image shape {img.shape} does not match {len(b)} bearings")
    px = pixel_m or max(range_resolution_m, diameter_m / 20.0)
    g = _grid(img.shape[0], b, range_resolution_m, px)
    cart = cv2.remap(img, g.map_col, g.map_row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    cart = np.where(g.inside, cart, 0.0).astype(np.float32)
    rad = 0.5 * diameter_m / px
    m_in = cv2.filter2D(cart, -1, _disk_kernel(0.5 * rad), borderType=cv2.BORDER_CONSTANT)
    ring = _disk_kernel(2.0 * rad, 1.2 * rad)
    m_ring = cv2.filter2D(cart, -1, ring, borderType=cv2.BORDER_CONSTANT)
    sq_ring = cv2.filter2D(cart * cart, -1, ring, borderType=cv2.BORDER_CONSTANT)
    s_ring = np.sqrt(np.clip(sq_ring - m_ring * m_ring, 0, None))
    floor = float(np.percentile(s_ring[g.inside], 50)) if g.inside.any() else 1e-3
    response = (m_in - m_ring) / (s_ring + 0.5 * floor + 1e-6)
    response[~g.inside] = 0
    peaks = (response == ndi.maximum_filter(response, size=int(2 * rad) | 1)) & (response > min_contrast)
    ys, xs = np.nonzero(peaks)
    order = np.argsort(-response[ys, xs])
    area_px = np.pi * rad * rad
    half = int(np.ceil(2.5 * rad))
    found: list[tuple[float, float, float, float, float]] = []  # (response, range, azimuth, size, elongation)
    for y, x in zip(ys[order], xs[order]):
        if len(found) >= 3 * max_candidates:
            break
        y0, y1, x0, x1 = max(y - half, 0), y + half + 1, max(x - half, 0), x + half + 1
        win = cart[y0:y1, x0:x1]
        level = 0.5 * (float(m_in[y, x]) + float(m_ring[y, x]))
        lab, _ = ndi.label(cv2.GaussianBlur(win, (0, 0), 0.6) > level)
        k = lab[y - y0, x - x0]
        if k == 0:
            continue
        sub = lab == k
        npx = int(sub.sum())
        if npx < 0.15 * area_px or npx > 2.5 * area_px:
            continue
        touches = sub[0].any() or sub[-1].any() or sub[:, 0].any() or sub[:, -1].any()
        yy, xx = np.nonzero(sub)
        cov = np.cov(np.stack([xx, yy]).astype(float)) if npx > 2 else np.eye(2)
        ev = np.sort(np.linalg.eigvalsh(cov + 1e-9 * np.eye(2)))
        elong = float(np.sqrt(ev[1] / max(ev[0], 1e-9)))
        if elong > 2.5 or touches:
            continue
        x_m = g.x0 + (x + 0.5) * px
        y_m = (y + 0.5) * px
        r_m = float(np.hypot(x_m, y_m))
        if r_m < min_range_m:
            continue
        found.append((float(response[y, x]), r_m, float(np.degrees(np.arctan2(x_m, y_m))),
                      2 * np.sqrt(npx / np.pi) * px, elong))
    out: list[EchoCandidate] = []
    for resp, r_m, az, size, elong in found:
        try:
            ref = refine_echo(img, b, range_resolution_m, r_m, az, window_m=1.2 * diameter_m)
        except ValueError:
            continue
        if any(np.hypot(*(np.subtract(c.fan_xy, _fan(ref.range_m, ref.azimuth_deg)))) < 0.6 * diameter_m
               for c in out):
            continue
        contrast_score = 1.0 - np.exp(-resp / (2 * min_contrast))
        shape_score = float(np.exp(-abs(np.log(max(size, 1e-3) / diameter_m))) / max(1.0, elong / 1.5))
        score = float(np.clip(contrast_score * shape_score, 0, 1))
        out.append(EchoCandidate(ref.range_m, ref.azimuth_deg, ref.sigma_range_m, ref.sigma_azimuth_deg,
                                 score, resp, float(size), float(elong)))
    out.sort(key=lambda c: -c.score)
    return out[:max_candidates]


def _fan(range_m: float, azimuth_deg: float) -> tuple[float, float]:
    a = np.radians(azimuth_deg)
    return (range_m * np.sin(a), range_m * np.cos(a))


def echo_marks(echoes: list[EchoCandidate], *, frame: int, stamp_ns: int | None = None,
               targets: list[int] | None = None) -> list[Mark]:
    """Detected echoes as sonar marks: with the given target ids, else numbered as candidates."""
    marks = []
    for i, c in enumerate(echoes):
        target = targets[i] if targets is not None else CANDIDATE_TARGET_BASE + i
        marks.append(Mark(target=int(target), frame=max(int(frame), 0), sensor="sonar",
                          position=(c.range_m, c.azimuth_deg), source="detected", refined=(c.range_m, c.azimuth_deg),
                          sigma=(max(c.sigma_range_m, 1e-4), max(c.sigma_azimuth_deg, 1e-3)),
                          score=float(np.clip(c.score, 0.0, 1.0)), stamp_ns=stamp_ns))
    return marks
