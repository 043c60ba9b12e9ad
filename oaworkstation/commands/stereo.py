"""`oaw stereo ...`: underwater stereo calibration and the calibration session's marks.

- `oaw stereo calibrate --left GLOB --right GLOB --board chessboard:COLSxROWS|charuco:COLSxROWS
  --square-size S --out DIR` writes DIR/stereo_calibration.json (the `oaw zed info` format
  plus rms_left, rms_right, rms_stereo and per-frame RMS).
- `oaw stereo marks SESSION` detects the opto-acoustic targets automatically in a session
  (both sensors, at still stations) and writes SESSION/marks.json for the operator to confirm.
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
from pathlib import Path

from oaworkstation.commands.arguments import (
    POSITIVE,
    add_command,
    existing_file,
    existing_folder,
    number_in,
    output_folder,
    positive_float,
)

# A sonar-stereo pair further apart than this is not a pair: at the simulated 5 Hz stereo and
# 15 Hz sonar the nearest ping is always within 34 ms, and the vehicle moves centimetres a second.
MAX_TOLERANCE_S = 1.0


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "stereo", help="underwater stereo calibration and target marks",
                    description="Stereo camera tools: calibrate in water from board images; "
                                "detect the opto-acoustic targets of a calibration session.")
    ssub = p.add_subparsers(dest="stereo_command", metavar="COMMAND")
    c = ssub.add_parser("calibrate", help="calibrate both cameras and the pair from board images",
                        description="Calibrate the ZED2 in water (paper 5.2) from left/right images of a "
                                    "chessboard or ChArUco board; writes DIR/stereo_calibration.json.")
    c.add_argument("--left", required=True, metavar="GLOB", help="left images, e.g. 'cal/left/*.png'")
    c.add_argument("--right", required=True, metavar="GLOB", help="right images (paired in sorted order)")
    c.add_argument("--board", required=True, metavar="KIND:COLSxROWS",
                   help="chessboard:COLSxROWS (inner corners), charuco:COLSxROWS (squares), or "
                        "coded:PLATE (the coded-target plate; PLATE = world.json or CSV id,x_m,y_m[,z_m])")
    c.add_argument("--square-size", type=positive_float, metavar="S",
                   help=f"square side in metres, chessboard and ChArUco ({POSITIVE})")
    c.add_argument("--marker-size", type=positive_float, default=None, metavar="M",
                   help=f"ChArUco marker side in metres ({POSITIVE}, smaller than the square; default 0.7 x square)")
    c.add_argument("--dictionary", default=None, help="ChArUco ArUco dictionary (default DICT_5X5_100)")
    c.add_argument("--legacy-pattern", action="store_true", help="ChArUco board made before OpenCV 4.6")
    c.add_argument("--initial", type=existing_file, default=None, metavar="FILE",
                   help="starting values: the factory SN<serial>.conf or a calibration JSON")
    c.add_argument("--max-frames", type=number_in(3, kind=int), default=40, metavar="N",
                   help="well-spread views to use (an integer >= 3; default 40)")
    c.add_argument("--fix-k3", action="store_true", help="keep the k3 distortion term at its start value")
    c.add_argument("--out", type=output_folder, required=True, metavar="DIR",
                   help="output folder for stereo_calibration.json")
    c.set_defaults(func=run_calibrate)
    m = ssub.add_parser("marks", help="detect the opto-acoustic targets of a session automatically",
                        description="Synchronise sonar and stereo at still stations, detect the cylinders in "
                                    "both sensors with proposed ids, and write SESSION/marks.json.")
    m.add_argument("session", type=existing_folder, metavar="SESSION",
                   help="a recorded or simulated session (sonar and stereo)")
    m.add_argument("--tolerance", type=number_in(0.0, MAX_TOLERANCE_S, low_open=True, unit="s"), default=0.050,
                   metavar="SECONDS", help=f"max sonar-stereo stamp difference of a pair (a finite number in "
                                           f"(0, {MAX_TOLERANCE_S:g}] s; default 0.05)")
    m.add_argument("--all-frames", action="store_true", help="also use pairs where the vehicle moves")
    m.add_argument("--force", action="store_true", help="replace an existing marks.json")
    m.set_defaults(func=run_marks)
    p.set_defaults(func=lambda args: _no_command(p))


def _no_command(parser: argparse.ArgumentParser) -> int:
    from oaworkstation.errors import UsageError

    raise UsageError("a sub-command is needed: calibrate or marks (see oaw stereo --help)")


def _images(pattern: str, which: str) -> list[str]:
    from oaworkstation.errors import UsageError

    files = sorted(glob.glob(pattern))
    files = [f for f in files if Path(f).is_file()]
    if not files:
        raise UsageError(f"--{which} {pattern!r}: no image files match")
    return files


def run_calibrate(args: argparse.Namespace) -> int:
    from oaworkstation.errors import UsageError
    from oaworkstation.geometry.stereo import CalibrationError, StereoCalibration
    from oaworkstation.sensors.zed.calibration import load_calibration
    from oaworkstation.vision.stereo_calibration import (
        BoardSpec,
        CalibrationInputError,
        calibrate_stereo,
        detect_views,
        read_gray_image,
    )

    try:
        board = BoardSpec.parse(args.board, args.square_size, args.marker_size, args.dictionary,
                                args.legacy_pattern)
    except CalibrationInputError as exc:
        raise UsageError(str(exc)) from None
    left, right = _images(args.left, "left"), _images(args.right, "right")
    if len(left) != len(right):
        raise UsageError(f"--left matches {len(left)} images but --right matches {len(right)}; "
                         f"they are paired in sorted order and must match one to one")
    try:
        first = read_gray_image(left[0])
    except CalibrationInputError as exc:
        raise UsageError(str(exc)) from None
    image_size = (first.shape[1], first.shape[0])
    initial = None
    if args.initial is not None:
        try:
            zed = load_calibration(args.initial)
        except CalibrationError as exc:
            raise UsageError(f"--initial: {exc}") from None
        initial = zed
        if initial.image_size != image_size:
            initial = StereoCalibration(initial.left.scaled(*image_size), initial.right.scaled(*image_size),
                                        initial.rotation, initial.translation_m)
    try:
        views, skipped = detect_views(left, right, board, names=[Path(f).name for f in left])
        print(f"stereo calibrate: board found in {len(views)} of {len(left)} stereo pairs", file=sys.stderr)
        cal = calibrate_stereo(views, board, image_size, initial=initial, max_views=args.max_frames,
                               fix_k3=args.fix_k3, skipped=skipped)
    except CalibrationInputError as exc:
        raise UsageError(str(exc)) from None
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out {args.out}: cannot create it ({exc.strerror})") from None
    out = args.out / "stereo_calibration.json"
    cal.save(out)
    print(json.dumps({"file": str(out), "frames_used": len(cal.frames_used), "rms_left": cal.rms_left,
                      "rms_right": cal.rms_right, "rms_stereo": cal.rms_stereo, "fx_left": cal.left.fx,
                      "baseline_m": cal.baseline_m}))
    return 0


def run_marks(args: argparse.Namespace) -> int:
    from oaworkstation.errors import UsageError
    from oaworkstation.workflows.calibrate_session import PipelineError, detect_session_marks

    if (args.session / "marks.json").exists() and not args.force:
        raise UsageError(f"{args.session / 'marks.json'} exists (use --force to replace it)")
    try:
        marks = detect_session_marks(args.session, tolerance_s=args.tolerance,
                                     stations_only=not args.all_frames, save=True)
    except PipelineError as exc:
        raise UsageError(str(exc)) from None
    counts = {s: len(marks.select(sensor=s)) for s in ("sonar", "left", "right")}
    print(json.dumps({"marks": str(args.session / "marks.json"), "pairs": len(marks.pairs), **counts}))
    return 0
