"""`oaw simulate`: write a whole simulated session with its ground truth."""

from __future__ import annotations

import argparse
import json
import sys

from oaworkstation.commands.arguments import SEED, add_command, number_in, output_folder, seed_int
from oaworkstation.sim.params import SECTION as SIM_SETTINGS
from oaworkstation.sim.presets import (
    DEFAULT_DURATION_S,
    MAX_CLOCK_OFFSET_S,
    MAX_DURATION_S,
    OPEN_WATER_PING_RATE_HZ,
    SESSION_PRESETS,
)
from oaworkstation.sim.presets import OPEN_WATER_PRESET as OPEN_WATER
from oaworkstation.sim.presets import POOL_PRESETS as PRESETS

SENSORS = ("stereo", "sonar", "telemetry")


def _rate_type(key: str):
    """--X-rate: the range of the sim.X_rate_hz setting, checked at parse time."""
    p = SIM_SETTINGS.param(key)
    return number_in(p.minimum, p.maximum, unit=p.unit), p


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "simulate", help="write a simulated pool or open-water session with ground truth",
                    description="Simulate the paper's pool (section 6) and write a session: ground truth, "
                                "stereo JPEG+EXIF, sonar log and telemetry tlog, all from one trajectory. "
                                f"The {OPEN_WATER} preset (a search, then an approach from 30 m to 1.5 m "
                                "toward 2-3 seabed targets among rocks, a fish school crossing the fan, the "
                                "sonar's range stepping 40 -> 10 -> 3 m) writes the sonar log and the telemetry "
                                "only: the stereo renderer draws the pool, not open water. "
                                "The session is written beside OUT_DIR and moved in only when complete: "
                                "an error or an interrupt (Ctrl-C, SIGTERM) leaves nothing behind. Progress "
                                "goes to stderr (a bar on a terminal, plain lines otherwise) unless --quiet.")
    p.add_argument("out_dir", type=output_folder, metavar="OUT_DIR",
                   help="session folder to create (must be absent or empty unless --force)")
    p.add_argument("--preset", choices=SESSION_PRESETS, default="pool-calibration",
                   help="trajectory: still stations for the calibration, a lawnmower survey, an approach in "
                        "the pool, a plate survey (the plate always in view: SLAM and the 3-D model), or "
                        f"{OPEN_WATER} (sonar and telemetry only) (default pool-calibration)")
    limits = ", ".join(f"{k} {DEFAULT_DURATION_S[k]:g} s, at most {MAX_DURATION_S[k]:g} s" for k in PRESETS)
    limits += (f", {OPEN_WATER} the whole approach (80-120 s, from the seeded speed; a shorter duration "
               f"cuts it short), at most {MAX_DURATION_S[OPEN_WATER]:g} s")
    p.add_argument("--duration", type=number_in(0.0, low_open=True, unit="s"), default=None, metavar="SECONDS",
                   help=f"trajectory length, > 0 (defaults and limits: {limits})")
    p.add_argument("--seed", type=seed_int, default=0,
                   help=f"random seed of the world, trajectory and sensor noise ({SEED}; default 0)")
    for sensor in SENSORS:
        kind, par = _rate_type(f"{sensor}_rate_hz")
        default = f"default {par.default:g}"
        if sensor == "sonar":  # a 40 m ping is 1000 x 512 bytes: the whole approach at 10 Hz is ~0.5 GB
            default += (f"; {OPEN_WATER}: the approach's {OPEN_WATER_PING_RATE_HZ:g} Hz, ~0.5 MB per ping "
                        "(1000 range bins x 512 beams)")
        p.add_argument(f"--{sensor}-rate", type=kind, default=None, metavar="HZ",
                       help=f"{par.description} ({kind.describe}; {default})")
    p.add_argument("--resolution", default="VGA", choices=("2K", "FHD", "HD", "VGA"),
                   help="stereo image size (default VGA)")
    p.add_argument("--sensors", default=None,
                   help="comma-separated subset of stereo,sonar,telemetry, or 'none' (ground truth only); "
                        f"default all three, sonar,telemetry for {OPEN_WATER}")
    p.add_argument("--force", action="store_true",
                   help="replace an existing session in OUT_DIR (the old one is removed only when the new "
                        "one is complete)")
    p.add_argument("--return-to-start", action="store_true",
                   help="plate-survey: the survey ends where it began (a loop for SLAM to close)")
    p.add_argument("--blackout", type=number_in(0.0, unit="s"), default=None, metavar="START_S",
                   help="the vehicle's lights go off at START_S for --blackout-duration seconds: the camera "
                        "sees black frames (SLAM is LOST, then relocalises)")
    p.add_argument("--blackout-duration", type=number_in(0.0, low_open=True, unit="s"), default=2.0,
                   metavar="SECONDS", help="length of the --blackout (default 2 s)")
    offset_kind = number_in(-MAX_CLOCK_OFFSET_S, MAX_CLOCK_OFFSET_S, unit="s")
    latency_gap = SIM_SETTINGS.param("sonar_latency_s").default - SIM_SETTINGS.param("stereo_latency_s").default
    p.add_argument("--clock-offset", type=offset_kind, default=0.0, metavar="SECONDS",
                   help="the sonar's host stamps are SECONDS later than true (negative: earlier), as with an "
                        "unknown sonar-camera clock offset; ground_truth/clock.json records it and the offset "
                        "`oaw calibrate --clock-offset` should find (it adds the sonar's latency minus the "
                        f"camera's, {latency_gap:+.3f} s by default) ({offset_kind.describe}; default 0)")
    add_progress_arguments(p)
    p.set_defaults(func=run)


def add_progress_arguments(p: argparse.ArgumentParser) -> None:
    """--quiet, and the hidden --progress-interval (seconds between plain progress lines; tests
    set it small so that a short job prints some)."""
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--progress-interval", type=number_in(0.0, unit="s"), default=5.0, help=argparse.SUPPRESS)


def run(args: argparse.Namespace) -> int:
    from oaworkstation.errors import UsageError
    from oaworkstation.workflows.simulate_session import simulate_session
    from oaworkstation.workflows.staging import Interrupted

    sensors: list[str] | None = None
    if args.sensors is not None:
        text = args.sensors.strip()
        sensors = [] if text == "none" else [s.strip() for s in text.split(",") if s.strip()]
        if not sensors and text != "none":
            raise UsageError("--sensors: give a comma-separated subset of stereo,sonar,telemetry, or 'none'")
        if len(set(sensors)) != len(sensors):
            raise UsageError(f"--sensors {args.sensors}: a sensor is named twice")
    rates = {"stereo": args.stereo_rate, "sonar": args.sonar_rate, "telemetry": args.telemetry_rate}
    try:
        summary = simulate_session(args.out_dir, preset=args.preset, seed=args.seed, duration_s=args.duration,
                                   rates=rates, resolution=args.resolution, sensors=sensors, force=args.force,
                                   quiet=args.quiet, progress_interval_s=args.progress_interval,
                                   return_to_start=args.return_to_start,
                                   blackout_s=(None if args.blackout is None
                                               else (args.blackout, args.blackout + args.blackout_duration)),
                                   clock_offset_s=args.clock_offset)
    except Interrupted as exc:
        print(f"oaw simulate: interrupted ({exc}): {args.out_dir} left as it was, nothing written",
              file=sys.stderr, flush=True)
        return 128 + exc.signum
    print(json.dumps(summary))
    return 0
