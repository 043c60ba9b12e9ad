"""One simulated pool scenario: world + rig + trajectory, the single ground truth.

Every simulated device (sonar server, stereo camera, ArduSub vehicle) takes a
PoolScenario and asks it for poses at simulation time t. Live devices in
different processes agree on t without talking to each other: ``live_time``
is wall-clock time modulo the trajectory's duration.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from oaworkstation.fileio import write_json_atomic
from oaworkstation.geometry.transforms import Transform
from oaworkstation.sim import trajectory as traj
from oaworkstation.sim.presets import DEFAULT_DURATION_S
from oaworkstation.sim.presets import POOL_PRESETS as PRESETS
from oaworkstation.sim.rig import Rig
from oaworkstation.sim.world import PoolWorld, make_pool_world


@dataclass
class PoolScenario:
    world: PoolWorld
    rig: Rig
    trajectory: traj.Trajectory
    preset: str = "custom"
    seed: int = 0
    sonar_range_m: float = 2.0
    # (start, end) seconds when the vehicle's lights are off (the camera sees nothing), or None
    blackout_s: tuple[float, float] | None = None

    @classmethod
    def from_preset(cls, preset: str = "pool-calibration", seed: int = 0, duration_s: float | None = None,
                    rig: Rig | None = None, world: PoolWorld | None = None, *, return_to_start: bool = False,
                    blackout_s: tuple[float, float] | None = None) -> "PoolScenario":
        """``return_to_start`` (plate-survey only): the survey ends where it began (a loop to close);
        ``blackout_s``: the lights are off over that interval (SLAM's loss and relocalisation)."""
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
        duration = DEFAULT_DURATION_S[preset] if duration_s is None else float(duration_s)
        if not duration > 0:
            raise ValueError(f"duration must be positive, got {duration_s}")
        if return_to_start and preset != "plate-survey":
            raise ValueError(f"a return to the start is a plate-survey option, not one of {preset}")
        if blackout_s is not None:
            a, b = (float(v) for v in blackout_s)
            if not 0 <= a < b <= duration:
                raise ValueError(f"blackout {a:g}-{b:g} s must lie inside the {duration:g} s trajectory")
            blackout_s = (a, b)
        rig = rig or Rig()
        world = world or make_pool_world(seed=seed)
        if preset == "pool-calibration":
            tr = traj.fixed_stations(world, rig, duration_s=duration, seed=seed)
        elif preset == "pool-survey":
            tr = traj.lawnmower(world, rig, duration_s=duration, seed=seed)
        elif preset == "plate-survey":
            tr = traj.plate_survey(world, rig, duration_s=duration, seed=seed, return_to_start=return_to_start)
        else:
            tr = traj.approach(world, rig, duration_s=duration, seed=seed)
        return cls(world=world, rig=rig, trajectory=tr, preset=preset, seed=seed, blackout_s=blackout_s)

    def is_dark(self, t: float) -> bool:
        """Whether the lights are off at simulation time t."""
        return self.blackout_s is not None and self.blackout_s[0] <= t < self.blackout_s[1]

    @property
    def duration(self) -> float:
        return self.trajectory.duration

    # poses at simulation time t ---------------------------------------------
    def body_to_world(self, t: float) -> Transform:
        return self.trajectory.body_to_world(t)

    def camera_to_world(self, t: float) -> Transform:
        return self.trajectory.body_to_world(t) @ self.rig.camera_to_body

    def right_camera_to_world(self, t: float) -> Transform:
        return self.camera_to_world(t) @ self.rig.right_from_left.inverse()

    def sonar_to_world(self, t: float) -> Transform:
        return self.camera_to_world(t) @ self.rig.sonar_to_camera

    def camera_to_world_matrices(self, ts) -> np.ndarray:
        return self.trajectory.body_to_world_matrices(ts) @ self.rig.camera_to_body.matrix

    def depth_m(self, t: float) -> float:
        """Vehicle depth below the water surface (positive down)."""
        return float(self.world.water_surface_z_m - self.trajectory.body_state([t])[0][0, 2])

    def attitude_rpy(self, t: float) -> np.ndarray:
        """(roll, pitch, yaw) radians, NED, as ArduSub reports; yaw in [-pi, pi)."""
        rpy = self.trajectory.body_state([t])[1][0].copy()
        rpy[2] = (rpy[2] + np.pi) % (2 * np.pi) - np.pi
        return rpy

    def is_still(self, t: float) -> bool:
        return self.trajectory.station_at(t) >= 0

    @staticmethod
    def live_time_of(duration: float, wall_time_s: float | None = None) -> float:
        return (time.time() if wall_time_s is None else wall_time_s) % duration

    def live_time(self, wall_time_s: float | None = None) -> float:
        """Simulation time for a live twin: shared by every process without coordination."""
        return self.live_time_of(self.duration, wall_time_s)

    # ground truth files -----------------------------------------------------
    def ground_truth_dict(self, resolution: str = "VGA") -> dict:
        d = {"schema_version": 1, "preset": self.preset, "seed": self.seed,
             "duration_s": self.duration, "sonar_range_m": self.sonar_range_m}
        d.update(self.world.to_dict())
        d.update(self.rig.to_dict(resolution))
        d["stations"] = [{"station": s, "start_s": a, "end_s": b}
                         for s, a, b in self.trajectory.station_intervals()]
        if self.blackout_s is not None:
            d["blackout_s"] = list(self.blackout_s)
        return d

    def write_ground_truth(self, out_dir: Path, resolution: str = "VGA") -> None:
        """ground_truth/world.json and ground_truth/trajectory.csv (atomic writes)."""
        gt = Path(out_dir) / "ground_truth"
        gt.mkdir(parents=True, exist_ok=True)
        write_json_atomic(gt / "world.json", self.ground_truth_dict(resolution))
        self.trajectory.write_camera_csv(gt / "trajectory.csv", self.rig.camera_to_body)


def plate_survey_scenario(seed: int = 0, duration_s: float = 120.0, *, return_to_start: bool = False,
                          rig: Rig | None = None, world: PoolWorld | None = None) -> PoolScenario:
    """The pool with :func:`oaworkstation.sim.trajectory.plate_survey` (the plate always in view): SLAM tests."""
    rig = rig or Rig()
    world = world or make_pool_world(seed=seed)
    tr = traj.plate_survey(world, rig, duration_s=duration_s, seed=seed, return_to_start=return_to_start)
    return PoolScenario(world=world, rig=rig, trajectory=tr,
                        preset="pool-plate-survey-loop" if return_to_start else "pool-plate-survey", seed=seed)
