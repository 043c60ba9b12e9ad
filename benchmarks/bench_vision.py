"""Vision/sonar calibration pipeline speed: echo and cylinder detection, stereo calibration,
target survey, and the whole session pipeline, against the sensor rates.

Run: .venv/bin/python benchmarks/bench_vision.py [SESSION]   (without SESSION a 24 s
simulated session is made in a temporary folder).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _best(fn, repeat: int = 5) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main(argv: list[str]) -> int:
    from oaworkstation.geometry.camera import project
    from oaworkstation.geometry.rotations import opk_to_matrix
    from oaworkstation.geometry.stereo import StereoCalibration
    from oaworkstation.sim.scenario import PoolScenario
    from oaworkstation.sim.sonar_render import SonarRenderConfig, SonarRenderer
    from oaworkstation.sim.stereo_render import StereoRenderer
    from oaworkstation.sonar.detect import detect_cylinder_echoes
    from oaworkstation.vision.cylinders import detect_cylinder_tops, projected_disk_center
    from oaworkstation.vision.stereo_calibration import BoardSpec, View, calibrate_stereo
    from oaworkstation.vision.survey import TargetObservation, triangulate_target

    sc = PoolScenario.from_preset("pool-calibration", seed=0, duration_s=60)
    st = sc.trajectory.station_intervals()[2]
    t = (st[1] + st[2]) / 2
    img = SonarRenderer(sc.world, seed=0).render(sc.sonar_to_world(t), SonarRenderConfig())
    samples = img.samples(8)
    echo_s = _best(lambda: detect_cylinder_echoes(samples, img.bearings_deg, img.range_resolution_m), 7)
    sonar_rate = 15.0
    print(f"sonar echo candidates, 500 x 512 ping: {echo_s * 1e3:.1f} ms "
          f"(sonar at {sonar_rate:g} Hz: {1 / echo_s / sonar_rate:.1f} x real time)")

    left, right = StereoRenderer(sc.world, sc.rig, "VGA", seed=0).render(sc.camera_to_world(t))
    pair_s = _best(lambda: (detect_cylinder_tops(left), detect_cylinder_tops(right)), 5)
    stereo_rate = 5.0
    print(f"cylinder tops, VGA stereo pair: {pair_s * 1e3:.1f} ms "
          f"(stereo at {stereo_rate:g} Hz: {1 / pair_s / stereo_rate:.2f} x real time)")

    rig = sc.rig
    true_l, true_r = rig.underwater_intrinsics("VGA")
    board = BoardSpec.parse("chessboard:9x6", 0.04)
    obj = board.object_points()
    rng = np.random.default_rng(0)
    views = []
    while len(views) < 60:
        rot = opk_to_matrix(*np.radians(rng.uniform(-35, 35, 3)))
        pts = (obj - obj.mean(0)) @ rot.T + [rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(0.5, 1.2)]
        pl, pr = project(pts, true_l), project(rig.right_from_left.apply(pts), true_r)
        both = np.vstack([pl, pr])
        if np.all(np.isfinite(both)) and both.min() > 2 and both[:, 0].max() < 669 and both[:, 1].max() < 373:
            views.append(View(str(len(views)), np.arange(len(obj)), pl + rng.normal(0, 0.1, pl.shape),
                              pr + rng.normal(0, 0.1, pr.shape)))
    fl, fr = rig.factory_intrinsics("VGA")
    init = StereoCalibration(fl, fr, np.eye(3), np.array([-0.12, 0, 0]))
    t0 = time.perf_counter()
    cal = calibrate_stereo(views, board, (672, 376), initial=init, max_views=40)
    cal_s = time.perf_counter() - t0
    print(f"stereo calibration, 60 views -> 40 chosen: {cal_s:.2f} s "
          f"(fx error {100 * (cal.left.fx / true_l.fx - 1):+.3f} %, baseline error "
          f"{1000 * (cal.baseline_m - 0.12):+.3f} mm; targets 0.5 % and 1 mm)")

    target = sc.world.cylinder_array()[1][0]
    obs = []
    for k, (_, a, b) in enumerate(sc.trajectory.station_intervals()):
        for j in range(5):
            c2w = sc.camera_to_world(a + (b - a) * (j + 0.5) / 5)
            for eye, intr, w2e in (("left", true_l, c2w.inverse()), ("right", true_r, rig.right_from_left @ c2w.inverse())):
                px = projected_disk_center(target, [0, 0, 1], 0.045, w2e, intr) + rng.normal(0, 0.3, 2)
                obs.append(TargetObservation(k * 5 + j, eye, tuple(px), c2w))
    survey_s = _best(lambda: triangulate_target(1, obs, true_l, true_r, rig.right_from_left), 3)
    print(f"target survey, {len(obs)} image marks: {survey_s * 1e3:.1f} ms per target")

    from oaworkstation.workflows.calibrate_session import build_observations

    if len(argv) > 1:
        root = Path(argv[1])
        tmp = None
    else:
        from oaworkstation.cli import main as oaw

        tmp = tempfile.TemporaryDirectory()
        root = Path(tmp.name) / "s"
        t0 = time.perf_counter()
        oaw(["simulate", str(root), "--duration", "24", "--sonar-rate", "4", "--stereo-rate", "4"])
        print(f"(simulated a 24 s session in {time.perf_counter() - t0:.1f} s)")
    t0 = time.perf_counter()
    obs_set = build_observations(root, detect="always", save_marks=False)
    pipe_s = time.perf_counter() - t0
    n_frames = len(obs_set.frames or {})
    print(f"session pipeline (pairs, automatic marks, survey, observations): {pipe_s:.1f} s for "
          f"{len(obs_set)} observations from {n_frames} synchronised frames")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
