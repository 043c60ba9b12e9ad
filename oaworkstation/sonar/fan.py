"""Fan image: the polar sonar image (n_ranges, n_beams) drawn in Cartesian pixels.

Beams are not evenly spaced, so the azimuth -> beam index mapping comes from the
ping's bearing table (linear interpolation between table entries). Range bin i is
centred at (i + 0.5) * range_resolution (the project's convention). The remap
tables are built once per geometry (bearings, n_ranges, resolution, output size)
and converted to OpenCV's fixed-point form; :meth:`FanMapper.render` is then one
``cv2.remap`` plus a colour lookup.

Pixel frame: u to the right, v down, pixel centres at integer coordinates (OpenCV);
the sonar sits at the bottom centre, boresight (+Y of frame S) points up and
positive azimuth (towards +X) is to the right. The map between pixels and
(range, azimuth) is exact both ways (:meth:`pixel_to_polar`, :meth:`polar_to_pixel`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import cv2
import numpy as np

from oaworkstation.sonar.colormaps import apply_colormap, colormap


@dataclass(frozen=True)
class FanPolyline:
    """A range ring or bearing line to draw: points (N, 2) in pixels (u, v), a label and where to put it."""

    kind: str  # "ring", "bearing" or "outline"
    value: float  # metres for rings, degrees for bearing lines
    points: np.ndarray
    label: str
    label_uv: tuple[float, float]


def _nice_step(span: float, target: int) -> float:
    raw = span / max(target, 1)
    mag = 10 ** np.floor(np.log10(raw))
    for m in (1, 2, 2.5, 5, 10):
        if m * mag >= raw:
            return float(m * mag)
    return float(10 * mag)


class FanMapper:
    """Polar -> Cartesian sonar image with cached fixed-point remap tables."""

    def __init__(self, bearings_deg, n_ranges: int, range_resolution_m: float, size: tuple[int, int] = (1000, 1000),
                 *, margin_px: int = 2, background: int = 0):
        self.size = (int(size[0]), int(size[1]))  # (width, height)
        if self.size[0] < 2 or self.size[1] < 2:
            raise ValueError(f"fan image size must be at least 2 x 2 pixels, got {size}")
        self.margin_px = margin_px
        self.background = background
        self.rebuilds = 0
        self._key: tuple | None = None
        self.set_geometry(bearings_deg, n_ranges, range_resolution_m)

    # geometry ------------------------------------------------------------------
    def set_geometry(self, bearings_deg, n_ranges: int, range_resolution_m: float,
                     size: tuple[int, int] | None = None) -> bool:
        """Use this geometry; rebuild the maps only if it differs. True when rebuilt."""
        b = np.asarray(bearings_deg, dtype=np.float64).ravel()
        if size is not None:
            self.size = (int(size[0]), int(size[1]))
        key = (hashlib.sha1(b.tobytes()).hexdigest(), int(n_ranges), float(range_resolution_m), self.size)
        if key == self._key:
            return False
        if b.size < 2 or np.any(np.diff(b) <= 0):
            raise ValueError("bearing table must hold at least 2 strictly increasing bearings")
        if n_ranges < 1 or not range_resolution_m > 0:
            raise ValueError(f"bad fan geometry: n_ranges {n_ranges}, range resolution {range_resolution_m}")
        self.bearings_deg = b
        self.n_ranges = int(n_ranges)
        self.range_resolution_m = float(range_resolution_m)
        self.n_beams = b.size
        self._build()
        self._key = key
        self.rebuilds += 1
        return True

    @property
    def max_range_m(self) -> float:
        """Outer edge of the last range bin."""
        return self.n_ranges * self.range_resolution_m

    @property
    def azimuth_limits_deg(self) -> tuple[float, float]:
        """The fan's angular extent: half a beam step beyond the first and last bearings."""
        b = self.bearings_deg
        return float(b[0] - 0.5 * (b[1] - b[0])), float(b[-1] + 0.5 * (b[-1] - b[-2]))

    def _build(self) -> None:
        w, h = self.size
        r_max = self.max_range_m
        a0, a1 = np.radians(self.azimuth_limits_deg)
        # bounding box of the fan in metres (x right, y forward)
        angles = np.concatenate([np.linspace(a0, a1, 721), [0.0] if a0 < 0 < a1 else []])
        xs = np.concatenate([[0.0], r_max * np.sin(angles)])
        ys = np.concatenate([[0.0], r_max * np.cos(angles)])
        x_lo, x_hi, y_lo, y_hi = xs.min(), xs.max(), ys.min(), ys.max()
        m = self.margin_px
        self.metres_per_px = max((x_hi - x_lo) / max(w - 1 - 2 * m, 1), (y_hi - y_lo) / max(h - 1 - 2 * m, 1))
        s = self.metres_per_px
        self.u0 = (w - 1) / 2.0 - (x_lo + x_hi) / (2.0 * s)  # pixel of the sonar origin
        self.v0 = (h - 1) / 2.0 + (y_lo + y_hi) / (2.0 * s)
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rng, az = self.pixel_to_polar(u, v)
        row = rng / self.range_resolution_m - 0.5
        col = np.interp(az, self.bearings_deg, np.arange(self.n_beams, dtype=np.float64))
        lo_deg, hi_deg = self.azimuth_limits_deg
        inside = (rng <= r_max) & (az >= lo_deg) & (az <= hi_deg)
        # half a bin/beam beyond the first/last centre: clamp onto the edge samples
        row = np.clip(row, 0.0, self.n_ranges - 1)
        b = self.bearings_deg
        col = np.where(az < b[0], 0.0, np.where(az > b[-1], self.n_beams - 1.0, col))
        map_x = np.where(inside, col, -10.0).astype(np.float32)
        map_y = np.where(inside, row, -10.0).astype(np.float32)
        self.mask = inside
        # remap only the fan's bounding box (a wide LF fan fills about half the rows of a square image)
        rows = np.flatnonzero(inside.any(axis=1))
        cols = np.flatnonzero(inside.any(axis=0))
        if rows.size == 0:
            rows = cols = np.array([0])
        self.box = (int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1)  # v0, v1, u0, u1
        r0, r1, c0, c1 = self.box
        self._map1, self._map2 = cv2.convertMaps(np.ascontiguousarray(map_x[r0:r1, c0:c1]),
                                                 np.ascontiguousarray(map_y[r0:r1, c0:c1]), cv2.CV_16SC2)

    # pixels <-> polar ------------------------------------------------------------
    def pixel_to_polar(self, u, v) -> tuple[np.ndarray, np.ndarray]:
        """(range_m, azimuth_deg) of pixel coordinates (vectorised, exact inverse of polar_to_pixel)."""
        x = (np.asarray(u, dtype=np.float64) - self.u0) * self.metres_per_px
        y = (self.v0 - np.asarray(v, dtype=np.float64)) * self.metres_per_px
        return np.hypot(x, y), np.degrees(np.arctan2(x, y))

    def polar_to_pixel(self, range_m, azimuth_deg) -> tuple[np.ndarray, np.ndarray]:
        """(u, v) pixel coordinates of (range, azimuth) (vectorised)."""
        r = np.asarray(range_m, dtype=np.float64)
        a = np.radians(np.asarray(azimuth_deg, dtype=np.float64))
        return self.u0 + r * np.sin(a) / self.metres_per_px, self.v0 - r * np.cos(a) / self.metres_per_px

    def pixel_to_bin(self, u, v) -> tuple[np.ndarray, np.ndarray]:
        """Fractional (range bin, beam index) under pixels; NaN outside the fan."""
        rng, az = self.pixel_to_polar(u, v)
        row = rng / self.range_resolution_m - 0.5
        col = np.interp(az, self.bearings_deg, np.arange(self.n_beams, dtype=np.float64))
        lo, hi = self.azimuth_limits_deg
        out = (rng > self.max_range_m) | (az < lo) | (az > hi)
        return np.where(out, np.nan, row), np.where(out, np.nan, col)

    def contains(self, u, v) -> np.ndarray:
        rng, az = self.pixel_to_polar(u, v)
        lo, hi = self.azimuth_limits_deg
        return (rng <= self.max_range_m) & (az >= lo) & (az <= hi)

    # images ------------------------------------------------------------------------
    @staticmethod
    def to_uint8(image: np.ndarray, vmax: float | None = None, gain: float = 1.0) -> np.ndarray:
        """Scale a polar image to uint8: by its type's full scale, or by vmax when given."""
        img = np.asarray(image)
        if img.dtype == np.uint8 and vmax is None and gain == 1.0:
            return img
        if vmax is None:
            vmax = float(np.iinfo(img.dtype).max) if np.issubdtype(img.dtype, np.integer) else 1.0
        scale = 255.0 * gain / max(float(vmax), 1e-12)
        if img.dtype not in (np.uint8, np.uint16, np.int16, np.float32):
            img = img.astype(np.float32)  # uint32 / float64: OpenCV's convertScaleAbs needs a type it knows
        return cv2.convertScaleAbs(img, alpha=scale)

    def remap(self, image: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        """The polar image (n_ranges, n_beams) in fan pixels (H, W), background outside the fan."""
        img = np.asarray(image)
        if img.shape[:2] != (self.n_ranges, self.n_beams):
            raise ValueError(f"image shape {img.shape[:2]} does not match the fan geometry "
                             f"({self.n_ranges}, {self.n_beams}); call set_geometry first")
        if img.dtype == np.uint32 or img.dtype == np.float64:
            img = img.astype(np.float32)
        return self._paste(self._remap_box(img, interpolation))

    def _remap_box(self, img: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        return cv2.remap(img, self._map1, self._map2, interpolation, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=self.background)

    def _paste(self, box_image: np.ndarray, fill=None) -> np.ndarray:
        w, h = self.size
        shape = (h, w) + box_image.shape[2:]
        bg = self.background if fill is None else fill
        out = np.zeros(shape, box_image.dtype) if np.all(np.asarray(bg) == 0) else np.full(shape, bg, box_image.dtype)
        r0, r1, c0, c1 = self.box
        out[r0:r1, c0:c1] = box_image
        return out

    def render(self, image: np.ndarray, colormap_name: str | np.ndarray | None = "oculus", *,
               vmax: float | None = None, gain: float = 1.0) -> np.ndarray:
        """RGB uint8 (H, W, 3) fan image (colormap None: uint8 (H, W) gray)."""
        img8 = self.to_uint8(image, vmax, gain)
        if img8.shape[:2] != (self.n_ranges, self.n_beams):
            raise ValueError(f"image shape {img8.shape[:2]} does not match the fan geometry "
                             f"({self.n_ranges}, {self.n_beams}); call set_geometry first")
        box = self._remap_box(img8)
        if colormap_name is None:
            return self._paste(box)
        lut = colormap(colormap_name) if isinstance(colormap_name, str) else np.asarray(colormap_name, np.uint8)
        return self._paste(apply_colormap(box, lut), fill=lut[self.background])

    def render_ping(self, ping, colormap_name: str | None = "oculus", **kw) -> np.ndarray:
        """Render a SimplePing (or anything with image, bearings_deg, range_resolution_m), adopting its geometry."""
        self.set_geometry(ping.bearings_deg, ping.image.shape[0], ping.range_resolution_m)
        return self.render(ping.image, colormap_name, **kw)

    # overlays ----------------------------------------------------------------------
    def range_rings(self, step_m: float | None = None, n_points: int = 181) -> list[FanPolyline]:
        """Arcs at multiples of step_m (auto: a round step giving about 4-6 rings) across the fan."""
        step = step_m or _nice_step(self.max_range_m, 5)
        lo, hi = self.azimuth_limits_deg
        az = np.linspace(lo, hi, n_points)
        out = []
        k = 1
        while k * step <= self.max_range_m * (1 + 1e-9):
            r = k * step
            u, v = self.polar_to_pixel(np.full_like(az, r), az)
            lu, lv = self.polar_to_pixel(r, hi)
            label = f"{r:g} m"
            out.append(FanPolyline("ring", r, np.stack([u, v], axis=1), label, (float(lu), float(lv))))
            k += 1
        return out

    def bearing_lines(self, step_deg: float = 15.0) -> list[FanPolyline]:
        """Straight lines from the origin to the outer range at multiples of step_deg inside the fan."""
        lo, hi = self.azimuth_limits_deg
        out = []
        for a in np.arange(np.ceil(lo / step_deg) * step_deg, hi + 1e-9, step_deg):
            u, v = self.polar_to_pixel(np.array([0.0, self.max_range_m]), np.array([a, a]))
            lu, lv = self.polar_to_pixel(self.max_range_m * 1.02, a)
            out.append(FanPolyline("bearing", float(a), np.stack([u, v], axis=1), f"{a:+.0f}\N{DEGREE SIGN}",
                                   (float(lu), float(lv))))
        return out

    def outline(self, n_points: int = 181) -> FanPolyline:
        """The fan's border: origin, left edge, outer arc, right edge, back to the origin."""
        lo, hi = self.azimuth_limits_deg
        az = np.linspace(lo, hi, n_points)
        u, v = self.polar_to_pixel(np.full_like(az, self.max_range_m), az)
        pts = np.concatenate([[[self.u0, self.v0]], np.stack([u, v], axis=1), [[self.u0, self.v0]]])
        return FanPolyline("outline", self.max_range_m, pts, "", (self.u0, self.v0))


__all__ = ["FanMapper", "FanPolyline", "apply_colormap", "colormap"]
