"""View planning for the opto-acoustic calibration: the planner's next three stations against three
random feasible stations of the same grid.

Per seed: the paper-like replica (5 cylinders x 4 views at one height, the weak start: omega std
about 10 deg), solved; the planner (oaworkstation.calibration.planning) picks three stations from
its grid at that weak estimate; three random feasible stations (predicted to see the whole group,
the planner's own feasibility) are drawn from the same grid; each
set is flown by the true rig (noisy rows: range 4 mm, azimuth 0.3 deg, target 3 mm, only the
targets the true rig sees) and re-solved. The figure is the weakest std, each parameter's std over
its goal (1 cm, 0.3 deg, 0.01), after re-solving. Prints per criterion (minimax, E, D): the share of
seeds where the planner's stations end weaker-std-better than the random ones (target >= 90 %),
the median ratio random / planner, the medians of the weakest std before and after, and which
parameter is weakest. Run: .venv/bin/python benchmarks/bench_planning.py [--seeds 100]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from dataclasses import replace

import numpy as np

from oaworkstation.calibration import planning as pl
from oaworkstation.calibration.adjustment import PARAMETER_NAMES, solve
from oaworkstation.calibration.replica import make_replica
from oaworkstation.sim.rig import Rig
from oaworkstation.sim.world import make_pool_world
from oaworkstation.specs import M750D_LF


def trial(seed: int, criterion: str, rig: Rig, world, camera, grid, true_model, targets) -> dict:
    rng = np.random.default_rng(10_000 + seed)
    rep = make_replica(seed, 4, "paper")
    res = solve(rep.observations)
    t0 = time.perf_counter()
    plan = pl.plan_next_stations(rep.observations, res, targets, M750D_LF, 2.0, camera, grid=grid,
                                 criterion=criterion, water_surface_z_m=world.water_surface_z_m)
    plan_s = time.perf_counter() - t0
    cands = plan.candidates
    picks = rng.choice(np.flatnonzero(cands.feasible), 3, replace=False)

    def resolve(poses):
        rows = pl.simulate_station_rows(true_model, targets, poses, rng, first_frame=100)
        r = solve(replace(rep.observations, observations=rep.observations.observations + rows))
        ratio = r.stds / pl.GOAL_STDS
        return float(ratio.max()), PARAMETER_NAMES[int(np.argmax(ratio))], len(rows)

    planned = resolve([s.camera_to_world for s in plan.suggestions])
    rand = resolve([cands.pose(int(k)) for k in picks])
    return {"now": float(np.max(res.stds / pl.GOAL_STDS)), "plan": planned[0], "random": rand[0],
            "weakest_after": planned[1], "rows_plan": planned[2], "rows_random": rand[2],
            "predicted": plan.suggestions[-1].criterion_after if criterion == "minimax" else float("nan"),
            "plan_s": plan_s, "feasible": plan.n_feasible, "candidates": plan.n_candidates}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=100)
    ap.add_argument("--criteria", default="minimax,E,D")
    args = ap.parse_args()
    rig, world = Rig(), make_pool_world(0)
    ids, tops = world.cylinder_array()
    targets = {int(i): t for i, t in zip(ids, tops)}
    camera = rig.underwater_intrinsics("VGA")[0]
    grid = pl.StationGrid(xy_min_m=tuple(world.tank_min_xy + 0.2), xy_max_m=tuple(world.tank_max_xy - 0.2))
    true_model = pl.SensorModel.for_mode(M750D_LF, 2.0, rig.sonar_to_camera, camera,
                                         water_surface_z_m=world.water_surface_z_m)
    t_all = time.perf_counter()
    for criterion in args.criteria.split(","):
        rows = [trial(s, criterion, rig, world, camera, grid, true_model, targets) for s in range(args.seeds)]
        now, plan, rand = (np.array([r[k] for r in rows]) for k in ("now", "plan", "random"))
        share = float(np.mean(plan < rand))
        print(f"{criterion} criterion, {args.seeds} seeds (grid {rows[0]['candidates']} stations, median "
              f"{np.median([r['feasible'] for r in rows]):.0f} feasible):")
        print(f"  planner better than 3 random feasible stations in {share * 100:.1f} % (target >= 90 %, "
              f"ratio {share / 0.9:.3f}); median weakest-std ratio random / planner {np.median(rand / plan):.2f}")
        print(f"  median weakest std / goal: now {np.median(now):.1f}, after the plan {np.median(plan):.1f}, "
              f"after random {np.median(rand):.1f}")
        if criterion == "minimax":
            pred = np.array([r["predicted"] for r in rows])
            print(f"  predicted after the plan {np.median(pred):.1f} (median re-solved / predicted "
                  f"{np.median(plan / pred):.2f}: the weak estimate's elevations are degrees off)")
        print(f"  rows flown: planner {np.mean([r['rows_plan'] for r in rows]):.1f}, random "
              f"{np.mean([r['rows_random'] for r in rows]):.1f}; weakest after the plan: "
              f"{dict(Counter(r['weakest_after'] for r in rows))}; planning "
              f"{np.median([r['plan_s'] for r in rows]) * 1000:.0f} ms median")
    print(f"({time.perf_counter() - t_all:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
