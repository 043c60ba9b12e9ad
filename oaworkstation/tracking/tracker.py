"""Multi-target tracking of sonar detections in a world-fixed frame.

Why our own filter and not Stone Soup: the problem here is small and fixed (a
2-D constant-velocity Kalman filter, chi-square gating, one global-nearest-
neighbour assignment per ping) and must run on every ping at up to 40 Hz next
to the detector within a few milliseconds. Stone Soup would bring a large
dependency tree and per-track, per-detection Python objects (its hypothesiser
and data associator build one object per pairing), which costs milliseconds
per ping at tens of tracks and detections; here prediction, gating and the
cost matrix are one batched numpy computation over all tracks and detections,
and the assignment is scipy.optimize.linear_sum_assignment.

Model: state (x, y, vx, vy) in the world's horizontal plane (ENU), white-noise
acceleration of spectral density ``process_noise`` (static targets are the
common case; a diver or a fish school still fits a constant velocity between
pings). A detection is placed in the world with the sonar's pose at the
ping, at the elevation the caller assumes (default 0: the middle of the
vertical beam, where a forward-looking sonar cannot tell); the unknown
elevation enters the measurement covariance as a uniform spread over the
vertical aperture. Heights (z) are kept as a running mean, not filtered:
an FLS does not observe them.

Track life: a detection that no track takes starts a tentative track when its
SNR reaches ``init_snr_db`` and it lies outside every track's gate; M of the
last N pings *in which the track was inside the fan* must hit for it to be
confirmed; a track is deleted after ``delete_after_s`` seconds of misses while
inside the fan (tentative tracks as soon as M hits have become impossible), or
when it has been out of view for ``max_out_of_view_s``. Out of view (the
range was stepped down, or the vehicle turned away) a track only coasts: that
is what keeps the ids of static targets through range changes and sweeps.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.stats import chi2

from oaworkstation.geometry.sonar import polar_to_sonar
from oaworkstation.geometry.transforms import Transform

TENTATIVE, CONFIRMED, COASTING = "tentative", "confirmed", "coasting"
_BIG = 1e9


@dataclass(frozen=True)
class TrackerConfig:
    process_noise: float = 0.01        # white acceleration spectral density, m^2/s^3
    gate_probability: float = 0.999    # chi-square gate on the 2-D innovation
    confirm_hits: int = 6              # M ...
    confirm_window: int = 8            # ... of N in-view pings
    delete_after_s: float = 3.0        # confirmed: seconds of in-view misses before deletion
    max_out_of_view_s: float = 120.0   # any track: seconds out of view before deletion
    init_snr_db: float = 12.0          # a detection must be this strong to start a track
    sigma_bearing_deg: float = 0.4     # bearing noise floor of a detection
    sigma_range_bins: float = 1.5      # range noise floor, in range bins
    extent_fraction: float = 0.15      # a blob of extent e adds e * this to both sigmas
    vertical_aperture_deg: float = 20.0  # unknown elevation spread inside it (M750d LF)
    pose_sigma_m: float = 0.05         # the vehicle pose's own position uncertainty
    initial_speed_sigma: float = 0.5   # m/s, velocity prior of a new track
    max_sigma_xy_m: float = 10.0       # a track vaguer than this is deleted
    view_margin_deg: float = 2.0       # a track this close to the fan's edge is out of view
    merge_sigma: float = 2.0           # two tracks closer than this many sigmas are one ...
    merge_distance_m: float = 0.5      # ... or closer than this (one object's echo split in two blobs)

    @property
    def gate(self) -> float:
        return float(chi2.ppf(self.gate_probability, 2))


@dataclass(frozen=True)
class FieldOfView:
    """What the sonar sees on a ping: pose, range interval and bearing limits."""

    sonar_to_world: Transform
    min_range_m: float
    max_range_m: float
    min_bearing_deg: float
    max_bearing_deg: float

    def contains(self, points_world: np.ndarray, margin_deg: float = 0.0) -> np.ndarray:
        """Which world points (N, 3) are inside the fan (horizontally: elevation is unknown)."""
        q = self.sonar_to_world.inverse().apply(np.atleast_2d(points_world))
        r = np.linalg.norm(q, axis=1)
        b = np.degrees(np.arctan2(q[:, 0], q[:, 1]))
        return ((r > self.min_range_m) & (r < 0.98 * self.max_range_m)
                & (b > self.min_bearing_deg + margin_deg) & (b < self.max_bearing_deg - margin_deg))


@dataclass
class Measurements:
    """Detections of one ping placed in the world (parallel arrays)."""

    xy: np.ndarray            # (D, 2) world
    z: np.ndarray             # (D,)
    cov: np.ndarray           # (D, 2, 2)
    snr_db: np.ndarray        # (D,)
    index: np.ndarray         # (D,) index into the ping's detections


def place_detections(range_m: np.ndarray, bearing_deg: np.ndarray, extent_m: np.ndarray, snr_db: np.ndarray,
                     range_resolution_m: float, sonar_to_world: Transform, config: TrackerConfig,
                     elevation_deg: float = 0.0) -> Measurements:
    """(range, bearing) detections -> world positions and their horizontal covariances."""
    r = np.asarray(range_m, dtype=float)
    a = np.radians(np.asarray(bearing_deg, dtype=float))
    e = math.radians(elevation_deg)
    p_s = polar_to_sonar(r, a, np.full_like(r, e))
    p_w = sonar_to_world.apply(p_s.reshape(-1, 3)) if r.size else np.zeros((0, 3))
    ext = np.asarray(extent_m, dtype=float)
    s_r = np.hypot(config.sigma_range_bins * range_resolution_m, config.extent_fraction * ext)
    s_b = np.hypot(math.radians(config.sigma_bearing_deg), config.extent_fraction * ext / np.maximum(r, 0.1))
    s_e = math.radians(config.vertical_aperture_deg) / math.sqrt(12.0)
    # unit vectors in S: radial, azimuthal, elevation; covariance = sum sigma^2 u u^T, rotated into W
    ca, sa, ce, se = np.cos(a), np.sin(a), math.cos(e), math.sin(e)
    u_r = np.stack([ce * sa, ce * ca, np.full_like(a, se)], axis=-1)
    u_a = np.stack([ca, -sa, np.zeros_like(a)], axis=-1)
    u_e = np.stack([-se * sa, -se * ca, np.full_like(a, ce)], axis=-1)
    rot = sonar_to_world.rotation
    cov = np.zeros((r.size, 3, 3))
    for u, s in ((u_r, s_r), (u_a, r * s_b), (u_e, r * s_e)):
        uw = u @ rot.T
        cov += (s ** 2)[:, None, None] * uw[:, :, None] * uw[:, None, :]
    cov2 = cov[:, :2, :2] + np.eye(2) * config.pose_sigma_m ** 2
    return Measurements(p_w[:, :2], p_w[:, 2], cov2, np.asarray(snr_db, dtype=float), np.arange(r.size))


@dataclass
class Track:
    id: int
    x: np.ndarray               # (4,) x, y, vx, vy
    p: np.ndarray               # (4, 4)
    z: float
    born_s: float
    last_hit_s: float
    status: str = TENTATIVE
    hits: int = 1
    z_count: int = 1
    history: deque = field(default_factory=lambda: deque(maxlen=8))  # in-view hit/miss flags
    out_of_view_since: float | None = None
    updated: bool = True
    miss_in_view_s: float = 0.0  # time inside the fan since the last hit
    last_detection: int = -1    # index of the detection that updated it on the last ping (-1: none)

    @property
    def confirmed(self) -> bool:
        return self.status in (CONFIRMED, COASTING)

    @property
    def sigma_xy_m(self) -> float:
        """RMS position uncertainty, sqrt(trace(P_xy) / 2)."""
        return float(math.sqrt(max(0.5 * (self.p[0, 0] + self.p[1, 1]), 0.0)))

    @property
    def position_world(self) -> np.ndarray:
        return np.array([self.x[0], self.x[1], self.z])

    def snapshot(self) -> dict:
        return {"track_id": self.id, "status": self.status, "x_m": float(self.x[0]), "y_m": float(self.x[1]),
                "z_m": float(self.z), "vx_m_s": float(self.x[2]), "vy_m_s": float(self.x[3]),
                "sigma_xy_m": self.sigma_xy_m, "cov_xy": self.p[:2, :2].tolist()}


class MultiTargetTracker:
    """GNN tracker over pings; ``step`` once per ping with that ping's placed detections."""

    def __init__(self, config: TrackerConfig | None = None):
        self.config = config or TrackerConfig()
        self.tracks: list[Track] = []
        self._next_id = 1
        self._time: float | None = None
        self.deleted: list[Track] = []

    # --- filter -----------------------------------------------------------------------
    def _predict(self, dt: float) -> None:
        if not self.tracks or dt <= 0:
            return
        q = self.config.process_noise
        f = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
        qm = q * np.array([[dt ** 3 / 3, 0, dt ** 2 / 2, 0], [0, dt ** 3 / 3, 0, dt ** 2 / 2],
                           [dt ** 2 / 2, 0, dt, 0], [0, dt ** 2 / 2, 0, dt]])
        xs = np.stack([t.x for t in self.tracks]) @ f.T
        ps = f @ np.stack([t.p for t in self.tracks]) @ f.T + qm
        for t, x, p in zip(self.tracks, xs, ps):
            t.x, t.p = x, p

    def step(self, time_s: float, meas: Measurements, fov: FieldOfView | None = None) -> list[Track]:
        """Predict to ``time_s``, associate, update, manage; returns the live tracks."""
        cfg = self.config
        dt = 0.0 if self._time is None else time_s - self._time
        if dt < 0:
            raise ValueError(f"pings out of order: {time_s} s after {self._time} s")
        self._time = time_s
        self._predict(dt)
        n_t, n_d = len(self.tracks), meas.xy.shape[0]
        assigned_t = np.full(n_t, -1)
        gated_any = np.zeros(n_d, dtype=bool)
        if n_t and n_d:
            hx = np.stack([t.x[:2] for t in self.tracks])             # (T, 2)
            hp = np.stack([t.p[:2, :2] for t in self.tracks])          # (T, 2, 2)
            s = hp[:, None] + meas.cov[None]                           # (T, D, 2, 2)
            nu = meas.xy[None] - hx[:, None]                           # (T, D, 2)
            det = s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] * s[..., 1, 0]
            d2 = (s[..., 1, 1] * nu[..., 0] ** 2 - 2 * s[..., 0, 1] * nu[..., 0] * nu[..., 1]
                  + s[..., 0, 0] * nu[..., 1] ** 2) / det
            inside = d2 < cfg.gate
            gated_any = inside.any(axis=0)
            cost = np.where(inside, d2 + np.log(det), _BIG)
            # confirmed tracks first: a tentative track never steals a confirmed one's detection
            prio = np.array([0.0 if t.confirmed else 1e3 for t in self.tracks])[:, None]
            cost = np.where(inside, cost + prio, _BIG)
            rows, cols = linear_sum_assignment(cost)
            ok = cost[rows, cols] < _BIG / 2
            assigned_t[rows[ok]] = cols[ok]
        in_view = (fov.contains(np.stack([t.position_world for t in self.tracks]), cfg.view_margin_deg)
                   if (fov is not None and n_t) else np.ones(n_t, dtype=bool))
        for i, t in enumerate(self.tracks):
            j = assigned_t[i]
            t.updated = j >= 0
            t.last_detection = int(meas.index[j]) if j >= 0 else -1
            if j >= 0:
                self._update(t, meas.xy[j], meas.cov[j], meas.z[j])
                t.last_hit_s = time_s
                t.hits += 1
                t.history.append(True)
                t.out_of_view_since = None
                t.miss_in_view_s = 0.0
            elif in_view[i]:
                t.history.append(False)
                t.out_of_view_since = None
                t.miss_in_view_s += dt
            elif t.out_of_view_since is None:
                t.out_of_view_since = time_s
        # births: strong detections no track gated
        used = np.zeros(n_d, dtype=bool)
        used[assigned_t[assigned_t >= 0]] = True
        taken = np.stack([t.x[:2] for t in self.tracks]) if self.tracks else np.zeros((0, 2))
        for j in np.flatnonzero(~used & ~gated_any & (meas.snr_db >= cfg.init_snr_db)):
            if taken.size and np.min(np.hypot(*(taken - meas.xy[j]).T)) < cfg.merge_distance_m:
                continue  # a second blob of an object already tracked
            self._birth(time_s, meas.xy[j], meas.cov[j], meas.z[j], int(meas.index[j]))
            taken = np.vstack([taken, meas.xy[j][None]])
        self._manage(time_s)
        return list(self.tracks)

    def _update(self, t: Track, xy: np.ndarray, r: np.ndarray, z: float) -> None:
        h = np.zeros((2, 4))
        h[0, 0] = h[1, 1] = 1.0
        s = t.p[:2, :2] + r
        k = t.p[:, :2] @ np.linalg.inv(s)
        t.x = t.x + k @ (xy - t.x[:2])
        ikh = np.eye(4) - k @ h
        t.p = ikh @ t.p @ ikh.T + k @ r @ k.T  # Joseph form: stays symmetric positive
        t.z_count += 1
        t.z += (z - t.z) / min(t.z_count, 20)

    def _birth(self, time_s: float, xy: np.ndarray, r: np.ndarray, z: float, det_index: int) -> None:
        p = np.zeros((4, 4))
        p[:2, :2] = r
        p[2, 2] = p[3, 3] = self.config.initial_speed_sigma ** 2
        t = Track(self._next_id, np.r_[xy, 0.0, 0.0], p, float(z), time_s, time_s)
        t.history = deque([True], maxlen=self.config.confirm_window)
        t.last_detection = det_index
        self._next_id += 1
        self.tracks.append(t)

    def _manage(self, time_s: float) -> None:
        cfg = self.config
        keep = []
        for t in self.tracks:
            misses_possible = cfg.confirm_window - cfg.confirm_hits
            if t.status == TENTATIVE:
                if sum(t.history) >= cfg.confirm_hits:
                    t.status = CONFIRMED
                elif len(t.history) - sum(t.history) > misses_possible:
                    self.deleted.append(t)
                    continue
            else:
                t.status = CONFIRMED if t.updated else COASTING
                if t.miss_in_view_s > cfg.delete_after_s:
                    self.deleted.append(t)
                    continue
            if t.out_of_view_since is not None and time_s - t.out_of_view_since > cfg.max_out_of_view_s:
                self.deleted.append(t)
                continue
            if t.sigma_xy_m > cfg.max_sigma_xy_m:
                self.deleted.append(t)
                continue
            keep.append(t)
        self.tracks = self._merge(keep)

    def _merge(self, tracks: list[Track]) -> list[Track]:
        """Drop the younger of two tracks that sit on one object (an extended echo split in two)."""
        if len(tracks) < 2:
            return tracks
        xy = np.stack([t.x[:2] for t in tracks])
        pc = np.stack([t.p[:2, :2] for t in tracks])
        drop = set()
        lim = self.config.merge_sigma ** 2
        for i in range(len(tracks)):
            for j in range(i + 1, len(tracks)):
                if i in drop or j in drop:
                    continue
                d = xy[i] - xy[j]
                s = pc[i] + pc[j]
                if d @ d < self.config.merge_distance_m ** 2 or d @ np.linalg.solve(s, d) < lim:
                    a, b = tracks[i], tracks[j]
                    older_first = (a.confirmed, -a.id) >= (b.confirmed, -b.id)
                    drop.add(j if older_first else i)
        for k in drop:
            self.deleted.append(tracks[k])
        return [t for k, t in enumerate(tracks) if k not in drop]

    def confirmed_tracks(self) -> list[Track]:
        return [t for t in self.tracks if t.confirmed]
