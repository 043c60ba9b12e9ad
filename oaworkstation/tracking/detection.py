"""Echo detection on every sonar ping: background normalisation, 2-D CFAR, blobs.

Works on the polar image of any imaging sonar: rows are range bins (bin i's
centre at (i + 0.5) * range_resolution_m), columns are beams looking along
``bearings_deg`` (the sonar's own, possibly non-uniform, table).

Steps, all vectorised (no Python loop over pixels):

1. Range pooling: long pings (more than ``max_rows`` bins) are averaged down in
   range by an integer factor, so the cost and the CFAR window's metric size
   stay bounded whatever the range setting.
2. Range-dependent background: the median of each row over the beams,
   smoothed along range. Dividing by it removes the receiver's TVG curve and
   the seabed's range dependence; what is left is unit-mean clutter plus echoes.
3. 2-D cell-averaging CFAR: each cell is compared with the mean of a training
   ring around it (guard cells excluded), built from two box filters. The
   threshold factor for the configured per-cell false-alarm probability is not
   taken from a textbook clutter model: real speckle is correlated across beams
   and heavier-tailed than Rayleigh (the real Oculus captures: p99.9/mean ~5 in
   the water column, where Rayleigh gives ~3). Instead the ping's own
   distribution of the CFAR ratio is measured at its 99th and 99.9th
   percentiles and the tail is extrapolated (exponential in the ratio) to the
   wanted probability. Targets occupy far less than 0.1 % of the cells' ratio
   tail, so they barely move it.
   Echoes too large for these guard cells (a reflector a couple of metres away)
   are caught by the same CFAR on the image pooled 4x and 16x in range and
   beams; an echo larger than the coarsest guard (a wall, the seabed) is not a
   point target: the obstacle profile reports it.
4. Blobs: threshold crossings are grouped by a small dilation (an echo broken
   by speckle is one blob) and connected components; per blob the
   intensity-weighted centroid gives range and bearing (fractional beam ->
   bearing by interpolating the real table), plus extent, peak, SNR and an
   acoustic-shadow score (how dark the same beams are just behind the echo,
   relative to the beams beside them).

Amplitude convention: image values are treated as amplitudes, so SNR in dB is
20 log10 of an amplitude ratio.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

SHADOW_EPS = 1e-6
SHADOW_DIRECT_MAX = 24    # blobs up to this many sum their shadow boxes directly (see _shadow_scores)
COARSE_GUARD = 2          # guard and training half-widths of the pooled scales (cells)
COARSE_TRAIN = 4
QUANTISATION_FLOOR = 3.0  # training means are held above this many quantisation steps


@dataclass(frozen=True)
class DetectorConfig:
    """Detection parameters (defaults in oaworkstation/tracking/params.py)."""

    pfa: float = 1e-4                 # per-cell false-alarm probability of the CFAR test
    guard_bins: int = 3               # guard half-width along range (pooled bins)
    guard_beams: int = 3              # guard half-width across beams
    train_bins: int = 10              # training ring thickness along range (pooled bins)
    train_beams: int = 8              # training ring thickness across beams
    min_range_m: float = 0.5          # ignore the near-field ringing nearer than this
    min_snr_db: float = 8.0           # a crossing must also stand this far above the range background
    min_cells: int = 2                # threshold crossings a blob needs (pooled cells)
    max_rows: int = 520               # pool longer pings down in range to about this many rows
    background_window_m: float = 0.0  # range smoothing of the row background (0: 2 x the CFAR window)
    shadow_length_m: float = 0.0      # how far behind an echo the shadow is looked for (0: 3 x its depth)
    max_detections: int = 100         # strongest blobs kept per ping
    scales: int = 3                   # CFAR at full resolution and pooled 4x, 16x (large echoes)

    def __post_init__(self) -> None:
        if not 0.0 < self.pfa < 0.01:
            raise ValueError(f"pfa must be in (0, 0.01), got {self.pfa!r}")
        for name in ("guard_bins", "guard_beams", "train_bins", "train_beams", "min_cells", "max_rows",
                     "max_detections"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < (0 if name.startswith("guard") else 1):
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not self.min_range_m >= 0.0:
            raise ValueError(f"min_range_m must be >= 0, got {self.min_range_m!r}")


@dataclass
class PingDetections:
    """The detections of one ping as parallel arrays (one entry per blob)."""

    range_m: np.ndarray
    bearing_deg: np.ndarray
    extent_m: np.ndarray          # the larger of the blob's depth and its cross-range width
    range_extent_m: np.ndarray
    width_m: np.ndarray
    peak: np.ndarray              # peak sample value, image units
    snr_db: np.ndarray            # peak over the range-dependent background, 20 log10
    shadow: np.ndarray            # 0 (no shadow) .. 1 (black behind the echo)
    n_cells: np.ndarray
    threshold_factor: float       # the CFAR ratio threshold used on this ping
    mask: np.ndarray = field(repr=False)    # (n_rows_pooled, n_beams) bool: cells of kept blobs
    pool: int = 1                 # range pooling factor used
    first_range_m: float = 0.0    # range of pooled row 0's centre
    normalised: np.ndarray | None = field(default=None, repr=False)  # pooled image / row background
    background: np.ndarray | None = field(default=None, repr=False)  # (n_rows_pooled,) row background
    at_edge: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    # (N,) bool: the blob touches the first or last beam (cut by the fan's edge)
    pooled: np.ndarray | None = field(default=None, repr=False)  # the pooled image (keep_normalised only)

    def __post_init__(self) -> None:
        if self.at_edge.shape != self.range_m.shape:
            self.at_edge = np.zeros(self.range_m.shape, dtype=bool)

    def __len__(self) -> int:
        return int(self.range_m.size)

    def records(self) -> list[dict]:
        """Plain dicts (JSON-ready), strongest first."""
        return [{"range_m": round(float(r), 4), "bearing_deg": round(float(b), 3), "peak": float(p),
                 "snr_db": round(float(s), 2), "extent_m": round(float(e), 4), "shadow": round(float(h), 3)}
                for r, b, p, s, e, h in zip(self.range_m, self.bearing_deg, self.peak, self.snr_db,
                                            self.extent_m, self.shadow)]


def validate_polar(image: np.ndarray, bearings_deg: np.ndarray, range_resolution_m: float) -> None:
    """Raise ValueError with a precise message when the polar image and its axes disagree."""
    if image.ndim != 2 or image.shape[0] < 2 or image.shape[1] < 2:
        raise ValueError(f"sonar image must be 2-D (range bins x beams), got shape {image.shape}")
    if bearings_deg.shape != (image.shape[1],):
        raise ValueError(f"bearing table has {bearings_deg.size} entries for {image.shape[1]} beams")
    if not np.all(np.diff(bearings_deg) > 0):
        raise ValueError("bearing table must increase strictly from the first beam to the last")
    if not (math.isfinite(range_resolution_m) and range_resolution_m > 0):
        raise ValueError(f"range resolution must be positive, got {range_resolution_m!r}")


def to_float(image: np.ndarray) -> np.ndarray:
    """Samples as float32; integer images scaled by their type's full scale (so 8 and 16 bit agree)."""
    a = np.asarray(image)
    if np.issubdtype(a.dtype, np.integer):
        return a.astype(np.float32) * np.float32(1.0 / float(np.iinfo(a.dtype).max))
    return np.asarray(a, dtype=np.float32)


def pool_rows(x: np.ndarray, factor: int) -> np.ndarray:
    """Average ``factor`` consecutive range bins (the tail that does not fill a group is dropped)."""
    if factor <= 1:
        return x
    n = (x.shape[0] // factor) * factor
    out = x[0:n:factor].copy()
    for k in range(1, factor):
        out += x[k:n:factor]
    out *= np.float32(1.0 / factor)
    return out


def pooled_float(image: np.ndarray, factor: int) -> np.ndarray:
    """``pool_rows(to_float(image), factor)`` in one pass: OpenCV adds the integer rows straight
    into float32 (a fifth of the time of converting first, on a 1000-bin ping)."""
    a = np.asarray(image)
    if factor <= 1 or a.dtype not in (np.uint8, np.uint16, np.int16, np.float32):
        return pool_rows(to_float(a), factor)
    n = (a.shape[0] // factor) * factor
    acc: np.ndarray = cv2.add(a[0:n:factor], a[1:n:factor], dtype=cv2.CV_32F)
    for k in range(2, factor):
        acc = cv2.add(acc, a[k:n:factor], dtype=cv2.CV_32F)
    acc *= np.float32(1.0 / (factor * _full_scale(a.dtype)))
    return acc


def row_median(x: np.ndarray) -> np.ndarray:
    """np.median(x, axis=1) by partitioning a contiguous copy (six times faster than np.median here)."""
    c = np.ascontiguousarray(x)
    n = c.shape[1]
    k = n // 2
    if n % 2:
        return np.partition(c, k, axis=1)[:, k]
    part = np.partition(c, (k - 1, k), axis=1)
    return 0.5 * (part[:, k - 1] + part[:, k])


def row_background(x: np.ndarray, first_row: int, window_rows: int) -> np.ndarray:
    """Range-dependent background: per-row median over beams, smoothed along range.

    The median (taken on every 4th beam when there are many: a quarter of the
    cost, nearly the same value on beam-correlated speckle) ignores the few
    beams a target occupies.
    """
    n = x.shape[0]
    step = max(1, x.shape[1] // 96)
    sub = x[:, ::step]
    med: np.ndarray = row_median(sub).astype(np.float32)
    if first_row > 0:
        med[:first_row] = med[min(first_row, n - 1)]
    k = max(3, int(window_rows) | 1)
    med = cv2.blur(med.reshape(-1, 1), (1, k), borderType=cv2.BORDER_REPLICATE).ravel()
    floor = max(float(np.max(med)) * 1e-3, 1e-6)
    return np.maximum(med, np.float32(floor))


def cfar_training_mean(z: np.ndarray, guard: tuple[int, int], train: tuple[int, int]) -> np.ndarray:
    """Mean of the training ring around every cell: (outer box sum - guard box sum) / count."""
    g_r, g_b = guard
    o_r, o_b = g_r + train[0], g_b + train[1]
    outer: np.ndarray = cv2.boxFilter(z, -1, (2 * o_b + 1, 2 * o_r + 1), normalize=False,
                                      borderType=cv2.BORDER_REFLECT)  # z's float dtype
    inner = cv2.boxFilter(z, -1, (2 * g_b + 1, 2 * g_r + 1), normalize=False, borderType=cv2.BORDER_REFLECT)
    n_train = (2 * o_b + 1) * (2 * o_r + 1) - (2 * g_b + 1) * (2 * g_r + 1)
    outer -= inner
    outer *= np.float32(1.0 / n_train)
    return outer


def _cfar_ratio(z: np.ndarray, floor_z: np.ndarray, guard: tuple[int, int], train: tuple[int, int]) -> np.ndarray:
    """Cell / training-ring mean; the mean is held above a few quantisation steps (``floor_z`` per row).

    A training mean below that is not a measured background: a ping whose near range is
    all zeros must not turn one-count samples into detections.
    """
    mean = cfar_training_mean(z, guard, train)
    np.maximum(mean, floor_z[:, None], out=mean)
    return z / mean


def upper_order_statistics(a: np.ndarray, ranks: tuple[int, ...]) -> np.ndarray:
    """``np.partition(a, ranks)[ranks]`` (exactly) for ranks in the upper tail of a flat array.

    Only the values above a bound are partitioned: the bound is a quantile of a 1/8
    subsample taken at three times the wanted tail's share, checked to leave every
    wanted rank above it (else the whole array is partitioned). Everything left out
    is smaller than everything kept, so the ranks just shift by the count left out.
    """
    n = a.size
    need = n - min(ranks)  # values from the lowest wanted rank up
    if n < 4096 or need * 10 > n:
        return np.partition(a, ranks)[list(ranks)]
    sub = a[::8]
    j = min(max(int((1.0 - 3.0 * need / n) * (sub.size - 1)), 0), sub.size - 1)
    bound = np.partition(sub, j)[j]
    top = a[a >= bound]
    if top.size < need:
        return np.partition(a, ranks)[list(ranks)]
    shifted = [k - (n - top.size) for k in ranks]
    return np.partition(top, shifted)[shifted]


def tail_threshold(ratio: np.ndarray, valid_from_row: int, pfa: float, rng_step: int = 3) -> float:
    """The CFAR ratio exceeded with probability ``pfa``, extrapolated from the ping's own tail.

    With p99 and p99.9 the ratio's 99th and 99.9th percentiles, an exponential
    tail gives t(P) = p99.9 + (p99.9 - p99) * log10(0.001 / P) (small images: the
    median and the 90th percentile instead, so that one large echo does not lift it). For Rayleigh
    amplitudes or exponential powers this is exact; for heavier tails it is the
    tail's own local slope, measured on this ping.
    """
    sample = ratio[valid_from_row::rng_step, ::rng_step].ravel()
    if sample.size < 20000:
        sample = ratio[valid_from_row:].ravel()
    if sample.size < 200:
        return float("inf")
    if sample.size >= 5000:  # enough cells for the 99.9th percentile
        lo, hi, p_hi = 0.99, 0.999, 0.001
    else:                    # a small (coarse-scale) image, where one large echo can fill a few % of
        lo, hi, p_hi = 0.50, 0.90, 0.1   # the cells: the median and the 90th percentile
    k_lo, k_hi = int(lo * (sample.size - 1)), int(hi * (sample.size - 1))
    q_lo, q_hi = (float(v) for v in upper_order_statistics(sample, (k_lo, k_hi)))
    decades = math.log10((1.0 - lo) / (1.0 - hi))
    slope = max(q_hi - q_lo, 0.05 * max(q_lo, 1e-3)) / decades  # ratio per decade of survival
    t = q_hi + slope * math.log10(p_hi / pfa)
    return max(t, 1.5)


def bearing_of_column(col: np.ndarray, bearings_deg: np.ndarray) -> np.ndarray:
    """Fractional beam index -> bearing (degrees), on the sonar's own table."""
    return np.interp(col, np.arange(bearings_deg.size, dtype=float), bearings_deg)


def detect(image: np.ndarray, bearings_deg: np.ndarray, range_resolution_m: float,
           config: DetectorConfig | None = None, keep_normalised: bool = False,
           first_range_m: float | None = None) -> PingDetections:
    """Detect the echoes of one ping (see the module docstring for the method).

    ``first_range_m``: the range of row 0's centre; default half a bin (the Oculus
    convention, bin i centred at (i + 0.5) * range_resolution_m).
    """
    cfg = config or DetectorConfig()
    image = np.asarray(image)
    bearings_deg = np.asarray(bearings_deg, dtype=float)
    validate_polar(image, bearings_deg, float(range_resolution_m))
    pool = max(1, int(math.ceil(image.shape[0] / cfg.max_rows)))
    x = pooled_float(image, pool)
    res = range_resolution_m * pool
    n_rows, n_beams = x.shape
    r0 = 0.5 * range_resolution_m if first_range_m is None else float(first_range_m)
    r0_pooled = r0 + 0.5 * (pool - 1) * range_resolution_m  # centre of pooled row 0
    first = min(max(int(math.ceil((cfg.min_range_m - r0_pooled) / res)), 0), n_rows)
    win_rows = (int(round(cfg.background_window_m / res)) if cfg.background_window_m > 0
                else 2 * (cfg.guard_bins + cfg.train_bins) + 1)
    bg = row_background(x, first, win_rows)
    z = x / bg[:, None]
    lsb = 1.0 / _full_scale(image.dtype) if np.issubdtype(image.dtype, np.integer) else 1e-4
    floor_z = (np.float32(QUANTISATION_FLOOR * lsb) / bg).astype(np.float32)
    ratio = _cfar_ratio(z, floor_z, (cfg.guard_bins, cfg.guard_beams), (cfg.train_bins, cfg.train_beams))
    t = tail_threshold(ratio, first, cfg.pfa)
    snr_min = np.float32(10.0 ** (cfg.min_snr_db / 20.0))
    mask = (ratio > np.float32(t)) & (z > snr_min)
    # coarser scales: echoes larger than the guard cells (near targets, long hulls) fill their own
    # training ring at full resolution; pooled 4x and 16x in range and beams they fit again
    z_prev, f_prev = z, 1
    for level in range(1, cfg.scales):
        f = 4 ** level
        if n_rows // f < 2 * (COARSE_GUARD + COARSE_TRAIN) + 1 or n_beams // f < 2 * (COARSE_GUARD + COARSE_TRAIN) + 1:
            break
        nr_c, nb_c = n_rows // f, n_beams // f
        # the mean over f x f cells is the mean over 4 x 4 cells of the previous scale's means
        # (n // f = (n // f_prev) // 4): pooled from that, a sixteenth of the pixels are read
        step = f // f_prev
        zc = cv2.resize(z_prev[:nr_c * step, :nb_c * step], (nb_c, nr_c), interpolation=cv2.INTER_AREA)
        z_prev, f_prev = zc, f
        fc = floor_z[:nr_c * f:f] / np.float32(math.sqrt(f * f))
        rc = _cfar_ratio(zc, fc, (COARSE_GUARD, COARSE_GUARD), (COARSE_TRAIN, COARSE_TRAIN))
        first_c = int(math.ceil(first / f))
        tc = tail_threshold(rc, first_c, cfg.pfa, rng_step=1)
        mc = ((rc > np.float32(tc)) & (zc > snr_min)).view(np.uint8)
        mc[:first_c] = 0
        if mc.any():
            coarse = cv2.findNonZero(mc).reshape(-1, 2)
            if coarse.shape[0] <= 64:  # a few coarse cells: set their blocks (cheaper than upsampling)
                for c_col, c_row in coarse:
                    mask[c_row * f:(c_row + 1) * f, c_col * f:(c_col + 1) * f] = True
            else:
                up = cv2.resize(mc, (nb_c * f, nr_c * f), interpolation=cv2.INTER_NEAREST).view(bool)
                mask[:nr_c * f, :nb_c * f] |= up
    mask[:first] = False
    empty = np.zeros(0)
    if not mask.any():
        return PingDetections(empty, empty, empty, empty, empty, empty, empty, empty, empty.astype(int), t, mask,
                              pool, r0_pooled, z if keep_normalised else None, bg,
                              pooled=x if keep_normalised else None)
    # group crossings of one echo: dilate across beams and range, then label the dilated mask
    grown = cv2.dilate(mask.view(np.uint8), np.ones((3, 3), np.uint8))
    n_lab, labels = cv2.connectedComponents(grown, connectivity=8)
    # the crossings in row-major order, as np.nonzero gives them (OpenCV's scan is 30x faster)
    points = cv2.findNonZero(mask.view(np.uint8)).reshape(-1, 2)
    rows, cols = points[:, 1].astype(np.intp), points[:, 0].astype(np.intp)
    lab = labels[rows, cols]
    w = z[rows, cols].astype(np.float64)
    count = np.bincount(lab, minlength=n_lab)
    keep = count >= cfg.min_cells
    keep[0] = False
    sel = keep[lab]
    rows, cols, lab, w = rows[sel], cols[sel], lab[sel], w[sel]
    if rows.size == 0:
        mask[:] = False
        return PingDetections(empty, empty, empty, empty, empty, empty, empty, empty, empty.astype(int), t, mask,
                              pool, r0_pooled, z if keep_normalised else None, bg,
                              pooled=x if keep_normalised else None)
    uniq, lab_c = np.unique(lab, return_inverse=True)
    nb = uniq.size
    wsum = np.bincount(lab_c, weights=w, minlength=nb)
    row_c = np.bincount(lab_c, weights=w * rows, minlength=nb) / wsum
    col_c = np.bincount(lab_c, weights=w * cols, minlength=nb) / wsum
    r_min = np.full(nb, n_rows, dtype=np.int64)
    r_max = np.zeros(nb, dtype=np.int64)
    c_min = np.full(nb, n_beams, dtype=np.int64)
    c_max = np.zeros(nb, dtype=np.int64)
    np.minimum.at(r_min, lab_c, rows)
    np.maximum.at(r_max, lab_c, rows)
    np.minimum.at(c_min, lab_c, cols)
    np.maximum.at(c_max, lab_c, cols)
    # peak: the strongest cell per blob (sort by blob then value; take each blob's last)
    order = np.lexsort((w, lab_c))
    last = np.r_[np.flatnonzero(np.diff(lab_c[order])), order.size - 1]
    peak_idx = order[last]
    pr, pc = rows[peak_idx], cols[peak_idx]
    peak = x[pr, pc] * _full_scale(image.dtype)
    snr_db = 20.0 * np.log10(np.maximum(z[pr, pc], 1e-6))  # peak over the range-dependent background
    ncell = np.bincount(lab_c, minlength=nb)
    range_m = r0_pooled + row_c * res
    bearing = bearing_of_column(col_c, bearings_deg)
    depth = (r_max - r_min + 1) * res
    b_lo = bearing_of_column(c_min - 0.5, bearings_deg)
    b_hi = bearing_of_column(c_max + 0.5, bearings_deg)
    width = range_m * np.radians(np.maximum(b_hi - b_lo, 0.0))
    extent = np.maximum(depth, width)
    shadow = _shadow_scores(z, r_max, c_min, c_max, depth, res, cfg)
    # strongest first, capped
    strongest = np.argsort(-snr_db, kind="stable")[:cfg.max_detections]
    kept_labels = uniq[strongest]
    lab_keep = np.zeros(n_lab, dtype=bool)
    lab_keep[kept_labels] = True
    mask[:] = False
    m = lab_keep[lab]
    mask[rows[m], cols[m]] = True
    s = strongest
    at_edge = (c_min <= 0) | (c_max >= n_beams - 1)
    return PingDetections(range_m[s], bearing[s], extent[s], depth[s], width[s], peak[s], snr_db[s], shadow[s],
                          ncell[s], t, mask, pool, r0_pooled, z if keep_normalised else None, bg, at_edge[s],
                          pooled=x if keep_normalised else None)


def _full_scale(dtype: np.dtype) -> float:
    return float(np.iinfo(dtype).max) if np.issubdtype(dtype, np.integer) else 1.0


def _shadow_scores(z: np.ndarray, r_max: np.ndarray, c_min: np.ndarray, c_max: np.ndarray, depth_m: np.ndarray,
                   res: float, cfg: DetectorConfig) -> np.ndarray:
    """1 - (mean behind the echo) / (mean at the same ranges in the beams beside it), clipped to [0, 1].

    A few blobs (the usual ping) sum their three boxes directly; many use one
    cumulative-sum table (four look-ups per box), whose float64 build over the whole
    image costs more than the boxes themselves below ``SHADOW_DIRECT_MAX`` blobs.
    """
    n_rows, n_beams = z.shape
    direct = r_max.size <= SHADOW_DIRECT_MAX
    ii = None if direct else cv2.integral(z, sdepth=cv2.CV_64F)  # (n_rows + 1, n_beams + 1), float64 sums

    def box(r0, r1, c0, c1):  # sums of z[r0:r1, c0:c1] (vectorised; empty boxes -> 0)
        r0, r1 = np.clip(r0, 0, n_rows), np.clip(r1, 0, n_rows)
        c0, c1 = np.clip(c0, 0, n_beams), np.clip(c1, 0, n_beams)
        if ii is None:
            s = np.array([z[a:b, c:d].sum(dtype=np.float64)
                          for a, b, c, d in zip(r0.tolist(), r1.tolist(), c0.tolist(), c1.tolist())])
        else:
            s = ii[r1, c1] - ii[r0, c1] - ii[r1, c0] + ii[r0, c0]
        return s, np.maximum(r1 - r0, 0) * np.maximum(c1 - c0, 0)

    length = (np.full(r_max.shape, cfg.shadow_length_m / res) if cfg.shadow_length_m > 0
              else np.maximum(3.0 * depth_m / res, 4.0))
    gap = 2
    r0 = r_max + 1 + gap
    r1 = r0 + np.ceil(length).astype(np.int64)
    width = c_max - c_min + 1
    s_in, n_in = box(r0, r1, c_min, c_max + 1)
    s_l, n_l = box(r0, r1, c_min - width - 2, c_min - 2)
    s_r, n_r = box(r0, r1, c_max + 3, c_max + 3 + width)
    behind = s_in / np.maximum(n_in, 1)
    beside = (s_l + s_r) / np.maximum(n_l + n_r, 1)
    score = 1.0 - behind / np.maximum(beside, SHADOW_EPS)
    score[(n_in == 0) | (n_l + n_r == 0)] = 0.0
    return np.clip(score, 0.0, 1.0)
