"""View planning: the forward model, the information it predicts, the greedy choice, and the done-when
line as a Monte Carlo on the replica: following the planner's first three stations reduces the
weakest std (normalised per parameter kind) more than three random feasible stations of the same
grid, after re-solving with simulated noisy observations at those stations."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from oaworkstation.calibration import planning as pl
from oaworkstation.calibration.adjustment import CalibrationOptions, predicted_covariance, solve
from oaworkstation.calibration.observations import ObservationSet
from oaworkstation.calibration.replica import make_replica
from oaworkstation.sim.rig import Rig
from oaworkstation.sim.world import make_pool_world
from oaworkstation.specs import M750D_HF, M750D_LF

RIG = Rig()
WORLD = make_pool_world(0)
_IDS, _TOPS = WORLD.cylinder_array()
TARGETS = {int(i): t for i, t in zip(_IDS, _TOPS)}
CAMERA = RIG.underwater_intrinsics("VGA")[0]
GRID = pl.StationGrid(xy_min_m=tuple(WORLD.tank_min_xy + 0.2), xy_max_m=tuple(WORLD.tank_max_xy - 0.2))
TRUE_MODEL = pl.SensorModel.for_mode(M750D_LF, 2.0, RIG.sonar_to_camera, CAMERA,
                                     water_surface_z_m=WORLD.water_surface_z_m)


def _looking_at(target, distance=1.2, height=0.6, tilt=None) -> pl.Transform:
    """A station due south of a target, looking north at it (tilted down onto it by default)."""
    pos = np.array([target[0], target[1] - distance, height])
    if tilt is None:
        tilt = float(np.degrees(np.arctan2(height - target[2], distance)))
    return pl.station_pose(pos, 0.0, tilt)


# --------------------------------------------------------------------------- stations
def test_station_pose_heading_and_tilt():
    c2w = pl.station_pose([1.0, 2.0, 0.5], 90.0, 30.0)  # looking East, 30 deg down
    axis = c2w.rotation[:, 2]
    np.testing.assert_allclose(axis, [np.cos(np.radians(30)), 0.0, -np.sin(np.radians(30))], atol=1e-12)
    np.testing.assert_allclose(c2w.rotation[:, 0], [0.0, -1.0, 0.0], atol=1e-12)  # right = South
    assert np.linalg.det(c2w.rotation) == pytest.approx(1.0)
    assert pl.heading_tilt_of(c2w) == pytest.approx((90.0, 30.0))
    pos, heading, tilt = pl.StationGrid(heights_m=(0.5,), distances_m=(1.0,), n_bearings=4,
                                        heading_offsets_deg=(0.0,), tilts_deg=(10.0,)).stations([1.0, 1.0])
    # every station looks at the centre
    for p, h in zip(pos, heading):
        axis = pl.station_pose(p, h, 0.0).rotation[:, 2]
        np.testing.assert_allclose(axis[:2], np.array([1.0, 1.0]) - p[:2], atol=1e-9)


def test_grid_respects_the_walls():
    pos, _, _ = GRID.stations(_TOPS[:, :2].mean(axis=0))
    assert len(pos) and np.all(pos[:, :2] >= np.asarray(GRID.xy_min_m) - 1e-9)
    assert np.all(pos[:, :2] <= np.asarray(GRID.xy_max_m) + 1e-9)


# --------------------------------------------------------------------------- forward model
def test_forward_model_predicts_only_targets_in_the_fan_and_the_image():
    t = np.array([1.0, 1.0, 0.02])
    c2w = _looking_at(t).matrix
    # the target itself; one far beyond the 2 m range; one 70 deg to the side (outside the 130 deg
    # fan and the image); one high above the beam (outside the vertical aperture); one behind
    pts = np.array([t, t + [0, 3.0, 0], t + [-1.2 * np.tan(np.radians(70)), 0, 0], t + [0, 0, 0.6],
                    t + [0, -2.0, 0]])
    pred = pl.predict(TRUE_MODEL, c2w[None], pts)
    assert pred.visible[0].tolist() == [True, False, False, False, False]
    assert not pred.in_fan[0, 1] and not pred.in_fan[0, 2] and not pred.in_fan[0, 3]
    assert not pred.in_image[0, 4]
    # the predicted range/azimuth/elevation are the sonar polar coordinates of the target
    p_s = RIG.sonar_to_camera.inverse().apply(pl.Transform.from_matrix(c2w).inverse().apply(t))
    assert pred.range_m[0, 0] == pytest.approx(np.linalg.norm(p_s))
    # a target inside the fan's azimuth but outside the camera's image is not predicted
    close = _looking_at(t, distance=0.9).matrix
    wide = t + [-0.9 * np.tan(np.radians(50)), 0, 0]
    pred = pl.predict(TRUE_MODEL, close[None], wide[None])
    assert pred.in_fan[0, 0] and not pred.in_image[0, 0] and not pred.visible[0, 0]
    # the narrower high-frequency fan (70 deg) loses a target at 40 deg azimuth that 750 kHz keeps
    side = np.array(t) + [-1.0 * np.tan(np.radians(40)), 0, 0]
    near = _looking_at(t, distance=1.0).matrix
    hf = replace(TRUE_MODEL, horizontal_aperture_deg=M750D_HF.horizontal_aperture_deg)
    assert pl.predict(TRUE_MODEL, near[None], side[None]).in_fan[0, 0]
    assert not pl.predict(hf, near[None], side[None]).in_fan[0, 0]


def test_shorter_range_loses_far_targets():
    c2w = _looking_at(_TOPS[0], distance=1.5).matrix
    far = pl.predict(TRUE_MODEL, c2w[None], _TOPS[:1])
    short = pl.predict(replace(TRUE_MODEL, range_m=1.0), c2w[None], _TOPS[:1])
    assert far.visible[0, 0] and not short.visible[0, 0]


# --------------------------------------------------------------------------- information
def test_row_information_matches_the_adjustments_predicted_covariance():
    """Noise-free rows: the sum of the per-row reduced blocks is the inverse of predicted_covariance."""
    rep = make_replica(4, 6, "spread")
    truth = rep.truth
    rows = pl.simulate_station_rows(TRUE_MODEL, TARGETS, rep.camera_to_world, np.random.default_rng(0),
                                    sigma_range_m=0.0, sigma_azimuth_deg=0.0, sigma_xyz_m=0.0)
    obs = ObservationSet(rows)
    opt = CalibrationOptions()
    arr = obs.arrays(opt.sigma_range_m, opt.sigma_azimuth_deg, opt.sigma_xyz_m)
    info = pl.row_information(truth, arr["xyz_m"], arr["cov_xyz_m2"], opt.sigma_range_m, opt.sigma_azimuth_deg)
    np.testing.assert_allclose(np.linalg.inv(info.sum(axis=0)), predicted_covariance(obs, opt, truth),
                               rtol=1e-5, atol=1e-12)


def _weak_start(seed: int):
    rep = make_replica(seed, 4, "paper")
    return rep, solve(rep.observations)


def test_plan_is_sequential_and_distinct():
    rep, res = _weak_start(0)
    plan = pl.plan_next_stations(rep.observations, res, TARGETS, M750D_LF, 2.0, CAMERA, grid=GRID,
                                 water_surface_z_m=WORLD.water_surface_z_m)
    assert len(plan.suggestions) == 3 and 0 < plan.n_feasible < plan.n_candidates
    crit = [plan.criterion_now] + [s.criterion_after for s in plan.suggestions]
    assert all(b < a for a, b in zip(crit, crit[1:]))  # each station improves on the previous ones
    for s, before in zip(plan.suggestions, [plan.stds_now] + [s.stds_after for s in plan.suggestions]):
        k = pl.PARAMETER_NAMES.index(s.weakest_parameter)
        assert s.std_before == pytest.approx(before[k]) and s.std_after < s.std_before
        assert len(s.targets) == 5 and 0.0 <= s.tilt_deg <= 45.0  # whole-group stations by default
    assert plan.stds_now[3] == pytest.approx(res.stds[3], rel=0.05)  # the planner's "now" is the result's
    keys = {tuple(s.position_m) + (s.heading_deg, s.tilt_deg) for s in plan.suggestions}
    assert len(keys) == 3
    # the suggestions' own targets are what the forward model predicts there
    for s in plan.suggestions:
        seen = pl.predict(plan.model, s.camera_to_world.matrix[None], _TOPS).visible[0]
        assert [int(i) for i, v in zip(_IDS, seen) if v] == s.targets
    doc = json.loads(json.dumps(plan.to_json()))
    first = doc["suggestions"][0]
    assert {"position_m", "heading_deg", "tilt_deg", "weakest_parameter", "std_before", "std_after"} <= set(first)
    assert len(plan.fan_footprints_world()) == 3


def test_criteria_differ_and_bad_criterion_is_refused():
    rep, res = _weak_start(1)
    picks = {}
    for crit in pl.CRITERIA:
        plan = pl.plan_next_stations(rep.observations, res, TARGETS, M750D_LF, 2.0, CAMERA, grid=GRID,
                                     criterion=crit, n_suggestions=1)
        picks[crit] = plan.suggestions[0].std_after
    assert all(np.isfinite(v) for v in picks.values())
    with pytest.raises(pl.PlanningError, match="criterion"):
        pl.plan_next_stations(rep.observations, res, TARGETS, M750D_LF, 2.0, CAMERA, criterion="A")
    with pytest.raises(pl.PlanningError, match="none of the"):  # a 0.3 m range sees nothing
        pl.plan_next_stations(rep.observations, res, TARGETS, M750D_LF, 0.31, CAMERA, grid=GRID)


def test_plan_is_the_same_in_either_camera_convention_and_with_a_fixed_scale():
    plans = {}
    for conv in ("opencv", "photogrammetric"):
        rep = make_replica(3, 4, "paper", convention=conv)
        plans[conv] = pl.plan_next_stations(rep.observations, solve(rep.observations), TARGETS, M750D_LF, 2.0,
                                            CAMERA, grid=GRID, n_suggestions=2)
    a, b = plans["opencv"].suggestions, plans["photogrammetric"].suggestions
    for s, t in zip(a, b):
        np.testing.assert_allclose(s.position_m, t.position_m)
        assert (s.heading_deg, s.tilt_deg, s.weakest_parameter) == (t.heading_deg, t.tilt_deg, t.weakest_parameter)
        assert s.std_after == pytest.approx(t.std_after, rel=1e-3)
    rep = make_replica(3, 4, "paper")
    fixed = solve(rep.observations, CalibrationOptions(fix_scale=True))
    plan = pl.plan_next_stations(rep.observations, fixed, TARGETS, M750D_LF, 2.0, CAMERA, grid=GRID)
    assert all(s.stds_after[6] == 0.0 and s.weakest_parameter != "scale" for s in plan.suggestions)
    assert plan.suggestions[-1].criterion_after < plan.criterion_now


def test_plan_starts_from_everything_the_set_holds():
    """Plate-onset rows (omega pinned) enter through predicted_covariance: "now" is the result's stds,
    and the plan still lowers the weakest one (the new stations' own onset rows are not predicted)."""
    rep = make_replica(0, 4, "paper", onset_beams=16)
    res = solve(rep.observations)
    plan = pl.plan_next_stations(rep.observations, res, TARGETS, M750D_LF, 2.0, CAMERA, grid=GRID)
    np.testing.assert_allclose(plan.stds_now, res.stds, rtol=0.05)
    weak_without = _weak_start(0)[1].stds[3]
    assert plan.stds_now[3] < weak_without / 5  # the onsets' omega, far better than the targets alone give
    assert plan.suggestions[-1].criterion_after < plan.criterion_now


# --------------------------------------------------------------------------- the done-when line
def _weakest(result) -> float:
    return float(np.max(result.stds / pl.GOAL_STDS))


def planner_against_random(seed: int) -> tuple[float, float, float]:
    """Weakest normalised std now, after the planner's three stations, after three random ones.

    Both sets are re-solved with noisy observations that the true rig makes at those stations
    (the planner only knew the weak estimate)."""
    rng = np.random.default_rng(10_000 + seed)
    rep, res = _weak_start(seed)
    plan = pl.plan_next_stations(rep.observations, res, TARGETS, M750D_LF, 2.0, CAMERA, grid=GRID,
                                 water_surface_z_m=WORLD.water_surface_z_m)
    cands = plan.candidates
    assert cands is not None
    random_picks = rng.choice(np.flatnonzero(cands.feasible), 3, replace=False)

    def resolve(poses) -> float:
        rows = pl.simulate_station_rows(TRUE_MODEL, TARGETS, poses, rng, first_frame=100)
        return _weakest(solve(replace(rep.observations, observations=rep.observations.observations + rows)))

    return (_weakest(res), resolve([s.camera_to_world for s in plan.suggestions]),
            resolve([cands.pose(int(k)) for k in random_picks]))


def _monte_carlo(n: int) -> tuple[float, float, float]:
    """Share of trials where the plan beats random, median ratio random / plan, share where the plan helps."""
    outcomes = np.array([planner_against_random(s) for s in range(n)])
    wins = outcomes[:, 1] < outcomes[:, 2]
    helps = outcomes[:, 1] < outcomes[:, 0]
    return float(wins.mean()), float(np.median(outcomes[:, 2] / outcomes[:, 1])), float(helps.mean())


def test_planner_beats_random_stations_small():
    """Small twin of the 100-trial run: 8 trials (about 10 s)."""
    share, ratio, helps = _monte_carlo(8)
    assert share >= 7 / 8, share
    assert ratio > 1.2 and helps == 1.0, (ratio, helps)


@pytest.mark.slow
def test_planner_beats_random_stations_in_90_percent_of_trials():
    share, ratio, helps = _monte_carlo(100)
    print(f"planner better than random in {share * 100:.0f} % of 100 trials; median ratio {ratio:.2f}; "
          f"the plan lowered the weakest std in {helps * 100:.0f} %")
    assert share >= 0.90, share
    # with a weak start (omega errs by up to ~8 deg) a plan can lose most of its targets out of the beam
    assert helps >= 0.95, helps


# --------------------------------------------------------------------------- the session glue and the command
def _set_with_frames(convention: str = "opencv") -> ObservationSet:
    rep = make_replica(5, 4, "paper")
    rows = pl.simulate_station_rows(TRUE_MODEL, TARGETS, rep.camera_to_world, np.random.default_rng(1),
                                    sigma_range_m=0.0, sigma_azimuth_deg=0.0, sigma_xyz_m=0.0)
    frames = {j + 1: {"camera_to_world": c.matrix.tolist()} for j, c in enumerate(rep.camera_to_world)}
    return ObservationSet(rows, frames=frames).to_convention(convention)


@pytest.mark.parametrize("convention", ["opencv", "photogrammetric"])
def test_targets_in_the_plate_frame_from_the_rows_and_their_poses(convention):
    from oaworkstation.workflows.plan_session import targets_in_plate_frame

    targets, _ = targets_in_plate_frame(_set_with_frames(convention))
    assert sorted(targets) == sorted(TARGETS)
    for tid, xyz in targets.items():
        np.testing.assert_allclose(xyz, TARGETS[tid], atol=1e-9)


def test_no_poses_no_plan():
    from oaworkstation.workflows.plan_session import targets_in_plate_frame

    with pytest.raises(pl.PlanningError, match="plate frame is unknown"):
        targets_in_plate_frame(make_replica(5, 4, "paper").observations)


def test_plan_with_obs_csv_is_refused_in_one_line(tmp_path, capsys):
    from oaworkstation.cli import main

    csv = tmp_path / "obs.csv"
    make_replica(2, 4).observations.write_csv(csv)
    out = tmp_path / "out"
    assert main(["calibrate", str(csv), "--out", str(out), "--plan"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--plan needs --session" in err
    assert not out.exists()


@pytest.mark.slow
def test_calibrate_session_plan_writes_plan_json(tmp_path, capsys):
    """`oaw simulate` then `oaw calibrate --session --plan`: three stations printed and in plan.json."""
    from oaworkstation.cli import main

    session = tmp_path / "session"
    assert main(["simulate", str(session), "--duration", "30", "--stereo-rate", "2", "--sonar-rate", "3",
                 "--quiet"]) == 0
    capsys.readouterr()
    out = tmp_path / "out"
    assert main(["calibrate", "--session", str(session), "--out", str(out), "--plan", "--quiet"]) == 0
    printed = capsys.readouterr().out
    doc = json.loads((out / "plan.json").read_text())
    assert len(doc["suggestions"]) == 3 and doc["criterion"] == "minimax"
    for k, s in enumerate(doc["suggestions"], start=1):
        assert len(s["position_m"]) == 3 and 0 <= s["tilt_deg"] <= 45 and s["std_after"] < s["std_before"]
        assert s["weakest_parameter"] in pl.PARAMETER_NAMES
        assert f"  {k}. camera at" in printed
    assert "plan.json" in printed
