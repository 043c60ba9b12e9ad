"""ZED2 benchmark: rectification, the simulated camera, and a 60 s simulated session.

Prints per figure the ratio to the camera's frame period (or to real time):
- building the rectification maps per mode (once, cached) and remapping one pair;
- the simulated live twin's frame time vs 15 fps;
- record_simulated of a 60 s pool-calibration session at 5 fps (the "done when"
  session): wall time and ratio to the 60 s it simulates.

Run: .venv/bin/python benchmarks/bench_zed.py [--skip-session]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from oaworkstation.sensors.zed.calibration import calibration_from_rig
from oaworkstation.sim.rig import Rig
from oaworkstation.specs import ZED_RESOLUTIONS


def bench_rectification() -> None:
    cal = calibration_from_rig(Rig(), "VGA")
    for res in ("VGA", "HD", "FHD", "2K"):
        w, h, rates = ZED_RESOLUTIONS[res]
        t0 = time.perf_counter()
        maps = cal.rectification_maps(res)
        build = time.perf_counter() - t0
        t0 = time.perf_counter()
        assert cal.rectification_maps(res) is maps
        cached = time.perf_counter() - t0
        img = np.random.default_rng(0).integers(0, 255, (h, w, 3), np.uint8)
        maps.rectify(img, img)
        reps = 20
        t0 = time.perf_counter()
        for _ in range(reps):
            maps.rectify(img, img)
        per_pair = (time.perf_counter() - t0) / reps
        fps = max(rates)
        print(f"rectify {res} {w}x{h}: maps built in {build * 1e3:.1f} ms (cached lookup {cached * 1e6:.1f} us), "
              f"remap of a pair {per_pair * 1e3:.2f} ms = {per_pair * fps:.2f} of the {fps} fps frame period "
              f"(headroom x{1 / (per_pair * fps):.1f})")


def bench_live_twin(n: int = 20) -> None:
    from oaworkstation.sensors.zed.simulated import SimulatedStereoCamera
    from oaworkstation.sim.scenario import PoolScenario

    scenario = PoolScenario.from_preset("pool-calibration", seed=0)
    cam = SimulatedStereoCamera(scenario, "VGA", 15, realtime=False)
    with cam:
        cam.grab(1.0)
        t0 = time.perf_counter()
        for _ in range(n):
            cam.grab(1.0)
        per = (time.perf_counter() - t0) / n
    print(f"simulated ZED2 VGA frame (render both eyes + IMU + metadata): {per * 1e3:.1f} ms "
          f"-> {1 / per:.1f} fps max; ratio to 15 fps period {per * 15:.2f} (headroom x{1 / (per * 15):.2f})")


def bench_session(tmp: Path) -> bool:
    from oaworkstation.recording.session import SessionWriter
    from oaworkstation.recording.stereo_session import StereoSessionReader
    from oaworkstation.sim.clock import SensorClock
    from oaworkstation.sim.scenario import PoolScenario
    from oaworkstation.timebase import SessionEpoch
    from oaworkstation.workflows.simulate_stereo import record_simulated

    scenario = PoolScenario.from_preset("pool-calibration", seed=0, duration_s=60)
    epoch = SessionEpoch.now()
    session = SessionWriter(tmp / "s60", source="simulated", epoch=epoch)
    t0 = time.perf_counter()
    res = record_simulated(scenario, session, rate_hz=5.0, clock=SensorClock(epoch, 0.045, 0.003), seed=0)
    wall = time.perf_counter() - t0
    t0 = time.perf_counter()
    reader = StereoSessionReader(tmp / "s60")
    n_ok = sum(1 for _ in reader)
    read = time.perf_counter() - t0
    print(f"record_simulated 60 s at 5 fps VGA: {res['frames']} pairs in {wall:.1f} s (rendering {res['render']}) "
          f"= {wall / 60:.2f} x real time (headroom x{60 / wall:.1f}); playback read+decode of all pairs "
          f"{read:.1f} s ({read / max(1, n_ok) * 1e3:.1f} ms per pair), {len(reader.skipped)} skipped")
    return n_ok == res["frames"] == 300


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--skip-session", action="store_true")
    args = ap.parse_args()
    bench_rectification()
    bench_live_twin()
    ok = True
    if not args.skip_session:
        tmp = Path(tempfile.mkdtemp(prefix="bench_zed_"))
        try:
            ok = bench_session(tmp)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    print("zed benchmark done" if ok else "zed benchmark: session check FAILED")
    return 0


if __name__ == "__main__":
    sys.exit(main())
