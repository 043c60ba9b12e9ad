"""The open-water approach, end to end: render, detect, track, score against the ground truth.

The default suite runs a short twin (12 m approach at 5 Hz); the three-seed runs
of the issue's done-when are @pytest.mark.slow (OAW_SLOW=1).
"""

from __future__ import annotations

import pytest

from oaworkstation.workflows.track_session import run_simulated_approach, write_simulated_outputs


def check_run(s: dict, rmse_bound: float = 1.0, no_warning: bool = True) -> None:
    assert s["pd"] >= 0.95, s["pd_per_target"]
    assert s["id_switches"] == 0, s["target_track_ids"]
    assert s["false_tracks_per_min"] <= 0.2, (s["false_tracks"], s["fish_tracks"])
    assert s["position_rmse_over_bound"] <= rmse_bound, s["position_rmse_m"]
    if no_warning:
        assert s["first_warning"] is None, s["first_warning"]


def test_short_approach_through_two_range_steps(tmp_path):
    r = run_simulated_approach(seed=0, start_distance_m=12.0, ping_rate_hz=5.0, n_targets=1, fish=False)
    s = r.summary
    assert len(s["range_steps_s"]) == 3  # 40 -> 10 -> 3 m
    assert s["detected_targets"] == 1
    check_run(s)  # no warning: the seabed's edge after the 40 -> 10 m step closes slower than the vehicle
    out = write_simulated_outputs(r, tmp_path / "out")
    assert (out / "track_summary.json").is_file()


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_open_water_approach_three_seeds(seed):
    s = run_simulated_approach(seed=seed).summary
    assert s["detected_targets"] == s["targets"]
    check_run(s)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_wall_warning_fires_before_one_metre(seed):
    s = run_simulated_approach(seed=seed, wall=True).summary
    w = s["first_warning"]
    assert w is not None
    assert w["wall_distance_m"] > 1.0
