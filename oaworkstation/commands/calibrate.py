"""`oaw calibrate`: the opto-acoustic calibration from OBS.csv or from a recorded session.

    oaw calibrate OBS.csv --out DIR [--camera-frame opencv|photogrammetric] [--sigma-range M]
                  [--sigma-azimuth-deg D] [--sigma-xyz M] [--vertical-aperture-deg 20] [--fix-scale]
    oaw calibrate --session DIR --out DIR [same options]

Writes DIR/calibration.json, DIR/report.html and DIR/report.pdf, and copies the
calibration to calib/opto_acoustic.json for the GUI (OAW_CALIB_DIR overrides
the calib/ folder). Every user error exits with status 2 before anything is
written; the outputs are produced in a staging folder and moved into DIR only
when all of them exist.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
from datetime import datetime, timezone
from pathlib import Path

from oaworkstation.fileio import write_json_atomic

CALIB_FILE = "opto_acoustic.json"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate", help="opto-acoustic calibration (sonar to camera) with its report",
        description="Estimate the sonar-to-camera transformation (7 parameters, one unknown elevation per "
                    "observation) from OBS.csv (columns frame,target,range_m,azimuth_deg,x_m,y_m,z_m; optional "
                    "sigma_range_m,sigma_azimuth_deg,sigma_xyz_m) or from a session with marks, and write "
                    "DIR/calibration.json, DIR/report.html and DIR/report.pdf.")
    p.add_argument("obs", nargs="?", metavar="OBS.csv", help="observations (x, y, z: the target in the camera "
                                                             "frame at that frame, in the --camera-frame convention)")
    p.add_argument("--session", metavar="DIR", help="a recorded session with marks (instead of OBS.csv)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--camera-frame", choices=("opencv", "photogrammetric"), default=None,
                   help="camera frame convention of x, y, z and of the result (default opencv)")
    p.add_argument("--sigma-range", type=float, default=None, metavar="M", help="a-priori range sigma (m)")
    p.add_argument("--sigma-azimuth-deg", type=float, default=None, metavar="D", help="a-priori azimuth sigma (deg)")
    p.add_argument("--sigma-xyz", type=float, default=None, metavar="M", help="a-priori target coordinate sigma (m)")
    p.add_argument("--vertical-aperture-deg", type=float, default=None, metavar="DEG",
                   help="sonar vertical aperture (default 20, the M750d at 750 kHz)")
    p.add_argument("--fix-scale", action="store_true", help="fix the scale lambda to 1")
    p.set_defaults(func=run)


def calib_dir() -> Path:
    """Where the GUI finds calibration files: $OAW_CALIB_DIR or the repository's calib/."""
    env = os.environ.get("OAW_CALIB_DIR")
    if env:
        return Path(env)
    import oaworkstation

    return Path(oaworkstation.__file__).resolve().parents[1] / "calib"


def _positive(value: float | None, flag: str, upper: float | None = None) -> float | None:
    from oaworkstation.errors import UsageError

    if value is None:
        return None
    if not (math.isfinite(value) and value > 0) or (upper is not None and value >= upper):
        raise UsageError(f"{flag} must be a positive number{f' below {upper:g}' if upper else ''}, got {value:g}")
    return value


def _settings(args: argparse.Namespace):
    from oaworkstation.errors import UsageError
    from oaworkstation.settings import Settings
    from oaworkstation.settings.schema import SettingsError

    try:
        return Settings.load(getattr(args, "config", None), getattr(args, "set", None) or [])
    except (SettingsError, OSError, ValueError) as exc:
        raise UsageError(str(exc)) from None


def _load_session(session: str, settings=None):
    """Steps 2-4 of issue 6 (pairs, marks, target 3D) live in oaworkstation.vision.pipeline."""
    from oaworkstation.calibration.observations import ObservationError, ObservationSet
    from oaworkstation.errors import UsageError

    root = Path(session)
    if not root.is_dir():
        raise UsageError(f"--session {session}: no such folder")
    try:
        from oaworkstation.vision.pipeline import build_observations
    except ImportError as exc:
        raise UsageError(f"--session needs oaworkstation.vision.pipeline.build_observations, which is not "
                         f"available in this installation ({exc}); export OBS.csv and run "
                         f"`oaw calibrate OBS.csv --out DIR` instead") from None
    import inspect

    kwargs = {}
    if settings is not None:
        accepted = inspect.signature(build_observations).parameters
        wanted = {"tolerance_s": settings["calibration.sync_tolerance_s"],
                  "stations_only": settings["calibration.stations_only"]}
        kwargs = {k: v for k, v in wanted.items() if k in accepted}
    try:
        obs = build_observations(root, **kwargs)
    except (ObservationError, ValueError, FileNotFoundError, KeyError) as exc:
        raise UsageError(f"--session {session}: {exc}") from None
    if not isinstance(obs, ObservationSet):
        raise UsageError(f"--session {session}: build_observations returned {type(obs).__name__}, "
                         f"not an ObservationSet")
    return obs


def _stage_outputs(result, out: Path) -> None:
    """Write calibration.json and the reports into a staging folder, then move them into out."""
    from oaworkstation.calibration.report import write_report

    anchor = out
    while not anchor.exists():
        anchor = anchor.parent
    if not anchor.is_dir():
        raise NotADirectoryError(str(anchor))
    stage = Path(tempfile.mkdtemp(prefix=".oaw-calibrate-", dir=anchor))
    try:
        (stage / "calibration.json").write_text(json.dumps(result.to_json(), indent=2) + "\n", encoding="utf-8")
        write_report(result, stage)
        out.mkdir(parents=True, exist_ok=True)
        for name in ("calibration.json", "report.html", "report.pdf"):
            os.replace(stage / name, out / name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def write_calib_copy(result, source: str, directory: Path | None = None) -> Path:
    """calib/opto_acoustic.json: calibration.json plus the OpenCV sonar_to_camera the GUI applies."""
    directory = calib_dir() if directory is None else directory
    directory.mkdir(parents=True, exist_ok=True)
    data = result.to_json()
    data["sonar_to_camera_opencv"] = result.sonar_to_camera_opencv().to_dict()
    data["source"] = source
    data["created_utc"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    path = directory / CALIB_FILE
    return write_json_atomic(path, data, indent=2, trailing_newline=True)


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
    from oaworkstation.calibration.adjustment import CalibrationOptions, solve
    from oaworkstation.calibration.observations import ObservationError, ObservationSet
    from oaworkstation.errors import UsageError

    if (args.obs is None) == (args.session is None):
        raise UsageError("give either OBS.csv or --session DIR (exactly one)")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    settings = _settings(args)
    sig_r = _positive(args.sigma_range, "--sigma-range")
    sig_a = _positive(args.sigma_azimuth_deg, "--sigma-azimuth-deg")
    sig_x = _positive(args.sigma_xyz, "--sigma-xyz")
    aperture = _positive(args.vertical_aperture_deg, "--vertical-aperture-deg", 180.0)
    fix_scale = bool(args.fix_scale or settings["calibration.fix_scale"])
    n_par = 6 if fix_scale else 7
    if args.obs is not None:
        convention = args.camera_frame or settings["calibration.camera_frame"]
        try:
            obs = ObservationSet.read_csv(args.obs, convention=convention, n_parameters=n_par)
        except ObservationError as exc:
            raise UsageError(str(exc)) from None
        source = str(Path(args.obs).resolve())
    else:
        obs = _load_session(args.session, settings)
        if args.camera_frame:
            obs = obs.to_convention(args.camera_frame)
        source = str(Path(args.session).resolve())
    if aperture is None:
        aperture = obs.vertical_aperture_deg or settings["calibration.vertical_aperture_deg"]
    try:
        options = CalibrationOptions(
            sigma_range_m=sig_r or settings["calibration.sigma_range_m"],
            sigma_azimuth_deg=sig_a or settings["calibration.sigma_azimuth_deg"],
            sigma_xyz_m=sig_x or settings["calibration.sigma_xyz_m"],
            vertical_aperture_deg=aperture, fix_scale=fix_scale,
            critical_w=settings["calibration.critical_w"],
            bound_elevations=settings["calibration.bound_elevations"])
        result = solve(obs, options)
    except (ObservationError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    try:
        _stage_outputs(result, out)
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot write ({exc})") from None
    print_summary(result)
    print(f"wrote {out / 'calibration.json'}, {out / 'report.html'}, {out / 'report.pdf'}")
    try:
        path = write_calib_copy(result, source)
        print(f"calibration copied to {path}")
    except OSError as exc:
        print(f"oaw calibrate: warning: could not copy the calibration into {calib_dir()}: {exc}", file=sys.stderr)
    return 0
