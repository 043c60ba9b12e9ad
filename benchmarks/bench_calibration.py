"""Accuracy of the opto-acoustic calibration on the paper's pool replica.

Monte Carlo over seeds (default 200; `--seeds N`) of the replica in
oaworkstation.calibration.replica: 5 cylinders x 4 views at <= 2 m range, 750 kHz
(vertical aperture 20 deg), noise range 4 mm, azimuth 0.3 deg, target 3 mm, the
simulator's rig (sonar_to_camera = the paper's Table 4 in OpenCV). Prints:
- median |error| and median std of each parameter beside the paper's Table 4,
- the share of trials with the truth inside +-3 sigma (target >= 98 %),
- the share of trials where an injected 10-sigma gross error (range or azimuth,
  alternating) is the rejected observation (target >= 95 %),
- the stds with 10 views spread in tilt and height (target: rotation <= 0.3 deg,
  translation <= 1 cm),
- the same 10 views with the plate's echo onset per beam as extra observations
  (`--onset-beams` rows per view, `--sigma-onset` each: the figures
  benchmarks/bench_plate_onset.py measured on rendered pings), beside the figures
  without the plate: median omega and phi stds (target <= 0.3 deg) and the share of
  trials with the truth inside +-3 sigma (target >= 98 % per parameter).
  `--rendered`: the onsets are not synthetic but extracted (sonar/plate_onset.py,
  through workflows/plate_echo.solve_with_plate_echo, two passes) from a ping the
  simulator renders at every station (oaworkstation.sim.sonar_render, speckle, texture,
  glint; a new seed and a new plate texture per trial): the honest figure, about 10 s per trial
  on one core, the trials spread over the cores.
Run: .venv/bin/python benchmarks/bench_calibration.py [--seeds 200] [--plate-only [--rendered]]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from oaworkstation.calibration.adjustment import PARAMETER_NAMES, solve
from oaworkstation.calibration.replica import make_replica
from oaworkstation.calibration.report import PAPER_TABLE4_PHOTOGRAMMETRIC

# one onset per beam group: the rendered-ping figures of bench_plate_onset.py
ONSET_BEAMS = 40
SIGMA_ONSET_M = 0.01

UNITS = (("X_OS", "cm", 100), ("Y_OS", "cm", 100), ("Z_OS", "cm", 100), ("omega", "deg", 1), ("phi", "deg", 1),
         ("kappa", "deg", 1), ("lambda", "", 1))


def monte_carlo(seeds: int, n_views: int, layout: str, gross: float = 0.0, base: int = 0, **replica) -> dict:
    errs, stds, found, rej = [], [], 0, []
    for s in range(seeds):
        comp = "range" if s % 2 else "azimuth"
        rep = make_replica(base + s, n_views, layout, gross_error_sigmas=gross, gross_error_component=comp,
                           **replica)
        res = solve(rep.observations)
        errs.append(res.parameters - rep.truth)
        stds.append(res.stds)
        rej.append(len(res.rejections))
        if gross:
            bad = rep.observations.observations[rep.gross_error_index]
            found += any((r.frame, r.target) == (bad.frame, bad.target) for r in res.rejections)
    errs, stds = np.array(errs), np.array(stds)
    inside = np.abs(errs) <= 3 * stds
    return {"errs": errs, "stds": stds, "inside": inside.mean(axis=0), "found": found / seeds,
            "rejections": float(np.mean(rej))}


def table(title: str, mc: dict, with_paper: bool) -> None:
    print(title)
    print(f"  {'param':>7} {'unit':>4} {'median|err|':>12} {'median std':>11} {'in +-3 sigma':>13}"
          + ("   paper std (Table 4)" if with_paper else ""))
    for k, (name, unit, f) in enumerate(UNITS):
        paper = PAPER_TABLE4_PHOTOGRAMMETRIC[PARAMETER_NAMES[k]][1] * f
        print(f"  {name:>7} {unit:>4} {np.median(np.abs(mc['errs'][:, k])) * f:12.3f} "
              f"{np.median(mc['stds'][:, k]) * f:11.3f} {mc['inside'][k] * 100:12.1f}%"
              + (f"   {paper:.2f}" if with_paper else ""))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=200)
    ap.add_argument("--onset-beams", type=int, default=ONSET_BEAMS, help="plate-onset rows per view")
    ap.add_argument("--sigma-onset", type=float, default=SIGMA_ONSET_M, help="sigma of one onset (m)")
    ap.add_argument("--plate-only", action="store_true", help="only the 10 spread views with and without the plate")
    ap.add_argument("--rendered", action="store_true", help="onsets extracted from rendered pings")
    ap.add_argument("--edge-per-view", action="store_true", help="one beam-edge elevation per view (else one)")
    args = ap.parse_args()
    n = args.seeds
    t0 = time.perf_counter()
    if args.plate_only:
        plate_comparison(n, args.onset_beams, args.sigma_onset, rendered=args.rendered, per_view=args.edge_per_view)
        print(f"({time.perf_counter() - t0:.0f} s)")
        return 0
    paper = monte_carlo(n, 4, "paper")
    table(f"paper replica, 5 targets x 4 views, {n} seeds (values in OpenCV frame; paper stds beside):", paper, True)
    worst = paper["inside"].min()
    print(f"  truth inside +-3 sigma: worst parameter {worst * 100:.1f}% (target >= 98%, ratio "
          f"{worst / 0.98:.3f}); mean false rejections per trial {paper['rejections']:.2f}")
    gross = monte_carlo(n, 4, "paper", gross=10.0, base=10_000)
    print(f"10-sigma gross error (range/azimuth alternating), {n} seeds: found and rejected in "
          f"{gross['found'] * 100:.1f}% (target >= 95%, ratio {gross['found'] / 0.95:.3f}); "
          f"mean rejections {gross['rejections']:.2f}")
    spread = monte_carlo(n, 10, "spread", base=20_000)
    table(f"10 views spread in tilt and height, {n} seeds:", spread, True)
    med = np.median(spread["stds"], axis=0)
    print(f"  median rotation stds omega {med[3]:.2f}, phi {med[4]:.2f}, kappa {med[5]:.2f} deg (target <= 0.3: "
          f"ratios {med[3] / 0.3:.1f}, {med[4] / 0.3:.1f}, {med[5] / 0.3:.2f}); translation stds "
          f"{med[0] * 100:.2f}, {med[1] * 100:.2f}, {med[2] * 100:.2f} cm (target <= 1 cm: ratio "
          f"{med[:3].max() / 0.01:.2f})")
    print("  omega and phi shift the azimuth only by tan(elevation) sin/cos(azimuth) per radian (the elevation is")
    print("  free): with the five clustered targets inside a 20 deg aperture omega cannot reach 0.3 deg; the")
    print("  paper's 0.02 deg is not supported by its geometry.")
    plate_comparison(n, args.onset_beams, args.sigma_onset, spread)
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


def _rendered_trial(args: tuple[int, int, int, bool]) -> tuple:
    """One rendered trial (a process of its own): (errors, stds, onsets used, edge elevation, inflation)."""
    from dataclasses import replace

    from oaworkstation.calibration.adjustment import CalibrationOptions
    from oaworkstation.calibration.observations import SonarView
    from oaworkstation.sim.rig import Rig
    from oaworkstation.sim.sonar_render import SonarRenderConfig, SonarRenderer
    from oaworkstation.sim.world import make_pool_world
    from oaworkstation.workflows.plate_echo import solve_with_plate_echo

    seed, n_views, base, per_view = args
    rig, config = Rig(), SonarRenderConfig()
    rep = make_replica(base + seed, n_views, "spread")
    # a new plate texture per trial: the onsets' errors follow the texture under the beam edge,
    # so trials on one texture from similar stations would repeat one error, not sample it
    world = make_pool_world(base + seed)
    renderer = SonarRenderer(world, seed=base + seed)
    views, frames = [], {}
    for j, camera_to_world in enumerate(rep.camera_to_world):
        ping = renderer.render(camera_to_world @ rig.sonar_to_camera, config)
        views.append(SonarView(j + 1, ping.intensity, ping.bearings_deg, ping.range_resolution_m))
        frames[j + 1] = {"camera_to_world": camera_to_world.matrix.tolist()}
    obs = replace(rep.observations, sonar_views=views, frames=frames)
    options = CalibrationOptions(vertical_aperture_deg=config.mode.vertical_aperture_deg,
                                 onset_elevation_per_view=per_view)
    res = solve_with_plate_echo(obs, options, plate_size_m=world.plate_size_m)
    pl = res.plate
    return (res.parameters - rep.truth, res.stds, pl.used if pl is not None else 0,
            pl.onset_elevation_deg if pl is not None else np.nan, pl.std_inflation if pl is not None else np.nan)


def rendered_plate_monte_carlo(seeds: int, n_views: int = 10, base: int = 20_000, per_view: bool = False) -> dict:
    """Replica marks plus onsets extracted from a rendered ping at every station (the real workflow),
    the trials spread over the machine's cores (each about 10 s on one core here)."""
    import os
    from multiprocessing import get_context

    jobs = [(s, n_views, base, per_view) for s in range(seeds)]
    with get_context("spawn").Pool(max(1, min(os.cpu_count() or 1, seeds))) as pool:
        out = pool.map(_rendered_trial, jobs)
    errs_a, stds_a = np.array([o[0] for o in out]), np.array([o[1] for o in out])
    return {"errs": errs_a, "stds": stds_a, "inside": (np.abs(errs_a) <= 3 * stds_a).mean(axis=0),
            "used": np.array([o[2] for o in out]), "edge": np.array([o[3] for o in out]),
            "inflation": np.array([o[4] for o in out])}


def plate_comparison(n: int, beams: int, sigma_onset_m: float, without: dict | None = None,
                     rendered: bool = False, per_view: bool = False) -> None:
    """10 spread views with and without the plate-onset rows, side by side."""
    without = without or monte_carlo(n, 10, "spread", base=20_000)
    if rendered:
        plate = rendered_plate_monte_carlo(n, per_view=per_view)
        print(f"10 spread views with the plate's echo onset extracted from rendered pings (median "
              f"{np.median(plate['used']):.0f} onsets per trial, edge elevation median "
              f"{np.nanmedian(plate['edge']):+.2f} deg, stds widened x {np.nanmedian(plate['inflation']):.2f} "
              f"for the onsets' correlation), {n} seeds, a new plate texture each, beside the same views "
              f"without it:")
    else:
        plate = monte_carlo(n, 10, "spread", base=20_000, onset_beams=beams, sigma_onset_m=sigma_onset_m)
        print(f"10 spread views with synthetic plate-onset rows ({beams} beams per view, sigma "
              f"{sigma_onset_m * 1000:.1f} mm each), {n} seeds, beside the same views without it:")
    print(f"  {'param':>7} {'unit':>4} {'std, plate':>11} {'std, none':>10} {'in 3 sigma, plate':>18} "
          f"{'in 3 sigma, none':>17}")
    for k, (name, unit, f) in enumerate(UNITS):
        print(f"  {name:>7} {unit:>4} {np.median(plate['stds'][:, k]) * f:11.3f} "
              f"{np.median(without['stds'][:, k]) * f:10.3f} {plate['inside'][k] * 100:17.1f}% "
              f"{without['inside'][k] * 100:16.1f}%")
    med = np.median(plate["stds"], axis=0)
    worst = plate["inside"].min()
    spread = plate["errs"].std(axis=0)
    print(f"  actual spread of the errors: omega {spread[3]:.3f}, phi {spread[4]:.3f} deg; error / std spread "
          f"omega {np.std(plate['errs'][:, 3] / plate['stds'][:, 3]):.2f}, phi "
          f"{np.std(plate['errs'][:, 4] / plate['stds'][:, 4]):.2f} (1 when the stds are honest)")
    print(f"  with the plate: median omega {med[3]:.3f}, phi {med[4]:.3f} deg (target <= 0.3: ratios "
          f"{med[3] / 0.3:.2f}, {med[4] / 0.3:.2f}); truth inside +-3 sigma: worst parameter {worst * 100:.1f}% "
          f"(target >= 98%, ratio {worst / 0.98:.3f})")


if __name__ == "__main__":
    sys.exit(main())
