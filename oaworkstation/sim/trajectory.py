"""Seeded, reproducible vehicle trajectories in the simulated pool.

A trajectory is the vehicle body's pose sampled at 100 Hz: position in the world
(ENU, z up) and roll/pitch/yaw as ArduSub reports them (body FRD relative to
NED, yaw = heading clockwise from North = world +y). Poses between samples are
interpolated. Every sensor renders from this one motion.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from oaworkstation.geometry.camera import project
from oaworkstation.geometry.sonar import sonar_to_polar
from oaworkstation.geometry.transforms import Transform
from oaworkstation.sim.rig import Rig
from oaworkstation.sim.world import PoolWorld

SAMPLE_RATE_HZ = 100.0
# world (ENU: x East, y North, z up) from NED
WORLD_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
GRAVITY_WORLD = np.array([0.0, 0.0, -9.80665])


def body_rotation_world(roll: npt.ArrayLike, pitch: npt.ArrayLike, yaw: npt.ArrayLike) -> np.ndarray:
    """(N, 3, 3) body(FRD)->world(ENU) rotations from NED Euler angles (ZYX)."""
    roll, pitch, yaw = (np.atleast_1d(np.asarray(a, dtype=float)) for a in (roll, pitch, yaw))
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    r = np.empty(roll.shape + (3, 3))
    # R_ned_body = Rz(yaw) Ry(pitch) Rx(roll)
    r[..., 0, 0] = cy * cp
    r[..., 0, 1] = cy * sp * sr - sy * cr
    r[..., 0, 2] = cy * sp * cr + sy * sr
    r[..., 1, 0] = sy * cp
    r[..., 1, 1] = sy * sp * sr + cy * cr
    r[..., 1, 2] = sy * sp * cr - cy * sr
    r[..., 2, 0] = -sp
    r[..., 2, 1] = cp * sr
    r[..., 2, 2] = cp * cr
    return WORLD_FROM_NED @ r


def euler_from_body_rotation(body_to_world_rotation: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`body_rotation_world` for one rotation: (roll, pitch, yaw) radians."""
    r = WORLD_FROM_NED.T @ np.asarray(body_to_world_rotation)
    pitch = float(np.arcsin(np.clip(-r[2, 0], -1, 1)))
    roll = float(np.arctan2(r[2, 1], r[2, 2]))
    yaw = float(np.arctan2(r[1, 0], r[0, 0]))
    return roll, pitch, yaw


def _min_jerk(tau: np.ndarray) -> np.ndarray:
    tau = np.clip(tau, 0.0, 1.0)
    return tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)


@dataclass
class Trajectory:
    """Body pose samples; ``station`` is the fixed-station index or -1 while moving."""

    t: np.ndarray
    position_world: np.ndarray  # (N, 3)
    rpy: np.ndarray  # (N, 3) roll, pitch, yaw radians (NED)
    station: np.ndarray  # (N,) int
    name: str = "custom"
    _acc: np.ndarray | None = field(default=None, init=False, repr=False)

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def _interp(self, ts, values) -> np.ndarray:
        ts = np.clip(np.asarray(ts, dtype=float), self.t[0], self.t[-1])
        return np.stack([np.interp(ts, self.t, values[:, k]) for k in range(values.shape[1])], axis=-1)

    def body_state(self, ts) -> tuple[np.ndarray, np.ndarray]:
        """(positions (M, 3), rpy (M, 3)) at times ts."""
        return self._interp(ts, self.position_world), self._interp(ts, self.rpy)

    def body_to_world_matrices(self, ts) -> np.ndarray:
        pos, rpy = self.body_state(np.atleast_1d(ts))
        m = np.tile(np.eye(4), (len(pos), 1, 1))
        m[:, :3, :3] = body_rotation_world(rpy[:, 0], rpy[:, 1], rpy[:, 2])
        m[:, :3, 3] = pos
        return m

    def body_to_world(self, t: float) -> Transform:
        return Transform.from_matrix(self.body_to_world_matrices([t])[0])

    def station_at(self, t: float) -> int:
        i = int(np.clip(np.searchsorted(self.t, t), 0, len(self.t) - 1))
        return int(self.station[i])

    def station_intervals(self) -> list[tuple[int, float, float]]:
        """(station index, start, end) of every fixed station."""
        out = []
        s = self.station
        edges = np.flatnonzero(np.diff(np.r_[-2, s, -2]) != 0)
        for a, b in zip(edges[:-1], edges[1:]):
            if s[a] >= 0:
                out.append((int(s[a]), float(self.t[a]), float(self.t[b - 1])))
        return out

    def acceleration_world(self, ts) -> np.ndarray:
        if self._acc is None:
            dt = 1.0 / SAMPLE_RATE_HZ
            vel = np.gradient(self.position_world, dt, axis=0)
            self._acc = np.gradient(vel, dt, axis=0)
        return self._interp(ts, self._acc)

    def angular_velocity_body(self, ts) -> np.ndarray:
        """Body-frame angular rate (M, 3) rad/s from the rotation's derivative."""
        ts = np.atleast_1d(np.asarray(ts, dtype=float))
        h = 0.5 / SAMPLE_RATE_HZ
        r0 = self.body_to_world_matrices(ts - h)[:, :3, :3]
        r1 = self.body_to_world_matrices(ts + h)[:, :3, :3]
        d = np.einsum("nji,njk->nik", r0, r1)  # R0^T R1 ~ I + [w] 2h
        w = np.stack([d[:, 2, 1] - d[:, 1, 2], d[:, 0, 2] - d[:, 2, 0], d[:, 1, 0] - d[:, 0, 1]], axis=-1)
        return w / (4.0 * h)

    # persistence ----------------------------------------------------------
    def write_camera_csv(self, path: Path, camera_to_body: Transform, rate_hz: float = SAMPLE_RATE_HZ) -> None:
        """ground_truth/trajectory.csv: timestamp, camera_to_world as 12 numbers (3x4 row-major)."""
        ts = np.arange(0.0, self.duration + 1e-9, 1.0 / rate_hz)
        b2w = self.body_to_world_matrices(ts)
        c2w = b2w @ camera_to_body.matrix
        tmp = Path(str(path) + ".part")
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["timestamp_s"] + [f"r{i}{j}" if j < 3 else f"t{i}" for i in range(3) for j in range(4)]
                       + ["station"])
            for t, m in zip(ts, c2w):
                w.writerow([f"{t:.6f}"] + [f"{v:.9f}" for v in m[:3, :4].reshape(-1)] + [self.station_at(t)])
        tmp.replace(path)


def read_camera_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps (N,), camera_to_world (N, 4, 4)) from a ground_truth/trajectory.csv."""
    rows = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    m = np.tile(np.eye(4), (len(rows), 1, 1))
    m[:, :3, :4] = rows[:, 1:13].reshape(-1, 3, 4)
    return rows[:, 0], m


# ---------------------------------------------------------------- generators
def _sample(segments: list[tuple[float, np.ndarray, np.ndarray, int]], name: str) -> Trajectory:
    """segments: (duration, start_state(6), end_state(6), station) joined by min-jerk."""
    ts, states, stations = [], [], []
    t0 = 0.0
    for dur, a, b, st in segments:
        n = max(2, int(round(dur * SAMPLE_RATE_HZ)))
        tau = np.arange(n) / n
        s = _min_jerk(tau)[:, None] if st < 0 else np.zeros((n, 1))
        states.append(a + (b - a) * s if st < 0 else np.repeat(a[None], n, axis=0))
        ts.append(t0 + tau * dur)
        stations.append(np.full(n, st))
        t0 += dur
    last = segments[-1]
    ts.append(np.array([t0]))
    states.append(last[2][None] if last[3] < 0 else last[1][None])
    stations.append(np.array([last[3]]))
    x = np.concatenate(states)
    t = np.concatenate(ts)
    return Trajectory(t=t, position_world=x[:, :3], rpy=x[:, 3:], station=np.concatenate(stations), name=name)


def _wrap_towards(yaw: float, ref: float) -> float:
    return ref + (yaw - ref + np.pi) % (2 * np.pi) - np.pi


def cylinders_visible(world: PoolWorld, rig: Rig, body_to_world: Transform, sonar_range_m: float = 2.0,
                      horizontal_aperture_deg: float = 130.0, vertical_aperture_deg: float = 20.0,
                      margin_px: float = 25.0) -> bool:
    """True when every cylinder is inside both images and well inside the sonar fan."""
    _, tops = world.cylinder_array()
    camera_to_world = body_to_world @ rig.camera_to_body
    world_to_camera = camera_to_world.inverse()
    left, right = rig.underwater_intrinsics("VGA")
    p_left = world_to_camera.apply(tops)
    p_right = rig.right_from_left.apply(p_left)
    for p, cam in ((p_left, left), (p_right, right)):
        px = project(p, cam)
        if not np.all(np.isfinite(px)):
            return False
        if np.any(px[:, 0] < margin_px) or np.any(px[:, 0] > cam.width - margin_px):
            return False
        if np.any(px[:, 1] < margin_px) or np.any(px[:, 1] > cam.height - margin_px):
            return False
    world_to_sonar = (camera_to_world @ rig.sonar_to_camera).inverse()
    rng, az, el = sonar_to_polar(world_to_sonar.apply(tops))
    if np.any(rng > sonar_range_m - 0.12) or np.any(rng < 0.4):
        return False
    if np.any(np.abs(np.degrees(az)) > horizontal_aperture_deg / 2 - 8):
        return False
    if np.any(np.abs(np.degrees(el)) > vertical_aperture_deg / 2 - 1.0):
        return False
    # distinct blobs: every pair apart by > 8 cm in the fan plane
    fan = np.stack([rng * np.sin(az), rng * np.cos(az)], axis=1)
    d = np.linalg.norm(fan[:, None] - fan[None], axis=-1) + np.eye(len(fan)) * 10
    return bool(np.all(d > 0.08))


def _in_tank(world: PoolWorld, xy: np.ndarray, margin: float = 0.3) -> bool:
    return bool(np.all(xy >= world.tank_min_xy + margin) and np.all(xy <= world.tank_max_xy - margin))


def fixed_stations(world: PoolWorld, rig: Rig, duration_s: float = 60.0, n_stations: int | None = None,
                   seed: int = 0, hold_fraction: float = 0.6, sonar_range_m: float = 2.0) -> Trajectory:
    """The paper's calibration: the ROV still at stations that see all five cylinders.

    Stations vary in viewing direction, distance, height and vehicle pitch; the
    vehicle moves between them with minimum-jerk transits.
    """
    rng = np.random.default_rng(seed)
    if n_stations is None:
        n_stations = max(6, int(duration_s // 10))
    _, tops = world.cylinder_array()
    centre = tops[:, :2].mean(axis=0)
    states: list[np.ndarray] = []
    tries = 0
    # stratified distances so the stations really differ in range; heights follow
    # (the 20-degree vertical aperture ties the height to the distance)
    distances = np.linspace(1.0, 1.5, n_stations)
    rng.shuffle(distances)
    height_fraction = np.linspace(0.0, 1.0, n_stations)
    rng.shuffle(height_fraction)
    while len(states) < n_stations:
        tries += 1
        if tries > 20000:
            raise RuntimeError(f"could not find {n_stations} stations seeing all cylinders (seed {seed})")
        k = len(states)
        beta = rng.uniform(-np.pi, np.pi)
        dist = distances[k] + rng.uniform(-0.04, 0.04)
        # feasible camera heights grow with distance (measured: 0.45 m at 1.0 m, 0.75 m at 1.5 m)
        h_max = 0.45 + 0.6 * (dist - 1.0)
        q = np.clip(height_fraction[k] + rng.uniform(-0.15, 0.15), 0.0, 1.0)
        h_cam = 0.34 + q * (h_max - 0.34)
        xy = centre - dist * np.array([np.cos(beta), np.sin(beta)])
        if not _in_tank(world, xy):
            continue
        toward = centre - xy
        yaw = np.arctan2(toward[0], toward[1]) + np.radians(rng.uniform(-8, 8))
        pitch = np.radians(rng.uniform(-7, 7))
        roll = np.radians(rng.uniform(-3, 3))
        # body z so that the camera is at h_cam above the plate
        r = body_rotation_world(roll, pitch, yaw)[0]
        cam_offset_world = r @ np.asarray(rig.camera_position_body_m)
        pos = np.array([xy[0], xy[1], h_cam - cam_offset_world[2]])
        if pos[2] > world.water_surface_z_m - 0.15:
            continue
        b2w = Transform(r, pos)
        if not cylinders_visible(world, rig, b2w, sonar_range_m=sonar_range_m):
            continue
        st = np.concatenate([pos, [roll, pitch, yaw]])
        if any(np.linalg.norm(st[:2] - s[:2]) < 0.2 for s in states):
            continue
        states.append(st)
    # order stations to keep transits short (greedy nearest neighbour)
    order = [0]
    rest = list(range(1, n_stations))
    while rest:
        last = states[order[-1]]
        j = min(rest, key=lambda i: np.linalg.norm(states[i][:2] - last[:2]))
        order.append(j)
        rest.remove(j)
    states = [states[i] for i in order]
    for i in range(1, len(states)):
        states[i][5] = _wrap_towards(states[i][5], states[i - 1][5])
    period = duration_s / n_stations
    hold = period * hold_fraction
    transit = period - hold
    segments = []
    for i, st in enumerate(states):
        segments.append((hold, st, st, i))
        if i + 1 < len(states):
            segments.append((transit, st, states[i + 1], -1))
    # the last station holds for the remaining time
    segments[-1] = (hold + transit, states[-1], states[-1], len(states) - 1)
    return _sample(segments, "pool-calibration")


CAMERA_WALL_CLEARANCE_M = 0.4


def lawnmower(world: PoolWorld, rig: Rig, duration_s: float = 60.0, seed: int = 0, height_m: float = 0.85,
              n_lines: int = 4) -> Trajectory:
    """A lawnmower survey over the plate with gentle pitch and roll (view diversity for calibration).

    The legs and the steps between them keep the camera (``rig.camera_position_body_m`` ahead of the
    body's centre, whatever the heading in a turn) ``CAMERA_WALL_CLEARANCE_M`` from the tank's walls:
    nearer, stereo has no depth (the ZED2's minimum is 0.3 m) and a pilot would not fly there.
    """
    rng = np.random.default_rng(seed)
    reach = CAMERA_WALL_CLEARANCE_M + float(np.hypot(*rig.camera_position_body_m[:2]))
    lo, hi = world.tank_min_xy + reach, world.tank_max_xy - reach
    x0, x1 = max(-0.55, float(lo[0])), min(world.plate_size_m[0] + 0.3, float(hi[0]))
    ys = np.linspace(max(-0.1, float(lo[1])), min(world.plate_size_m[1] - 0.1, float(hi[1])), n_lines)
    corners: list[tuple[float, float]] = []
    for i, y in enumerate(ys):
        a, b = (x0, x1) if i % 2 == 0 else (x1, x0)
        corners += [(a, y), (b, y)]
    waypoints = np.array(corners)
    seg_len = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    total = seg_len.sum()
    t_wp = np.concatenate([[0.0], np.cumsum(seg_len)]) / total * duration_s
    n = max(2, int(round(duration_s * SAMPLE_RATE_HZ)) + 1)
    t = np.linspace(0.0, duration_s, n)
    # position along the polyline with min-jerk within each leg (stops at the turns)
    pos = np.empty((n, 3))
    yaw = np.empty(n)
    for k in range(len(waypoints) - 1):
        m = (t >= t_wp[k]) & (t <= t_wp[k + 1])
        tau = (t[m] - t_wp[k]) / max(t_wp[k + 1] - t_wp[k], 1e-9)
        s = _min_jerk(tau)[:, None]
        pos[m, :2] = waypoints[k] + (waypoints[k + 1] - waypoints[k]) * s
        d = waypoints[k + 1] - waypoints[k]
        yaw[m] = np.arctan2(d[0], d[1])
    yaw = np.unwrap(yaw)
    # smooth the heading turns over 2 s
    kern = np.ones(int(2 * SAMPLE_RATE_HZ)) / (2 * SAMPLE_RATE_HZ)
    yaw = np.convolve(np.pad(yaw, (len(kern) // 2, len(kern) - len(kern) // 2 - 1), mode="edge"), kern, "valid")
    phase = rng.uniform(0, 2 * np.pi, 3)
    pitch = np.radians(9.0) * np.sin(2 * np.pi * t / 11.0 + phase[0])
    roll = np.radians(6.0) * np.sin(2 * np.pi * t / 7.0 + phase[1])
    pos[:, 2] = height_m + 0.12 * np.sin(2 * np.pi * t / 17.0 + phase[2])
    return Trajectory(t=t, position_world=pos, rpy=np.stack([roll, pitch, yaw], axis=1),
                      station=np.full(n, -1), name="pool-survey")


def approach(world: PoolWorld, rig: Rig, target_id: int = 1, duration_s: float = 30.0, seed: int = 0,
             start_distance_m: float = 2.2, end_distance_m: float = 0.6) -> Trajectory:
    """Approach a cylinder head-on from far to close (the pilot-assist scenario)."""
    rng = np.random.default_rng(seed)
    top = world.cylinder(target_id).top_center_world
    # start from the side with the most room (the tank's long axis), jittered by the seed
    best: tuple[float, np.ndarray] | None = None  # (room, direction)
    for beta in np.radians([180.0, 0.0, 90.0, -90.0]) + rng.uniform(-0.25, 0.25):
        u = np.array([np.cos(beta), np.sin(beta)])
        room = max((d for d in np.linspace(end_distance_m + 0.3, start_distance_m, 30)
                    if _in_tank(world, top[:2] + d * u, margin=0.25)), default=0.0)
        if best is None or room > best[0]:
            best = (room, u)
    assert best is not None  # the first heading always sets it
    d0, u = best
    start_xy, end_xy = top[:2] + d0 * u, top[:2] + end_distance_m * u
    yaw = np.arctan2(-u[0], -u[1])
    a = np.array([start_xy[0], start_xy[1], 0.9, 0.0, 0.0, yaw])
    b = np.array([end_xy[0], end_xy[1], 0.45, 0.0, np.radians(-5), yaw])
    return _sample([(duration_s * 0.1, a, a, 0), (duration_s * 0.8, a, b, -1), (duration_s * 0.1, b, b, 1)],
                   "approach")


def plate_survey(world: PoolWorld, rig: Rig, duration_s: float = 120.0, seed: int = 0, height_m: float = 0.55,
                 n_lines: int = 4, return_to_start: bool = False) -> Trajectory:
    """A survey that keeps the plate in the camera's view: constant heading (+x), crabbing between lines.

    For visual SLAM tests: the lawnmower's heading turns sweep the view off the plate
    onto blank water. Here the vehicle faces +x all along, runs the legs forwards and
    backwards and steps sideways between them; the forward-looking, tilted camera sees
    the plate ahead. ``return_to_start`` adds a last leg back to the first waypoint
    (a loop for loop-closure tests).
    """
    rng = np.random.default_rng(seed)
    look_ahead = height_m / np.tan(np.radians(rig.tilt_down_deg))
    x0 = 0.25 - look_ahead * 0.6
    x1 = world.plate_size_m[0] - look_ahead - 0.1
    ys = np.linspace(0.25, world.plate_size_m[1] - 0.25, n_lines)
    corners: list[tuple[float, float]] = []
    for i, y in enumerate(ys):
        a, b = (x0, x1) if i % 2 == 0 else (x1, x0)
        corners += [(a, y), (b, y)]
    if return_to_start:
        corners.append(corners[0])
    waypoints = np.array(corners)
    seg_len = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    t_wp = np.concatenate([[0.0], np.cumsum(seg_len)]) / seg_len.sum() * duration_s
    n = max(2, int(round(duration_s * SAMPLE_RATE_HZ)) + 1)
    t = np.linspace(0.0, duration_s, n)
    pos = np.empty((n, 3))
    for k in range(len(waypoints) - 1):
        m = (t >= t_wp[k]) & (t <= t_wp[k + 1])
        tau = (t[m] - t_wp[k]) / max(t_wp[k + 1] - t_wp[k], 1e-9)
        pos[m, :2] = waypoints[k] + (waypoints[k + 1] - waypoints[k]) * _min_jerk(tau)[:, None]
    phase = rng.uniform(0, 2 * np.pi, 4)
    yaw = np.pi / 2 + np.radians(6.0) * np.sin(2 * np.pi * t / 13.0 + phase[3])  # NED yaw: +x is east
    pitch = np.radians(5.0) * np.sin(2 * np.pi * t / 11.0 + phase[0])
    roll = np.radians(4.0) * np.sin(2 * np.pi * t / 7.0 + phase[1])
    pos[:, 2] = height_m + 0.06 * np.sin(2 * np.pi * t / 17.0 + phase[2])
    return Trajectory(t=t, position_world=pos, rpy=np.stack([roll, pitch, yaw], axis=1),
                      station=np.full(n, -1), name="pool-plate-survey")
