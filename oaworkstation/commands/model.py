"""`oaw model SESSION --out DIR [--voxel M] [--poses DIR]`: the 3D model of a session with its targets.

Writes mesh.ply, cloud.ply, targets.csv, model.json and overview.png into DIR (staged
beside it, renamed at the end) and prints model.json's counts as one JSON line.
"""

from __future__ import annotations

import argparse
import json

from oaworkstation.commands.arguments import POSITIVE, add_command, existing_folder, output_folder, positive_float


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = add_command(sub, "model", help="dense 3D model (mesh, cloud, targets) of a session",
                    description="Dense stereo depth per keyframe fused into a TSDF: a coloured mesh, a point "
                                "cloud with normals, the coded targets and cylinder tops with 3-D sigmas, and an "
                                "overview image. Poses: --poses (an `oaw slam` output), else a slam/ folder in the "
                                "session, else a simulated session's ground truth, else the ZED SDK pose in the "
                                "frames' EXIF.")
    p.add_argument("session", type=existing_folder, metavar="SESSION", help="session folder")
    p.add_argument("--out", required=True, type=output_folder, help="output folder (absent or empty, or --force)")
    p.add_argument("--voxel", type=positive_float, default=None, metavar="M",
                   help=f"TSDF voxel size in metres ({POSITIVE}; default from the scene's range: 5 mm in the pool)")
    p.add_argument("--poses", type=existing_folder, default=None, metavar="DIR",
                   help="an `oaw slam` output folder (keyframes.csv) to take the poses from")
    p.add_argument("--no-render", action="store_true", help="skip overview.png")
    p.add_argument("--force", action="store_true", help="replace a non-empty --out (only when the new one is complete)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from oaworkstation.commands.arguments import Interrupted, interrupts_raise, say
    from oaworkstation.workflows.model_session import ModelOptions, model_session

    options = ModelOptions(voxel_m=args.voxel, poses=args.poses, render=not args.no_render, quiet=args.quiet)
    try:
        with interrupts_raise():
            summary = model_session(args.session, args.out, options, force=args.force)
    except Interrupted as exc:
        say("model", f"interrupted ({exc}): {args.out} left as it was")
        return 128 + exc.signum
    print(json.dumps(summary))
    return 0
