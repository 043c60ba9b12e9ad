"""The simulated ZED2: a live camera twin and the recorder of simulated sessions.

Both render the shared pool (sim/stereo_render.py) from the scenario's camera
pose, with the IMU of sim/imu.py (the ZED2's IMU is taken as aligned with the
left camera) and slowly drifting temperatures. The metadata carries the
simulated "SDK pose" (camera_to_world of the scenario, as the ZED SDK's
tracking would give) so the calibration pipeline can use it like the real one.
"""

from __future__ import annotations

import os
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from oaworkstation.sensors.zed.camera import StereoCamera
from oaworkstation.sensors.zed.types import StereoFrame
from oaworkstation.timebase import Stamp

if TYPE_CHECKING:
    from oaworkstation.sim.imu import ImuModel

TEMPERATURE_OFFSETS_C = {"left": 3.1, "right": 3.4}  # onboard sensors run warmer than the IMU


def make_renderer(scenario, resolution: str, seed: int, noise: bool = True, threads: bool = True):
    from oaworkstation.sim.stereo_render import StereoRenderer

    return StereoRenderer(scenario.world, scenario.rig, resolution, seed=seed, noise=noise, threads=threads)


def render_pair(renderer, camera_to_world, frame: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    # frame k's noise comes from (seed, k), so a frame's pixels do not depend on which
    # worker process rendered it
    left, right = renderer.render(camera_to_world, frame_index=None if frame is None else int(frame))
    return np.ascontiguousarray(left, dtype=np.uint8), np.ascontiguousarray(right, dtype=np.uint8)


def frame_fields(scenario, t: float, imu_row: dict, temperature_imu_c: float, camera_to_world: np.ndarray) -> dict:
    """Metadata fields of a simulated frame at simulation time t (IMU, temperatures, SDK pose)."""
    temps = {"imu": float(temperature_imu_c)}
    temps.update({k: float(temperature_imu_c + v) for k, v in TEMPERATURE_OFFSETS_C.items()})
    return {
        "imu": imu_row,
        "temperatures_c": temps,
        "sdk_pose": {"camera_to_world": np.asarray(camera_to_world, dtype=float).tolist(),
                     "source": "simulated", "frame": "pool world W (ENU, plate corner)"},
        "sim": {"t_s": float(t), "station": int(scenario.trajectory.station_at(t))},
    }


def imu_rows(sample) -> list[dict]:
    return [{"orientation_xyzw": sample.orientation_xyzw[i].tolist(),
             "linear_acceleration_mps2": sample.linear_acceleration[i].tolist(),
             "angular_velocity_radps": sample.angular_velocity[i].tolist()} for i in range(len(sample.t))]


class SimulatedStereoCamera(StereoCamera):
    """Live twin paced in real time on ``scenario.live_time()`` (every process agrees on t).

    Fault knobs: ``latency_s``/``jitter_s`` of the host stamp, ``drop_rate`` (frames
    the 'USB link' loses). ``realtime=False`` renders as fast as possible at
    consecutive frame times (tests, benchmarks).
    """

    backend = "sim"
    strict_modes = False

    def __init__(self, scenario=None, resolution: str = "VGA", fps: float = 15, *, seed: int = 0,
                 noise: bool = True, latency_s: float = 0.045, jitter_s: float = 0.003, drop_rate: float = 0.0,
                 realtime: bool = True, renderer=None, render_threads: bool = True, **kwargs: Any):
        if scenario is None:
            from oaworkstation.sim.scenario import PoolScenario

            scenario = PoolScenario.from_preset("pool-calibration", seed=seed)
        kwargs.setdefault("serial_number", int(scenario.rig.serial_number))
        super().__init__(resolution, fps, **kwargs)
        if not 0.0 <= drop_rate < 1.0:
            raise ValueError(f"drop_rate must be in [0, 1), got {drop_rate}")
        self.scenario, self.seed, self.noise = scenario, seed, noise
        self.latency_s, self.jitter_s, self.drop_rate, self.realtime = latency_s, jitter_s, drop_rate, realtime
        self._renderer = renderer
        self.render_threads = render_threads  # False: both eyes on the capture thread (less CPU, more time)
        self._rng = np.random.default_rng(seed + 7)
        self._imu: ImuModel | None = None  # made by _do_open
        self._next_tick = 0.0
        self._sim_t = 0.0
        self.missed_ticks = self.dropped = 0

    def calibration(self):
        if self._calibration is None:
            from oaworkstation.sensors.zed.calibration import calibration_from_rig

            self._calibration = calibration_from_rig(self.scenario.rig, self.resolution)
        return self._calibration

    def _do_open(self) -> None:
        from oaworkstation.sim.imu import ImuModel

        if self._renderer is None:
            self._renderer = make_renderer(self.scenario, self.resolution, self.seed, self.noise,
                                           threads=self.render_threads)
        self._imu = ImuModel(self.scenario.trajectory, seed=self.seed)
        period = 1.0 / self.fps
        self._next_tick = (np.floor(time.time() / period) + 1) * period
        self._sim_t = 0.0

    def _do_close(self) -> None:
        pass

    def _do_grab(self, timeout: float) -> StereoFrame | None:
        period = 1.0 / self.fps
        if self.realtime:
            now = time.time()
            if self._next_tick < now - period:  # rendering fell behind: skip to the next tick
                skipped = int((now - self._next_tick) // period)
                self.missed_ticks += skipped
                self._next_tick += skipped * period
            wait = self._next_tick + self.latency_s - now
            if wait > timeout:
                time.sleep(timeout)
                return None
            if wait > 0:
                time.sleep(wait)
            tick = self._next_tick
            self._next_tick += period
            t = self.scenario.live_time(tick)
        else:
            tick = time.time()
            t = self._sim_t % self.scenario.duration
            self._sim_t += period
        if self.drop_rate and self._rng.random() < self.drop_rate:
            self.dropped += 1
            return None
        camera_to_world = self.scenario.camera_to_world(t)
        left, right = render_pair(self._renderer, camera_to_world)
        assert self._imu is not None  # grab() runs only while open
        sample = self._imu.sample([t], self.scenario.rig.camera_to_body)
        jitter = abs(self._rng.normal(0.0, self.jitter_s)) if self.jitter_s > 0 else 0.0
        receive_wall = (tick + self.latency_s + jitter) if self.realtime else time.time()
        now_wall_ns, now_mono_ns = time.time_ns(), time.monotonic_ns()
        wall_ns = int(round(receive_wall * 1e9))
        stamp = Stamp(now_mono_ns - (now_wall_ns - wall_ns), wall_ns)
        fields = frame_fields(self.scenario, t, imu_rows(sample)[0], sample.temperature_c[0],
                              camera_to_world.matrix)
        return self._make_frame(left, right, stamp, **fields)

    def _do_info(self) -> dict:
        return {"preset": self.scenario.preset, "missed_ticks": self.missed_ticks, "dropped": self.dropped,
                "realtime": self.realtime}


# --------------------------------------------------------------------------- sessions
_WORKER: dict[str, Any] = {}


def worker_init(scenario, resolution: str, seed: int) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import cv2

        cv2.setNumThreads(1)
    except Exception:
        pass
    _WORKER["scenario"] = scenario
    _WORKER["renderer"] = make_renderer(scenario, resolution, seed, threads=False)  # one core each


def worker_render(k: int, camera_to_world) -> tuple[int, np.ndarray, np.ndarray]:
    from oaworkstation.geometry.transforms import Transform

    left, right = render_pair(_WORKER["renderer"], Transform.from_matrix(camera_to_world), k)
    return k, left, right
