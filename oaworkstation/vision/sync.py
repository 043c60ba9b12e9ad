"""Synchronised sonar/stereo pairs from host receive timestamps, at still stations.

The sonar and the camera are not hardware-synchronised (seed paper 4.1): only
host receive stamps exist, with an unknown, variable delay between them. The
paper avoids that delay by using only frames where the ROV stands still; we
do the same automatically: pair each stereo frame with the nearest sonar ping
within a tolerance, then keep the pairs inside still intervals found from
telemetry (attitude and depth rates), the IMU, or image motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from oaworkstation.measures.marks import SyncPair

DEFAULT_TOLERANCE_S = 0.050


def nearest_pairs(stereo_times_s: np.ndarray, sonar_times_s: np.ndarray,
                  tolerance_s: float = DEFAULT_TOLERANCE_S) -> list[tuple[int, int, float]]:
    """(stereo index, sonar index, sonar minus stereo time) for every stereo frame whose
    nearest sonar ping lies within ``tolerance_s``; each ping is used at most once
    (by the stereo frame closest to it)."""
    ts = np.asarray(stereo_times_s, dtype=float).reshape(-1)
    tp = np.asarray(sonar_times_s, dtype=float).reshape(-1)
    if tolerance_s <= 0:
        raise ValueError(f"tolerance must be positive, got {tolerance_s}")
    if len(ts) == 0 or len(tp) == 0:
        return []
    order = np.argsort(tp, kind="stable")
    tps = tp[order]
    j = np.searchsorted(tps, ts)
    lo = np.clip(j - 1, 0, len(tps) - 1)
    hi = np.clip(j, 0, len(tps) - 1)
    pick = np.where(np.abs(tps[lo] - ts) <= np.abs(tps[hi] - ts), lo, hi)
    dt = tps[pick] - ts
    ok = np.abs(dt) <= tolerance_s
    best: dict[int, tuple[int, float]] = {}
    for i in np.flatnonzero(ok):
        p = int(order[pick[i]])
        if p not in best or abs(dt[i]) < abs(best[p][1]):
            best[p] = (int(i), float(dt[i]))
    out = [(i, p, d) for p, (i, d) in best.items()]
    out.sort()
    return out


@dataclass(frozen=True)
class StillnessThresholds:
    """What counts as still: rates below these over a window (paper: fixed stations)."""

    rate_deg_s: float = 0.5  # roll/pitch/yaw rate
    depth_rate_m_s: float = 0.01
    image_motion: float = 1.0  # mean absolute grey-level change of blurred, downscaled frames
    window_s: float = 0.6  # the vehicle must be still over +-window/2 around a sample
    min_station_s: float = 1.0  # shorter still intervals are not stations


def _rate(times: np.ndarray, values: np.ndarray) -> np.ndarray:
    if len(times) < 2:
        return np.zeros_like(values)
    return np.abs(np.gradient(values, times, axis=0))


def _window_max(times: np.ndarray, values: np.ndarray, window_s: float) -> np.ndarray:
    """Max of ``values`` over [t - w/2, t + w/2] for each sample (values sorted by time)."""
    lo = np.searchsorted(times, times - window_s / 2, side="left")
    hi = np.searchsorted(times, times + window_s / 2, side="right")
    out = np.empty(len(values))
    for k in range(len(values)):
        out[k] = values[lo[k]:hi[k]].max()
    return out


def still_from_telemetry(times_s: npt.ArrayLike, roll_deg: npt.ArrayLike, pitch_deg: npt.ArrayLike,
                         yaw_deg: npt.ArrayLike, depth_m: npt.ArrayLike,
                         thresholds: StillnessThresholds = StillnessThresholds()) -> np.ndarray:
    """Per-sample stillness (bool) from attitude and depth: all rates small over the window."""
    t = np.asarray(times_s, dtype=float)
    order = np.argsort(t, kind="stable")
    t = t[order]
    att = np.stack([np.asarray(roll_deg, float), np.asarray(pitch_deg, float),
                    np.degrees(np.unwrap(np.radians(np.asarray(yaw_deg, float))))], axis=1)[order]
    depth = np.asarray(depth_m, float)[order]
    att_rate = _rate(t, att).max(axis=1)
    depth_rate = _rate(t, depth)
    moving = (att_rate > thresholds.rate_deg_s) | (depth_rate > thresholds.depth_rate_m_s)
    moving_w = _window_max(t, moving.astype(float), thresholds.window_s) > 0
    still = np.empty(len(t), dtype=bool)
    still[order] = ~moving_w
    return still


def still_from_imu(times_s: np.ndarray, gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray,
                   thresholds: StillnessThresholds = StillnessThresholds(),
                   accel_tolerance_m_s2: float = 0.05) -> np.ndarray:
    """Per-sample stillness from an IMU: small angular rate and specific force ~ gravity."""
    t = np.asarray(times_s, dtype=float)
    order = np.argsort(t, kind="stable")
    gyro = np.linalg.norm(np.asarray(gyro_rad_s, float), axis=1)[order]
    acc = np.linalg.norm(np.asarray(accel_m_s2, float), axis=1)[order]
    moving = (np.degrees(gyro) > thresholds.rate_deg_s) | (np.abs(acc - 9.80665) > accel_tolerance_m_s2)
    moving_w = _window_max(t[order], moving.astype(float), thresholds.window_s) > 0
    still = np.empty(len(t), dtype=bool)
    still[order] = ~moving_w
    return still


def image_motion(frames_gray: list[np.ndarray | None], size: tuple[int, int] = (84, 47)) -> np.ndarray:
    """Mean absolute change between consecutive frames after blurring and downscaling.

    Downscaling by area averages out sensor noise, so a still vehicle gives ~0
    and a moving one gives several grey levels. Element k compares frame k with
    frame k-1 (element 0 repeats element 1). A frame that could not be decoded
    (None, e.g. a truncated JPEG) gives +inf for both comparisons it is in: its
    motion is unknown, so it is never taken as still.
    """
    import cv2

    small = [None if f is None else cv2.resize(f if f.ndim == 2 else cv2.cvtColor(f, cv2.COLOR_BGR2GRAY), size,
                                               interpolation=cv2.INTER_AREA).astype(np.float32)
             for f in frames_gray]
    if len(small) < 2:
        return np.zeros(len(small))
    d = np.array([np.inf if a is None or b is None else np.mean(np.abs(b - a)) for a, b in zip(small[:-1], small[1:])])
    return np.r_[d[:1], d]


def still_from_image_motion(times_s: np.ndarray, motion: np.ndarray,
                            thresholds: StillnessThresholds = StillnessThresholds()) -> np.ndarray:
    t = np.asarray(times_s, dtype=float)
    order = np.argsort(t, kind="stable")
    moving = np.asarray(motion, float)[order] > thresholds.image_motion
    moving_w = _window_max(t[order], moving.astype(float), thresholds.window_s) > 0
    still = np.empty(len(t), dtype=bool)
    still[order] = ~moving_w
    return still


def still_at(query_times_s: np.ndarray, sample_times_s: np.ndarray, still: np.ndarray) -> np.ndarray:
    """Stillness at arbitrary times: still only if the nearest samples on both sides are still
    (and the query lies inside the sampled span)."""
    q = np.asarray(query_times_s, float)
    t = np.asarray(sample_times_s, float)
    s = np.asarray(still, bool)
    if len(t) == 0:
        return np.zeros(len(q), dtype=bool)
    order = np.argsort(t, kind="stable")
    t, s = t[order], s[order]
    j = np.searchsorted(t, q)
    lo = np.clip(j - 1, 0, len(t) - 1)
    hi = np.clip(j, 0, len(t) - 1)
    inside = (q >= t[0]) & (q <= t[-1])
    return inside & s[lo] & s[hi]


def station_labels(times_s: np.ndarray, still: np.ndarray,
                   min_station_s: float = StillnessThresholds.min_station_s,
                   max_gap_s: float = 1.0) -> np.ndarray:
    """Number the still intervals (0, 1, ...) of a time-ordered boolean series; -1 elsewhere.

    Intervals shorter than ``min_station_s`` are not stations; a gap in time
    longer than ``max_gap_s`` splits an interval.
    """
    t = np.asarray(times_s, float)
    s = np.asarray(still, bool)
    labels = np.full(len(t), -1, dtype=int)
    k, start, n = 0, None, len(t)
    for i in range(n + 1):
        boundary = i == n or not s[i] or (start is not None and t[i] - t[i - 1] > max_gap_s)
        if start is None:
            if i < n and s[i]:
                start = i
            continue
        if boundary:
            if t[i - 1] - t[start] >= min_station_s:
                labels[start:i] = k
                k += 1
            start = i if (i < n and s[i]) else None
    return labels


def synchronise(stereo_times_s: np.ndarray, sonar_times_s: np.ndarray, *,
                tolerance_s: float = DEFAULT_TOLERANCE_S, still: np.ndarray | None = None,
                stations_only: bool = True,
                min_station_s: float = StillnessThresholds.min_station_s) -> list[SyncPair]:
    """Pairs of (stereo frame, sonar ping) indices, labelled with their station.

    ``still`` is per stereo frame (True where the vehicle is still). With
    ``stations_only`` the pairs outside stations are dropped; without stillness
    information every pair is kept with station -1 unless ``stations_only`` is
    set, in which case it is an error (say where stillness comes from).
    """
    ts = np.asarray(stereo_times_s, float)
    pairs = nearest_pairs(ts, sonar_times_s, tolerance_s)
    if still is None:
        if stations_only:
            raise ValueError("stations_only needs stillness (telemetry, IMU or image motion)")
        return [SyncPair(i, p, d, -1) for i, p, d in pairs]
    still = np.asarray(still, bool)
    if still.shape != ts.shape:
        raise ValueError(f"still has {still.shape[0]} entries for {ts.shape[0]} stereo frames")
    order = np.argsort(ts, kind="stable")
    labels_sorted = station_labels(ts[order], still[order], min_station_s=min_station_s)
    labels = np.empty(len(ts), dtype=int)
    labels[order] = labels_sorted
    out = [SyncPair(i, p, d, int(labels[i])) for i, p, d in pairs]
    if stations_only:
        out = [q for q in out if q.station >= 0]
    return out


def pick_per_station(pairs: list[SyncPair], per_station: int = 1) -> list[SyncPair]:
    """``per_station`` pairs per station, evenly spread inside it (the middle one for 1):
    repeated pings at one standstill add little geometry but correlated errors."""
    if per_station <= 0:
        return [p for p in pairs if p.station >= 0]
    by_station: dict[int, list[SyncPair]] = {}
    for p in pairs:
        if p.station >= 0:
            by_station.setdefault(p.station, []).append(p)
    out: list[SyncPair] = []
    for st in sorted(by_station):
        group = sorted(by_station[st], key=lambda q: q.stereo_frame)
        n = min(per_station, len(group))
        idx = np.unique(np.round((np.arange(n) + 0.5) * len(group) / n - 0.5).astype(int))
        out.extend(group[i] for i in idx)
    return out
