"""`oaw track`: sonar detection and multi-target tracking over a session or an image sequence.

- `oaw track SESSION --out DIR`: every ping of a recorded session, posed from its
  telemetry (heading, attitude, depth; dead reckoning of the reported velocity);
- `oaw track --images GLOB --fov-deg F --min-range R0 --max-range R1 [--bearings FILE]
  --fps F --out DIR`: polar images of any imaging sonar (rows = range bins from R0 in the
  first row to R1 in the last, columns = beams, linear over F unless a table is given),
  a stationary sonar at F frames per second.

Writes DIR/tracks.csv, DIR/detections.csv and DIR/track_summary.json (whole or not at all)
and prints the summary as one JSON line.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from oaworkstation.commands.arguments import (
    NON_NEGATIVE,
    POSITIVE,
    add_command,
    existing_file,
    finite_float,
    non_negative_float,
    output_folder,
    positive_float,
)
from oaworkstation.commands.simulate import add_progress_arguments
from oaworkstation.errors import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "track", help="detect and track sonar targets over a session or polar images",
                    description="Pilot assist offline: per-ping detection, obstacle profile and multi-target "
                                "tracking; writes tracks.csv, detections.csv and track_summary.json. A simulated "
                                "open-water-approach session (oaw simulate --preset open-water-approach) is also "
                                "scored against its ground truth (targets, detected_targets, pd, "
                                "false_tracks_per_min, id_switches, position_rmse_m in the summary). Progress "
                                "goes to stderr (a bar on a terminal, plain lines otherwise) unless --quiet.")
    p.add_argument("session", nargs="?", type=Path, metavar="SESSION", help="a recorded session folder")
    add_image_arguments(p)
    p.add_argument("--fps", type=positive_float, default=None, metavar="F",
                   help=f"frame rate of the image sequence ({POSITIVE}; with --images)")
    p.add_argument("--out", type=output_folder, required=True, metavar="DIR", help="output folder")
    add_progress_arguments(p)
    p.set_defaults(func=run)


def add_image_arguments(p: argparse.ArgumentParser) -> None:
    """--images/--fov-deg/--min-range/--max-range/--bearings (shared with `oaw sonar detect`)."""
    p.add_argument("--images", metavar="GLOB", default=None,
                   help="polar images (rows = range bins R0..R1, columns = beams), e.g. 'pings/*.png'")
    p.add_argument("--fov-deg", type=finite_float, default=None, metavar="F",
                   help=f"horizontal field of view, beams linearly spaced over it ({POSITIVE})")
    p.add_argument("--min-range", type=non_negative_float, default=None, metavar="R0",
                   help=f"range of the first row, metres ({NON_NEGATIVE})")
    p.add_argument("--max-range", type=positive_float, default=None, metavar="R1",
                   help=f"range of the last row, metres ({POSITIVE}, above R0)")
    p.add_argument("--bearings", type=existing_file, default=None, metavar="FILE",
                   help="bearing table, degrees, one per column (replaces the linear spacing over F)")


def image_options(args: argparse.Namespace) -> tuple[float | None, float, float]:
    """(fov, min range, max range) of --images, checked: one line naming what is wrong."""
    from oaworkstation.workflows.track_session import check_image_geometry

    if args.min_range is None or args.max_range is None:
        raise UsageError("--images needs --min-range and --max-range")
    if args.fov_deg is None and args.bearings is None:
        raise UsageError("--images needs --fov-deg (or a --bearings table)")
    check_image_geometry(args.fov_deg, args.min_range, args.max_range)
    return args.fov_deg, args.min_range, args.max_range


def run(args: argparse.Namespace) -> int:
    from oaworkstation.workflows import track_session as wf

    if args.images is not None:
        if args.session is not None:
            raise UsageError("give either SESSION or --images, not both")
        fov, r0, r1 = image_options(args)
        if args.fps is None:
            raise UsageError("--images needs --fps")
        summary = wf.track_images(args.images, fov, r0, r1, args.fps, args.out, args.bearings,
                                  quiet=args.quiet, progress_interval_s=args.progress_interval)
    else:
        if args.session is None:
            raise UsageError("a SESSION folder or --images is needed")
        if not args.session.is_dir():
            raise UsageError(f"{args.session}: no such session folder")
        summary = wf.track_session(args.session, args.out, quiet=args.quiet,
                                   progress_interval_s=args.progress_interval)
    print(json.dumps(summary))
    return 0
