"""Speed of the opto-acoustic adjustment with all statistics.

Targets: 20 observations solved with all statistics (covariance, correlation,
redundancy numbers, w-tests with iterative rejection, warnings) in <= 50 ms;
10,000 observations in <= 2 s. Prints the median time and its ratio to the
target (ratio < 1 meets it). Run: .venv/bin/python benchmarks/bench_helmert.py
"""

from __future__ import annotations

import statistics
import sys
import time

from oaworkstation.calibration.adjustment import CalibrationOptions, solve
from oaworkstation.calibration.replica import make_large_replica, make_replica


def _time(fn, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def main() -> int:
    print("opto-acoustic adjustment speed (median wall time; this machine is shared, 2 cores)")
    rep20 = make_replica(1, 4, "paper")
    solve(rep20.observations)  # warm up imports and caches
    t20, r20 = _time(lambda: solve(rep20.observations), 30)
    print(f"  20 observations (5 targets x 4 views), all statistics: {t20 * 1000:7.1f} ms  "
          f"target 50 ms  ratio {t20 / 0.050:.2f}  ({r20.iterations} iterations, dof {r20.dof})")
    rep20g = make_replica(2, 4, "paper", gross_error_sigmas=10.0)
    t20g, r20g = _time(lambda: solve(rep20g.observations), 30)
    print(f"  20 observations with a gross error (1 rejection):  {t20g * 1000:7.1f} ms  "
          f"target 50 ms  ratio {t20g / 0.050:.2f}  ({len(r20g.rejections)} rejection(s))")
    t0 = time.perf_counter()
    big = make_large_replica(3, 10_000)
    print(f"  (simulated 10,000 observations in {time.perf_counter() - t0:.1f} s)")
    tb, rb = _time(lambda: solve(big.observations, CalibrationOptions(reject_outliers=False)), 3)
    print(f"  10,000 observations, one adjustment + all statistics: {tb:6.2f} s   target 2 s  ratio {tb / 2.0:.2f}  "
          f"({rb.iterations} iterations)")
    tr, rr = _time(lambda: solve(big.observations), 1)
    print(f"  10,000 observations with w-test data snooping:        {tr:6.2f} s   target 2 s  ratio {tr / 2.0:.2f}  "
          f"({len(rr.rejections)} rejections at alpha 0.001 from clean data)")
    err = abs(rb.parameters - big.truth)
    print(f"  10,000 observations: max |error| translation {err[:3].max() * 1000:.2f} mm, "
          f"rotation {err[3:6].max():.3f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
