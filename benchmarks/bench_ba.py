"""`oaw ba` time on the BAL problems in shared/data/bal, beside C++ Ceres when it is installed.

Prints each problem's final cost against Ceres' reference (shared/data/bal/README.md)
and the seconds (problem building + solving). The C++ comparison needs libceres and
Ceres' own `bundle_adjuster` example binary on PATH (target: oaw ba <= 2 x its time at
the same final cost); without them the script says so.

Run: .venv/bin/python benchmarks/bench_ba.py [FILE ...]
"""

from __future__ import annotations

import ctypes.util
import shutil
import subprocess
import sys
import time
from pathlib import Path

REFERENCE_FINAL = {"problem-49-7776-pre.txt.bz2": 1.334432e04, "problem-21-11315-pre.txt.bz2": 3.037865e04}
SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bal"


def main(argv: list[str]) -> int:
    from oaworkstation.slam.bal import read_bal
    from oaworkstation.slam.bal_solver import solve_bal

    files = [Path(a) for a in argv] or [SHARED / name for name in REFERENCE_FINAL]
    ceres_lib = ctypes.util.find_library("ceres")
    ceres_bin = shutil.which("bundle_adjuster")
    for path in files:
        t0 = time.perf_counter()
        problem = read_bal(path)
        read_s = time.perf_counter() - t0
        best = None
        for _ in range(3):
            sol = solve_bal(problem)
            best = sol if best is None or sol.seconds < best.seconds else best
        ref = REFERENCE_FINAL.get(path.name)
        rel = f", {100 * (best.final_cost - ref) / ref:+.4f} % vs Ceres' reference {ref:.6e}" if ref else ""
        print(f"{path.name}: {problem.n_cameras} cameras, {problem.n_points} points, {problem.n_observations} obs; "
              f"read {read_s:.2f} s; oaw ba {best.seconds:.2f} s (best of 3), {best.iterations} iterations, "
              f"final cost {best.final_cost:.6e}{rel}")
        if ceres_lib and ceres_bin:
            import bz2
            import tempfile
            with tempfile.NamedTemporaryFile("w", suffix=".txt") as fh:
                fh.write(bz2.open(path, "rt").read() if path.suffix == ".bz2" else path.read_text())
                fh.flush()
                t0 = time.perf_counter()
                out = subprocess.run([ceres_bin, f"--input={fh.name}", "--num_threads=1"], capture_output=True,
                                     text=True)
                ceres_s = time.perf_counter() - t0
            print(f"  C++ Ceres bundle_adjuster: {ceres_s:.2f} s (includes its file reading); ratio "
                  f"{best.seconds / ceres_s:.2f} (target <= 2)\n  " + out.stdout.strip().splitlines()[-1]
                  if out.stdout.strip() else "")
        else:
            print(f"  C++ Ceres comparison skipped: libceres {'found' if ceres_lib else 'not installed'}, "
                  f"bundle_adjuster binary {'found' if ceres_bin else 'not on PATH'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
