"""`oaw zed ...`: calibration file info, session frame listing, index rebuild, a short capture."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from oaworkstation.specs import RESOLUTION_NAMES


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("zed", help="ZED2 stereo camera: calibration files, stereo sessions, capture",
                       description="ZED2 stereo camera tools.")
    zsub = p.add_subparsers(dest="zed_command", metavar="COMMAND")
    info = zsub.add_parser("info", help="print a calibration file (SN<serial>.conf or our JSON) as JSON")
    info.add_argument("file", type=Path, metavar="FILE")
    info.add_argument("--resolution", choices=RESOLUTION_NAMES, default=None,
                      help="mode to print (default: the JSON file's own; VGA for a .conf)")
    frames = zsub.add_parser("frames", help="list the stereo frames of a session (JSON lines)")
    frames.add_argument("session", type=Path, metavar="SESSION")
    frames.add_argument("--check", action="store_true", help="decode every frame; report unusable ones")
    rebuild = zsub.add_parser("rebuild-index", help="recreate stereo/index.csv from the image files")
    rebuild.add_argument("session", type=Path, metavar="SESSION")
    rec = zsub.add_parser("record", help="record a camera into a session folder for a while")
    rec.add_argument("out_dir", type=Path, metavar="OUT_DIR")
    rec.add_argument("--backend", default="sim", choices=("sim", "uvc", "zed", "playback"))
    rec.add_argument("--source", default="0", help="uvc: device index or video file; playback: session")
    rec.add_argument("--resolution", choices=RESOLUTION_NAMES, default="VGA")
    rec.add_argument("--fps", type=float, default=15)
    rec.add_argument("--seconds", type=float, default=5.0)
    rec.add_argument("--quality", type=int, default=90)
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
    from oaworkstation.sensors.zed.exif import MetadataError
    from oaworkstation.recording.stereo_session import StereoSessionReader

    try:
        reader = StereoSessionReader(args.session)
    except MetadataError as exc:
        raise UsageError(str(exc)) from None
    times = reader.times_s() if len(reader) else []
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
    from oaworkstation.sensors.zed.exif import MetadataError
    from oaworkstation.recording.stereo_session import rebuild_index

    try:
        n, problems = rebuild_index(args.session)
    except MetadataError as exc:
        raise UsageError(str(exc)) from None
    for p in problems:
        print(f"oaw zed rebuild-index: {p}", file=sys.stderr)
    print(json.dumps({"session": str(args.session), "frames": n, "problems": len(problems)}))
    return 0


def _record(args, UsageError) -> int:
    from oaworkstation.recording.session import SessionError, SessionWriter
    from oaworkstation.recording.stereo_session import StereoSessionWriter
    from oaworkstation.live.cameras import open_camera
    from oaworkstation.sensors.zed.capture import CaptureThread
    from oaworkstation.sensors.zed.types import CameraError

    if not args.seconds > 0:
        raise UsageError("--seconds must be positive")
    opts: dict = {}
    if args.backend == "playback":
        opts = {"session": args.source}
    else:
        opts = {"resolution": args.resolution, "fps": args.fps}
        if args.backend == "uvc":
            opts["source"] = int(args.source) if args.source.isdigit() else args.source
    try:
        camera = open_camera(args.backend, **opts)
        session = SessionWriter(args.out_dir, source=f"zed-{args.backend}")
    except (CameraError, SessionError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    writer = StereoSessionWriter(args.out_dir, jpeg_quality=args.quality, camera=camera.camera_metadata())
    cal = camera.calibration()
    if cal is not None:
        cal.save(writer.dir / "calibration.json")
    capture = CaptureThread(camera, writer.write)
    try:
        capture.start()
    except CameraError as exc:
        raise UsageError(str(exc)) from None
    end = time.monotonic() + args.seconds
    while time.monotonic() < end and capture.running:
        time.sleep(0.05)
    capture.stop()
    stats = writer.close()
    session.add_sensor("stereo", "stereo", writer.files(), rate_hz=camera.fps, resolution=camera.resolution,
                       frames=stats["written"], dropped=stats["dropped"])
    session.finish()
    print(json.dumps({"session": str(args.out_dir), "capture": capture.counters(),
                      "written": stats["written"], "dropped": stats["dropped"], "max_queued": stats["max_queued"]}))
    return 0
