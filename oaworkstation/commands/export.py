"""`oaw export SESSION --video OUT.mp4 [--from S] [--to S]`: left image + sonar fan + HUD video, .ass beside it."""

from __future__ import annotations

import argparse
import json

from oaworkstation.commands.arguments import NON_NEGATIVE, add_command, existing_folder, non_negative_float, output_file
from oaworkstation.errors import UsageError


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = add_command(sub, "export", help="export a session as an MP4 with a telemetry .ass subtitle file",
                    description="The left image, the sonar fan with its echoes and a telemetry HUD composed at "
                                "the recording's stereo rate (OpenCV's MP4 writer), and OUT.ass beside OUT.mp4 "
                                "with one event per frame (time, depth, heading, attitude).")
    p.add_argument("session", type=existing_folder, metavar="SESSION", help="session folder")
    p.add_argument("--video", required=True, type=output_file, metavar="OUT.mp4", help="video file to write")
    p.add_argument("--from", dest="start", type=non_negative_float, default=None, metavar="S",
                   help=f"start, seconds after the first frame ({NON_NEGATIVE})")
    p.add_argument("--to", dest="stop", type=non_negative_float, default=None, metavar="S",
                   help=f"end, seconds after the first frame ({NON_NEGATIVE})")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from oaworkstation.commands.arguments import Interrupted, interrupts_raise, say
    from oaworkstation.workflows.export_session import export_session

    if args.video.suffix.lower() != ".mp4":
        raise UsageError(f"--video {args.video}: the name must end in .mp4")
    try:
        with interrupts_raise():
            summary = export_session(args.session, args.video, start_s=args.start, stop_s=args.stop, quiet=args.quiet)
    except Interrupted as exc:
        say("export", f"interrupted ({exc}): nothing written")
        return 128 + exc.signum
    print(json.dumps(summary))
    return 0
