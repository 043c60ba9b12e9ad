"""Write docs/images/stereo_pair.jpg: a simulated ZED2 left|right pair from a pool-calibration station.

    .venv/bin/python scripts/make_stereo_image.py [--out docs/images/stereo_pair.jpg]
        [--resolution VGA] [--seed 0] [--station N]

The station defaults to the one that sees the five cylinders closest to the image
centre. The images are the renderer's real output (noise, backscatter, vignetting
on); the JPEG is written atomically (.part then rename).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import cv2
import numpy as np

from oaworkstation.sim.scenario import PoolScenario
from oaworkstation.sim.stereo_render import StereoRenderer

REPO = Path(__file__).resolve().parents[1]


def best_station(sc: PoolScenario, renderer: StereoRenderer) -> int:
    """The station whose view has all cylinders inside both images and nearest the centre."""
    _, tops = sc.world.cylinder_array()
    w, h = renderer.image_size
    best, best_score = 0, np.inf
    for s, a, b in sc.trajectory.station_intervals():
        pose = sc.camera_to_world((a + b) / 2)
        score = 0.0
        for eye in ("left", "right"):
            px = renderer.project(tops, pose, eye)
            if not np.all(np.isfinite(px)) or np.any(px < 20) or np.any(px[:, 0] > w - 20) or np.any(px[:, 1] > h - 20):
                score = np.inf
                break
            score += float(np.abs(px - (w / 2, h * 0.55)).mean())
        if score < best_score:
            best, best_score = s, score
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "images" / "stereo_pair.jpg")
    ap.add_argument("--resolution", default="VGA")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--station", type=int, default=None)
    args = ap.parse_args(argv)
    sc = PoolScenario.from_preset("pool-calibration", seed=args.seed)
    renderer = StereoRenderer(sc.world, sc.rig, args.resolution, seed=args.seed)
    intervals = {s: (a, b) for s, a, b in sc.trajectory.station_intervals()}
    station = best_station(sc, renderer) if args.station is None else args.station
    if station not in intervals:
        print(f"error: no station {station}; the preset has {sorted(intervals)}", file=sys.stderr)
        return 2
    a, b = intervals[station]
    left, right = renderer.render(sc.camera_to_world((a + b) / 2))
    pair = np.hstack([left, np.full((left.shape[0], 4, 3), 255, np.uint8), right])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    ok, data = cv2.imencode(".jpg", pair, [cv2.IMWRITE_JPEG_QUALITY, 92])
    if not ok:
        print("error: JPEG encoding failed", file=sys.stderr)
        return 1
    part = args.out.with_name(args.out.name + ".part")
    part.write_bytes(data.tobytes())
    os.replace(part, args.out)
    print(f"wrote {args.out} ({pair.shape[1]} x {pair.shape[0]}, station {station}, {args.resolution})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
