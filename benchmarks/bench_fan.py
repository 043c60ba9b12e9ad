"""Benchmark: sonar fan image, 512 beams into 1000 x 1000 px (target <= 3 ms after warm-up).

Run: .venv/bin/python benchmarks/bench_fan.py [--repeats N]
Prints, per polar size, the median / 90th percentile time of FanMapper's cached
fixed-point remap (gray fan) and of the full render with a colour map, their
ratio to the 3 ms target and the headroom at the sonar's 40 Hz, plus the one-off
map build time paid when the geometry changes. Exits 0 (figures, not a test).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from oaworkstation.geometry.sonar import oculus_like_bearings
from oaworkstation.sonar.fan import FanMapper

TARGET_MS = 3.0
RATE_HZ = 40.0


def timings(fn, repeats: int) -> np.ndarray:
    for _ in range(5):  # warm-up
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return np.array(out) * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args()
    print(f"fan image benchmark ({os.cpu_count()} CPUs visible, load average {os.getloadavg()[0]:.2f}), "
          f"1000 x 1000 px, {args.repeats} repeats, target <= {TARGET_MS:g} ms")
    rng = np.random.default_rng(0)
    for n_ranges, dtype in ((500, np.uint8), (2000, np.uint8), (2000, np.uint16)):
        bearings = oculus_like_bearings(512, 130.0)
        t0 = time.perf_counter()
        fan = FanMapper(bearings, n_ranges, 2.0 / n_ranges, (1000, 1000))
        build_ms = (time.perf_counter() - t0) * 1e3
        img = rng.integers(0, np.iinfo(dtype).max, size=(n_ranges, 512), dtype=dtype)
        for label, fn in (("gray fan (remap)", lambda: fan.render(img, None)),
                          ("fan + colour map", lambda: fan.render(img, "oculus"))):
            ms = timings(fn, args.repeats)
            med, p90 = float(np.median(ms)), float(np.percentile(ms, 90))
            print(f"  512 x {n_ranges:4d} {np.dtype(dtype).name:6s} {label:18s} median {med:6.2f} ms, p90 {p90:6.2f} ms"
                  f" -> target/median {TARGET_MS / med:5.2f}, {1000.0 / RATE_HZ / med:5.1f} x the 40 Hz budget")
        print(f"  512 x {n_ranges:4d} map build (once per geometry) {build_ms:.0f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
