"""Pilot-assist processing time per ping: detection + obstacle profile + tracking.

Targets (issue: pilot assist): <= 5 ms median per 512 x 1000 8-bit ping and <= 10 ms per
512 x 2000 16-bit ping on one core, so every sensor rate up to 40 Hz fits. The pings are
simulated open-water pings (seabed, targets, rocks, fish, speckle) at 40 m range,
rendered once beforehand; the tracker runs on them in order, so its cost (gating,
assignment, track management over tens of tracks) is included.

The wall-clock median is the figure the target is about; the thread's CPU time is printed
beside it because on a shared machine the wall clock also counts time spent waiting for a core.

Run: .venv/bin/python benchmarks/bench_tracking.py [--pings N]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from host_speed import host_speed_line, host_speed_probe  # noqa: E402

from oaworkstation.sim.open_water import OpenWaterScenario, OpenWaterSonarRenderer  # noqa: E402
from oaworkstation.tracking.pipeline import PilotAssist  # noqa: E402

TARGETS_MS = {(1000, 8): 5.0, (2000, 16): 10.0}


def pings(n_ranges: int, bits: int, n: int) -> list[tuple[float, np.ndarray, np.ndarray, float, object]]:
    sc = OpenWaterScenario.from_preset(seed=0)
    ren = OpenWaterSonarRenderer(sc.world, seed=0)
    out = []
    t0 = sc.search_s
    for k in range(n):
        t = t0 + k / sc.ping_rate_hz
        s2w = sc.sonar_to_world(t)
        img = ren.render(s2w, 40.0, t, n_ranges=n_ranges)
        out.append((t, img.samples(bits), img.bearings_deg, img.range_resolution_m, s2w))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pings", type=int, default=120)
    a = ap.parse_args()
    cv2.setNumThreads(1)  # one core, as the target says
    print(f"bench_tracking: {a.pings} simulated pings per case, one core; {host_speed_line(host_speed_probe())}")
    for (n_ranges, bits), target in TARGETS_MS.items():
        data = pings(n_ranges, bits, a.pings)
        pa = PilotAssist()
        times, cpu, n_tracks, n_det = [], [], 0, 0
        for t, img, bearings, res, s2w in data:
            t0, c0 = time.perf_counter(), time.thread_time()
            r = pa.process(t, img, bearings, res, s2w)
            times.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
            n_tracks = max(n_tracks, len(r.tracks))
            n_det += len(r.detections)
        ms = np.array(times[5:]) * 1e3
        med = float(np.median(ms))
        cpu_med = float(np.median(np.array(cpu[5:]) * 1e3))
        print(f"  512 x {n_ranges} {bits:2d}-bit: median {med:6.2f} ms, p90 {np.percentile(ms, 90):6.2f} ms, "
              f"max {ms.max():6.2f} ms  (target {target:.0f} ms, ratio {med / target:.2f}); "
              f"CPU median {cpu_med:5.2f} ms (ratio {cpu_med / target:.2f}); "
              f"{n_det / len(data):.1f} detections/ping, up to {n_tracks} tracks")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
