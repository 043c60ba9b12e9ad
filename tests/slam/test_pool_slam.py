"""SLAM on the simulated pool: the plate survey at 15 fps, with and without a blackout, and the plate datum.

The default suite renders 6 s of the 2-minute survey (90 VGA pairs) straight from the
simulator; the slow test runs a whole simulated session (`OAW_SLOW=1`).
"""

from __future__ import annotations

import numpy as np
import pytest

from oaworkstation.slam.metrics import associate, trajectory_errors
from oaworkstation.slam.system import LOST, RELOCALISED, TRACKING
from oaworkstation.workflows.slam_session import StereoInput, run_slam

FPS = 15.0


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    from oaworkstation.sensors.zed.calibration import calibration_from_rig
    from oaworkstation.sim.scenario import plate_survey_scenario
    from oaworkstation.sim.stereo_render import StereoRenderer
    from oaworkstation.slam.calibration import load_stereo_calibration

    scenario = plate_survey_scenario(seed=0, duration_s=120.0)
    path = tmp_path_factory.mktemp("calib") / "stereo_calibration.json"
    calibration_from_rig(scenario.rig, "VGA").save(path)
    renderer = StereoRenderer(scenario.world, scenario.rig, "VGA", seed=0)
    times = np.arange(90) / FPS
    frames = [renderer.render(scenario.camera_to_world(float(t)), frame_index=k) for k, t in enumerate(times)]
    truth = scenario.camera_to_world_matrices(times)
    _, layout_xyz = scenario.world.coded_target_array()
    layout_ids = [t.id for t in scenario.world.coded_targets]
    plate = {int(i): np.asarray(x, float) for i, x in zip(layout_ids, layout_xyz)}
    return {"path": path, "load": lambda: load_stereo_calibration(path), "times": times, "frames": frames,
            "truth": truth, "plate": plate}


def _inputs(survey, black=None):
    for k, (t, (left, right)) in enumerate(zip(survey["times"], survey["frames"])):
        if black is not None and black[0] <= k < black[1]:
            left, right = np.zeros_like(left), np.zeros_like(right)
        yield StereoInput(k, float(t), left, right, f"frame {k}")


def test_survey_tracked_to_a_centimetre_in_the_plate_frame(survey):
    run = run_slam(_inputs(survey), survey["load"](), plate=survey["plate"])
    states = [f[4] for f in run.slam.frames]
    assert states.count(LOST) == 0
    assert run.datum.startswith("coded plate")
    times, poses, _ = run.camera_to_world()
    errors = trajectory_errors(survey["times"], survey["truth"], times, poses)
    assert errors.ate_rmse_m <= 0.01
    assert errors.scale_error <= 0.01  # over 6 s (0.35 m of path); 0.3 % is checked on the 2-minute run
    ri, ei = associate(survey["times"], times)
    unaligned = np.linalg.norm(poses[ei, :3, 3] - survey["truth"][ri, :3, 3], axis=1)
    assert unaligned.max() < 0.02  # the map is in the plate's frame, not merely alignable to it


def test_offline_pass_ties_the_map_to_the_plate_targets(survey):
    """--global: the coded targets decoded on every 3rd keyframe are control points of the global BA;
    the trajectory moves closer to the truth in the plate frame (no alignment) than the live pass's."""
    from oaworkstation.slam.system import SlamParams

    live = run_slam(_inputs(survey), survey["load"](), plate=survey["plate"])
    offline = run_slam(_inputs(survey), survey["load"](), SlamParams(global_adjustment=True), plate=survey["plate"])
    assert offline.slam.global_control >= 30  # sightings of targets on at least a few keyframes

    def unaligned_rms(run):
        times, poses, _ = run.camera_to_world()
        ri, ei = associate(survey["times"], times)
        return float(np.sqrt(np.mean(np.sum((poses[ei, :3, 3] - survey["truth"][ri, :3, 3]) ** 2, axis=1))))

    before, after = unaligned_rms(live), unaligned_rms(offline)
    assert after < 0.8 * before, (before, after)
    times, poses, _ = offline.camera_to_world()
    assert trajectory_errors(survey["times"], survey["truth"], times, poses).ate_rmse_m <= 0.01


def test_blackout_lost_then_relocalised_within_a_second(survey):
    black = (30, 60)  # 2 s of black frames
    run = run_slam(_inputs(survey, black), survey["load"]())
    states = {f[0]: f[4] for f in run.slam.frames}
    assert all(states[k] == LOST for k in range(*black))
    assert all(states[k] == TRACKING for k in range(black[0]))
    back = next(k for k in range(black[1], 90) if states[k] != LOST)
    assert states[back] == RELOCALISED
    assert (back - black[1]) / FPS <= 1.0
    assert all(states[k] in (TRACKING,) for k in range(back + 1, 90))
    assert run.slam.lost_events == 1 and run.slam.relocalisations == 1
    times, poses, _ = run.camera_to_world()
    errors = trajectory_errors(survey["times"], survey["truth"], times, poses)
    assert errors.ate_rmse_m <= 0.02


def test_blackout_while_moving_relocalised_by_the_coded_plate():
    """A 2 s blackout at 40 s, during which the camera moves 0.19 m and drops 5 cm: the keyframe map's
    ORB matches cannot place the first frame back (measured: 30-40 matches, under 30 PnP inliers), the
    coded targets can, in the plate's frame the map already uses."""
    from oaworkstation.sensors.zed.calibration import calibration_from_rig
    from oaworkstation.sim.scenario import plate_survey_scenario
    from oaworkstation.sim.stereo_render import StereoRenderer
    from oaworkstation.slam.calibration import rectifier_from_calibration

    scenario = plate_survey_scenario(seed=0, duration_s=120.0)
    rectifier = rectifier_from_calibration(calibration_from_rig(scenario.rig, "VGA"), "the rig's calibration")
    renderer = StereoRenderer(scenario.world, scenario.rig, "VGA", seed=0)
    times = 38.5 + np.arange(84) / FPS  # 38.5-44 s
    black = (times >= 40.0) & (times < 42.0)
    frames = [renderer.render(scenario.camera_to_world(float(t)), frame_index=k) for k, t in enumerate(times)]
    truth = scenario.camera_to_world_matrices(times)
    _, layout_xyz = scenario.world.coded_target_array()
    plate = {int(t.id): np.asarray(x, float) for t, x in zip(scenario.world.coded_targets, layout_xyz)}

    def inputs():
        for k, (t, (left, right)) in enumerate(zip(times, frames)):
            if black[k]:
                left, right = np.zeros_like(left), np.zeros_like(right)
            yield StereoInput(k, float(t), left, right, f"frame {k}")

    run = run_slam(inputs(), rectifier, plate=plate)
    assert run.datum.startswith("coded plate")
    states = [f[4] for f in run.slam.frames]
    first_back = int(np.flatnonzero(black)[-1]) + 1
    assert all(states[k] == LOST for k in np.flatnonzero(black))
    back = next(k for k in range(first_back, len(times)) if states[k] != LOST)
    assert states[back] == RELOCALISED and (back - first_back) / FPS <= 1.0
    assert all(s == TRACKING for s in states[back + 1:])
    assert run.slam.lost_events == 1 and run.slam.relocalisations == 1 and run.slam.pose_fixes == 1
    t, poses, _ = run.camera_to_world()
    assert trajectory_errors(times, truth, t, poses).ate_rmse_m <= 0.02
    ri, ei = associate(times, t)
    after = times[ri] >= 42.0
    unaligned = np.linalg.norm(poses[ei, :3, 3] - truth[ri, :3, 3], axis=1)
    assert unaligned[after].max() < 0.02, unaligned[after].max()  # back in the plate's frame, no jump

    plain = run_slam(inputs(), rectifier)  # the map alone: lost for good
    assert [f[4] for f in plain.slam.frames][first_back:].count(LOST) == len(times) - first_back


def _lawnmower_segment(t0: float, n: int, seed: int = 0):
    """Frames of the 2-minute pool survey (the lawnmower, whose heading turns face the tank's walls)."""
    from oaworkstation.sensors.zed.calibration import calibration_from_rig
    from oaworkstation.sim.scenario import PoolScenario
    from oaworkstation.sim.stereo_render import StereoRenderer
    from oaworkstation.slam.calibration import rectifier_from_calibration

    scenario = PoolScenario.from_preset("pool-survey", seed=seed, duration_s=120.0)
    rectifier = rectifier_from_calibration(calibration_from_rig(scenario.rig, "VGA"), "the rig's calibration")
    renderer = StereoRenderer(scenario.world, scenario.rig, "VGA", seed=seed)
    first = int(round(t0 * FPS))
    times = (first + np.arange(n)) / FPS
    frames = [renderer.render(scenario.camera_to_world(float(t)), frame_index=first + k) for k, t in enumerate(times)]
    _, layout_xyz = scenario.world.coded_target_array()
    plate = {int(t.id): np.asarray(x, float) for t, x in zip(scenario.world.coded_targets, layout_xyz)}
    inputs = [StereoInput(k, float(t), left, right, f"frame {k}") for k, (t, (left, right)) in enumerate(zip(times, frames))]
    return inputs, rectifier, scenario.camera_to_world_matrices(times), plate


def test_survey_tracked_on_the_tank_while_facing_the_wall():
    """15-21 s of the pool survey: the plate's far edge slides out of view and the camera closes on the east
    wall and the floor before it. Tracking carries on on the tank's own detail; the blank tank of before
    (1 cm floor texels, plain walls) was lost at the second frame. The twin of test_two_minute_pool_survey."""
    inputs, rectifier, truth, _ = _lawnmower_segment(15.0, 90)
    run = run_slam(iter(inputs), rectifier)
    states = [f[4] for f in run.slam.frames]
    assert states.count(LOST) == 0, [k for k, s in enumerate(states) if s == LOST][:5]
    times, poses, _ = run.camera_to_world()
    errors = trajectory_errors(np.array([f.time_s for f in inputs]), truth, times, poses)
    assert errors.ate_rmse_m <= 0.01, errors.ate_rmse_m


def _pool_survey_summaries(tmp_path, seed: int) -> dict[str, dict]:
    """`oaw slam SESSION` (live, and with --global) on the 2-minute lawnmower pool survey at 15 fps."""
    from oaworkstation.settings import Settings
    from oaworkstation.sim.scenario import PoolScenario
    from oaworkstation.slam.system import SlamParams
    from oaworkstation.workflows.simulate_session import _write_session
    from oaworkstation.workflows.slam_session import slam_on_session

    scenario = PoolScenario.from_preset("pool-survey", seed=seed, duration_s=120.0)
    settings = Settings()
    settings.set("sim.stereo_rate_hz", FPS)
    _write_session(tmp_path / "session", scenario, preset=scenario.preset, seed=seed, resolution="VGA",
                   sensors=["stereo"], settings=settings)
    return {name: slam_on_session(tmp_path / "session", tmp_path / name, params=params)
            for name, params in (("live", SlamParams()), ("global", SlamParams(global_adjustment=True)))}


@pytest.mark.slow
@pytest.mark.timeout(900)  # 4-5 min alone on this 2-core host, over 300 s with any other load
@pytest.mark.parametrize("seed", [0, 1])
def test_two_minute_pool_survey(tmp_path, seed):
    """The issue's line on the lawnmower pool survey, whose heading turns face the tank's walls for seconds:
    ATE <= 1 cm and scale error <= 0.3 %, live and with --global. Measured with `oaw simulate` + `oaw slam`
    (the same code), the camera kept 0.4 m from the walls: seed 0 live 3.5 mm / 0.09 %; seed 1 live
    3.6 mm / 0.16 %, global 3.5 mm / 0.15 % (before that margin, 0.13-0.17 m from two walls: seed 0 live
    5.8 mm / 0.24 %, global 5.4 mm / 0.22 %; without control_revisit: live 47 mm / 0.61 %). Never LOST is
    the next test."""
    for name, summary in _pool_survey_summaries(tmp_path, seed).items():
        assert summary["ate_rmse_m"] <= 0.01, (name, summary["ate_rmse_m"])
        assert summary["scale_error"] <= 0.003, (name, summary["scale_error"])


@pytest.mark.slow
@pytest.mark.timeout(900)  # 4-5 min alone on this 2-core host, over 300 s with any other load
def test_two_minute_pool_survey_never_lost(tmp_path):
    """Tracked on every frame, live and with --global (seeds 0 and 1 measured: tracked_fraction 1.0, no lost
    event). It failed while the lawnmower took the camera 0.13-0.17 m from the north and west walls, nearer than
    stereo gives depth (the ZED2's minimum is 0.3 m): trajectory.lawnmower now keeps it 0.4 m away."""
    for name, summary in _pool_survey_summaries(tmp_path, 0).items():
        assert summary["lost_events"] == 0 and summary["tracked_fraction"] == 1.0, (name, summary)


@pytest.mark.slow
@pytest.mark.timeout(900)  # 4-5 min alone on this 2-core host, over 300 s with any other load
def test_two_minute_simulated_session(tmp_path):
    """`oaw slam SESSION` on a whole simulated plate survey at 15 fps (renders 1800 VGA pairs)."""
    import json

    from oaworkstation.settings import Settings
    from oaworkstation.sim.scenario import plate_survey_scenario
    from oaworkstation.workflows.simulate_session import _write_session
    from oaworkstation.workflows.slam_session import slam_on_session

    scenario = plate_survey_scenario(seed=0, duration_s=120.0)
    settings = Settings()
    settings.set("sim.stereo_rate_hz", FPS)
    _write_session(tmp_path / "session", scenario, preset=scenario.preset, seed=0, resolution="VGA",
                   sensors=["stereo"], settings=settings)
    from oaworkstation.slam.system import SlamParams

    # with the offline global BA (--global), before the coded targets were its tie points and its
    # tracks were cut: measured ATE 6.7 mm, scale error 0.27 %; the live pass alone ATE 6.3 mm and scale
    # error 0.31 % on this survey (seed 0), just over 0.3 %
    summary = slam_on_session(tmp_path / "session", tmp_path / "out", params=SlamParams(global_adjustment=True))
    assert summary == json.loads((tmp_path / "out" / "slam.json").read_text())
    assert summary["lost_events"] == 0 and summary["tracked_fraction"] == 1.0
    assert summary["ate_rmse_m"] <= 0.01
    assert summary["scale_error"] <= 0.003


@pytest.mark.slow
@pytest.mark.timeout(900)  # 4-5 min alone on this 2-core host, over 300 s with any other load
def test_return_to_start_the_loop_closure_lowers_the_end_point_error():
    """The 2-minute plate survey back to its start (1800 VGA pairs): the revisits of the start are
    closed and the end lands nearer the truth than with loop detection off. Measured (seed 0, the
    closure's adjustment with the datum's control sightings): end 3.95 -> 2.92 mm from the truth in
    the plate frame (3.71 -> 2.71 mm after alignment), ATE 1.39 -> 1.34 mm (without the control
    sightings the closure worsened the aligned end and the ATE: 3.89 and 2.51 mm);
    the small twin is tests/slam/test_slam_parts.py::test_a_revisit_closes_the_loop_through_the_whole_map_adjustment."""
    from oaworkstation.sensors.zed.calibration import calibration_from_rig
    from oaworkstation.sim.scenario import plate_survey_scenario
    from oaworkstation.sim.stereo_render import StereoRenderer
    from oaworkstation.slam.calibration import rectifier_from_calibration
    from oaworkstation.slam.system import SlamParams

    scenario = plate_survey_scenario(seed=0, duration_s=120.0, return_to_start=True)
    rectifier = rectifier_from_calibration(calibration_from_rig(scenario.rig, "VGA"), "the rig's calibration")
    renderer = StereoRenderer(scenario.world, scenario.rig, "VGA", seed=0)
    times = np.arange(int(120.0 * FPS) + 1) / FPS
    frames = [renderer.render(scenario.camera_to_world(float(t)), frame_index=k) for k, t in enumerate(times)]
    truth = scenario.camera_to_world_matrices(times)
    _, layout_xyz = scenario.world.coded_target_array()
    plate = {int(t.id): np.asarray(x, float) for t, x in zip(scenario.world.coded_targets, layout_xyz)}

    def end_errors(params):
        run = run_slam((StereoInput(k, float(t), left, right, f"frame {k}")
                        for k, (t, (left, right)) in enumerate(zip(times, frames))), rectifier, params, plate=plate)
        t, poses, _ = run.camera_to_world()
        ri, ei = associate(times, t)
        errors = trajectory_errors(times, truth, t, poses)
        return run, float(np.linalg.norm(poses[ei[-1], :3, 3] - truth[ri[-1], :3, 3])), errors

    _, open_end, open_errors = end_errors(SlamParams(loop_min_gap_keyframes=10**6))
    closed, closed_end, closed_errors = end_errors(SlamParams())
    starts = [e for e in closed.slam.loop_events if e["matched_keyframe"] <= 10 and e["corrected"]]
    print(f"return to start: end {open_end * 1e3:.2f} -> {closed_end * 1e3:.2f} mm in the plate frame, "
          f"{open_errors.end_point_error_m * 1e3:.2f} -> {closed_errors.end_point_error_m * 1e3:.2f} mm aligned, "
          f"ATE {open_errors.ate_rmse_m * 1e3:.2f} -> {closed_errors.ate_rmse_m * 1e3:.2f} mm")
    assert starts, closed.slam.loop_events
    assert closed_end < 0.8 * open_end, (open_end, closed_end)
    assert closed_errors.end_point_error_m < open_errors.end_point_error_m
    assert closed_errors.ate_rmse_m <= open_errors.ate_rmse_m
