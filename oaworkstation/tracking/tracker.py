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

Amplitude: each track keeps a running mean of its echo's SNR, and a detection
more than ``snr_drop_db`` weaker than that cannot update it (a steady echo does
not drop by that much from one ping to the next; a speckle spot near a
coasting track's widened gate does, and would otherwise drag the track along
with the vehicle). The reference is forgotten when the sonar's range or mode
changes (``forget_amplitudes``): the SNR of one echo differs between range
settings. A track missed for more than ``reacquire_after_s`` is re-acquired
only by a detection as strong as a new track needs (``init_snr_db``).

Track life: a detection that no track takes starts a tentative track when its
SNR reaches ``init_snr_db`` and it lies outside every track's gate. To be
confirmed a track needs M hits in the last N pings *in which it was inside the
fan*, and it must pass a sequential probability-ratio test (Wald's SPRT) on
its in-view hits and misses: hypothesis H1, a steady echo detected with
probability ``steady_pd`` on every ping, against H0, an intermittent one
(``intermittent_pd``): a fluctuating scatterer near the threshold, such as a
fish of a school (Rayleigh-fluctuating, detected on some pings and not on
others), a patch of speckle, or a wandering track that hops between them.
The score is confirmed at ln((1 - beta) / alpha) and the track dropped at
ln(beta / (1 - alpha)) (alpha = ``false_confirm_probability``, beta =
``missed_confirm_probability``). Sliding M-of-N alone confirms an echo seen
on 60 % of the pings sooner or later; the SPRT does not.
The test is weighted by the clutter density around the track: with mu the
mean number of *other* detections falling in its gate per ping (measured on
the track's own pings, an exponential average), a hit would also happen with
probability 1 - exp(-mu) without any target, so a hit counts for
ln(P1 / P0) with Pi = 1 - (1 - pd_i) exp(-mu): inside a school, where other
fish fall in every gate, hits are worth little and misses as much as ever.
A track is deleted after ``delete_after_s`` seconds of misses while
inside the fan (tentative tracks as soon as the SPRT rejects them), or when it has been out of view for
``max_out_of_view_s``. Out of view (the
range was stepped down, or the vehicle turned away) a track only coasts: that
is what keeps the ids of static targets through range changes and sweeps.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from functools import cached_property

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
    steady_pd: float = 0.9             # SPRT H1: a real target's per-ping detection probability ...
    intermittent_pd: float = 0.6       # ... H0: a fluctuating scatterer's (fish, speckle)
    false_confirm_probability: float = 1e-3   # SPRT alpha
    missed_confirm_probability: float = 0.05  # SPRT beta
    clutter_smoothing: float = 0.2     # weight of a ping in the gate's clutter-count average
    snr_drop_db: float = 6.0           # a detection this much weaker than a track's echo is not its echo
    snr_smoothing: float = 0.2         # weight of a hit in the track's running SNR
    reacquire_after_s: float = 1.0     # missed this long: only a detection of init_snr_db re-acquires it
    coast_velocity_time_s: float = 2.0  # ... and its velocity decays with this time constant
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

    def __post_init__(self) -> None:
        if not 0.0 < self.intermittent_pd < self.steady_pd < 1.0:
            raise ValueError(f"need 0 < intermittent_pd < steady_pd < 1, got {self.intermittent_pd!r} and "
                             f"{self.steady_pd!r}")
        for name in ("false_confirm_probability", "missed_confirm_probability"):
            v = getattr(self, name)
            if not 0.0 < v < 0.5:
                raise ValueError(f"{name} must be in (0, 0.5), got {v!r}")

    @cached_property
    def gate(self) -> float:
        """The chi-square gate (2 dof); cached: scipy's ppf costs about 0.4 ms, every ping."""
        return float(chi2.ppf(self.gate_probability, 2))

    @property
    def confirm_score(self) -> float:
        """SPRT upper threshold ln((1 - beta) / alpha)."""
        return math.log((1.0 - self.missed_confirm_probability) / self.false_confirm_probability)

    @property
    def reject_score(self) -> float:
        """SPRT lower threshold ln(beta / (1 - alpha))."""
        return math.log(self.missed_confirm_probability / (1.0 - self.false_confirm_probability))

    def hit_score(self, clutter_in_gate: float | np.ndarray) -> float | np.ndarray:
        """ln(P1 / P0) of a hit when ``clutter_in_gate`` other detections fall in the gate per ping."""
        keep = np.exp(-np.asarray(clutter_in_gate, dtype=float))
        return np.log((1.0 - (1.0 - self.steady_pd) * keep) / (1.0 - (1.0 - self.intermittent_pd) * keep))

    @property
    def miss_score(self) -> float:
        """ln((1 - pd1) / (1 - pd0)) of a miss (the clutter term cancels)."""
        return math.log((1.0 - self.steady_pd) / (1.0 - self.intermittent_pd))


@dataclass(frozen=True)
class FieldOfView:
    """What the sonar sees on a ping: pose, range interval and bearing limits."""

    sonar_to_world: Transform
    min_range_m: float
    max_range_m: float
    min_bearing_deg: float
    max_bearing_deg: float

    @cached_property
    def world_to_sonar(self) -> Transform:
        return self.sonar_to_world.inverse()

    def contains(self, points_world: np.ndarray, margin_deg: float = 0.0) -> np.ndarray:
        """Which world points (N, 3) are inside the fan (horizontally: elevation is unknown)."""
        q = self.world_to_sonar.apply(np.atleast_2d(points_world))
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
    score: float = 0.0          # SPRT log-likelihood ratio, steady vs intermittent echo
    clutter_in_gate: float = 0.0  # mean number of other detections in its gate per in-view ping
    snr_db: float = math.nan    # running mean of its echo's SNR (NaN: none since the last range change)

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
    def _predict(self, dt: float, time_s: float) -> None:
        """Constant velocity while a track is being hit; once it has been missed for
        ``reacquire_after_s`` its velocity decays (time constant ``coast_velocity_time_s``).

        Static targets are the common case: a track that coasts (out of view, or not seen
        for a while) is far more likely to have stayed than to go on at its last velocity
        estimate, and a velocity integrated over a long coast both moves it away from its
        object and widens its gate until unrelated echoes fall inside and drag it off.
        """
        if not self.tracks or dt <= 0:
            return
        cfg = self.config
        q = cfg.process_noise
        tau = cfg.coast_velocity_time_s
        lost = np.array([time_s - t.last_hit_s > cfg.reacquire_after_s for t in self.tracks])
        decay = np.where(lost, math.exp(-dt / tau), 1.0)                  # (T,)
        reach = np.where(lost, tau * (1.0 - decay), dt)                     # position gain of the velocity
        f = np.zeros((len(self.tracks), 4, 4))
        f[:, 0, 0] = f[:, 1, 1] = 1.0
        f[:, 0, 2] = f[:, 1, 3] = reach
        f[:, 2, 2] = f[:, 3, 3] = decay
        qm = q * np.array([[dt ** 3 / 3, 0, dt ** 2 / 2, 0], [0, dt ** 3 / 3, 0, dt ** 2 / 2],
                           [dt ** 2 / 2, 0, dt, 0], [0, dt ** 2 / 2, 0, dt]])
        xs = np.einsum("tij,tj->ti", f, np.stack([t.x for t in self.tracks]))
        ps = f @ np.stack([t.p for t in self.tracks]) @ f.transpose(0, 2, 1) + qm
        for t, x, p in zip(self.tracks, xs, ps):
            t.x, t.p = x, p

    def step(self, time_s: float, meas: Measurements, fov: FieldOfView | None = None) -> list[Track]:
        """Predict to ``time_s``, associate, update, manage; returns the live tracks."""
        cfg = self.config
        dt = 0.0 if self._time is None else time_s - self._time
        if dt < 0:
            raise ValueError(f"pings out of order: {time_s} s after {self._time} s")
        self._time = time_s
        self._predict(dt, time_s)
        if fov is not None and meas.xy.shape[0]:
            # an echo at the fan's edge is cut by it (its centroid pulled inwards): not used, as tracks
            # there are out of view
            usable = fov.contains(np.c_[meas.xy, meas.z], cfg.view_margin_deg)
            if not usable.all():
                meas = Measurements(meas.xy[usable], meas.z[usable], meas.cov[usable], meas.snr_db[usable],
                                    meas.index[usable])
        n_t, n_d = len(self.tracks), meas.xy.shape[0]
        assigned_t = np.full(n_t, -1)
        gated_any = np.zeros(n_d, dtype=bool)
        in_gate = np.zeros(n_t)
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
            in_gate = inside.sum(axis=1).astype(float)
            ref = np.array([t.snr_db for t in self.tracks])[:, None]
            weak = np.isfinite(ref) & (meas.snr_db[None, :] < ref - cfg.snr_drop_db)
            # a track missed for a while (its gate has grown) is re-acquired only by an echo as strong
            # as a new track needs
            lost = np.array([time_s - t.last_hit_s > cfg.reacquire_after_s for t in self.tracks])[:, None]
            weak |= lost & (meas.snr_db[None, :] < cfg.init_snr_db)
            inside &= ~weak  # counted as clutter around the track, never its echo
            cost = np.where(inside, d2 + np.log(det), _BIG)
            # confirmed tracks first: a tentative track never steals a confirmed one's detection
            prio = np.array([0.0 if t.confirmed else 1e3 for t in self.tracks])[:, None]
            cost = np.where(inside, cost + prio, _BIG)
            rows, cols = linear_sum_assignment(cost)
            ok = cost[rows, cols] < _BIG / 2
            assigned_t[rows[ok]] = cols[ok]
        in_view = (fov.contains(np.stack([t.position_world for t in self.tracks]), cfg.view_margin_deg)
                   if (fov is not None and n_t) else np.ones(n_t, dtype=bool))
        w = cfg.clutter_smoothing
        hit = np.flatnonzero(assigned_t >= 0)
        if hit.size:  # the Kalman updates of every hit track at once
            self._update_many([self.tracks[i] for i in hit], meas.xy[assigned_t[hit]], meas.cov[assigned_t[hit]],
                              meas.z[assigned_t[hit]])
        for i, t in enumerate(self.tracks):
            j = assigned_t[i]
            t.updated = j >= 0
            t.last_detection = int(meas.index[j]) if j >= 0 else -1
            if j >= 0 or in_view[i]:  # the clutter around it, then the SPRT on this ping's hit or miss
                t.clutter_in_gate += w * (in_gate[i] - (1.0 if j >= 0 else 0.0) - t.clutter_in_gate)
                if t.status == TENTATIVE:
                    t.score += float(cfg.hit_score(t.clutter_in_gate)) if j >= 0 else cfg.miss_score
            if j >= 0:
                snr = float(meas.snr_db[j])
                t.snr_db = snr if not math.isfinite(t.snr_db) else t.snr_db + cfg.snr_smoothing * (snr - t.snr_db)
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
            self._birth(time_s, meas.xy[j], meas.cov[j], meas.z[j], int(meas.index[j]), float(meas.snr_db[j]))
            taken = np.vstack([taken, meas.xy[j][None]])
        self._manage(time_s)
        return list(self.tracks)

    def forget_amplitudes(self) -> None:
        """Drop every track's SNR reference (call when the sonar's range or mode changes)."""
        for t in self.tracks:
            t.snr_db = math.nan

    @staticmethod
    def _update_many(tracks: list[Track], xy: np.ndarray, r: np.ndarray, z: np.ndarray) -> None:
        """``_update`` of several tracks in one batch of 4 x 4 products (the per-track numpy calls
        cost more than the arithmetic)."""
        x = np.stack([t.x for t in tracks])                            # (k, 4)
        p = np.stack([t.p for t in tracks])                            # (k, 4, 4)
        s = p[:, :2, :2] + r
        det = s[:, 0, 0] * s[:, 1, 1] - s[:, 0, 1] * s[:, 1, 0]
        s_inv = np.empty_like(s)
        s_inv[:, 0, 0], s_inv[:, 1, 1] = s[:, 1, 1] / det, s[:, 0, 0] / det
        s_inv[:, 0, 1], s_inv[:, 1, 0] = -s[:, 0, 1] / det, -s[:, 1, 0] / det
        k = p[:, :, :2] @ s_inv                                        # (k, 4, 2)
        x = x + np.einsum("kij,kj->ki", k, xy - x[:, :2])
        ikh = np.broadcast_to(np.eye(4), p.shape).copy()
        ikh[:, :, :2] -= k
        p = ikh @ p @ ikh.transpose(0, 2, 1) + k @ r @ k.transpose(0, 2, 1)  # Joseph form
        for t, xi, pi, zi in zip(tracks, x, p, z):
            t.x, t.p = xi, pi
            t.z_count += 1
            t.z += (float(zi) - t.z) / min(t.z_count, 20)

    def _birth(self, time_s: float, xy: np.ndarray, r: np.ndarray, z: float, det_index: int,
               snr_db: float = math.nan) -> None:
        p = np.zeros((4, 4))
        p[:2, :2] = r
        p[2, 2] = p[3, 3] = self.config.initial_speed_sigma ** 2
        t = Track(self._next_id, np.r_[xy, 0.0, 0.0], p, float(z), time_s, time_s)
        t.score = float(self.config.hit_score(0.0))
        t.snr_db = float(snr_db)
        t.history = deque([True], maxlen=self.config.confirm_window)
        t.last_detection = det_index
        self._next_id += 1
        self.tracks.append(t)

    def _manage(self, time_s: float) -> None:
        cfg = self.config
        keep = []
        for t in self.tracks:
            if t.status == TENTATIVE:
                if sum(t.history) >= cfg.confirm_hits and t.score >= cfg.confirm_score:
                    t.status = CONFIRMED
                elif t.score <= cfg.reject_score:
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
        # every pair at once: squared distance and Mahalanobis distance (closed-form 2 x 2 inverse)
        d = xy[:, None] - xy[None]                                   # (T, T, 2)
        s = pc[:, None] + pc[None]                                   # (T, T, 2, 2)
        det = s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] * s[..., 1, 0]
        m2 = (s[..., 1, 1] * d[..., 0] ** 2 - 2 * s[..., 0, 1] * d[..., 0] * d[..., 1]
              + s[..., 0, 0] * d[..., 1] ** 2) / np.maximum(det, 1e-18)
        close = (np.einsum("ijk,ijk->ij", d, d) < self.config.merge_distance_m ** 2) | (m2 < self.config.merge_sigma ** 2)
        drop: set[int] = set()
        for i, j in zip(*np.nonzero(np.triu(close, 1))):  # few pairs: in index order, as before
            if i in drop or j in drop:
                continue
            a, b = tracks[i], tracks[j]
            older_first = (a.confirmed, -a.id) >= (b.confirmed, -b.id)
            drop.add(int(j) if older_first else int(i))
        for k in drop:
            self.deleted.append(tracks[k])
        return [t for k, t in enumerate(tracks) if k not in drop]

    def confirmed_tracks(self) -> list[Track]:
        return [t for t in self.tracks if t.confirmed]
