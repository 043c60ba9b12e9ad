"""Benchmark: one simulated Oculus M750d ping, 512 beams x 700 ranges (target <= 30 ms).

Run: .venv/bin/python benchmarks/bench_sim_sonar.py [--repeats N]
Prints the per-ping time (median, best, 90th percentile) over the stations of the
pool-calibration preset, its ratio to the 30 ms target and the headroom at the
sonar's 15 Hz and 40 Hz ping rates. Exits 0 (figures, not a pass/fail test).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from oaworkstation.sim.scenario import PoolScenario
from oaworkstation.sim.sonar_render import SonarRenderConfig, SonarRenderer
from oaworkstation.specs import M750D_HF, M750D_LF

TARGET_MS = 30.0


def bench(renderer: SonarRenderer, poses, config: SonarRenderConfig, repeats: int) -> tuple[np.ndarray, np.ndarray]:
    """Wall-clock and CPU milliseconds per ping (the machine is shared: CPU time is steadier)."""
    for p in poses:  # warm-up: builds the config cache
        renderer.render(p, config)
    wall, cpu = [], []
    for k in range(repeats):
        p = poses[k % len(poses)]
        t0, c0 = time.perf_counter(), time.process_time()
        renderer.render(p, config)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return np.array(wall) * 1e3, np.array(cpu) * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=60)
    args = ap.parse_args()
    sc = PoolScenario.from_preset("pool-calibration")
    poses = [sc.sonar_to_world(0.5 * (a + b)) for _, a, b in sc.trajectory.station_intervals()]
    renderer = SonarRenderer(sc.world, seed=0)
    print(f"sonar renderer benchmark ({os.cpu_count()} CPUs visible, load average "
          f"{os.getloadavg()[0]:.2f}), {args.repeats} pings over {len(poses)} stations")
    rows = [("LF 512 x 700, speckle + noise", SonarRenderConfig(mode=M750D_LF, n_ranges=700)),
            ("LF 512 x 500 (datasheet 4 mm)", SonarRenderConfig(mode=M750D_LF)),
            ("HF 512 x 800 (datasheet 2.5 mm)", SonarRenderConfig(mode=M750D_HF))]
    for name, cfg in rows:
        ms, cpu = bench(renderer, poses, cfg, args.repeats)
        med, best, p90 = np.median(ms), ms.min(), np.percentile(ms, 90)
        print(f"{name:32s} wall median {med:5.1f} ms (best {best:5.1f}, p90 {p90:5.1f}), "
              f"CPU median {np.median(cpu):5.1f} ms | ratio to the {TARGET_MS:.0f} ms target {med / TARGET_MS:4.2f} | "
              f"headroom at 15 Hz x{(1000 / 15) / med:4.1f}, at 40 Hz x{(1000 / 40) / med:4.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
