"""`oaw zed ...`: calibration file info, session frame listing, index rebuild, a short capture."""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import TYPE_CHECKING

from oaworkstation.commands.arguments import (
    add_command,
    existing_file,
    existing_folder,
    interrupts_raise,
    number_in,
    output_folder,
    require_empty_folder,
    staged_output,
)
from oaworkstation.specs import RESOLUTION_NAMES

if TYPE_CHECKING:
    import numpy as np

MAX_RECORD_SECONDS = 86400.0  # one recording of at most a day: longer asks are typos (ms for s)


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "zed", help="ZED2 stereo camera: calibration files, stereo sessions, capture",
                    description="ZED2 stereo camera tools.")
    zsub = p.add_subparsers(dest="zed_command", metavar="COMMAND")
    info = zsub.add_parser("info", help="print a calibration file (SN<serial>.conf or our JSON) as JSON")
    info.add_argument("file", type=existing_file, metavar="FILE",
                      help="the ZED factory SN<serial>.conf or a calibration JSON")
    info.add_argument("--resolution", choices=RESOLUTION_NAMES, default=None,
                      help="mode to print (default: the JSON file's own; VGA for a .conf)")
    frames = zsub.add_parser("frames", help="list the stereo frames of a session (JSON lines)")
    frames.add_argument("session", type=existing_folder, metavar="SESSION", help="a recorded or simulated session")
    frames.add_argument("--check", action="store_true", help="decode every frame; report unusable ones")
    rebuild = zsub.add_parser("rebuild-index", help="recreate stereo/index.csv from the image files")
    rebuild.add_argument("session", type=existing_folder, metavar="SESSION",
                         help="session whose stereo/left and stereo/right images are indexed anew")
    rec = zsub.add_parser("record", help="record a camera into a session folder for a while",
                          description="Record a camera into a new session. The session is written beside "
                                      "OUT_DIR and moved in when the recording ends; Ctrl-C or SIGTERM ends "
                                      "it early, and the shortened session is marked so (interrupted: true).")
    rec.add_argument("out_dir", type=output_folder, metavar="OUT_DIR", help="session folder to create (absent or empty)")
    rec.add_argument("--backend", default="sim", choices=("sim", "uvc", "zed", "playback"),
                     help="camera: the simulated ZED2, a UVC webcam, the ZED SDK, or a recorded session")
    rec.add_argument("--source", default="0", help="uvc: device index or video file; playback: session")
    rec.add_argument("--resolution", choices=RESOLUTION_NAMES, default="VGA", help="ZED2 mode (default VGA)")
    rec.add_argument("--fps", type=number_in(0.0, 100.0, low_open=True, unit="Hz"), default=15.0, metavar="HZ",
                     help="frame rate asked of the camera (a finite number in (0, 100] Hz; default 15)")
    rec.add_argument("--seconds", type=number_in(0.0, MAX_RECORD_SECONDS, low_open=True, unit="s"), default=5.0,
                     help=f"recording length (a finite number in (0, {MAX_RECORD_SECONDS:g}] s; default 5)")
    rec.add_argument("--quality", type=number_in(1, 100, kind=int), default=90,
                     help="JPEG quality (an integer in [1, 100]; default 90)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from oaworkstation.errors import UsageError

    cmd = getattr(args, "zed_command", None)
    if cmd == "info":
        return _info(args, UsageError)
    if cmd == "frames":
        return _frames(args, UsageError)
    if cmd == "rebuild-index":
        return _rebuild(args, UsageError)
    if cmd == "record":
        return _record(args, UsageError)
    raise UsageError("choose a command: info, frames, rebuild-index, record")


def _info(args, UsageError) -> int:
    from oaworkstation.geometry.stereo import CalibrationError
    from oaworkstation.sensors.zed.calibration import load_calibration

    try:
        cal = load_calibration(args.file, args.resolution)
    except CalibrationError as exc:
        raise UsageError(str(exc)) from None
    print(json.dumps(cal.info_dict(), indent=1))
    return 0


def _frames(args, UsageError) -> int:
    from oaworkstation.recording.stereo_session import StereoSessionReader
    from oaworkstation.sensors.zed.exif import MetadataError

    try:
        reader = StereoSessionReader(args.session)
    except MetadataError as exc:
        raise UsageError(str(exc)) from None
    times: np.ndarray | list[float] = reader.times_s() if len(reader) else []
    for e, t in zip(reader.entries, times):
        print(json.dumps({"frame_index": e.frame_index, "t_s": round(float(t), 6),
                          "monotonic_ns": e.stamp.monotonic_ns, "wall_ns": e.stamp.wall_ns,
                          "left": str(e.left.relative_to(reader.root)), "right": str(e.right.relative_to(reader.root))}))
    bad = 0
    if args.check:
        n = sum(1 for _ in reader)
        bad = len(reader.skipped)
        for s in reader.skipped:
            print(f"oaw zed frames: unusable: {s.reason}", file=sys.stderr)
        print(f"oaw zed frames: {n} usable, {bad} skipped of {len(reader)}", file=sys.stderr)
    for p in reader.problems:
        print(f"oaw zed frames: {p}", file=sys.stderr)
    bad += sum("skipped" in p for p in reader.problems)
    return 1 if bad else 0


def _rebuild(args, UsageError) -> int:
    from oaworkstation.recording.stereo_session import rebuild_index
    from oaworkstation.sensors.zed.exif import MetadataError

    try:
        n, problems = rebuild_index(args.session)
    except MetadataError as exc:
        raise UsageError(str(exc)) from None
    for p in problems:
        print(f"oaw zed rebuild-index: {p}", file=sys.stderr)
    print(json.dumps({"session": str(args.session), "frames": n, "problems": len(problems)}))
    return 0


def _record(args, UsageError) -> int:
    from oaworkstation.live.cameras import open_camera
    from oaworkstation.recording.session import SessionError, SessionWriter
    from oaworkstation.recording.stereo_session import StereoSessionWriter
    from oaworkstation.sensors.zed.capture import CaptureThread
    from oaworkstation.sensors.zed.types import CameraError

    require_empty_folder(args.out_dir, "OUT_DIR")
    opts: dict = {}
    if args.backend == "playback":
        opts = {"session": args.source}
    else:
        opts = {"resolution": args.resolution, "fps": args.fps}
        if args.backend == "uvc":
            opts["source"] = int(args.source) if args.source.isdigit() else args.source
    try:
        camera = open_camera(args.backend, **opts)
    except (CameraError, ValueError, OSError) as exc:
        raise UsageError(f"--backend {args.backend}: {exc}") from None
    interrupted = None
    with interrupts_raise(), staged_output(args.out_dir, flag="OUT_DIR", force_flag=None) as stage:
        try:
            session = SessionWriter(stage, source=f"zed-{args.backend}")
        except SessionError as exc:
            raise UsageError(str(exc)) from None
        writer = StereoSessionWriter(stage, jpeg_quality=args.quality, camera=camera.camera_metadata())
        cal = camera.calibration()
        if cal is not None:
            cal.save(writer.dir / "calibration.json")
        capture = CaptureThread(camera, writer.write)
        try:
            capture.start()
        except CameraError as exc:
            writer.close()
            raise UsageError(str(exc)) from None
        end = time.monotonic() + args.seconds
        try:
            while time.monotonic() < end and capture.running:
                time.sleep(0.05)
        except KeyboardInterrupt as exc:  # Ctrl-C or SIGTERM: keep what was recorded, say it is short
            interrupted = getattr(exc, "signum", None) or 2
        finally:
            capture.stop()
            stats = writer.close()
        # a second interrupt from here on leaves nothing (staged_output removes the stage)
        session.add_sensor("stereo", "stereo", writer.files(), rate_hz=camera.fps, resolution=camera.resolution,
                           frames=stats["written"], dropped=stats["dropped"])
        if interrupted:
            session.update(interrupted=True, requested_seconds=args.seconds)
        session.finish()
    print(json.dumps({"session": str(args.out_dir), "capture": capture.counters(), "interrupted": bool(interrupted),
                      "written": stats["written"], "dropped": stats["dropped"], "max_queued": stats["max_queued"]}))
    return 0
