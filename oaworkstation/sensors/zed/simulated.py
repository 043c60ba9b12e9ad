"""The simulated ZED2: a live camera twin and the recorder of simulated sessions.

Both render the shared pool (sim/stereo_render.py) from the scenario's camera
pose, with the IMU of sim/imu.py (the ZED2's IMU is taken as aligned with the
left camera) and slowly drifting temperatures. The metadata carries the
simulated "SDK pose" (camera_to_world of the scenario, as the ZED SDK's
tracking would give) so the calibration pipeline can use it like the real one.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import time
from collections import deque
from typing import Any

import numpy as np

from oaworkstation.sensors.zed.camera import StereoCamera
from oaworkstation.sensors.zed.types import StereoFrame, resolution_size
from oaworkstation.timebase import Stamp

TEMPERATURE_OFFSETS_C = {"left": 3.1, "right": 3.4}  # onboard sensors run warmer than the IMU


def _make_renderer(scenario, resolution: str, seed: int, noise: bool = True):
    from oaworkstation.sim.stereo_render import StereoRenderer

    return StereoRenderer(scenario.world, scenario.rig, resolution, seed=seed, noise=noise)


def _render(renderer, camera_to_world, frame: int | None = None) -> tuple[np.ndarray, np.ndarray]:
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


def _imu_rows(sample) -> list[dict]:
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
                 realtime: bool = True, renderer=None, **kwargs: Any):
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
        self._rng = np.random.default_rng(seed + 7)
        self._imu = None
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
            self._renderer = _make_renderer(self.scenario, self.resolution, self.seed, self.noise)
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
        left, right = _render(self._renderer, camera_to_world)
        sample = self._imu.sample([t], self.scenario.rig.camera_to_body)
        jitter = abs(self._rng.normal(0.0, self.jitter_s)) if self.jitter_s > 0 else 0.0
        receive_wall = (tick + self.latency_s + jitter) if self.realtime else time.time()
        now_wall_ns, now_mono_ns = time.time_ns(), time.monotonic_ns()
        wall_ns = int(round(receive_wall * 1e9))
        stamp = Stamp(now_mono_ns - (now_wall_ns - wall_ns), wall_ns)
        fields = frame_fields(self.scenario, t, _imu_rows(sample)[0], sample.temperature_c[0],
                              camera_to_world.matrix)
        return self._make_frame(left, right, stamp, **fields)

    def _do_info(self) -> dict:
        return {"preset": self.scenario.preset, "missed_ticks": self.missed_ticks, "dropped": self.dropped,
                "realtime": self.realtime}


# --------------------------------------------------------------------------- sessions
_WORKER: dict[str, Any] = {}


def _worker_init(scenario, resolution: str, seed: int) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import cv2

        cv2.setNumThreads(1)
    except Exception:
        pass
    _WORKER["scenario"] = scenario
    _WORKER["renderer"] = _make_renderer(scenario, resolution, seed)


def _worker_render(k: int, camera_to_world) -> tuple[int, np.ndarray, np.ndarray]:
    from oaworkstation.geometry.transforms import Transform

    left, right = _render(_WORKER["renderer"], Transform.from_matrix(camera_to_world), k)
    return k, left, right


def record_simulated(scenario, session, *, rate_hz: float, clock, seed: int = 0, resolution: str = "VGA",
                     jpeg_quality: int = 90, workers: int | None = None, parallel: bool | None = None,
                     renderer=None, progress=None) -> dict:
    """Render and write the stereo stream of a simulated session (``oaw simulate``).

    Frames at t_k = k / rate_hz over the scenario, stamped ``clock.stamp(t_k)``;
    writes stereo/left|right/NNNNNN.jpg, stereo/index.csv, stereo/calibration.json
    (the true in-water calibration) and stereo/SN<serial>.conf (factory, in air),
    then registers the sensor. Rendering runs in ``workers`` processes when it is
    slow enough to pay for them (``parallel`` None: decide from the first frame's time);
    each frame's noise depends only on (seed, k), so the result is the same either way. JPEG encoding and writing go through the writer
    pool (policy ``block``: a simulated session never drops a frame).
    """
    from oaworkstation.recording.stereo_session import StereoSessionWriter
    from oaworkstation.sensors.zed.calibration import (calibration_from_rig, factory_calibrations_from_rig,
                                                       write_factory_conf)
    from oaworkstation.sim.imu import ImuModel

    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    resolution_size(resolution)
    rig = scenario.rig
    n = int(np.ceil(scenario.duration * rate_hz - 1e-9))
    ts = np.arange(n) / rate_hz
    stamps = [clock.stamp(float(t)) for t in ts]
    imu = ImuModel(scenario.trajectory, seed=seed).sample(ts, rig.camera_to_body) if n else None
    imu_rows = _imu_rows(imu) if n else []
    poses = scenario.camera_to_world_matrices(ts) if n else np.zeros((0, 4, 4))
    camera = {"make": "Stereolabs", "model": "ZED2", "serial_number": int(rig.serial_number),
              "resolution": resolution, "fps": float(rate_hz), "backend": "sim"}
    exposure = {"exposure_time_s": min(0.5 / rate_hz, 1 / 60), "exposure_percent": -1,
                "gain_percent": -1}

    from oaworkstation.recording.exif import build_metadata

    root = session.root
    writer = StereoSessionWriter(root, jpeg_quality=jpeg_quality, threads=2, queue_frames=16, policy="block",
                                 camera=camera)
    t_start = time.perf_counter()

    def submit(k: int, left: np.ndarray, right: np.ndarray) -> None:
        md = build_metadata(k, stamps[k], camera=camera, exposure=exposure,
                            **frame_fields(scenario, float(ts[k]), imu_rows[k], imu.temperature_c[k], poses[k]))
        writer.write(StereoFrame(k, left, right, stamps[k], md))
        if progress is not None:
            progress(k + 1, n)

    from oaworkstation.geometry.transforms import Transform

    mode = "none"
    try:
        if n:
            local = renderer or _make_renderer(scenario, resolution, seed)
            submit(0, *_render(local, Transform.from_matrix(poses[0]), 0))  # warms the renderer's caches
            first = 1
            per_frame = 0.0
            if n > 1:
                t0 = time.perf_counter()
                submit(1, *_render(local, Transform.from_matrix(poses[1]), 1))
                per_frame, first = time.perf_counter() - t0, 2
            n_workers = workers if workers is not None else min(2, os.cpu_count() or 1)
            use_processes = per_frame * (n - first) > 12.0 if parallel is None else parallel
            if renderer is None and n_workers > 1 and n > first and use_processes:
                mode = f"{n_workers} processes"
                ctx = multiprocessing.get_context("spawn")  # no fork of a threaded parent
                with cf.ProcessPoolExecutor(n_workers, mp_context=ctx, initializer=_worker_init,
                                            initargs=(scenario, resolution, seed)) as pool:
                    pending: deque = deque()
                    for k in range(first, n):
                        pending.append(pool.submit(_worker_render, k, poses[k]))
                        if len(pending) >= 2 * n_workers:
                            submit(*pending.popleft().result())
                    while pending:
                        submit(*pending.popleft().result())
            else:
                mode = "in process"
                for k in range(first, n):
                    submit(k, *_render(local, Transform.from_matrix(poses[k]), k))
    finally:
        stats = writer.close()
    elapsed = time.perf_counter() - t_start
    if stats["dropped"] or stats["failed"]:
        raise RuntimeError(f"{writer.index_path}: {stats['dropped']} frames dropped, {stats['failed']} failed "
                           f"({'; '.join(writer._pool.errors[:3])})")
    calibration_from_rig(rig, resolution).save(writer.dir / "calibration.json")
    conf_name = f"SN{int(rig.serial_number)}.conf"
    write_factory_conf(writer.dir / conf_name, factory_calibrations_from_rig(rig),
                       misc={"Sensor_ID": 1, "IMU_Serial": int(rig.serial_number)})
    files = writer.files()
    files["factory_calibration"] = f"{writer.sensor_dir}/{conf_name}"
    session.add_sensor("stereo", "stereo", files, rate_hz=float(rate_hz), resolution=resolution, frames=n,
                       dropped=0, serial_number=int(rig.serial_number), jpeg_quality=int(jpeg_quality))
    return {"frames": n, "elapsed_s": elapsed, "render": mode, **{k: stats[k] for k in ("written", "max_queued")}}
