"""bench_model: dense depth and TSDF integration per VGA keyframe, and a survey's full model vs its duration.

    .venv/bin/python benchmarks/bench_model.py [--duration S]

Simulates a pool-survey session (default 20 s; the issue's figure is the 2-minute one:
--duration 120), models it with ground-truth poses and prints the figures with their
ratios to the targets (dense depth 60 ms, integration 30 ms per keyframe, the model's
wall time <= the survey's duration). The machine may be shared: the load average
(os.getloadavg, as `uptime` shows it) before and after, and the process's CPU time
beside the wall time, say how much of the wall time was waiting for a core.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=20.0)
    args = ap.parse_args()
    from oaworkstation.workflows.model_session import ModelOptions, build_model

    with tempfile.TemporaryDirectory() as tmp:
        session = Path(tmp) / "s"
        subprocess.run([sys.executable, "-m", "oaworkstation", "simulate", str(session), "--preset", "pool-survey",
                        "--duration", str(args.duration), "--sensors", "stereo"], check=True, cwd=ROOT,
                       capture_output=True)
        load_before = os.getloadavg()
        t0, cpu0 = time.monotonic(), time.process_time()
        result = build_model(session, ModelOptions(render=False, quiet=True))
        wall, cpu = time.monotonic() - t0, time.process_time() - cpu0
        load_after = os.getloadavg()
    s = result.summary
    figures = {
        "keyframes": s["keyframes"],
        "dense_depth_ms_median": s["dense_depth_ms_median"],
        "dense_depth_ratio_to_60ms": s["dense_depth_ms_median"] / 60.0,
        "integration_ms_median": s["integration_ms_median"],
        "integration_ratio_to_30ms": s["integration_ms_median"] / 30.0,
        "top_fill_ms_median": s["top_fill_ms_median"],
        "model_wall_s": wall,
        "model_cpu_s": cpu,
        "cores": os.cpu_count(),
        "load_average_1_5_15_before": [round(x, 2) for x in load_before],
        "load_average_1_5_15_after": [round(x, 2) for x in load_after],
        "survey_duration_s": args.duration,
        "model_time_ratio_to_duration": wall / args.duration,
        "model_cpu_ratio_to_duration": cpu / args.duration,
        "voxel_m": s["voxel_m"],
    }
    print(json.dumps(figures, indent=1))


if __name__ == "__main__":
    main()
