"""Benchmark: simulated ZED2 stereo pair rendering (target: a VGA pair in <= 20 ms on 2 cores).

Renders pairs along the pool-calibration trajectory (stations and transits, so the
views vary) with noise and backscatter on, after a warm-up. Prints wall-clock time
per pair (median, 10th percentile, best), the process CPU time per pair, the ratio
to the 20 ms target and the headroom at the ZED2's 15 fps. The machine is shared:
the load average is printed so a slow run can be read in context.

    .venv/bin/python benchmarks/bench_sim_stereo.py [--frames N] [--resolution VGA]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from oaworkstation.sim.scenario import PoolScenario
from oaworkstation.sim.stereo_render import StereoRenderer

TARGET_MS = 20.0
FPS = 15.0


def run(resolution: str, frames: int, seed: int = 0) -> dict:
    sc = PoolScenario.from_preset("pool-calibration", seed=seed)
    t0 = time.perf_counter()
    renderer = StereoRenderer(sc.world, sc.rig, resolution, seed=seed)
    setup_s = time.perf_counter() - t0
    ts = np.linspace(0.0, sc.duration, frames, endpoint=False)
    poses = [sc.camera_to_world(t) for t in ts]
    for p in poses[:5]:
        renderer.render(p)  # warm-up: caches, noise bank
    wall, cpu = [], []
    for p in poses:
        c0, w0 = time.process_time(), time.perf_counter()
        renderer.render(p)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    wall_ms, cpu_ms = np.array(wall) * 1e3, np.array(cpu) * 1e3
    return {"resolution": resolution, "frames": frames, "setup_s": setup_s,
            "median_ms": float(np.median(wall_ms)), "p10_ms": float(np.percentile(wall_ms, 10)),
            "best_ms": float(wall_ms.min()), "cpu_ms": float(np.median(cpu_ms))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--resolution", default="VGA")
    args = ap.parse_args(argv)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    r = run(args.resolution, max(5, args.frames))
    print(f"stereo pair {r['resolution']}: {r['frames']} frames, set-up {r['setup_s']:.2f} s "
          f"(textures, ray cache), load average {load:.2f} on {os.cpu_count()} cores")
    print(f"  wall per pair: median {r['median_ms']:.1f} ms, p10 {r['p10_ms']:.1f} ms, best {r['best_ms']:.1f} ms")
    print(f"  CPU per pair (all threads): median {r['cpu_ms']:.1f} ms")
    if r["resolution"] == "VGA":
        print(f"  ratio to the {TARGET_MS:.0f} ms target: median {r['median_ms'] / TARGET_MS:.2f}, "
              f"best {r['best_ms'] / TARGET_MS:.2f} ({'met' if r['median_ms'] <= TARGET_MS else 'NOT met'} "
              f"at the median)")
    budget = 1e3 / FPS
    print(f"  headroom at {FPS:.0f} fps ({budget:.1f} ms per frame): {budget / r['median_ms']:.2f}x "
          f"(max {1e3 / r['median_ms']:.1f} pairs/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
