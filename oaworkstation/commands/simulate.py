"""`oaw simulate`: write a whole simulated session with its ground truth."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from oaworkstation.sim.scenario import PRESETS

SENSORS = ("stereo", "sonar", "telemetry")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="write a simulated pool session with ground truth",
                       description="Simulate the paper's pool (section 6) and write a session: ground truth, "
                                   "stereo JPEG+EXIF, sonar log and telemetry tlog, all from one trajectory.")
    p.add_argument("out_dir", type=Path, metavar="OUT_DIR")
    p.add_argument("--preset", choices=PRESETS, default="pool-calibration")
    p.add_argument("--duration", type=float, default=None, metavar="SECONDS")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stereo-rate", type=float, default=None, metavar="HZ", help="default 5")
    p.add_argument("--sonar-rate", type=float, default=None, metavar="HZ", help="default 15")
    p.add_argument("--telemetry-rate", type=float, default=None, metavar="HZ", help="default 10")
    p.add_argument("--resolution", default="VGA", choices=("2K", "FHD", "HD", "VGA"))
    p.add_argument("--sensors", default="stereo,sonar,telemetry",
                   help="comma-separated subset of stereo,sonar,telemetry, or 'none' (ground truth only)")
    p.add_argument("--force", action="store_true", help="replace an existing session in OUT_DIR")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from oaworkstation.errors import UsageError
    from oaworkstation.workflows.simulate_session import simulate_session

    sensors = [] if args.sensors.strip() == "none" else [s.strip() for s in args.sensors.split(",") if s.strip()]
    if args.duration is not None and not args.duration > 0:
        raise UsageError("--duration must be positive")
    rates = {"stereo": args.stereo_rate, "sonar": args.sonar_rate, "telemetry": args.telemetry_rate}
    summary = simulate_session(args.out_dir, preset=args.preset, seed=args.seed, duration_s=args.duration,
                               rates=rates, resolution=args.resolution, sensors=sensors, force=args.force)
    print(json.dumps(summary))
    return 0
