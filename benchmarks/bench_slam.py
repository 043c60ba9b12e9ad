"""SLAM speed and memory on the simulated pool (VGA, 15 fps plate survey).

Prints: front end (tracking, PnP, keyframe stereo matching; the back end excluded)
median and p95 ms per VGA frame (targets 40 / 66 ms: live at 15 fps), window BA ms per
keyframe (target 150 ms), and resident memory growth over a long survey (target
<= 200 MB over 10 minutes). The long survey replays the rendered frames forwards and
backwards (a continuous motion, so tracking never breaks) to reach the duration
without rendering 9000 pairs. Beside the growth it prints what grows: keyframes (none are
culled; a revisit adds new ones), the SLAM object's own arrays, and the whole-map adjustments
(loop closures) with their time, whose problem is the size of the whole map.

Run: .venv/bin/python benchmarks/bench_slam.py [--render-s 40] [--minutes 10]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from host_speed import host_speed_line, host_speed_probe

FPS = 15.0


def main(argv: list[str]) -> int:
    import psutil

    from oaworkstation.sensors.zed.calibration import calibration_from_rig
    from oaworkstation.sim.scenario import plate_survey_scenario
    from oaworkstation.sim.stereo_render import StereoRenderer
    from oaworkstation.slam.calibration import load_stereo_calibration
    from oaworkstation.slam.system import StereoSLAM

    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--render-s", type=float, default=40.0, help="seconds of survey to render (default 40)")
    parser.add_argument("--minutes", type=float, default=10.0, help="length of the memory run (default 10)")
    args = parser.parse_args(argv)

    scenario = plate_survey_scenario(seed=0, duration_s=120.0)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "calibration.json"
        calibration_from_rig(scenario.rig, "VGA").save(path)
        rect = load_stereo_calibration(path)
    renderer = StereoRenderer(scenario.world, scenario.rig, "VGA", seed=0)
    n = int(args.render_s * FPS)
    t0 = time.perf_counter()
    pairs = [rect.rectify(*renderer.render(scenario.camera_to_world(k / FPS), frame_index=k)) for k in range(n)]
    print(f"rendered + rectified {n} VGA pairs in {time.perf_counter() - t0:.1f} s; {host_speed_line(host_speed_probe())}")

    process = psutil.Process()
    slam = StereoSLAM(rect.intrinsics)
    slam.set_initial_world_to_camera(rect.left_to_rectified())
    total = int(args.minutes * 60 * FPS)
    order = np.concatenate([np.arange(n), np.arange(n - 2, 0, -1)])  # ping-pong: continuous motion
    rss = []
    whole_map: list[tuple[int, float]] = []  # (keyframes, seconds) of each whole-map adjustment
    adjust = slam._adjust

    def timed_adjust(use, *args, **kwargs):
        t = time.perf_counter()
        adjust(use, *args, **kwargs)
        whole_map.append((len(use), time.perf_counter() - t))

    slam._adjust = timed_adjust  # type: ignore[method-assign]
    for k in range(total):
        left, right = pairs[order[k % len(order)]]
        slam.process(left, right, k / FPS, k)
        if k == n - 1 or k % int(60 * FPS) == 0:
            rss.append((k / FPS, process.memory_info().rss / 2**20))
    rss.append((total / FPS, process.memory_info().rss / 2**20))
    first = np.array(slam.frontend_ms[:n])
    ba = np.array(slam.ba_ms)
    lost = sum(1 for f in slam.frames if f[4] == "LOST")
    print(f"front end over the first {n} frames: median {np.median(first):.1f} ms (target 40, ratio "
          f"{np.median(first) / 40:.2f}), p95 {np.percentile(first, 95):.1f} ms (target 66, ratio "
          f"{np.percentile(first, 95) / 66:.2f})")
    all_fe = np.array(slam.frontend_ms)
    print(f"front end over all {total} frames: median {np.median(all_fe):.1f} ms, p95 {np.percentile(all_fe, 95):.1f} ms")
    print(f"window BA: {ba.size} keyframes, median {np.median(ba):.1f} ms (target 150, ratio "
          f"{np.median(ba) / 150:.2f}), p95 {np.percentile(ba, 95):.1f} ms")
    print(f"whole frame (front + back end): median {np.median(slam.frame_ms):.1f} ms, "
          f"p95 {np.percentile(slam.frame_ms, 95):.1f} ms; LOST frames {lost}; map points {len(slam.points)}; "
          f"keyframes {len(slam.keyframes)}")
    base = rss[0][1]
    for t, mb in rss:
        print(f"  t = {t:6.0f} s  RSS {mb:7.1f} MB  (+{mb - base:.1f})")
    growth = rss[-1][1] - base
    kf_bytes = sum(kf.point_ids.nbytes + kf.left_px.nbytes + kf.right_x.nbytes
                   + (kf.descriptors.nbytes if kf.descriptors is not None else 0)
                   + (kf.descriptor_point_ids.nbytes if kf.descriptor_point_ids is not None else 0)
                   for kf in slam.keyframes)
    print(f"what grows: {len(slam.keyframes)} keyframes ({len(slam.keyframes) / args.minutes:.0f} per minute, none "
          f"culled), their arrays {kf_bytes / 2**20:.1f} MB; {len(slam.points)} map points; "
          f"{slam.loop_closures} loop closures")
    if whole_map:
        sizes = np.array([n for n, _ in whole_map])
        secs = np.array([s for _, s in whole_map])
        print(f"whole-map adjustments: {len(whole_map)}, over {sizes.min()}-{sizes.max()} keyframes, "
              f"{secs.min():.1f}-{secs.max():.1f} s each ({secs.sum():.0f} s in all)")
    print(f"memory growth over {args.minutes:g} min: {growth:.1f} MB (target 200, ratio {growth / 200:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
