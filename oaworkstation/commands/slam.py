"""`oaw slam`: stereo visual SLAM on a recorded / simulated session or on plain image folders.

    oaw slam SESSION --out DIR [--global] [--ground-truth FILE]
    oaw slam --left GLOB --right GLOB --calibration FILE --out DIR [--fps F | --times FILE] [--ground-truth FILE]

Writes trajectory.tum, keyframes.csv, sparse.ply, colmap/ and slam.json into DIR
(atomically: a temporary folder beside it, renamed at the end) and prints slam.json's
figures as one JSON line.
"""

from __future__ import annotations

import argparse
import json

from oaworkstation.errors import UsageError


def register(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "slam", help="stereo visual SLAM on a session or on image folders",
        description="Stereo visual odometry with a sliding-window bundle adjustment (CPU). On a session "
        "(recorded or simulated; a simulated session's ground truth is used unless --ground-truth is given), "
        "or on image folders with --left/--right/--calibration. Calibration: our stereo_calibration.json, a "
        "folder with OpenCV's stereo_calib intrinsics.yml + extrinsics.yml, or a KITTI calib.txt. Ground "
        "truth: TUM or KITTI poses.txt.")
    parser.add_argument("session", nargs="?", help="session folder (omit with --left/--right)")
    parser.add_argument("--out", required=True, help="output folder (replaced atomically)")
    parser.add_argument("--left", help="glob of the left images (png or jpg, grey or colour), sorted by name")
    parser.add_argument("--right", help="glob of the right images")
    parser.add_argument("--calibration", help="stereo_calibration.json, an OpenCV stereo_calib folder or a "
                        "KITTI calib.txt")
    timing = parser.add_mutually_exclusive_group()
    timing.add_argument("--fps", type=float, help="frame rate of the image folders (default 10)")
    timing.add_argument("--times", help="file of frame times in seconds, one per line")
    parser.add_argument("--ground-truth", help="TUM trajectory or KITTI poses.txt to score against")
    parser.add_argument("--global", dest="global_ba", action="store_true",
                        help="after the live pass, a global bundle adjustment over all keyframes")
    parser.add_argument("--window", type=int, default=10, help="keyframes in the sliding window (default 10)")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress on stderr (by default a bar on a terminal, plain lines otherwise)")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    from oaworkstation.slam.system import SlamParams
    from oaworkstation.workflows import slam_session

    if args.window < 2:
        raise UsageError(f"--window must be >= 2, got {args.window}")
    if args.fps is not None and not args.fps > 0:
        raise UsageError(f"--fps must be > 0, got {args.fps}")
    params = SlamParams(window_keyframes=args.window, global_adjustment=args.global_ba)
    folders = args.left is not None or args.right is not None or args.calibration is not None
    if folders:
        if args.session is not None:
            raise UsageError("give either a SESSION or --left/--right/--calibration, not both")
        missing = [name for name, v in (("--left", args.left), ("--right", args.right),
                                        ("--calibration", args.calibration)) if v is None]
        if missing:
            raise UsageError(f"image folders need --left, --right and --calibration (missing {', '.join(missing)})")
        summary = slam_session.slam_on_folders(args.left, args.right, args.calibration, args.out, fps=args.fps,
                                               times_file=args.times, ground_truth=args.ground_truth, params=params,
                                               quiet=args.quiet)
    else:
        if args.session is None:
            raise UsageError("give a SESSION folder, or --left/--right/--calibration for image folders")
        if args.fps is not None or args.times is not None:
            raise UsageError("--fps/--times are for image folders; a session has its own time stamps")
        summary = slam_session.slam_on_session(args.session, args.out, ground_truth=args.ground_truth,
                                               params=params, quiet=args.quiet)
    print(json.dumps(summary))
    return 0
