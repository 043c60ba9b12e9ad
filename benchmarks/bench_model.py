"""bench_model: dense depth and TSDF integration per VGA keyframe, and a survey's full model vs its duration.

    .venv/bin/python benchmarks/bench_model.py [--duration S] [--preset pool-survey|plate-survey]

Simulates a session (default a 20 s pool-survey; the issue's figure is the 2-minute one:
--duration 120; plate-survey flies nearer, 0.4-0.55 m), models it with ground-truth poses
and prints the figures with their ratios to the targets (dense depth 60 ms, integration
30 ms per keyframe, the model's wall time <= the survey's duration), the disparity windows
the scene gave the matcher (model/depth.py) and the plate's surface error. The machine may be shared: the load average
(os.getloadavg, as `uptime` shows it) before and after, and the process's CPU time
beside the wall time, say how much of the wall time was waiting for a core.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from host_speed import host_speed_probe

ROOT = Path(__file__).resolve().parents[1]


def stage_times(session: Path, voxel_m: float, max_sigma_m: float, samples: int = 20) -> dict:
    """Dense depth and integration one at a time on ``samples`` frames (in the model they overlap
    on the two cores, so their own clocks there include waiting for each other), wall and CPU."""
    import cv2
    import numpy as np

    from oaworkstation.model.depth import DenseStereo, DepthParams
    from oaworkstation.model.fusion import FusionParams, TsdfModel
    from oaworkstation.workflows.model_session import choose_poses, open_stereo

    sess, reader, calibration = open_stereo(session)
    poses = choose_poses(sess, reader, None)
    maps = calibration.rectification_maps()
    P1 = maps.projection_left
    left_to_rect = np.eye(4)
    left_to_rect[:3, :3] = maps.rectify_left
    stereo = DenseStereo(float(P1[0, 0]), maps.baseline_m, DepthParams())
    w, h = maps.image_size
    tsdf = TsdfModel(w, h, P1[0, 0], P1[1, 1], P1[0, 2], P1[1, 2],
                     FusionParams(voxel_m=voxel_m, max_depth_m=DepthParams().max_depth_m(P1[0, 0], maps.baseline_m)))
    walls: dict[str, list[float]] = {"depth": [], "integration": [], "window_probe": []}
    cpus: dict[str, list[float]] = {"depth": [], "integration": [], "window_probe": []}
    for pos in np.linspace(0, len(reader) - 1, samples).round().astype(int):
        pose = poses.by_frame.get(int(reader.entry(int(pos)).frame_index))
        if pose is None:
            continue
        frame = reader.load(int(pos))
        left, right = maps.rectify(frame.left, frame.right)
        t0, c0 = time.perf_counter(), time.process_time()
        dm = stereo.compute(left, right)  # the scene's window (its probe) included
        t1, c1 = time.perf_counter(), time.process_time()
        tsdf.integrate(left, np.where(dm.sigma_m <= max_sigma_m, dm.depth_m, 0.0), pose @ np.linalg.inv(left_to_rect))
        t2, c2 = time.perf_counter(), time.process_time()
        gray = [cv2.cvtColor(x, cv2.COLOR_BGR2GRAY) for x in (left, right)]
        t3, c3 = time.perf_counter(), time.process_time()
        stereo.windows(*gray)
        walls["window_probe"].append((time.perf_counter() - t3) * 1e3)
        cpus["window_probe"].append((time.process_time() - c3) * 1e3)
        walls["depth"].append((t1 - t0) * 1e3)
        cpus["depth"].append((c1 - c0) * 1e3)
        walls["integration"].append((t2 - t1) * 1e3)
        cpus["integration"].append((c2 - c1) * 1e3)
    return {f"{k}_alone_{kind}_ms_median": float(np.median(v[k]))
            for kind, v in (("wall", walls), ("cpu", cpus)) for k in v}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--preset", choices=("pool-survey", "plate-survey"), default="pool-survey")
    ap.add_argument("--integrate-while-matching", action="store_true",
                    help="let the TSDF integration overlap the next keyframe's SGBM (ModelOptions)")
    args = ap.parse_args()
    import numpy as np

    probe_ms = host_speed_probe()

    from oaworkstation.model.metrics import seen_plate_cells, surface_errors
    from oaworkstation.recording.session import Session
    from oaworkstation.workflows.model_session import ModelOptions, build_model

    with tempfile.TemporaryDirectory() as tmp:
        session = Path(tmp) / "s"
        subprocess.run([sys.executable, "-m", "oaworkstation", "simulate", str(session), "--preset", args.preset,
                        "--duration", str(args.duration), "--sensors", "stereo"], check=True, cwd=ROOT,
                       capture_output=True)
        load_before = os.getloadavg()
        t0, cpu0 = time.monotonic(), time.process_time()
        result = build_model(session, ModelOptions(render=False, quiet=True,
                                                   integrate_while_matching=args.integrate_while_matching))
        wall, cpu = time.monotonic() - t0, time.process_time() - cpu0
        load_after = os.getloadavg()
        stages = stage_times(session, result.summary["voxel_m"], result.summary["fused_max_depth_sigma_m"])
        g = Session(session).ground_truth()
        assert g is not None, "a simulated session has its ground truth"
        plate = tuple(g["plate_size_m"])
        seen = seen_plate_cells(plate, result.keyframe_poses, result.rectified_K, result.image_size,
                                result.max_depth_m, border_px=result.border_px)
        vertices = np.asarray(result.mesh.vertices)  # type: ignore[attr-defined]  # an open3d TriangleMesh
        errors = surface_errors(vertices, plate, np.array([c["xyz"] for c in g["cylinders"]]), 0.09, seen)
    s = result.summary
    figures = {
        "preset": args.preset,
        "integrate_while_matching": args.integrate_while_matching,
        "keyframes": s["keyframes"],
        "disparity_window": s["disparity_window"],
        "dense_depth_ms_median": s["dense_depth_ms_median"],
        "dense_depth_ratio_to_60ms": s["dense_depth_ms_median"] / 60.0,
        "integration_ms_median": s["integration_ms_median"],
        "integration_ratio_to_30ms": s["integration_ms_median"] / 30.0,
        **stages,
        "dense_depth_alone_ratio_to_60ms": stages["depth_alone_wall_ms_median"] / 60.0,
        "integration_alone_ratio_to_30ms": stages["integration_alone_wall_ms_median"] / 30.0,
        "top_fill_ms_median": s["top_fill_ms_median"],
        "coded_detection_ms_median": s["coded_detection_ms_median"],  # in the frame loader thread
        "extraction_ms": s["extraction_ms"],
        "voxel_blocks": s["voxel_blocks"],
        "model_wall_s": wall,
        "model_cpu_s": cpu,
        "cores": os.cpu_count(),
        "host_speed_probe_ms": round(probe_ms, 1),  # benchmarks/host_speed.py: its range on this host so far
        "load_average_1_5_15_before": [round(x, 2) for x in load_before],
        "load_average_1_5_15_after": [round(x, 2) for x in load_after],
        "survey_duration_s": args.duration,
        "model_time_ratio_to_duration": wall / args.duration,
        "model_cpu_ratio_to_duration": cpu / args.duration,
        "voxel_m": s["voxel_m"],
        "fused_max_depth_sigma_mm": s["fused_max_depth_sigma_m"] * 1e3,
        "plate_rms_mm": errors.plate_rms_m * 1e3,
        "plate_p95_mm": errors.plate_p95_m * 1e3,
        "plate_coverage": errors.coverage,
        "cylinder_heights_mm": [round(h * 1e3, 2) for h in errors.cylinder_heights_m],
        "plain_faces": s["plain_faces"],
    }
    print(json.dumps(figures, indent=1))


if __name__ == "__main__":
    main()
