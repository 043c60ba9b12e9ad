"""`oaw simulate`: write a whole simulated session with its ground truth."""

from __future__ import annotations

import argparse
import importlib
import json
import shutil
import sys
from pathlib import Path

from oaworkstation.sim.scenario import PRESETS

# sensor -> (module with record_simulated, settings key of its rate, clock latency key)
SIM_RECORDERS = {
    "stereo": ("oaworkstation.sensors.zed.simulated", "sim.stereo_rate_hz", "sim.stereo_latency_s"),
    "sonar": ("oaworkstation.sensors.oculus.simulated", "sim.sonar_rate_hz", "sim.sonar_latency_s"),
    "telemetry": ("oaworkstation.sensors.mavlink.simulated", "sim.telemetry_rate_hz", "sim.telemetry_latency_s"),
}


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
    from oaworkstation.recording.session import SessionError, SessionWriter
    from oaworkstation.settings import Settings
    from oaworkstation.sim.clock import SensorClock
    from oaworkstation.timebase import SessionEpoch
    from oaworkstation.sim.scenario import PoolScenario

    sensors = [] if args.sensors.strip() == "none" else [s.strip() for s in args.sensors.split(",") if s.strip()]
    unknown = [s for s in sensors if s not in SIM_RECORDERS]
    if unknown:
        raise UsageError(f"--sensors: unknown {', '.join(unknown)} (choose from {', '.join(SIM_RECORDERS)})")
    if args.duration is not None and not args.duration > 0:
        raise UsageError("--duration must be positive")
    settings = Settings()
    rates = {"stereo": args.stereo_rate, "sonar": args.sonar_rate, "telemetry": args.telemetry_rate}
    for name, rate in rates.items():
        if rate is not None:
            settings.set(SIM_RECORDERS[name][1], rate, where=f"--{name}-rate")
    out: Path = args.out_dir
    if out.exists() and any(out.iterdir()):
        if not args.force:
            raise UsageError(f"{out}: not empty (use --force to replace it)")
        shutil.rmtree(out)
    scenario = PoolScenario.from_preset(args.preset, seed=args.seed, duration_s=args.duration)
    epoch = SessionEpoch.now()
    try:
        session = SessionWriter(out, source="simulated", epoch=epoch, extra={
            "simulation": {"preset": args.preset, "seed": args.seed, "duration_s": scenario.duration,
                           "resolution": args.resolution}})
    except SessionError as exc:
        raise UsageError(str(exc)) from None
    scenario.write_ground_truth(out, args.resolution)
    session.add_sensor("ground_truth", "ground_truth",
                       {"world": "ground_truth/world.json", "trajectory": "ground_truth/trajectory.csv"})
    jitter = settings["sim.jitter_s"]
    for i, name in enumerate(sensors):
        module, rate_key, latency_key = SIM_RECORDERS[name]
        clock = SensorClock(epoch, latency_s=settings[latency_key], jitter_s=jitter, seed=args.seed * 31 + i)
        recorder = importlib.import_module(module)
        print(f"simulate: {name} at {settings[rate_key]:g} Hz ...", file=sys.stderr, flush=True)
        recorder.record_simulated(scenario, session, rate_hz=settings[rate_key], clock=clock,
                                  seed=args.seed, resolution=args.resolution)
    stereo = session.manifest["sensors"].get("stereo")
    if stereo and "calibration" in stereo.get("files", {}):
        # the calibration used: the rig's true in-water stereo calibration (as if Dataset 1 had been run)
        session.manifest["calibration"] = {"stereo": stereo["files"]["calibration"],
                                           "source": "simulated ground truth", "opto_acoustic": None}
    session.finish()
    summary = {"session": str(out), "preset": args.preset, "seed": args.seed, "duration_s": scenario.duration,
               "sensors": sorted(session.manifest["sensors"])}
    print(json.dumps(summary))
    return 0
