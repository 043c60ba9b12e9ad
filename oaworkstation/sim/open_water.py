"""The `open-water-approach` scenario: search, then approach 2-3 targets on a rocky seabed.

World (ENU, z up, flat seabed at z = 0): a strong triplane-like reflector (the
primary target), one or two weaker cylinders lying on the seabed, some tens of
rocks, a school of fish crossing the fan in mid-water, and optionally a
vertical wall across the path (the collision test). The vehicle holds still
and sweeps its heading (the search), then flies at 0.3-0.6 m/s (seeded) toward
the primary target from 30 m, descending as it closes, and brakes to a stop
1.5 m from it (speed proportional to the remaining distance over the last 2 m:
how a pilot eases into a station). With a wall the vehicle does not brake: it
flies on into the wall. The sonar's range steps down 40 m -> 10 m -> 3 m as the
target comes within each range.

The renderer makes Oculus-like polar images in closed form per (range bin,
beam) rather than by ray casting (the open-water world is a plane with compact
objects on it): each beam of the asin-spaced bearing table
(``geometry.sonar.oculus_like_bearings``) meets the seabed at the elevations
where ``range * (world z of the ray direction) = -height``; the bottom returns
Lambert-like ``mu sin^2(grazing)`` times a seeded log-normal texture fixed to
the seabed, over the footprint ``r dbeta dr / cos(grazing)``, weighted by the
two-way vertical beam pattern. Compact objects (targets, rocks, fish) are 2-D
Gaussians in (range, sin bearing) whose widths are the pulse and beam widths
combined with their size; their strength is their backscattering cross-section
(target strength) over r^4, with a per-ping fluctuation (steady triplanes,
Rayleigh-fluctuating fish) and an aspect dependence for cylinders. Objects on
the seabed cast a shadow over the seabed behind them. The wall is a vertical
plane sampled by elevation rays per beam. Speckle is fully developed and
correlated across beams and range bins like the real Oculus captures' (beam
lag-1 correlation ~0.85, range ~0.6), drawn from a seeded bank. Then receiver
noise, a TVG (r^2 and absorption), a gain set so that the clutter's 90th
percentile sits at 0.25 of full scale (as an operator would), and a soft compression to [0, 1).

Units: cross-sections in m^2 (target strength TS = 10 log10 sigma), so the
relative levels follow the sonar equation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import scipy.ndimage as ndi

from oaworkstation.fileio import write_json_atomic, write_text_atomic
from oaworkstation.geometry.sonar import oculus_like_bearings
from oaworkstation.geometry.transforms import Transform
from oaworkstation.sim.presets import OPEN_WATER_PING_RATE_HZ, OPEN_WATER_PRESET
from oaworkstation.sim.rig import Rig
from oaworkstation.sim.sonar_render import SonarImage, absorption_db_per_m, vertical_pattern
from oaworkstation.sim.trajectory import SAMPLE_RATE_HZ, Trajectory
from oaworkstation.specs import M750D_LF, SonarMode

PRESET = OPEN_WATER_PRESET

# --- acoustic levels (m^2; TS = 10 log10) -----------------------------------------------
SEABED_MU_DB = -27.0          # Lambert parameter of sand/mud
SEABED_TEXTURE_SIGMA = 0.5    # log-normal spread of the seabed's strength
TRIPLANE_TS_DB = -3.0         # ~0.5 m trihedral corner reflector
CYLINDER_TS_DB = -18.0        # ~0.5 m x 2 m cylinder, broadside; end-on is weaker (aspect)
CYLINDER_ENDON_FRACTION = 0.12
ROCK_TS_DB = (-40.0, -32.0)   # uniform range of the rocks' TS
FISH_TS_DB = -45.0            # one ~20 cm fish (the school's echo is many of them)
WALL_MU_DB = -15.0            # concrete / steel wall, Lambert
NOISE_DB = -118.0             # receiver noise power in the same units as sigma / r^4
ADC_NOISE_LEVEL = 0.03        # amplitude of the noise added after the TVG
CLUTTER_LEVEL = 0.25          # image amplitude of the clutter's 90th percentile (the gain setting)
SHADOW_FACTOR = 0.04          # what is left of the seabed inside a shadow
SPECKLE_BEAM_SIGMA = 1.7      # Gaussian correlation of the complex field, beams
SPECKLE_RANGE_SIGMA = 1.0     # ... and range bins
SPECKLE_BANK_ROWS = 6144
MAX_RANGE_BINS = 1000
WATER_SURFACE_Z_M = 20.0      # the flat seabed 20 m deep
RANGE_STEPS = ((8.5, 40.0), (2.7, 10.0), (0.0, 3.0))  # (distance to the primary target above which, range)


@dataclass(frozen=True)
class SeabedObject:
    """A target or a rock on the seabed; ``position_world`` is its echo centre."""

    id: int
    kind: str                      # "triplane", "cylinder" or "rock"
    position_world: np.ndarray     # (3,)
    ts_db: float                   # target strength at its best aspect
    size_m: float                  # largest dimension in the fan plane
    height_m: float                # height above the seabed (shadow length)
    axis_deg: float = 0.0          # cylinders: axis direction, degrees from East (counter-clockwise)
    echo_size_m: float = 0.0       # spread of its echo (a triplane's is its corner; 0: size_m / 2)

    @property
    def echo_spread_m(self) -> float:
        return self.echo_size_m if self.echo_size_m > 0 else self.size_m / 2

    def sigma(self, look_world: np.ndarray) -> float:
        """Backscattering cross-section (m^2) seen along the horizontal look direction."""
        s = 10.0 ** (self.ts_db / 10.0)
        if self.kind != "cylinder":
            return s
        a = math.radians(self.axis_deg)
        axis = np.array([math.cos(a), math.sin(a)])
        h = look_world[:2] / max(float(np.linalg.norm(look_world[:2])), 1e-9)
        broadside = 1.0 - float(np.dot(axis, h)) ** 2  # sin^2 of the angle to the axis
        return s * (CYLINDER_ENDON_FRACTION + (1.0 - CYLINDER_ENDON_FRACTION) * broadside ** 2)

    def to_dict(self) -> dict:
        return {"id": self.id, "kind": self.kind, "position_world": [float(v) for v in self.position_world],
                "ts_db": self.ts_db, "size_m": self.size_m, "height_m": self.height_m, "axis_deg": self.axis_deg,
                "echo_size_m": self.echo_size_m}

    @classmethod
    def from_dict(cls, d: dict) -> "SeabedObject":
        """The inverse of :meth:`to_dict` (a session's ground truth read back for scoring)."""
        return cls(int(d["id"]), str(d["kind"]), np.asarray(d["position_world"], dtype=float), float(d["ts_db"]),
                   float(d["size_m"]), float(d["height_m"]), float(d.get("axis_deg", 0.0)),
                   float(d.get("echo_size_m", 0.0)))


@dataclass
class FishSchool:
    """Fish crossing the fan: a cloud moving at ``velocity_world`` plus each fish's own wander."""

    centre0_world: np.ndarray      # at time start_s
    velocity_world: np.ndarray
    offsets0: np.ndarray           # (n, 3) fish offsets from the centre at start_s
    wander_phase: np.ndarray       # (n, 3)
    wander_rate: np.ndarray        # (n, 3) rad/s
    wander_amp_m: float = 0.6
    start_s: float = 0.0
    ts_db: float = FISH_TS_DB

    def positions(self, t: float) -> np.ndarray:
        dt = t - self.start_s
        c = self.centre0_world + self.velocity_world * dt
        wobble = self.wander_amp_m * np.sin(self.wander_phase + self.wander_rate * dt)
        return c + self.offsets0 + wobble

    def centre(self, t: float) -> np.ndarray:
        return self.centre0_world + self.velocity_world * (t - self.start_s)

    def to_dict(self) -> dict:
        """Every parameter, so that each fish's position at any time can be recomputed from the file."""
        return {"centre0_world": self.centre0_world.tolist(), "velocity_world": self.velocity_world.tolist(),
                "n_fish": int(self.offsets0.shape[0]), "start_s": self.start_s, "ts_db": self.ts_db,
                "radius_m": float(np.sqrt(np.mean(np.sum(self.offsets0 ** 2, axis=1)))),
                "position_model": "centre0_world + velocity_world (t - start_s) + offsets0 "
                                  "+ wander_amp_m sin(wander_phase + wander_rate (t - start_s))",
                "wander_amp_m": self.wander_amp_m, "offsets0": self.offsets0.tolist(),
                "wander_phase": self.wander_phase.tolist(), "wander_rate": self.wander_rate.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "FishSchool":
        return cls(np.asarray(d["centre0_world"], dtype=float), np.asarray(d["velocity_world"], dtype=float),
                   np.asarray(d["offsets0"], dtype=float).reshape(-1, 3),
                   np.asarray(d["wander_phase"], dtype=float).reshape(-1, 3),
                   np.asarray(d["wander_rate"], dtype=float).reshape(-1, 3), float(d["wander_amp_m"]),
                   float(d["start_s"]), float(d["ts_db"]))


@dataclass(frozen=True)
class Wall:
    """A vertical plane through ``point_world`` with horizontal unit ``normal_world`` (facing the vehicle)."""

    point_world: np.ndarray
    normal_world: np.ndarray
    height_m: float = 6.0

    def distance(self, p_world: np.ndarray) -> np.ndarray:
        return (np.asarray(p_world) - self.point_world) @ self.normal_world

    def to_dict(self) -> dict:
        return {"point_world": self.point_world.tolist(), "normal_world": self.normal_world.tolist(),
                "height_m": self.height_m}

    @classmethod
    def from_dict(cls, d: dict) -> "Wall":
        return cls(np.asarray(d["point_world"], dtype=float), np.asarray(d["normal_world"], dtype=float),
                   float(d["height_m"]))


@dataclass
class OpenWaterWorld:
    targets: list[SeabedObject]
    rocks: list[SeabedObject]
    school: FishSchool | None
    wall: Wall | None
    seed: int = 0
    seabed_z_m: float = 0.0
    water_surface_z_m: float = WATER_SURFACE_Z_M  # the seabed lies this deep: what the depth gauge reads
    texture_origin_xy: tuple[float, float] = (-60.0, -60.0)
    texture_cell_m: float = 0.25
    texture: np.ndarray | None = field(default=None, repr=False)  # (nx, ny) multiplicative strength

    def objects(self) -> list[SeabedObject]:
        return list(self.targets) + list(self.rocks)

    def seabed_strength(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if self.texture is None:
            raise ValueError("this open-water world was made without a seabed texture")
        i = np.clip(((x - self.texture_origin_xy[0]) / self.texture_cell_m).astype(np.intp), 0,
                    self.texture.shape[0] - 1)
        j = np.clip(((y - self.texture_origin_xy[1]) / self.texture_cell_m).astype(np.intp), 0,
                    self.texture.shape[1] - 1)
        return self.texture[i, j]

    def to_dict(self) -> dict:
        return {"seabed_z_m": self.seabed_z_m, "water_surface_z_m": self.water_surface_z_m,
                "targets": [o.to_dict() for o in self.targets],
                "rocks": [o.to_dict() for o in self.rocks],
                "fish_school": self.school.to_dict() if self.school else None,
                "wall": self.wall.to_dict() if self.wall else None}

    @classmethod
    def from_dict(cls, d: dict, seed: int = 0) -> "OpenWaterWorld":
        """The world of a ground-truth file, without the seabed texture (enough to score, not to render)."""
        return cls([SeabedObject.from_dict(o) for o in d["targets"]], [SeabedObject.from_dict(o) for o in d["rocks"]],
                   FishSchool.from_dict(d["fish_school"]) if d.get("fish_school") else None,
                   Wall.from_dict(d["wall"]) if d.get("wall") else None, seed=int(seed),
                   seabed_z_m=float(d.get("seabed_z_m", 0.0)),
                   water_surface_z_m=float(d.get("water_surface_z_m", WATER_SURFACE_Z_M)))


def _texture(rng: np.random.Generator, n: int) -> np.ndarray:
    f = np.zeros((n, n))
    for scale, amp in ((1.0, 0.6), (4.0, 1.0), (16.0, 0.7)):  # cells: grain, patches, large-scale
        g = ndi.gaussian_filter(rng.standard_normal((n, n)), scale, mode="wrap")
        f += amp * g / max(float(g.std()), 1e-12)
    f /= float(f.std())
    return np.exp(SEABED_TEXTURE_SIGMA * f - 0.5 * SEABED_TEXTURE_SIGMA ** 2).astype(np.float32)


# --- the scenario ----------------------------------------------------------------------
@dataclass
class OpenWaterScenario:
    """World + rig + trajectory + the sonar's range schedule: the one ground truth of a run."""

    world: OpenWaterWorld
    rig: Rig
    trajectory: Trajectory
    range_times_s: np.ndarray      # start time of each range step
    range_values_m: np.ndarray     # the range from then on
    speed_m_s: float
    search_s: float
    seed: int = 0
    preset: str = PRESET
    ping_rate_hz: float = OPEN_WATER_PING_RATE_HZ
    mode: SonarMode = M750D_LF

    @classmethod
    def from_preset(cls, seed: int = 0, wall: bool = False, n_targets: int | None = None,
                    fish: bool = True, start_distance_m: float = 30.0, stop_distance_m: float = 1.5,
                    duration_s: float | None = None) -> "OpenWaterScenario":
        """The seeded `open-water-approach` run (``wall=True``: the collision variant)."""
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x0FE2]))
        speed = float(rng.uniform(0.3, 0.6))
        n_t = int(n_targets) if n_targets is not None else int(rng.integers(2, 4))
        if not 1 <= n_t <= 3:
            raise ValueError(f"n_targets must be 1..3, got {n_targets}")
        primary = np.array([0.0, 0.0, 0.35])
        targets = [SeabedObject(1, "triplane", primary, TRIPLANE_TS_DB, 0.6, 0.7, echo_size_m=0.12)]
        side = rng.choice([-1.0, 1.0])
        if n_t >= 2:  # beside the path, passed on the way
            p = np.array([side * rng.uniform(3.0, 6.0), rng.uniform(-16.0, -7.0), 0.25])
            targets.append(SeabedObject(2, "cylinder", p, CYLINDER_TS_DB, 2.0, 0.5, float(rng.uniform(0, 180))))
        if n_t >= 3:  # beyond the primary target, on the other side
            p = np.array([-side * rng.uniform(2.5, 5.0), rng.uniform(3.0, 8.0), 0.25])
            kind = "cylinder" if rng.random() < 0.5 else "triplane"
            ts = CYLINDER_TS_DB if kind == "cylinder" else TRIPLANE_TS_DB
            targets.append(SeabedObject(3, kind, p, ts, 2.0 if kind == "cylinder" else 0.6,
                                        0.5 if kind == "cylinder" else 0.7, float(rng.uniform(0, 180)),
                                        echo_size_m=0.0 if kind == "cylinder" else 0.12))
        start = np.array([rng.uniform(-2.0, 2.0), -start_distance_m])
        rocks: list[SeabedObject] = []
        k = 100
        while len(rocks) < 40:
            xy = np.array([rng.uniform(-25.0, 25.0), rng.uniform(-35.0, 15.0)])
            if min(np.linalg.norm(xy - t.position_world[:2]) for t in targets) < 3.0:
                continue
            h = float(rng.uniform(0.1, 0.35))
            rocks.append(SeabedObject(k, "rock", np.array([xy[0], xy[1], h / 2]), float(rng.uniform(*ROCK_TS_DB)),
                                      float(rng.uniform(0.2, 0.6)), h))
            k += 1
        wall_obj = None
        if wall:
            u = -start / np.linalg.norm(start)
            # the wall stands just beyond the primary target's station, across the path
            wall_obj = Wall(np.array([primary[0] - u[0] * 0.5, primary[1] - u[1] * 0.5, 0.0]),
                            np.array([-u[0], -u[1], 0.0]))
            targets = [t for t in targets if wall_obj.distance(t.position_world) > 1.0]
        search_s = 15.0
        traj, t_ranges, ranges = _approach_trajectory(start, primary, speed, search_s, rng, wall_obj,
                                                      stop_distance_m, duration_s)
        school = None
        if fish:
            # crosses the approach line ~12 m ahead of the vehicle, mid-way through the approach
            t_cross = search_s + 0.45 * (traj.duration - search_s)
            pos_cross = traj.body_state([t_cross])[0][0]
            u = (primary[:2] - start) / np.linalg.norm(primary[:2] - start)
            centre_cross = np.r_[pos_cross[:2] + 12.0 * u, 1.8]
            v_dir = np.array([u[1], -u[0], 0.0]) * rng.choice([-1.0, 1.0])
            vel = v_dir * rng.uniform(0.5, 0.9)
            t0 = t_cross - 30.0
            n_fish = 40
            offs = rng.normal(0.0, 1.2, (n_fish, 3)) * np.array([1.0, 1.0, 0.4])
            school = FishSchool(centre_cross - vel * 30.0, vel, offs, rng.uniform(0, 2 * np.pi, (n_fish, 3)),
                                rng.uniform(0.2, 0.6, (n_fish, 3)), start_s=t0)
        tex = _texture(np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EAB])), 480)
        world = OpenWaterWorld(targets, rocks, school, wall_obj, seed=int(seed), texture=tex)
        rig = Rig(tilt_down_deg=10.0)
        return cls(world, rig, traj, t_ranges, ranges, speed, search_s, seed=int(seed))

    @property
    def duration(self) -> float:
        return self.trajectory.duration

    def body_to_world(self, t: float) -> Transform:
        return self.trajectory.body_to_world(t)

    def sonar_to_world(self, t: float) -> Transform:
        return self.trajectory.body_to_world(t) @ self.rig.sonar_to_body

    def camera_to_world(self, t: float) -> Transform:
        return self.trajectory.body_to_world(t) @ self.rig.camera_to_body

    def range_at(self, t: float) -> float:
        i = int(np.searchsorted(self.range_times_s, t, side="right")) - 1
        return float(self.range_values_m[max(i, 0)])

    def velocity_world(self, t: float) -> np.ndarray:
        h = 0.05
        a, b = self.trajectory.body_state([max(t - h, 0.0), min(t + h, self.duration)])[0]
        return (b - a) / (min(t + h, self.duration) - max(t - h, 0.0))

    def ping_times(self) -> np.ndarray:
        """t_k = k / rate over the run: the same pings as a written session's sonar log."""
        n = int(math.floor(self.duration * self.ping_rate_hz - 1e-9)) + 1
        return np.arange(n) / self.ping_rate_hz

    def in_fan(self, t: float, p_world: np.ndarray, margin_deg: float = 1.0,
               min_range_m: float = 0.5) -> tuple[bool, float, float, float]:
        """(inside the fan and its range, range, bearing deg, elevation deg) of a world point at t."""
        q = self.sonar_to_world(t).inverse().apply(np.asarray(p_world, dtype=float))
        r = float(np.linalg.norm(q))
        b = math.degrees(math.atan2(q[0], q[1]))
        e = math.degrees(math.atan2(q[2], math.hypot(q[0], q[1])))
        ok = (min_range_m < r < 0.97 * self.range_at(t) and abs(b) < self.mode.horizontal_aperture_deg / 2 - margin_deg
              and abs(e) < self.mode.vertical_aperture_deg / 2)
        return ok, r, b, e

    def attitude_rpy(self, t: float) -> np.ndarray:
        """Roll, pitch, yaw (rad, NED; yaw in [-pi, pi)) as the autopilot reports them."""
        rpy = self.trajectory.body_state([t])[1][0].copy()
        rpy[2] = (rpy[2] + np.pi) % (2 * np.pi) - np.pi
        return rpy

    def depth_m(self, t: float) -> float:
        """The depth gauge's reading: the body origin's depth under the surface."""
        return float(self.world.water_surface_z_m - self.trajectory.body_state([t])[0][0][2])

    def ground_truth_dict(self, resolution: str = "VGA") -> dict:
        d = {"schema_version": 1, "preset": self.preset, "seed": self.seed, "duration_s": self.duration,
             "speed_m_s": self.speed_m_s, "search_s": self.search_s, "ping_rate_hz": self.ping_rate_hz,
             "sonar_mode": self.mode.name,
             "range_steps": [{"start_s": float(a), "range_m": float(b)}
                             for a, b in zip(self.range_times_s, self.range_values_m)],
             "sonar_to_body": self.rig.sonar_to_body.to_dict(),
             "camera_position_body_m": [float(v) for v in self.rig.camera_position_body_m],
             "files": {"vehicle": "ground_truth/vehicle.csv", "trajectory": "ground_truth/trajectory.csv",
                       "fish_school": "ground_truth/fish_school.csv" if self.world.school else None},
             **self.world.to_dict()}
        # the pool's keys too (sonar_to_camera, camera_to_body, tilt, camera): readers of either find the rig
        d.update(self.rig.to_dict(resolution))
        return d

    def write_ground_truth(self, out_dir: Path, resolution: str = "VGA") -> dict[str, str]:
        """ground_truth/: world.json (targets, rocks, fish school, wall, range steps, rig),
        trajectory.csv (left camera, as the pool presets), vehicle.csv (body pose, depth and the
        sonar's range at 100 Hz) and fish_school.csv (the school's centre at 10 Hz); atomic writes.
        Returns the files by role, relative to ``out_dir``."""
        gt = Path(out_dir) / "ground_truth"
        gt.mkdir(parents=True, exist_ok=True)
        write_json_atomic(gt / "world.json", self.ground_truth_dict(resolution))
        self.trajectory.write_camera_csv(gt / "trajectory.csv", self.rig.camera_to_body)
        tr = self.trajectory
        pos, rpy = tr.position_world, tr.rpy
        ranges = self.range_values_m[np.clip(np.searchsorted(self.range_times_s, tr.t, side="right") - 1, 0, None)]
        rows = ["time_s,x_m,y_m,z_m,roll_deg,pitch_deg,yaw_deg,depth_m,sonar_range_m"]
        deg = np.degrees(rpy)
        depth = self.world.water_surface_z_m - pos[:, 2]
        rows += [f"{t:.4f},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f},{a[0]:.6f},{a[1]:.6f},{a[2]:.6f},{dz:.6f},{r:g}"
                 for t, p, a, dz, r in zip(tr.t, pos, deg, depth, ranges)]
        write_text_atomic(gt / "vehicle.csv", "\n".join(rows) + "\n")
        files = {"world": "ground_truth/world.json", "trajectory": "ground_truth/trajectory.csv",
                 "vehicle": "ground_truth/vehicle.csv"}
        if self.world.school is not None:
            ts = np.arange(0.0, self.duration + 1e-9, 0.1)
            lines = ["time_s,x_m,y_m,z_m,spread_m"]
            for t in ts:
                f = self.world.school.positions(float(t))
                c = f.mean(axis=0)
                spread = float(np.sqrt(np.mean(np.sum((f - c) ** 2, axis=1))))
                lines.append(f"{t:.2f},{c[0]:.4f},{c[1]:.4f},{c[2]:.4f},{spread:.4f}")
            write_text_atomic(gt / "fish_school.csv", "\n".join(lines) + "\n")
            files["fish_school"] = "ground_truth/fish_school.csv"
        return files

    @classmethod
    def from_ground_truth(cls, gt_dir: str | Path) -> "OpenWaterScenario":
        """The scenario of a written session's ground_truth/ (world.json and vehicle.csv): enough to
        score a run against (targets, fish, fan and range at every time); not to render (no texture).
        Raises ValueError naming the file when it is not an open-water ground truth."""
        import json

        gt_dir = Path(gt_dir)
        world_path, vehicle_path = gt_dir / "world.json", gt_dir / "vehicle.csv"
        try:
            d = json.loads(world_path.read_text())
            if d.get("preset") != PRESET:
                raise ValueError(f"preset {d.get('preset')!r}, not {PRESET}")
            world = OpenWaterWorld.from_dict(d, seed=int(d.get("seed", 0)))
            s2c = Transform.from_matrix(np.asarray(d["sonar_to_camera"]["matrix"], dtype=float))
            cpb = [float(v) for v in d["camera_position_body_m"]]
            rig = Rig(tilt_down_deg=float(d["tilt_down_deg"]), camera_position_body_m=(cpb[0], cpb[1], cpb[2]),
                      sonar_to_camera=s2c)
            steps = d["range_steps"]
            times = np.array([float(st["start_s"]) for st in steps])
            values = np.array([float(st["range_m"]) for st in steps])
        except (OSError, ValueError, KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"{world_path}: not an {PRESET} ground truth ({exc})") from None
        try:
            rows = np.loadtxt(vehicle_path, delimiter=",", skiprows=1, ndmin=2)
            if rows.shape[1] < 7 or rows.shape[0] < 2:
                raise ValueError(f"{rows.shape[0]} rows of {rows.shape[1]} columns")
        except (OSError, ValueError) as exc:
            raise ValueError(f"{vehicle_path}: unreadable ({exc})") from None
        traj = Trajectory(t=rows[:, 0], position_world=rows[:, 1:4], rpy=np.radians(rows[:, 4:7]),
                          station=np.full(rows.shape[0], -1), name=PRESET)
        mode = M750D_LF
        return cls(world, rig, traj, times, values, float(d.get("speed_m_s", 0.0)), float(d.get("search_s", 0.0)),
                   seed=int(d.get("seed", 0)), ping_rate_hz=float(d.get("ping_rate_hz", OPEN_WATER_PING_RATE_HZ)), mode=mode)


def _approach_trajectory(start_xy: np.ndarray, target: np.ndarray, speed: float, search_s: float,
                         rng: np.random.Generator, wall: Wall | None, stop_distance_m: float,
                         duration_s: float | None) -> tuple[Trajectory, np.ndarray, np.ndarray]:
    """100 Hz samples: the search sweep, then the approach; and the range schedule."""
    dt = 1.0 / SAMPLE_RATE_HZ
    to_target = target[:2] - start_xy
    d0 = float(np.linalg.norm(to_target))
    u = to_target / d0
    yaw0 = math.atan2(u[0], u[1])  # NED yaw: clockwise from North (+y)
    sweep = math.radians(35.0)
    ts, pos, yaw = [], [], []

    def altitude(d: float) -> float:  # keeps the target near the middle of the vertical beam
        return target[2] + float(np.clip(d * math.tan(math.radians(10.0)), 0.2, 3.0))

    t = 0.0
    while t < search_s:
        ts.append(t)
        pos.append([start_xy[0], start_xy[1], altitude(d0)])
        yaw.append(yaw0 + sweep * math.sin(2 * math.pi * t / search_s))
        t += dt
    travelled, v = 0.0, 0.0
    ramp_s = 4.0
    t_move = t
    while True:
        d = d0 - travelled
        if wall is None:
            remaining = d - stop_distance_m
            v_cmd = speed * min(1.0, max(remaining, 0.0) / 2.0)
            if remaining < 0.01 or v_cmd < 0.005:
                break
        else:
            p = start_xy + u * travelled
            if float(wall.distance(np.r_[p, 0.0])) < 0.3:
                break
            v_cmd = speed
        v_cmd *= min(1.0, (t - t_move) / ramp_s)
        v = v_cmd if v_cmd < v else min(v_cmd, v + 0.1 * dt * 10)
        travelled += v * dt
        p = start_xy + u * travelled
        ts.append(t)
        pos.append([p[0], p[1], altitude(max(d0 - travelled, 0.0))])
        yaw.append(yaw0 + math.radians(1.5) * math.sin(0.21 * t))
        t += dt
        if duration_s is not None and t >= duration_s:
            break
    for _ in range(int(3 * SAMPLE_RATE_HZ)):  # hold at the end
        ts.append(t)
        pos.append(pos[-1])
        yaw.append(yaw[-1])
        t += dt
    if duration_s is not None:  # a run of the length asked for: cut in the search, the approach or the hold
        keep = max(int(np.searchsorted(np.asarray(ts), duration_s + 1e-9)), 2)
        ts, pos, yaw = ts[:keep], pos[:keep], yaw[:keep]
    pos_a = np.asarray(pos)
    n = len(ts)
    rpy = np.zeros((n, 3))
    rpy[:, 2] = yaw
    rpy[:, 0] = np.radians(1.0) * np.sin(0.37 * np.asarray(ts) + rng.uniform(0, 6))  # a little roll
    traj = Trajectory(t=np.asarray(ts), position_world=pos_a, rpy=rpy, station=np.full(n, -1), name=PRESET)
    # range steps on the horizontal distance to the primary target
    dist = np.linalg.norm(pos_a[:, :2] - target[:2], axis=1)
    times, values = [0.0], [RANGE_STEPS[0][1]]
    for limit, rng_m in RANGE_STEPS[1:]:
        prev_limit = [lim for lim, r in RANGE_STEPS if r == values[-1]][0]
        idx = np.flatnonzero(dist < prev_limit)
        if idx.size == 0:
            break
        times.append(float(ts[idx[0]]))
        values.append(rng_m)
    return traj, np.asarray(times), np.asarray(values)


# --- the renderer ----------------------------------------------------------------------
class OpenWaterSonarRenderer:
    """Oculus-like polar pings of an OpenWaterWorld (seeded speckle and fluctuations)."""

    def __init__(self, world: OpenWaterWorld, seed: int = 0, n_beams: int = 512):
        self.world = world
        self.n_beams = int(n_beams)
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x0A11]))
        # speckle bank: |complex Gaussian|^2 with the beam and range correlation of the real captures
        pad = 8
        re = self._rng.standard_normal((SPECKLE_BANK_ROWS, self.n_beams + 2 * pad), dtype=np.float32)
        im = self._rng.standard_normal((SPECKLE_BANK_ROWS, self.n_beams + 2 * pad), dtype=np.float32)
        sig = (SPECKLE_RANGE_SIGMA, SPECKLE_BEAM_SIGMA)
        re = ndi.gaussian_filter(re, sig, mode="wrap")[:, pad:-pad]
        im = ndi.gaussian_filter(im, sig, mode="wrap")[:, pad:-pad]
        s = re * re + im * im
        self._speckle = (s / s.mean()).astype(np.float32)

    def render(self, sonar_to_world: Transform, range_m: float, t: float, mode: SonarMode = M750D_LF,
               n_ranges: int | None = None, speckle: bool = True) -> SonarImage:
        w = self.world
        nb = self.n_beams
        nr = int(n_ranges or min(MAX_RANGE_BINS, max(2, round(range_m / mode.range_resolution_m))))
        res = range_m / nr
        bearings = oculus_like_bearings(nb, mode.horizontal_aperture_deg)
        beta = np.radians(bearings)
        r = ((np.arange(nr) + 0.5) * res).astype(np.float64)
        rot = sonar_to_world.rotation
        o = sonar_to_world.translation
        height = float(o[2] - w.seabed_z_m)
        half_v = math.radians(mode.vertical_aperture_deg) / 2.0
        d_beta = np.gradient(beta)
        alpha_db = absorption_db_per_m(mode.frequency_hz)
        absorb = 10.0 ** (-2.0 * alpha_db * r / 10.0)  # two-way, power
        power = np.zeros((nr, nb), dtype=np.float64)
        # seabed: elevations where r * (a cos d + b sin d) = -height; on a coarse grid (its
        # texture cells are 25 cm; the speckle adds the fine scale), then interpolated
        if height > 0:
            fr = max(1, int(math.ceil(nr / 250)))
            fb = 4 if nb >= 128 else 1
            rc = ((np.arange(int(math.ceil(nr / fr))) + 0.5) * fr * res)
            bc = np.interp(np.arange(0, nb, fb) + 0.5 * (fb - 1), np.arange(nb), beta)
            dbc = np.interp(np.arange(0, nb, fb) + 0.5 * (fb - 1), np.arange(nb), d_beta) * fb
            coarse = self._seabed(rot, o, height, rc, bc, dbc, fr * res, mode)
            fine = cv2.resize(coarse.astype(np.float32), (coarse.shape[1] * fb, coarse.shape[0] * fr),
                              interpolation=cv2.INTER_LINEAR)
            power += fine[:nr, :nb] / (fr * fb)
        shadow = np.ones((nr, nb))
        points = np.zeros((nr, nb))
        pulse_sigma = max(mode.range_resolution_m, res) / 2.3548
        beam_sigma_s = math.radians(mode.angular_resolution_deg) / 2.3548
        sin_b = np.sin(beta)
        world_to_sonar = sonar_to_world.inverse()

        def add_point(q: np.ndarray, sigma: float, size: float) -> None:
            rq = float(np.linalg.norm(q))
            if rq < 0.05 or rq > range_m + 3 * size or q[1] <= 0:
                return
            h = math.hypot(q[0], q[1])
            el = math.atan2(q[2], h)
            if abs(el) > 1.6 * half_v:
                return
            sq = q[0] / max(h, 1e-9)  # sin(bearing)
            e = sigma * float(vertical_pattern(el, mode.vertical_aperture_deg)) / rq ** 4
            e *= 10.0 ** (-2.0 * alpha_db * rq / 10.0)
            sr = math.hypot(pulse_sigma, size / 4.0)
            ss = math.hypot(beam_sigma_s, size / 4.0 / max(rq, 0.1))
            i0, i1 = max(int((rq - 5 * sr) / res), 0), min(int((rq + 5 * sr) / res) + 1, nr)
            k0 = int(np.searchsorted(sin_b, sq - 5 * ss))
            k1 = int(np.searchsorted(sin_b, sq + 5 * ss))
            if i0 >= i1 or k0 >= k1:
                return
            dr = r[i0:i1] - rq
            ds = sin_b[k0:k1] - sq
            g = np.exp(-0.5 * (dr[:, None] / sr) ** 2 - 0.5 * (ds[None, :] / ss) ** 2)
            # a point's peak is sigma / r^4; an extended object spreads the same energy thinner
            g *= e * (pulse_sigma * beam_sigma_s) / (sr * ss)
            points[i0:i1, k0:k1] += g

        for obj in w.objects():
            q = world_to_sonar.apply(obj.position_world)
            look = obj.position_world - o
            fluct = 1.0 if obj.kind == "triplane" else float(self._rng.gamma(8.0, 1.0 / 8.0))
            add_point(q, obj.sigma(look) * fluct, obj.echo_spread_m)
            # its shadow on the seabed: from just behind it to where the ray over its top meets the seabed
            if height > obj.height_m + 0.05:
                rq = float(np.linalg.norm(q))
                hz = height - (obj.position_world[2] - w.seabed_z_m)
                horiz = math.sqrt(max(rq * rq - hz * hz, 0.0))
                ground_far = horiz * height / max(height - obj.height_m, 1e-3)
                r_far = math.hypot(ground_far, height)
                i0 = int(np.clip((rq + obj.size_m / 2) / res, 0, nr))
                i1 = int(np.clip(r_far / res, 0, nr))
                hq = math.hypot(q[0], q[1])
                sq = q[0] / max(hq, 1e-9)
                half_s = obj.size_m / 2 / max(rq, 0.1)
                k0 = int(np.searchsorted(sin_b, sq - half_s))
                k1 = int(np.searchsorted(sin_b, sq + half_s))
                if i1 > i0 and k1 > k0:
                    shadow[i0:i1, k0:k1] = SHADOW_FACTOR
        if w.school is not None:
            fish = w.school.positions(t)
            qs = world_to_sonar.apply(fish)
            for qf in qs:
                add_point(qf, 10.0 ** (w.school.ts_db / 10.0) * float(self._rng.exponential()), 0.2)
        if w.wall is not None:
            power += self._wall(sonar_to_world, r, beta, d_beta, res, mode, nr)
        power *= shadow
        power *= absorb[:, None]
        noise = 10.0 ** (NOISE_DB / 10.0)
        clutter = power + noise
        if speckle:
            off = int(self._rng.integers(0, SPECKLE_BANK_ROWS - nr))
            sp = self._speckle[off:off + nr]
            if self._rng.random() < 0.5:
                sp = sp[:, ::-1]
            total = clutter * sp + points
        else:
            total = clutter + points
        # TVG (r^2 and absorption, on power) and the gain of this range setting
        tvg = r ** 2 / absorb
        # the gain: the clutter's 90th percentile (seabed and noise, after TVG) at CLUTTER_LEVEL of full
        # scale, as an operator sets it (a strong target saturates, the seabed does not)
        ref = float(np.percentile((clutter * tvg[:, None])[::4, ::8], 90)) / CLUTTER_LEVEL ** 2
        power_img = total * (tvg / ref)[:, None]
        # the receiver's own noise after the TVG (the real captures' near range sits at ~3 % of full scale)
        floor = ADC_NOISE_LEVEL ** 2 * (sp if speckle else 1.0)
        amp = np.sqrt(power_img + floor)
        img = (1.0 - np.exp(-amp)).astype(np.float32)
        return SonarImage(img, bearings, res, mode)

    def _seabed(self, rot: np.ndarray, o: np.ndarray, height: float, r: np.ndarray, beta: np.ndarray,
                d_beta: np.ndarray, res: float, mode: SonarMode) -> np.ndarray:
        """Seabed power (len(r), len(beta)) per cell of size (res, d_beta)."""
        w = self.world
        a = rot[2, 0] * np.sin(beta) + rot[2, 1] * np.cos(beta)
        b = rot[2, 2]
        amp = np.hypot(a, b)
        phi = np.arctan2(b, a)
        c = -height / (r[:, None] * amp[None, :])
        ok = np.abs(c) <= 1.0
        acos = np.arccos(np.clip(c, -1.0, 1.0))
        sin_g = np.clip(height / r, 0.0, 1.0)[:, None]
        cos_g = np.sqrt(np.maximum(1.0 - sin_g ** 2, 1e-6))
        mu = 10.0 ** (SEABED_MU_DB / 10.0)
        base = mu * sin_g ** 2 * (r[:, None] * d_beta[None, :] * res) / cos_g / r[:, None] ** 4
        out = np.zeros((r.size, beta.size))
        for sign in (1.0, -1.0):
            delta = phi[None, :] + sign * acos
            delta = (delta + np.pi) % (2 * np.pi) - np.pi
            pattern = vertical_pattern(delta, mode.vertical_aperture_deg) * ok
            live = pattern > 1e-4
            if not live.any():
                continue
            cd = np.cos(delta)
            ux, uy, uz = cd * np.sin(beta)[None, :], cd * np.cos(beta)[None, :], np.sin(delta)
            px = o[0] + r[:, None] * (rot[0, 0] * ux + rot[0, 1] * uy + rot[0, 2] * uz)
            py = o[1] + r[:, None] * (rot[1, 0] * ux + rot[1, 1] * uy + rot[1, 2] * uz)
            contrib = base * pattern * w.seabed_strength(px, py)
            if w.wall is not None:  # no seabed behind the wall
                behind = ((px - w.wall.point_world[0]) * w.wall.normal_world[0]
                          + (py - w.wall.point_world[1]) * w.wall.normal_world[1]) < 0
                contrib[behind] = 0.0
            out += np.where(live, contrib, 0.0)
        return out

    def _wall(self, sonar_to_world: Transform, r: np.ndarray, beta: np.ndarray, d_beta: np.ndarray, res: float,
              mode: SonarMode, nr: int) -> np.ndarray:
        """Wall returns: elevation rays per beam, their hit ranges binned."""
        wall = self.world.wall
        assert wall is not None  # the caller draws a wall only when the world has one
        half_v = math.radians(mode.vertical_aperture_deg) / 2.0
        n_el = 41
        d_el = 3.2 * half_v / n_el
        delta = -1.6 * half_v + (np.arange(n_el) + 0.5) * d_el
        cd, sd = np.cos(delta), np.sin(delta)
        u = np.stack([cd[:, None] * np.sin(beta)[None, :], cd[:, None] * np.cos(beta)[None, :],
                      np.broadcast_to(sd[:, None], (n_el, beta.size))], axis=-1)  # (n_el, nb, 3) in S
        dirs = u @ sonar_to_world.rotation.T
        o = sonar_to_world.translation
        denom = dirs @ wall.normal_world
        t = -(float(wall.distance(o))) / np.where(np.abs(denom) > 1e-9, denom, -1e-9)
        z = o[2] + t * dirs[..., 2]
        ok = (t > 0) & (t < r[-1] + res) & (z > self.world.seabed_z_m) & (z < self.world.seabed_z_m + wall.height_m)
        cos_inc = np.abs(denom)
        mu = 10.0 ** (WALL_MU_DB / 10.0)
        area = t * d_beta[None, :] * t * d_el / np.maximum(cos_inc, 0.05)
        e = mu * cos_inc ** 2 * area / np.maximum(t, 0.05) ** 4 * vertical_pattern(delta, mode.vertical_aperture_deg)[:, None]
        out = np.zeros(nr * beta.size)
        bins = np.clip((t / res).astype(np.int64), 0, nr - 1)
        idx = bins * beta.size + np.arange(beta.size)[None, :]
        np.add.at(out, idx[ok], e[ok])
        return out.reshape(nr, beta.size)


__all__ = ["OpenWaterScenario", "OpenWaterWorld", "OpenWaterSonarRenderer", "SeabedObject", "FishSchool", "Wall",
           "PRESET"]
