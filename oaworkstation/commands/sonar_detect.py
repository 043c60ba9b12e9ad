"""`oaw sonar detect`: echo detections and the obstacle profile of every ping, one JSON line each.

- `oaw sonar detect FILE.oculus` (or a raw Oculus capture);
- `oaw sonar detect --images GLOB --fov-deg F --min-range R0 --max-range R1 [--bearings FILE]`
  for polar images of any imaging sonar (rows = range bins from R0 to R1, columns = beams).

Each line: {"image", "detections": [{"range_m", "bearing_deg", "peak", "snr_db", "extent_m"}],
"profile": [range in metres or null, one per column]}. Added to the `oaw sonar` group by
``register_detect(sonar_subparsers)``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Iterable

from oaworkstation.commands.track import add_image_arguments, image_options
from oaworkstation.errors import UsageError

if TYPE_CHECKING:
    from oaworkstation.workflows.track_session import PolarFrame


def register_detect(ss: argparse._SubParsersAction) -> argparse.ArgumentParser:
    d = ss.add_parser("detect", help="detections and obstacle profile per ping (one JSON line each)",
                      description="Per-ping echo detection (CFAR) and obstacle profile of an Oculus log or raw "
                                  "capture, or of polar images of any imaging sonar.")
    d.add_argument("file", nargs="?", type=Path, metavar="FILE", help=".oculus log or raw Oculus capture")
    add_image_arguments(d)
    d.set_defaults(func=run)
    return d


def run(args: argparse.Namespace) -> int:
    from oaworkstation.workflows import track_session as wf

    frames: Iterable[PolarFrame]  # images are all read (and checked) first; a log is streamed
    if args.images is not None:
        if args.file is not None:
            raise UsageError("give either FILE or --images, not both")
        fov, r0, r1 = image_options(args)
        frames = list(wf.image_frames(args.images, fov, r0, r1, args.bearings))  # every image checked first
    else:
        if args.file is None:
            raise UsageError("a FILE (.oculus log or raw capture) or --images is needed")
        frames = wf.oculus_frames(args.file)
    n = 0
    for rec in wf.detect_frames(frames):
        sys.stdout.write(json.dumps(rec) + "\n")
        n += 1
    sys.stdout.flush()
    if n == 0:
        raise UsageError(f"{args.file}: no ping in the file")
    return 0
