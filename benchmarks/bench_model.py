"""bench_model: dense depth and TSDF integration per VGA keyframe, and a survey's full model vs its duration.

    .venv/bin/python benchmarks/bench_model.py [--duration S]

Simulates a pool-survey session (default 20 s; the issue's figure is the 2-minute one:
--duration 120), models it with ground-truth poses and prints the figures with their
ratios to the targets (dense depth 60 ms, integration 30 ms per keyframe, the model's
wall time <= the survey's duration).
"""

from __future__ import annotations

import argparse
import json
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
        t0 = time.monotonic()
        result = build_model(session, ModelOptions(render=False, quiet=True))
        wall = time.monotonic() - t0
    s = result.summary
    figures = {
        "keyframes": s["keyframes"],
        "dense_depth_ms_median": s["dense_depth_ms_median"],
        "dense_depth_ratio_to_60ms": s["dense_depth_ms_median"] / 60.0,
        "integration_ms_median": s["integration_ms_median"],
        "integration_ratio_to_30ms": s["integration_ms_median"] / 30.0,
        "model_wall_s": wall,
        "survey_duration_s": args.duration,
        "model_time_ratio_to_duration": wall / args.duration,
        "voxel_m": s["voxel_m"],
    }
    print(json.dumps(figures, indent=1))


if __name__ == "__main__":
    main()
