"""`oaw calibrate`: the opto-acoustic calibration from OBS.csv or from a recorded session.

    oaw calibrate OBS.csv --out DIR [--camera-frame opencv|photogrammetric] [--sigma-range M]
                  [--sigma-azimuth-deg D] [--sigma-xyz M] [--vertical-aperture-deg 20] [--fix-scale]
    oaw calibrate --session DIR --out DIR [same options] [--plan]

Writes DIR/calibration.json, DIR/report.html and DIR/report.pdf; with --install
the calibration also becomes the workstation's active one (in the user's
configuration folder, $XDG_CONFIG_HOME/oaworkstation/calib; OAW_CALIB_DIR
overrides). Every user error exits with status 2 before anything is written;
the outputs are produced in a staging folder and moved into DIR only when all
of them exist. The session pipeline itself is workflows/calibrate_session.py.
"""

from __future__ import annotations

import argparse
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


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(
        sub, "calibrate", help="opto-acoustic calibration (sonar to camera) with its report",
        description="Estimate the sonar-to-camera transformation (7 parameters, one unknown elevation per "
                    "observation) from OBS.csv (columns frame,target,range_m,azimuth_deg,x_m,y_m,z_m; optional "
                    "sigma_range_m,sigma_azimuth_deg,sigma_xyz_m) or from a session with marks, and write "
                    "DIR/calibration.json, DIR/report.html and DIR/report.pdf.")
    p.add_argument("obs", nargs="?", type=existing_file, metavar="OBS.csv", help="observations (x, y, z: the target in the camera "
                                                             "frame at that frame, in the --camera-frame convention)")
    p.add_argument("--session", type=existing_folder, metavar="DIR", help="a recorded session with marks (instead of OBS.csv)")
    p.add_argument("--out", required=True, type=output_folder, metavar="DIR",
                   help="output folder for calibration.json and the reports (created if needed)")
    p.add_argument("--camera-frame", choices=("opencv", "photogrammetric"), default=None,
                   help="camera frame convention of x, y, z and of the result (default opencv)")
    p.add_argument("--sigma-range", type=positive_float, default=None, metavar="M",
                   help=f"a-priori range sigma in metres ({POSITIVE})")
    p.add_argument("--sigma-azimuth-deg", type=positive_float, default=None, metavar="D",
                   help=f"a-priori azimuth sigma in degrees ({POSITIVE})")
    p.add_argument("--sigma-xyz", type=positive_float, default=None, metavar="M",
                   help=f"a-priori target coordinate sigma in metres ({POSITIVE})")
    p.add_argument("--vertical-aperture-deg", type=number_in(0.0, 180.0, low_open=True, high_open=True, unit="deg"),
                   default=None, metavar="DEG",
                   help="sonar vertical aperture (a finite number in (0, 180) deg; default 20, the M750d at 750 kHz)")
    p.add_argument("--fix-scale", action="store_true", help="fix the scale lambda to 1")
    p.add_argument("--clock-offset", action="store_true", default=None,
                   help="also estimate the sonar-camera clock offset (sonar stamp minus camera stamp, s): the pings "
                        "while the vehicle moves join a --session's calibration; OBS.csv needs the columns "
                        "vx_m_s,vy_m_s,vz_m_s (the target's velocity in the camera frame) "
                        "(setting calibration.estimate_clock_offset)")
    p.add_argument("--poses", choices=("auto", "ground-truth", "sdk", "slam"), default="auto",
                   help="camera poses of a --session's target survey: auto (default) takes the simulator's ground "
                        "truth, else the ZED SDK pose in the frames' EXIF, else runs the workstation's visual SLAM; "
                        "slam always runs SLAM; the report names the source")
    p.add_argument("--quiet", action="store_true",
                   help="no progress on stderr (by default a bar on a terminal, plain lines otherwise)")
    p.add_argument("--plate-echo", action="store_true", default=None,
                   help="with --session: add the plate's echo onset, beam by beam, as observations of the sonar's "
                        "tilt over the plate (setting calibration.plate_echo)")
    p.add_argument("--plan", action="store_true",
                   help="with --session: after the solve, print the next three stations (camera position over the "
                        "plate, heading, tilt) that most reduce the weakest std and write DIR/plan.json")
    p.add_argument("--install", action="store_true",
                   help="also make the result the workstation's active calibration (in the user's configuration "
                        "folder, $XDG_CONFIG_HOME/oaworkstation/calib; OAW_CALIB_DIR overrides)")
    p.set_defaults(func=run)


def _settings(args: argparse.Namespace):
    from oaworkstation.errors import UsageError
    from oaworkstation.settings import Settings
    from oaworkstation.settings.schema import SettingsError

    try:
        return Settings.load(getattr(args, "config", None), getattr(args, "set", None) or [])
    except (SettingsError, OSError, ValueError) as exc:
        raise UsageError(str(exc)) from None


def print_summary(result, out=None) -> None:
    from oaworkstation.calibration.report import summary_lines, table4_rows

    out = sys.stdout if out is None else out
    print(f"{'parameter':>9} {'unit':>4} {'value':>10} {'std':>9}   paper", file=out)
    for lab, unit, v, s, pv, ps in table4_rows(result):
        print(f"{lab:>9} {unit:>4} {v:>10} {s:>9}   {pv} +- {ps}", file=out)
    for line in summary_lines(result)[1:]:
        print(line, file=out)
    for r in result.rejections:
        print(r.text(), file=out)
    for w in result.warnings:
        print(f"warning: {w}", file=out)


def run(args: argparse.Namespace) -> int:
    from oaworkstation.calibration.calibration_file import CalibrationFileError, install_calibration
    from oaworkstation.calibration.observations import ObservationError, ObservationSet
    from oaworkstation.errors import UsageError
    from oaworkstation.workflows.calibrate_session import (
        PipelineError,
        SessionCalibrationOptions,
        session_observations,
        solve_observations,
        write_calibration_outputs,
    )

    if (args.obs is None) == (args.session is None):
        raise UsageError("give either OBS.csv or --session DIR (exactly one)")
    if getattr(args, "plan", False) and args.obs is not None:
        raise UsageError("--plan needs --session DIR: OBS.csv has no camera poses, so no plate frame to plan in")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    settings = _settings(args)
    options = SessionCalibrationOptions.from_settings(
        settings, convention=args.camera_frame, pose_source=args.poses,
        vertical_aperture_deg=args.vertical_aperture_deg, clock_offset=args.clock_offset,
        plate_echo=getattr(args, "plate_echo", None),
        adjustment={"sigma_range_m": args.sigma_range,
                    "sigma_azimuth_deg": args.sigma_azimuth_deg,
                    "sigma_xyz_m": args.sigma_xyz,
                    "fix_scale": True if args.fix_scale else None})
    n_par = 6 if options.adjustment["fix_scale"] else 7
    if args.obs is not None:
        try:
            obs = ObservationSet.read_csv(args.obs, convention=options.convention, n_parameters=n_par)
        except ObservationError as exc:
            raise UsageError(str(exc)) from None
        if options.clock_offset and not any(o.velocity_xyz_m_s is not None for o in obs.observations):
            raise UsageError(f"--clock-offset (calibration.estimate_clock_offset): {args.obs} has no velocities "
                             f"(columns vx_m_s,vy_m_s,vz_m_s); the clock offset needs rows of moving frames "
                             f"(or use --session)")
        source = str(Path(args.obs).resolve())
    else:
        root = Path(args.session)
        try:
            obs = session_observations(root, options, quiet=args.quiet)
        except (ObservationError, PipelineError, ValueError, FileNotFoundError, KeyError) as exc:
            raise UsageError(f"--session {args.session}: {exc}") from None
        source = str(root.resolve())
    try:
        result = solve_observations(obs, options)  # with --clock-offset, re-solved with the chord velocities
    except (ObservationError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    plan = None
    if getattr(args, "plan", False):
        from oaworkstation.calibration.planning import PlanningError
        from oaworkstation.workflows.plan_session import plan_session

        try:  # before anything is written: a plan that fails leaves --out as it was
            plan = plan_session(args.session, result)
        except PlanningError as exc:
            raise UsageError(f"--plan: {exc}") from None
    try:
        written = write_calibration_outputs(result, out, source=source)
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot write ({exc})") from None
    print_summary(result)
    if plan is not None:
        from oaworkstation.workflows.plan_session import plan_lines, write_plan

        for line in plan_lines(plan):
            print(line)
        try:
            written["plan.json"] = write_plan(plan, out / "plan.json")
        except OSError as exc:
            raise UsageError(f"--out {out}: cannot write plan.json ({exc})") from None
    print(f"wrote {', '.join(str(p) for p in written.values())}")
    if args.install:
        try:
            path = install_calibration(written["calibration.json"])
        except (OSError, CalibrationFileError) as exc:
            raise UsageError(f"--install: cannot install the calibration: {exc}") from None
        print(f"installed as the active calibration: {path}")
    return 0
