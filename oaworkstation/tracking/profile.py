"""Obstacle profile (nearest return per beam) and the collision warning.

Per beam, the profile is the nearest range beyond the minimum range where
either a strong detected echo starts (``blob_snr_db`` above the range
background) or a *leading edge* rises: the mean of the
``edge_window`` bins ahead of a cell exceeds the mean of the bins before it
by ``edge_ratio_db`` and stands ``edge_level_db`` above the quietest water
seen nearer on the ping. The leading-edge test is the classic bottom/wall
detector: walls, hulls and the seabed are extended returns that a
cell-averaging CFAR cannot see inside (they fill their own training ring),
but their near edge is a step. The far-range noise that the receiver's TVG
amplifies grows slowly and never makes a step.

The warning fires when an obstacle inside the heading sector (default +-15
deg) is nearer than a distance (default 1 m) or its time to contact at the
closing speed is under a limit (default 5 s). The closing speed is the
vehicle's velocity along the obstacle's bearing, but never more than the rate
at which the sector's nearest range is measured to shrink, and only while
that rate is surely (its lower confidence bound) at least half of it. A wall ahead closes at the vehicle's speed;
the seabed seen ahead moves with the vehicle: it stays at the same slant range
in level flight, and in a gentle descent its leading edge closes at a fraction
of the speed (the descent rate over the sine of the beam's lower edge), which
is the real time to reach it. Both the nearest range and its rate are robust
to single-ping outliers (a speckle edge on one ping): the range is the median
of the last pings', the rate a Theil-Sen slope over the recent history.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass
from statistics import NormalDist

import cv2
import numpy as np

from oaworkstation.tracking.detection import PingDetections


@dataclass(frozen=True)
class ProfileConfig:
    edge_window_m: float = 0.0     # bins ahead/behind for the edge test (0: ~1 % of the range, >= 4 bins)
    edge_ratio_db: float = 6.0     # ahead / behind (amplitude, 20 log10)
    edge_level_db: float = 9.0     # ahead / quietest nearer water
    beams_smooth: int = 3          # beams averaged for the edge test (speckle)
    blob_snr_db: float | None = 20.0  # detected cells this far above the range background also count


def obstacle_profile(det: PingDetections, range_resolution_m: float, min_range_m: float,
                     config: ProfileConfig | None = None) -> np.ndarray:
    """(n_beams,) nearest obstacle range per beam in metres, NaN where the beam is clear.

    Needs the detections made with ``keep_normalised=True`` (their pooled,
    background-normalised image is reused; nothing is recomputed).
    """
    cfg = config or ProfileConfig()
    if det.normalised is None or det.background is None:
        raise ValueError("obstacle_profile needs detect(..., keep_normalised=True)")
    x = det.pooled if det.pooled is not None else det.normalised * det.background[:, None]  # the pooled image
    n_rows, n_beams = x.shape
    res = range_resolution_m * det.pool
    first = min(max(int(math.ceil((min_range_m - det.first_range_m) / res)), 0), n_rows)
    win = (int(round(cfg.edge_window_m / res)) if cfg.edge_window_m > 0
           else int(np.clip(round(0.01 * n_rows), 4, 32)))
    # ahead[i] = mean x[i : i + win] (a box anchored at its first row) over beams_smooth beams (speckle);
    # behind[i] = ahead[i - win - 1]. One 2-D box: replicated borders make it equal to the two 1-D ones
    k_b = max(int(cfg.beams_smooth), 1)
    ahead = cv2.blur(x, (k_b, win), anchor=(k_b // 2, 0), borderType=cv2.BORDER_REPLICATE)
    # quietest nearer water: cumulative minimum of the row background from the minimum range on
    quiet = np.minimum.accumulate(det.background[first:]) if first < n_rows else det.background[-1:]
    quiet = np.concatenate([np.full(first, quiet[0] if quiet.size else 1.0), quiet])[:n_rows].astype(np.float32)
    # an edge stands above both the bins behind it and the quiet water: one comparison with the larger
    ratio = np.float32(10 ** (cfg.edge_ratio_db / 20.0))
    needed = np.empty_like(ahead)
    np.multiply(ahead[:n_rows - win - 1], ratio, out=needed[win + 1:])
    needed[:win + 1] = ahead[:1] * ratio
    np.maximum(needed, (quiet * np.float32(10 ** (cfg.edge_level_db / 20.0)))[:, None], out=needed)
    edge = ahead > needed
    edge[:first + win + 1] = False
    hit = edge
    if len(det) and cfg.blob_snr_db is not None and det.mask.any():
        # strong compact echoes (a hull's highlight, a reflector) count too; weak CFAR blobs
        # (speckle, fish) do not make an obstacle. The mask is sparse: test its cells only
        cells = np.asarray(cv2.findNonZero(det.mask.view(np.uint8)), np.intp).reshape(-1, 2)
        m_rows, m_cols = cells[:, 1], cells[:, 0]
        strong = det.normalised[m_rows, m_cols] > np.float32(10.0 ** (cfg.blob_snr_db / 20.0))
        hit[m_rows[strong], m_cols[strong]] = True
    hit[:first] = False
    out = np.full(n_beams, np.nan)
    if not hit.any():
        return out
    # nearest hit per beam: OpenCV lists the hits in row-major order, so a beam's first is its nearest
    points = np.asarray(cv2.findNonZero(hit.view(np.uint8)), np.intp).reshape(-1, 2)
    beams, first_index = np.unique(points[:, 0], return_index=True)
    out[beams] = det.first_range_m + points[first_index, 1] * res
    return out


@dataclass(frozen=True)
class WarningConfig:
    sector_deg: float = 15.0        # half-width of the heading sector
    distance_m: float = 1.0         # warn nearer than this
    time_to_contact_s: float = 5.0  # warn when contact is sooner than this
    min_beams: int = 3              # beams that must agree (one speckle beam does not warn)
    history_s: float = 1.5          # how far back the sector's range rate is measured
    median_pings: int = 3           # the nearest range is the median of this many last pings
    closing_confidence: float = 0.9  # the measured closing's lower bound at this confidence must confirm it


@dataclass(frozen=True)
class CollisionStatus:
    warning: bool
    reason: str                     # "", "distance" or "time to contact"
    nearest_m: float                # sector's nearest obstacle (NaN: clear)
    bearing_deg: float
    closing_m_s: float              # the closing speed used (NaN when not approaching)
    time_to_contact_s: float        # NaN when not approaching


class CollisionMonitor:
    """Keeps the sector's recent nearest ranges, so the closing speed can be confirmed."""

    def __init__(self, config: WarningConfig | None = None):
        self.config = config or WarningConfig()
        self._history: deque[tuple[float, float]] = deque()

    def reset(self) -> None:
        """Forget the range history (the sonar's range or mode changed: old and new profiles differ)."""
        self._history.clear()

    def update(self, time_s: float, profile_m: np.ndarray, bearings_deg: np.ndarray,
               velocity_sonar_xy: tuple[float, float] | None = None) -> CollisionStatus:
        """One ping's profile -> status. ``velocity_sonar_xy``: the vehicle's (right, forward) m/s in S."""
        cfg = self.config
        b = np.asarray(bearings_deg, dtype=float)
        p = np.asarray(profile_m, dtype=float)
        in_sector = (np.abs(b) <= cfg.sector_deg) & np.isfinite(p)
        nearest, bearing = math.nan, math.nan
        if np.count_nonzero(in_sector) >= cfg.min_beams:
            idx = np.flatnonzero(in_sector)
            order = idx[np.argsort(p[idx], kind="stable")]
            k = order[cfg.min_beams - 1]  # the min_beams-th nearest: a lone bright beam is not a wall
            nearest, bearing = float(p[k]), float(b[k])
        hist = self._history
        hist.append((float(time_s), nearest))
        while hist and hist[0][0] < time_s - cfg.history_s:
            hist.popleft()
        recent = [r for _, r in list(hist)[-cfg.median_pings:]]
        # one ping's outlier (nearer or clear) does not move the median of the last few
        nearest = statistics.median(recent) if sum(map(math.isfinite, recent)) * 2 > len(recent) else math.nan
        if not math.isfinite(nearest):
            bearing = math.nan
        closing = math.nan
        if math.isfinite(nearest):  # the closing is measured only where it is used (a Theil-Sen fit)
            if velocity_sonar_xy is not None:
                vx, vy = velocity_sonar_xy
                a = math.radians(bearing)
                along = vx * math.sin(a) + vy * math.cos(a)
                if along > 0:
                    measured, surely = self._measured_closing()
                    if math.isfinite(surely) and surely >= 0.5 * along:
                        closing = min(along, measured)
            else:
                measured, surely = self._measured_closing()
                if math.isfinite(surely) and surely > 0.05:
                    closing = measured
        ttc = nearest / closing if math.isfinite(closing) and closing > 0 else math.nan
        reason = ""
        if math.isfinite(nearest) and nearest < cfg.distance_m:
            reason = "distance"
        elif math.isfinite(ttc) and ttc < cfg.time_to_contact_s:
            reason = "time to contact"
        return CollisionStatus(bool(reason), reason, nearest, bearing, closing, ttc)

    def _measured_closing(self) -> tuple[float, float]:
        """(closing, its lower confidence bound) in m/s: -(d range / dt) of the sector's nearest range
        over the history.

        Theil-Sen (the median of the pairwise slopes), so that a few outlying pings do not make a
        closing, with its ``closing_confidence`` interval: the nearest range of a speckled seabed
        edge jumps by tens of centimetres from ping to ping, and a closing is only taken as
        measured when even its lower bound is one. A wall's edge is crisp: its bound is tight.
        """
        pts = [(t, r) for t, r in self._history if math.isfinite(r)]
        if len(pts) < 4 or pts[-1][0] - pts[0][0] < 0.5 * self.config.history_s:
            return math.nan, math.nan
        t = np.array([q[0] for q in pts])
        r = np.array([q[1] for q in pts])
        slope, _, high = theil_sen(t, r, self.config.closing_confidence)
        return -slope, -high


def _tie_term(values: np.ndarray) -> float:
    """Sum of k (k - 1) (2k + 5) over groups of k equal values (Sen's tie correction)."""
    _, k = np.unique(values, return_counts=True)
    k = k[k > 1].astype(float)
    return float(np.sum(k * (k - 1) * (2 * k + 5)))


def theil_sen(x: np.ndarray, y: np.ndarray, confidence: float) -> tuple[float, float, float]:
    """(slope, low, high): the median pairwise slope and its two-sided ``confidence`` interval.

    The estimator and the interval of Sen (1968, eq. 2.6), as scipy.stats.theilslopes
    computes them (tests compare the two), without its per-call overhead (about 2 ms,
    too much on every ping).
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    dx = x[:, None] - x[None, :]
    pos = dx > 0
    slopes = np.sort((y[:, None] - y[None, :])[pos] / dx[pos])
    if slopes.size == 0:
        return math.nan, math.nan, math.nan
    alpha = 1.0 - confidence if confidence > 0.5 else confidence
    z = NormalDist().inv_cdf(alpha / 2.0)
    n, nt = y.size, slopes.size
    sigma = math.sqrt(max((n * (n - 1) * (2 * n + 5) - _tie_term(x) - _tie_term(y)) / 18.0, 0.0))
    upper = min(int(np.round((nt - z * sigma) / 2.0)), nt - 1)
    lower = max(int(np.round((nt + z * sigma) / 2.0)) - 1, 0)
    return float(np.median(slopes)), float(slopes[lower]), float(slopes[upper])
