"""Stereo part of `oaw simulate`: the simulated ZED2's frames written as a session's stereo stream.

The frames come from the simulated camera's renderer (sensors/zed/simulated.py, the
same images the live twin shows), in worker processes when that pays; JPEG + EXIF
writing goes through recording's stereo session writer.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import os
import signal
import time
from collections import deque
from typing import Iterator

import numpy as np

from oaworkstation.geometry.transforms import Transform
from oaworkstation.recording.stereo_session import StereoSessionWriter
from oaworkstation.sensors.zed.calibration import (
    calibration_from_rig,
    factory_calibrations_from_rig,
    write_factory_conf,
)
from oaworkstation.sensors.zed.exif import build_metadata
from oaworkstation.sensors.zed.simulated import (
    frame_fields,
    imu_rows,
    make_renderer,
    render_pair,
    worker_init,
    worker_render,
)
from oaworkstation.sensors.zed.types import StereoFrame
from oaworkstation.signal_hold import interrupts_held
from oaworkstation.sim.imu import ImuModel
from oaworkstation.specs import resolution_size


@contextlib.contextmanager
def _sigint_blocked() -> Iterator[None]:
    """Block SIGINT in this thread while render workers may be spawned.

    Ctrl-C reaches the whole process group: workers would die mid-import with a
    KeyboardInterrupt traceback each. Spawned with SIGINT blocked, they leave the
    interrupt to the parent, which stops submitting and cleans up.
    """
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def dark_frame(shape: tuple[int, ...], seed: int, k: int) -> np.ndarray:
    """What the camera sees with the lights off: black with the sensor's read noise (a few DN)."""
    rng = np.random.default_rng([seed, k, 7])
    return np.clip(rng.normal(3.0, 2.0, shape), 0, 255).astype(np.uint8)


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

    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    resolution_size(resolution)
    rig = scenario.rig
    n = int(np.ceil(scenario.duration * rate_hz - 1e-9))
    ts = np.arange(n) / rate_hz
    stamps = [clock.stamp(float(t)) for t in ts]
    imu = ImuModel(scenario.trajectory, seed=seed).sample(ts, rig.camera_to_body) if n else None
    rows = imu_rows(imu) if n else []
    poses = scenario.camera_to_world_matrices(ts) if n else np.zeros((0, 4, 4))
    camera = {"make": "Stereolabs", "model": "ZED2", "serial_number": int(rig.serial_number),
              "resolution": resolution, "fps": float(rate_hz), "backend": "sim"}
    exposure = {"exposure_time_s": min(0.5 / rate_hz, 1 / 60), "exposure_percent": -1,
                "gain_percent": -1}


    root = session.root
    writer = StereoSessionWriter(root, jpeg_quality=jpeg_quality, threads=2, queue_frames=16, policy="block",
                                 camera=camera)
    t_start = time.perf_counter()

    def submit(k: int, left: np.ndarray, right: np.ndarray) -> None:
        assert imu is not None  # frames exist only when n > 0, and then the IMU was sampled
        if getattr(scenario, "is_dark", None) is not None and scenario.is_dark(float(ts[k])):
            left, right = dark_frame(left.shape, seed, k), dark_frame(left.shape, seed, k + 1_000_003)
        md = build_metadata(k, stamps[k], camera=camera, exposure=exposure,
                            **frame_fields(scenario, float(ts[k]), rows[k], imu.temperature_c[k], poses[k]))
        writer.write(StereoFrame(k, left, right, stamps[k], md))
        if progress is not None:
            progress(k + 1, n)


    mode = "none"
    try:
        if n:
            local = renderer or make_renderer(scenario, resolution, seed)
            submit(0, *render_pair(local, Transform.from_matrix(poses[0]), 0))  # warms the renderer's caches
            first = 1
            per_frame = 0.0
            if n > 1:
                t0 = time.perf_counter()
                submit(1, *render_pair(local, Transform.from_matrix(poses[1]), 1))
                per_frame, first = time.perf_counter() - t0, 2
            n_workers = workers if workers is not None else min(2, os.cpu_count() or 1)
            use_processes = per_frame * (n - first) > 12.0 if parallel is None else parallel
            if renderer is None and n_workers > 1 and n > first and use_processes:
                mode = f"{n_workers} processes"
                ctx = multiprocessing.get_context("spawn")  # no fork of a threaded parent
                with cf.ProcessPoolExecutor(n_workers, mp_context=ctx, initializer=worker_init,
                                            initargs=(scenario, resolution, seed)) as pool:
                    pending: deque = deque()
                    for k in range(first, n):
                        # a worker spawned now inherits the mask; an interrupt waits until its start is whole
                        with _sigint_blocked(), interrupts_held():
                            pending.append(pool.submit(worker_render, k, poses[k]))
                        if len(pending) >= 2 * n_workers:
                            submit(*pending.popleft().result())
                    while pending:
                        submit(*pending.popleft().result())
            else:
                mode = "in process"
                for k in range(first, n):
                    submit(k, *render_pair(local, Transform.from_matrix(poses[k]), k))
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
