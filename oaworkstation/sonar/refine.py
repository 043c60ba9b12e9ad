"""Refine a sonar mark to its echo: local peak or intensity centroid in the polar image.

The polar image is (n_ranges, n_beams); bin i's centre is at (i + 0.5) *
range_resolution_m and beam k looks along bearings_deg[k] (not evenly spaced:
the Oculus table is close to uniform in sin(bearing)). A fractional beam
position converts to azimuth by interpolating the bearing table, so a
centroid is exact on the real beam geometry.

The centroid is taken over the echo's core (intensity above the local
background plus half the peak contrast) in a window of fixed metric size
around the mark, re-centred until it settles; this is what an operator's
click wants (the paper measured the target in the sonar image by hand).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oaworkstation.measures.subpixel import peak_offset_2d


@dataclass(frozen=True)
class RefinedEcho:
    """A refined sonar position with its uncertainty (from the echo's shape and contrast)."""

    range_m: float
    azimuth_deg: float
    sigma_range_m: float
    sigma_azimuth_deg: float
    peak: float  # peak intensity (image units)
    contrast: float  # peak above the local background, in units of the background's spread
    row: float  # fractional range bin
    col: float  # fractional beam


def as_float_image(image: np.ndarray) -> np.ndarray:
    """Any sonar sample type -> float32 in [0, 1] (integers by their full scale)."""
    a = np.asarray(image)
    if np.issubdtype(a.dtype, np.integer):
        return a.astype(np.float32) / float(np.iinfo(a.dtype).max)
    return a.astype(np.float32, copy=False)


def beam_to_azimuth_deg(col: np.ndarray | float, bearings_deg: np.ndarray) -> np.ndarray | float:
    """Fractional beam index -> azimuth (degrees) on the sonar's own bearing table (a scalar for a scalar)."""
    b = np.asarray(bearings_deg, dtype=float)
    return np.interp(col, np.arange(len(b)), b)


def azimuth_to_beam(azimuth_deg: np.ndarray | float, bearings_deg: np.ndarray) -> np.ndarray | float:
    b = np.asarray(bearings_deg, dtype=float)
    return np.interp(azimuth_deg, b, np.arange(len(b)))


def range_to_row(range_m, range_resolution_m: float):
    return np.asarray(range_m, dtype=float) / range_resolution_m - 0.5


def row_to_range(row, range_resolution_m: float):
    return (np.asarray(row, dtype=float) + 0.5) * range_resolution_m


def _window(center_row: float, center_col: float, range_m: float, bearings_deg: np.ndarray,
            range_resolution_m: float, shape: tuple[int, int], window_m: float) -> tuple[slice, slice]:
    half_rows = max(2, int(np.ceil(window_m / 2 / range_resolution_m)))
    half_az = np.degrees(np.arctan2(window_m / 2, max(range_m, 0.05)))
    az = float(beam_to_azimuth_deg(center_col, bearings_deg))
    c0 = float(azimuth_to_beam(az - half_az, bearings_deg))
    c1 = float(azimuth_to_beam(az + half_az, bearings_deg))
    half_cols = max(2, int(np.ceil(max(center_col - c0, c1 - center_col))))
    r0, r1 = int(round(center_row)) - half_rows, int(round(center_row)) + half_rows + 1
    q0, q1 = int(round(center_col)) - half_cols, int(round(center_col)) + half_cols + 1
    return slice(max(r0, 0), min(r1, shape[0])), slice(max(q0, 0), min(q1, shape[1]))


def refine_echo(image: np.ndarray, bearings_deg: np.ndarray, range_resolution_m: float, range_m: float,
                azimuth_deg: float, *, window_m: float = 0.10, method: str = "centroid",
                iterations: int = 4) -> RefinedEcho:
    """Move a (range, azimuth) mark to the echo it sits on.

    method "peak": the brightest sample of the smoothed window (sub-bin by a
    parabola through its neighbours); "centroid": the intensity centroid of the
    echo core. Raises ValueError when the mark lies outside the image or there
    is no echo above the background around it.
    """
    if method not in ("centroid", "peak"):
        raise ValueError(f"method must be 'centroid' or 'peak', got {method!r}")
    img = as_float_image(image)
    if img.ndim != 2 or img.shape[1] != len(bearings_deg):
        raise ValueError(f"image shape {img.shape} does not match {len(bearings_deg)} bearings")
    b = np.asarray(bearings_deg, dtype=float)
    if not (b[0] <= azimuth_deg <= b[-1]):
        raise ValueError(f"azimuth {azimuth_deg:.2f} deg is outside the fan ({b[0]:.1f}..{b[-1]:.1f} deg)")
    row = float(range_to_row(range_m, range_resolution_m))
    if not (0 <= row <= img.shape[0] - 1):
        raise ValueError(f"range {range_m:.3f} m is outside the image (0..{img.shape[0] * range_resolution_m:.3f} m)")
    col = float(azimuth_to_beam(azimuth_deg, b))
    import scipy.ndimage as ndi

    for _ in range(max(1, iterations)):
        rng_now = float(row_to_range(row, range_resolution_m))
        rs, cs = _window(row, col, rng_now, b, range_resolution_m, img.shape, window_m)
        win = img[rs, cs].astype(np.float64)
        if win.shape[0] < 3 or win.shape[1] < 3:
            raise ValueError("the mark is too close to the image edge to refine")
        smooth = ndi.uniform_filter(win, size=3, mode="nearest")
        # background: around the window, out to twice its size (the echo fills the window)
        rs2, cs2 = _window(row, col, rng_now, b, range_resolution_m, img.shape, 2.0 * window_m)
        outer = img[rs2, cs2].astype(np.float64)
        inside = np.zeros(outer.shape, bool)
        inside[rs.start - rs2.start:rs.stop - rs2.start, cs.start - cs2.start:cs.stop - cs2.start] = True
        border = outer[~inside] if (~inside).any() else np.concatenate([win[0], win[-1]])
        bg = float(np.median(border))
        spread = float(1.4826 * np.median(np.abs(border - bg))) + 1e-6
        pk = np.unravel_index(int(np.argmax(smooth)), smooth.shape)
        peak = float(smooth[pk])
        if peak - bg <= 3.0 * spread:
            raise ValueError(f"no echo above the background near {range_m:.3f} m, {azimuth_deg:.2f} deg")
        if method == "peak":
            dcol, drow = peak_offset_2d(smooth, int(pk[1]), int(pk[0]))
            new_row, new_col = rs.start + float(pk[0]) + drow, cs.start + float(pk[1]) + dcol
            w_sum, var_r, var_c = 1.0, 0.25, 0.25
        else:
            level = bg + 0.5 * (peak - bg)
            w = np.clip(win - level, 0.0, None)
            # keep only the connected core holding the peak (not a neighbouring echo)
            lab, _ = ndi.label(ndi.uniform_filter(win, size=3, mode="nearest") > level)
            core = lab == lab[pk] if lab[pk] > 0 else np.ones_like(lab, bool)
            w = np.where(core, w, 0.0)
            w_sum = float(w.sum())
            if w_sum <= 0:
                raise ValueError(f"no echo core near {range_m:.3f} m, {azimuth_deg:.2f} deg")
            rr, cc = np.mgrid[0:win.shape[0], 0:win.shape[1]]
            cr, ccol = float((w * rr).sum() / w_sum), float((w * cc).sum() / w_sum)
            var_r = float((w * (rr - cr) ** 2).sum() / w_sum)
            var_c = float((w * (cc - ccol) ** 2).sum() / w_sum)
            new_row, new_col = rs.start + cr, cs.start + ccol
        moved = abs(new_row - row) + abs(new_col - col)
        row, col = new_row, new_col
        if moved < 0.05:
            break
    rng_out = float(row_to_range(row, range_resolution_m))
    az_out = float(beam_to_azimuth_deg(col, b))
    # uncertainty: the core's spread over the effective number of independent samples,
    # floored by a quarter of a resolution cell
    n_eff = max(1.0, float((np.clip(win - bg, 0, None) > 0.5 * (peak - bg)).sum()) / 4.0)
    beam_step = float(np.mean(np.diff(b)))
    snr = (peak - bg) / spread
    sigma_r = max(0.25 * range_resolution_m, np.sqrt(var_r / n_eff) * range_resolution_m * (1 + 3 / snr))
    sigma_a = max(0.25 * beam_step, np.sqrt(var_c / n_eff) * beam_step * (1 + 3 / snr))
    return RefinedEcho(rng_out, az_out, float(sigma_r), float(sigma_a), peak, float(snr), row, col)


def sonar_mark_from_fan_pixel(mapper, u: float, v: float, image: np.ndarray, *, target: int, frame: int,
                              refine: bool = True, method: str = "centroid", window_m: float = 0.10,
                              stamp_ns: int | None = None):
    """A clicked sonar mark: fan pixel -> (range, azimuth) exactly through the fan mapping
    (``sonar.fan.FanMapper``), then refined to the echo under it.

    The mark keeps the click (fan pixel and its polar position) and the refined
    position with its uncertainty; without an echo the refinement is left out.
    """
    from oaworkstation.measures.marks import Mark, MarksError

    if not bool(mapper.contains(u, v)):
        raise MarksError(f"fan pixel ({u:.1f}, {v:.1f}) lies outside the sonar fan")
    rng, az = mapper.pixel_to_polar(u, v)
    rng, az = float(rng), float(az)
    refined = sigma = None
    if refine:
        try:
            r = refine_echo(image, mapper.bearings_deg, mapper.range_resolution_m, rng, az, window_m=window_m,
                            method=method)
            refined, sigma = (r.range_m, r.azimuth_deg), (r.sigma_range_m, r.sigma_azimuth_deg)
        except ValueError:
            pass
    return Mark(target=int(target), frame=int(frame), sensor="sonar", position=(rng, az), source="clicked",
                refined=refined, sigma=sigma, fan_pixel=(float(u), float(v)), stamp_ns=stamp_ns)
