"""A replica of the paper's pool calibration (section 6) as observations with known truth.

The five cylinders of the simulated pool (oaworkstation.sim.world) are seen
from ROV stations chosen so that every cylinder lies in both the left image
and the sonar fan (2 m range, 130 x 20 deg at 750 kHz); the rig is the
simulator's default (oaworkstation.sim.rig: sonar_to_camera = the paper's
Table 4 in the OpenCV frame). Each observation is the cylinder top's exact
(range, azimuth) plus Gaussian noise and its camera-frame coordinates plus
noise, exactly what the adjustment assumes. Used by the Monte Carlo tests and
the benchmarks; no image is rendered.

Layouts: "paper" = stations at about one height with little pitch (the
paper's four views); "spread" = stations spread in tilt and height (the views
the weak-geometry warnings ask for).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from oaworkstation.calibration.observations import Observation, ObservationSet, PlateOnset
from oaworkstation.geometry.camera import project
from oaworkstation.geometry.rotations import OPENCV_FROM_PHOTOGRAMMETRIC
from oaworkstation.geometry.sonar import sonar_to_polar
from oaworkstation.geometry.transforms import Transform
from oaworkstation.sim.rig import Rig
from oaworkstation.sim.trajectory import body_rotation_world
from oaworkstation.sim.world import PoolWorld, make_pool_world
from oaworkstation.specs import M750D_LF


@dataclass
class Replica:
    observations: ObservationSet
    truth: np.ndarray  # (7,) tx, ty, tz, omega, phi, kappa (deg), scale in the set's convention
    camera_to_world: list[Transform]
    gross_error_index: int | None = None
    gross_error_component: str | None = None


def truth_vector(rig: Rig, convention: str = "opencv") -> np.ndarray:
    s2c = rig.sonar_to_camera
    if convention == "photogrammetric":
        d = OPENCV_FROM_PHOTOGRAMMETRIC  # its own inverse
        s2c = Transform(d @ s2c.rotation, d @ s2c.translation, s2c.scale)
    return np.array([*s2c.translation, *s2c.opk(degrees=True), s2c.scale])


def _visible(world_to_camera: Transform, world_to_sonar: Transform, tops: np.ndarray, rig: Rig,
             range_m: float, h_ap: float, v_ap: float, margin_deg: float) -> bool:
    p_c = world_to_camera.apply(tops)
    left, _ = rig.underwater_intrinsics("VGA")
    px = project(p_c, left)
    if not np.all(np.isfinite(px)) or np.any(p_c[:, 2] <= 0.2):
        return False
    if np.any(px[:, 0] < 20) or np.any(px[:, 0] > left.width - 20) or np.any(px[:, 1] < 20) \
            or np.any(px[:, 1] > left.height - 20):
        return False
    rng, az, el = sonar_to_polar(world_to_sonar.apply(tops))
    if np.any(rng > range_m - 0.05) or np.any(rng < 0.5):
        return False
    if np.any(np.abs(np.degrees(az)) > h_ap / 2 - 5):
        return False
    return not np.any(np.abs(np.degrees(el)) > v_ap / 2 - margin_deg)


def station_poses(rng: np.random.Generator, n_views: int, layout: str, world: PoolWorld, rig: Rig,
                  range_m: float = 2.0, vertical_aperture_deg: float = 20.0) -> list[Transform]:
    """camera_to_world of n_views stations that see all cylinders in both sensors."""
    _, tops = world.cylinder_array()
    centre = tops[:, :2].mean(axis=0)
    lo, hi = world.tank_min_xy + 0.2, world.tank_max_xy - 0.2
    poses: list[Transform] = []
    tries = 0
    while len(poses) < n_views:
        tries += 1
        if tries > 200000:
            raise RuntimeError(f"could not place {n_views} {layout} stations")
        k = len(poses)
        if layout == "paper":
            # like the paper: about one height, level vehicle, different directions
            height = rng.uniform(0.60, 0.70)
            pitch = rng.uniform(-3, 3)
            dist = rng.uniform(1.1, 1.5)
            yaw_off = rng.uniform(-10, 10)
        elif layout == "spread":
            # pitch stratified over the views (tilt), distance free (range), the height chosen below
            frac = (k + rng.uniform()) / n_views if tries < 20000 else rng.uniform()
            pitch = -15.0 + 30.0 * frac
            height = 0.6
            dist = rng.uniform(0.5, 1.9)
            yaw_off = rng.choice([-1.0, 1.0]) * rng.uniform(0, 35)  # the cluster across the fan
        else:
            raise ValueError(f"unknown layout {layout!r} (paper or spread)")
        beta = rng.uniform(-np.pi, np.pi)
        xy = centre - dist * np.array([np.cos(beta), np.sin(beta)])
        if np.any(xy < lo) or np.any(xy > hi):
            continue
        toward = centre - xy
        yaw = math.atan2(toward[0], toward[1]) + math.radians(yaw_off)
        roll = math.radians(rng.uniform(-3, 3))
        r = body_rotation_world(roll, math.radians(pitch), yaw)[0]
        b2w = Transform(r, np.zeros(3))
        c2w = b2w @ rig.camera_to_body
        pos = np.array([xy[0], xy[1], height]) - c2w.translation
        b2w = Transform(r, pos)
        c2w = b2w @ rig.camera_to_body
        if layout == "spread":
            # choose the height that puts the cluster high (even views) or low (odd views) in the
            # beam: boresight depression (tilt - pitch) minus the cluster's depression = its elevation
            s2w = c2w @ rig.sonar_to_camera
            boresight = s2w.apply_vector(np.array([0.0, 1.0, 0.0]))
            depression = math.degrees(math.asin(-boresight[2]))
            target_el = (1.0 if k % 2 == 0 else -1.0) * rng.uniform(2.5, 5.5)
            d_s = float(np.linalg.norm(centre - s2w.translation[:2]))
            z_s = float(tops[:, 2].mean()) + d_s * math.tan(math.radians(depression - target_el))
            b2w = Transform(r, pos + np.array([0.0, 0.0, z_s - s2w.translation[2]]))
            c2w = b2w @ rig.camera_to_body
            if c2w.translation[2] < 0.25:
                continue
        if c2w.translation[2] > world.water_surface_z_m - 0.1:
            continue
        s2w = c2w @ rig.sonar_to_camera
        if s2w.translation[2] > world.water_surface_z_m - 0.1:
            continue
        if _visible(c2w.inverse(), s2w.inverse(), tops, rig, range_m, M750D_LF.horizontal_aperture_deg,
                    vertical_aperture_deg, 1.0):
            if layout == "spread" and tries < 20000:
                el = np.degrees(sonar_to_polar(s2w.inverse().apply(tops))[2]).mean()
                if (el < 2.0) if k % 2 == 0 else (el > -2.0):
                    continue
            poses.append(c2w)
            tries = 0
    return poses


def make_replica(seed: int, n_views: int = 4, layout: str = "paper", *, sigma_range_m: float = 0.004,
                 sigma_azimuth_deg: float = 0.3, sigma_xyz_m: float = 0.003, range_m: float = 2.0,
                 vertical_aperture_deg: float = 20.0, gross_error_sigmas: float = 0.0,
                 gross_error_component: str = "range", convention: str = "opencv",
                 rig: Rig | None = None, world: PoolWorld | None = None, onset_beams: int = 0,
                 sigma_onset_m: float = 0.01, onset_elevation_deg: float | None = None,
                 clock_offset_s: float = 0.0, moving: bool = False) -> Replica:
    """Noisy observations of the five cylinders from n_views stations (5 n_views rows).

    ``onset_beams`` > 0 adds that many plate-onset rows per view: the range at which the ray at the
    beam's bearing and ``onset_elevation_deg`` (default: the lower -3 dB edge, -aperture/2) meets the
    plate's plane z = 0, plus Gaussian noise. ``moving`` gives every view an apparent motion (the
    vehicle translating at 0.1-0.3 m/s and yawing at 5-15 deg/s) and every row its velocity; the
    camera coordinates are then taken ``clock_offset_s`` after the sonar's instant.
    """
    rng = np.random.default_rng(seed)
    rig = rig or Rig()
    world = world or make_pool_world(0)
    ids, tops = world.cylinder_array()
    poses = station_poses(rng, n_views, layout, world, rig, range_m, vertical_aperture_deg)
    rows: list[Observation] = []
    gross_idx = None
    n = n_views * len(ids)
    if gross_error_sigmas:
        gross_idx = int(rng.integers(n))
    i = 0
    onsets: list[PlateOnset] = []
    edge = math.radians(-vertical_aperture_deg / 2 if onset_elevation_deg is None else onset_elevation_deg)
    for j, c2w in enumerate(poses):
        w2c = c2w.inverse()
        p_c = w2c.apply(tops)
        p_s = rig.sonar_to_camera.inverse().apply(p_c)
        rho, az, _ = sonar_to_polar(p_s)
        vel = np.zeros_like(p_c)
        if moving:
            # camera-frame rate of the targets: -(w x p) - v for camera velocity v and rate w
            speed = rng.uniform(0.1, 0.3) * _unit(rng.normal(size=3))
            yaw_rate = math.radians(rng.uniform(5, 15)) * rng.choice([-1.0, 1.0])
            w_cam = w2c.rotation @ np.array([0.0, 0.0, yaw_rate])  # world-vertical axis in the camera
            vel = -np.cross(w_cam, p_c) - speed
        if onset_beams:
            onsets += _plate_onsets(rng, j + 1, w2c, rig, onset_beams, edge, range_m, sigma_onset_m, convention)
        for t, tid in enumerate(ids):
            r_obs = rho[t] + rng.normal(0, sigma_range_m)
            a_obs = math.degrees(az[t]) + rng.normal(0, sigma_azimuth_deg)
            xyz = p_c[t] + clock_offset_s * vel[t] + rng.normal(0, sigma_xyz_m, 3)
            v_row = vel[t].copy()
            if i == gross_idx:
                sign = rng.choice([-1.0, 1.0])
                if gross_error_component == "range":
                    r_obs += sign * gross_error_sigmas * sigma_range_m
                elif gross_error_component == "azimuth":
                    a_obs += sign * gross_error_sigmas * sigma_azimuth_deg
                else:
                    raise ValueError(f"gross_error_component must be range or azimuth, not {gross_error_component!r}")
            if convention == "photogrammetric":
                xyz = OPENCV_FROM_PHOTOGRAMMETRIC @ xyz
                v_row = OPENCV_FROM_PHOTOGRAMMETRIC @ v_row
            rows.append(Observation(frame=j + 1, target=int(tid), range_m=float(r_obs), azimuth_deg=float(a_obs),
                                    xyz_m=(float(xyz[0]), float(xyz[1]), float(xyz[2])),
                                    velocity_xyz_m_s=(float(v_row[0]), float(v_row[1]), float(v_row[2]))
                                    if moving else None,
                                    source=f"replica seed {seed} view {j + 1} target {tid}"))
            i += 1
    obs = ObservationSet(rows, convention=convention, source=f"replica (seed {seed}, {n_views} {layout} views)",
                         vertical_aperture_deg=vertical_aperture_deg, plate_onsets=onsets)
    return Replica(obs, truth_vector(rig, convention), poses, gross_idx,
                   gross_error_component if gross_error_sigmas else None)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _plate_onsets(rng: np.random.Generator, frame: int, world_to_camera: Transform, rig: Rig, n_beams: int,
                  edge_rad: float, range_m: float, sigma_m: float, convention: str) -> list[PlateOnset]:
    """Onset rows of one view: rays at the edge elevation over the fan meeting the plane z = 0."""
    camera_to_world = world_to_camera.inverse()
    sonar_to_world = camera_to_world @ rig.sonar_to_camera
    half = math.radians(M750D_LF.horizontal_aperture_deg / 2 - 2.0)
    theta = np.linspace(-half, half, n_beams)
    u = np.stack([math.cos(edge_rad) * np.sin(theta), math.cos(edge_rad) * np.cos(theta),
                  np.full(n_beams, math.sin(edge_rad))], axis=1)
    d_w = sonar_to_world.apply_vector(u)
    o_w = sonar_to_world.translation
    with np.errstate(divide="ignore", invalid="ignore"):
        r = -o_w[2] / d_w[:, 2] / sonar_to_world.scale
    ok = np.isfinite(r) & (r > 0.3) & (r < range_m - 0.05)
    # the plane z = 0 in the camera frame: n_c . X_c = d_c
    n_c = world_to_camera.rotation @ np.array([0.0, 0.0, 1.0])
    d_c = float(n_c @ world_to_camera.translation)
    if convention == "photogrammetric":
        n_c = OPENCV_FROM_PHOTOGRAMMETRIC @ n_c
    return [PlateOnset(frame, float(math.degrees(t)), float(rr + rng.normal(0, sigma_m)),
                       (float(n_c[0]), float(n_c[1]), float(n_c[2])), d_c, source=f"replica onset view {frame}")
            for t, rr in zip(theta[ok], r[ok])]


def make_large_replica(seed: int, n_observations: int, n_stations: int = 40, *, sigma_range_m: float = 0.004,
                       sigma_azimuth_deg: float = 0.3, sigma_xyz_m: float = 0.003) -> Replica:
    """Many observations cheaply: n_stations spread stations, each revisited with fresh noise.

    Every revisit is its own frame (frame ids 1..), as a long recording would give.
    """
    rng = np.random.default_rng(seed)
    rig, world = Rig(), make_pool_world(0)
    ids, tops = world.cylinder_array()
    poses = station_poses(rng, n_stations, "spread", world, rig)
    s2c_inv = rig.sonar_to_camera.inverse()
    p_c = np.stack([c2w.inverse().apply(tops) for c2w in poses])  # (S, T, 3)
    rho, az, _ = sonar_to_polar(s2c_inv.apply(p_c.reshape(-1, 3)))
    n_t = len(ids)
    n_views = math.ceil(n_observations / n_t)
    station = np.arange(n_views) % n_stations
    idx = (station[:, None] * n_t + np.arange(n_t)[None, :]).reshape(-1)[:n_observations]
    frames = (np.repeat(np.arange(n_views), n_t)[:n_observations] + 1)
    targets = np.tile(ids, n_views)[:n_observations]
    r_obs = rho[idx] + rng.normal(0, sigma_range_m, idx.size)
    a_obs = np.degrees(az[idx]) + rng.normal(0, sigma_azimuth_deg, idx.size)
    xyz = p_c.reshape(-1, 3)[idx] + rng.normal(0, sigma_xyz_m, (idx.size, 3))
    rows = [Observation(int(f), int(t), float(r), float(a), (float(x[0]), float(x[1]), float(x[2])))
            for f, t, r, a, x in zip(frames, targets, r_obs, a_obs, xyz)]
    obs = ObservationSet(rows, source=f"large replica (seed {seed}, {n_observations} observations)",
                         vertical_aperture_deg=20.0)
    return Replica(obs, truth_vector(rig), poses)
