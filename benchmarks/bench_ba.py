"""`oaw ba` time on the BAL problems in shared/data/bal, beside C++ Ceres when it is installed.

Prints each problem's final cost against Ceres' reference (shared/data/bal/README.md)
and the seconds (problem building + solving). The C++ baseline is benchmarks/ceres_bal.cc,
the same problem (BAL's camera model, no robust loss, Levenberg-Marquardt on one thread,
the iteration cap and tolerances of `oaw ba`) written straight against Ceres' C++ API and
compiled here with g++; it needs libceres and its headers (Debian: apt-get install
libceres-dev). Target: oaw ba <= 2 x its time at the same final cost. Without libceres the
script says so.

Run: .venv/bin/python benchmarks/bench_ba.py [FILE ...]
"""

from __future__ import annotations

import bz2
import ctypes.util
import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REFERENCE_FINAL = {"problem-49-7776-pre.txt.bz2": 1.334432e04, "problem-21-11315-pre.txt.bz2": 3.037865e04}
SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bal"
BASELINE_SOURCE = Path(__file__).resolve().with_name("ceres_bal.cc")


def ceres_baseline() -> tuple[Path | None, str]:
    """The compiled C++ baseline (cached by the source's hash), or None and why not."""
    if not ctypes.util.find_library("ceres"):
        return None, "libceres not installed (Debian: apt-get install libceres-dev)"
    if not Path("/usr/include/ceres/ceres.h").exists():
        return None, "Ceres headers not found (/usr/include/ceres)"
    compiler = shutil.which("g++")
    if compiler is None:
        return None, "no g++ to build benchmarks/ceres_bal.cc"
    digest = hashlib.sha256(BASELINE_SOURCE.read_bytes()).hexdigest()[:12]
    binary = Path(tempfile.gettempdir()) / f"oaw-ceres-bal-{digest}"
    if not binary.exists():
        partial = binary.with_suffix(".partial")
        build = subprocess.run([compiler, "-O2", "-std=c++17", "-I/usr/include/eigen3", str(BASELINE_SOURCE),
                                "-o", str(partial), "-lceres", "-lglog"], capture_output=True, text=True)
        if build.returncode != 0:
            return None, "benchmarks/ceres_bal.cc did not build: " + (build.stderr.strip().splitlines() or ["?"])[-1]
        partial.replace(binary)
    return binary, ""


def run_baseline(binary: Path, path: Path, repeats: int = 3) -> dict:
    """The C++ solve of ``path`` (decompressed to a temporary file first): its fastest of ``repeats``."""
    with tempfile.NamedTemporaryFile("w", suffix=".txt") as fh:
        fh.write(bz2.open(path, "rt").read() if path.suffix == ".bz2" else path.read_text())
        fh.flush()
        runs = []
        for _ in range(repeats):
            out = subprocess.run([str(binary), fh.name], capture_output=True, text=True, check=True)
            runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    return min(runs, key=lambda r: r["seconds"])


def main(argv: list[str]) -> int:
    from oaworkstation.slam.bal import read_bal
    from oaworkstation.slam.bal_solver import solve_bal

    files = [Path(a) for a in argv] or [SHARED / name for name in REFERENCE_FINAL]
    baseline, why_not = ceres_baseline()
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
        if baseline is not None:
            c = run_baseline(baseline, path)
            print(f"  C++ Ceres (benchmarks/ceres_bal.cc, {c['linear_solver']}): {c['seconds']:.2f} s (best of 3), "
                  f"{c['iterations']} iterations, final cost {c['final_cost']:.6e} "
                  f"(oaw ba's {100 * (best.final_cost - c['final_cost']) / c['final_cost']:+.4f} % from it); "
                  f"ratio oaw ba / C++ {best.seconds / c['seconds']:.2f} (target <= 2)")
        else:
            print(f"  C++ Ceres comparison skipped: {why_not}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
