"""`oaw ba FILE`: solve a BAL bundle-adjustment problem and print one JSON line.

The same solver stack as the SLAM window (pycolmap's Ceres bundle adjuster, compiled
cost functions), here with no robust loss. seconds = building the problem + solving;
reading the file is excluded.
"""

from __future__ import annotations

import argparse
import json

from oaworkstation.errors import UsageError


def register(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "ba", help="solve a BAL bundle-adjustment problem (.txt or .bz2) and print one JSON line",
        description="Solve a Bundle Adjustment in the Large problem with pycolmap's Ceres bundle adjuster "
        "(no robust loss) and print {cameras, points, observations, initial_cost, final_cost, iterations, "
        "seconds}; cost = 0.5 x the sum of squared residuals.")
    parser.add_argument("file", help="BAL problem: .txt, .bz2 or .gz")
    parser.add_argument("--max-iterations", type=int, default=50, help="Levenberg-Marquardt iteration cap "
                        "(default 50, Ceres' default)")
    parser.add_argument("--threads", type=int, default=1, help="solver threads (default 1)")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    from oaworkstation.slam.bal import BALFormatError, read_bal
    from oaworkstation.slam.bal_solver import solve_bal

    if args.max_iterations < 1:
        raise UsageError(f"--max-iterations must be >= 1, got {args.max_iterations}")
    if args.threads < 1:
        raise UsageError(f"--threads must be >= 1, got {args.threads}")
    try:
        problem = read_bal(args.file)
    except BALFormatError as exc:
        raise UsageError(str(exc)) from None
    solution = solve_bal(problem, max_iterations=args.max_iterations, threads=args.threads)
    print(json.dumps({
        "cameras": problem.n_cameras,
        "points": problem.n_points,
        "observations": problem.n_observations,
        "initial_cost": solution.initial_cost,
        "final_cost": solution.final_cost,
        "iterations": solution.iterations,
        "seconds": round(solution.seconds, 4),
    }))
    return 0
