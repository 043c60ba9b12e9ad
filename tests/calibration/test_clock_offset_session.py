"""The sonar-camera clock offset, data side: `oaw simulate --clock-offset`, the moving-segment rows of
a session (interpolated poses, target velocities) and their recovery by `oaw calibrate --clock-offset`.

The offset is (the sonar's host stamp) - (the camera's host stamp) of one instant; the simulator
records the one a calibration should find in ground_truth/clock.json (its --clock-offset plus the
sonar's latency minus the camera's)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from oaworkstation.calibration.observations import ObservationError, ObservationSet
from oaworkstation.cli import main
from oaworkstation.recording.session import Session
from oaworkstation.settings import Settings
from oaworkstation.sim.scenario import PoolScenario
from oaworkstation.workflows.calibrate_session import (
    DERIVATIVES_KEY,
    CameraPoseInterpolator,
    SessionCalibrationOptions,
    chord_velocities,
    session_observations,
    solve_observations,
)
from oaworkstation.workflows.simulate_session import simulate_session


# ------------------------------------------------------------------ the interpolation, against the truth
def _transit_motion(method: str, frame_rate_hz: float = 5.0, latency_s: float = 0.045, offset_s: float = 0.047):
    """Interpolated target coordinates and velocities at the pings of the pool-calibration transits,
    and the truth there: frames stamped latency_s late, pings (15 Hz) stamped latency_s + offset_s late."""
    scenario = PoolScenario.from_preset("pool-calibration", seed=0, duration_s=60.0)
    _, tops = scenario.world.cylinder_array()
    t_frames = np.arange(0.0, scenario.duration, 1.0 / frame_rate_hz)
    interp = CameraPoseInterpolator(t_frames + latency_s, scenario.camera_to_world_matrices(t_frames),
                                    max_gap_s=1.5 / frame_rate_hz, method=method)
    t_pings = np.arange(15, int(scenario.duration * 15) - 15) / 15.0
    t_pings = t_pings[np.array([scenario.trajectory.station_at(t) < 0 for t in t_pings])]
    stamps = t_pings + latency_s + offset_s
    step = 1.0 / frame_rate_hz if method == "linear" else 0.2 / 40
    xyz, velocity = interp.target_motion(tops, stamps, step)

    def truth(t: np.ndarray) -> np.ndarray:
        world_to_camera = np.linalg.inv(scenario.camera_to_world_matrices(t))
        return np.einsum("nij,kj->nki", world_to_camera[:, :3, :3], tops) + world_to_camera[:, None, :3, 3]

    h = 1e-3  # the ground truth's own finite difference (its trajectory is sampled at 100 Hz)
    t_seen = t_pings + offset_s  # the true instant the camera clock calls the ping's stamp
    true_velocity = (truth(t_seen + h) - truth(t_seen - h)) / (2 * h)
    return xyz, velocity, truth(t_seen), true_velocity, truth(t_pings)


@pytest.mark.parametrize("method, max_rel_error, max_position_mm", [("cubic", 0.01, 0.02), ("linear", 0.06, 1.5)])
def test_interpolated_velocities_agree_with_finite_differences_of_the_truth(method, max_rel_error, max_position_mm):
    xyz, velocity, true_xyz, true_velocity, _ = _transit_motion(method)
    speed_rms = np.sqrt(np.mean(np.sum(true_velocity ** 2, axis=-1)))
    assert speed_rms > 0.1  # the transits move the targets through the camera frame
    v_err = np.sqrt(np.mean(np.sum((velocity - true_velocity) ** 2, axis=-1)))
    p_err = np.sqrt(np.mean(np.sum((xyz - true_xyz) ** 2, axis=-1)))
    assert v_err < max_rel_error * speed_rms, (v_err, speed_rms)
    assert p_err * 1000 < max_position_mm, p_err


@pytest.mark.parametrize("offset_s", [0.0, 0.047, -0.08])
def test_interpolated_rows_regress_to_the_offset(offset_s):
    """Camera coordinates at the ping's stamp minus the truth at the ping's instant, regressed on the
    velocity, give back the offset (the model the adjustment fits) within 1 ms; no offset gives 0."""
    xyz, velocity, _, _, at_ping = _transit_motion("cubic", offset_s=offset_s)
    d = xyz - at_ping
    offset = float(np.sum(d * velocity) / np.sum(velocity * velocity))
    assert abs(offset - offset_s) < 0.001, offset


def test_the_interpolation_does_not_bridge_a_gap():
    scenario = PoolScenario.from_preset("pool-calibration", seed=0, duration_s=60.0)
    t = np.r_[np.arange(0, 10, 0.2), np.arange(12, 20, 0.2)]  # no pose between 10 and 12 s
    for method in ("cubic", "linear"):
        interp = CameraPoseInterpolator(t, scenario.camera_to_world_matrices(t), max_gap_s=0.3, method=method)
        assert interp.covers(np.array([5.0, 15.0])).all()
        assert not interp.covers(np.array([11.0, -1.0, 25.0])).any()
        np.testing.assert_allclose(interp.matrices([5.0])[0], scenario.camera_to_world_matrices([5.0])[0], atol=1e-9)
    with pytest.raises(ValueError, match="method"):
        CameraPoseInterpolator(t, scenario.camera_to_world_matrices(t), max_gap_s=0.3, method="nearest")


# ------------------------------------------------------------------ OBS.csv with velocities
def _rows_csv(path: Path, header: str, rows: list[str]) -> Path:
    path.write_text("\n".join([header, *rows]) + "\n")
    return path


def test_obs_csv_velocity_columns_round_trip(tmp_path):
    from oaworkstation.calibration.replica import make_replica

    obs = make_replica(2, 4).observations
    rows = [o if i % 2 else type(o)(**{**o.__dict__, "velocity_xyz_m_s": (0.1 * i, -0.02, 0.003)})
            for i, o in enumerate(obs.observations)]
    path = tmp_path / "OBS.csv"
    ObservationSet(rows, convention=obs.convention).write_csv(path)
    assert path.read_text().splitlines()[0].endswith("vx_m_s,vy_m_s,vz_m_s")
    back = ObservationSet.read_csv(path)
    assert [o.velocity_xyz_m_s for o in back.observations] == [o.velocity_xyz_m_s for o in rows]
    # without any velocity the columns are not written
    ObservationSet(obs.observations, convention=obs.convention).write_csv(path)
    assert "vx_m_s" not in path.read_text()


def test_obs_csv_velocity_columns_refused_when_incomplete(tmp_path):
    head = "frame,target,range_m,azimuth_deg,x_m,y_m,z_m"
    row = "1,1,1.2,3.0,0.1,0.2,1.1"
    with pytest.raises(ObservationError, match=r"vx_m_s, vy_m_s without vz_m_s"):
        ObservationSet.read_csv(_rows_csv(tmp_path / "a.csv", head + ",vx_m_s,vy_m_s", [row + ",0.1,0.2"]),
                                validate=False)
    with pytest.raises(ObservationError, match=r"row 1 \(line 2\): vz_m_s empty"):
        ObservationSet.read_csv(_rows_csv(tmp_path / "b.csv", head + ",vx_m_s,vy_m_s,vz_m_s", [row + ",0.1,0.2,"]),
                                validate=False)
    with pytest.raises(ObservationError, match=r"row 1 \(line 2\): vy_m_s is not a number"):
        ObservationSet.read_csv(_rows_csv(tmp_path / "c.csv", head + ",vx_m_s,vy_m_s,vz_m_s", [row + ",0.1,x,0"]),
                                validate=False)


def test_calibrate_clock_offset_on_obs_csv_without_velocities_is_a_usage_error(tmp_path, capsys, monkeypatch):
    from oaworkstation.calibration.replica import make_replica

    monkeypatch.setenv("OAW_CALIB_DIR", str(tmp_path / "calib"))
    path = tmp_path / "OBS.csv"
    make_replica(2, 4).observations.write_csv(path)
    out = tmp_path / "R"
    assert main(["calibrate", str(path), "--out", str(out), "--clock-offset"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "vx_m_s" in err[0] and str(path) in err[0]
    assert not out.exists()


# ------------------------------------------------------------------ oaw simulate --clock-offset
def test_simulate_clock_offset_shifts_the_sonar_stamps_and_records_the_truth(tmp_path):
    session = tmp_path / "s"
    assert main(["simulate", str(session), "--duration", "2", "--clock-offset", "-0.05", "--quiet",
                 "--sensors", "stereo,sonar"]) == 0
    truth = json.loads((session / "ground_truth" / "clock.json").read_text())
    settings = Settings()
    lat_sonar, lat_stereo = settings["sim.sonar_latency_s"], settings["sim.stereo_latency_s"]
    assert truth["sonar_clock_offset_s"] == -0.05
    assert truth["sonar_minus_camera_offset_s"] == pytest.approx(-0.05 + lat_sonar - lat_stereo, abs=1e-12)
    s = Session(session)
    assert s.manifest["sensors"]["ground_truth"]["files"]["clock"] == "ground_truth/clock.json"
    pings = np.array([s.time_s(rp.stamp.monotonic_ns) for rp in s.sonar_pings()])
    late = pings - np.arange(len(pings)) / settings["sim.sonar_rate_hz"]
    jitter_mean = settings["sim.jitter_s"] * math.sqrt(2 / math.pi)
    assert np.mean(late) == pytest.approx(lat_sonar - 0.05 + jitter_mean, abs=0.002)
    assert np.all(late >= lat_sonar - 0.05 - 1e-6)


@pytest.mark.parametrize("args, message", [(["--clock-offset", "5"], "--clock-offset"),
                                           (["--clock-offset", "0.1", "--sensors", "stereo"], "no sonar")])
def test_simulate_clock_offset_refused(tmp_path, capsys, args, message):
    out = tmp_path / "s"
    assert main(["simulate", str(out), "--duration", "1", "--quiet", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not out.exists()


# ------------------------------------------------------------------ the chord velocity
def test_chord_velocities_from_the_rows_acceleration_and_jerk():
    from oaworkstation.calibration.observations import Observation

    rows = [Observation("ping7", 1, 1.2, 3.0, (0.1, 0.2, 1.1), velocity_xyz_m_s=(0.3, -0.1, 0.05)),
            Observation("ping7", 2, 1.3, -4.0, (0.2, 0.2, 1.2), velocity_xyz_m_s=(0.2, 0.0, 0.0)),
            Observation(12, 1, 1.1, 2.0, (0.1, 0.1, 1.0))]
    derivatives = {"1": {"acceleration_m_s2": [1.0, 2.0, -4.0], "jerk_m_s3": [6.0, 0.0, 60.0]}}
    frames = {"ping7": {"moving": True, DERIVATIVES_KEY: derivatives, "derivatives_convention": "opencv"},
              12: {"station": 0}}
    obs = ObservationSet(rows, frames=frames)
    out = chord_velocities(obs, 0.1)  # v - 0.05 a + 0.01 / 6 j
    np.testing.assert_allclose(out.observations[0].velocity_xyz_m_s, (0.3 - 0.05 + 0.01, -0.1 - 0.1, 0.05 + 0.2 + 0.1))
    assert out.observations[1:] == rows[1:]  # no derivatives recorded; a still row
    # in the photogrammetric convention the recorded (OpenCV) derivatives are turned too
    ph = chord_velocities(obs.to_convention("photogrammetric"), 0.1)
    np.testing.assert_allclose(ph.observations[0].velocity_xyz_m_s, (0.3 - 0.05 + 0.01, 0.1 + 0.1, -0.05 - 0.2 - 0.1))
    assert chord_velocities(ObservationSet(rows[2:]), 0.1).observations == rows[2:]


def test_chord_velocity_from_the_interpolated_derivatives_matches_the_chord():
    """v - d/2 a + d^2/6 j from the interpolator equals the chord (x(t) - x(t - d)) / d it stands for."""
    scenario = PoolScenario.from_preset("pool-calibration", seed=0, duration_s=30.0)
    _, tops = scenario.world.cylinder_array()
    t = np.arange(0.0, scenario.duration, 0.2)
    interp = CameraPoseInterpolator(t, scenario.camera_to_world_matrices(t), max_gap_s=0.3)
    ts = np.arange(3.1, 4.9, 0.05)  # the first transit (stations hold 3 s of every 5 s)
    step, offset = 0.005, 0.08
    _, v = interp.target_motion(tops, ts, step)
    chord = (interp.camera_coordinates(tops, ts) - interp.camera_coordinates(tops, ts - offset)) / offset
    taylor = v - offset / 2 * interp.target_acceleration(tops, ts, step) \
        + offset ** 2 / 6 * interp.target_jerk(tops, ts, step)
    speed = np.abs(chord).max()
    assert speed > 0.1
    assert np.abs(taylor - chord).max() < 0.01 * speed
    assert np.abs(v - chord).max() > 5 * np.abs(taylor - chord).max()


# ------------------------------------------------------------------ recovery on simulated sessions
SESSION_DURATION_S = 30.0  # six stations with 2 s transits between them


def _simulated(root: Path, clock_offset_s: float, *, equal_latencies: bool = False) -> tuple[Path, float]:
    settings = Settings()
    if equal_latencies:  # the sonar's latency the camera's: the offset to find is then exactly --clock-offset
        settings.set("sim.sonar_latency_s", settings["sim.stereo_latency_s"])
    simulate_session(root, preset="pool-calibration", seed=0, duration_s=SESSION_DURATION_S, quiet=True,
                     settings=settings, clock_offset_s=clock_offset_s)
    truth = json.loads((root / "ground_truth" / "clock.json").read_text())
    return root, float(truth["sonar_minus_camera_offset_s"])


OPTIONS = SessionCalibrationOptions.from_settings(Settings(), clock_offset=True)


@pytest.fixture(scope="module")
def offset_session(tmp_path_factory):
    """A 30 s pool-calibration session simulated with --clock-offset 0.08 and the camera's latency for
    the sonar's (so the offset to find is 80 ms), and its observations (about 60 s on two idle cores:
    the simulation, then the station pipeline and ~200 moving pings)."""
    session, effective = _simulated(tmp_path_factory.mktemp("clock") / "s", 0.08, equal_latencies=True)
    return session, effective, session_observations(session, OPTIONS)


def test_moving_rows_carry_velocities_and_interpolated_poses(offset_session):
    session, effective, obs = offset_session
    moving = [o for o in obs.observations if o.velocity_xyz_m_s is not None]
    still = [o for o in obs.observations if o.velocity_xyz_m_s is None]
    assert len(moving) > 3 * len(still) > 0
    assert all(str(o.frame).startswith("ping") and obs.frames[o.frame]["moving"] for o in moving)
    speeds = np.linalg.norm([o.velocity_xyz_m_s for o in moving], axis=1)
    assert np.percentile(speeds, 90) > 0.1
    assert all(o.time_s is not None for o in obs.observations)
    assert all(str(o.target) in obs.frames[o.frame][DERIVATIVES_KEY] for o in moving)


def test_simulated_80_ms_offset_is_recovered_within_5_ms(offset_session):
    session, effective, obs = offset_session
    result = solve_observations(obs, OPTIONS)
    offset, std = result.clock_offset_s, result.clock_offset_std_s
    assert effective == pytest.approx(0.08, abs=1e-12)
    assert abs(offset - effective) < 0.005, (offset, effective, std)
    assert abs(offset - effective) < 3 * std, (offset, effective, std)
    assert result.to_json()["clock_offset"]["moving_observations"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("clock_offset_s, equal_latencies", [(0.0, True), (-0.08, False)])
def test_other_offsets_are_found_within_3_sigma(tmp_path, clock_offset_s, equal_latencies):
    """No offset and the same latency for both (the estimate is 0 within 3 sigma), and -80 ms with
    the default latencies (-113 ms to find); another 30 s session each, about a minute (the
    regression twins above run in the default suite)."""
    session, effective = _simulated(tmp_path / "s", clock_offset_s, equal_latencies=equal_latencies)
    if equal_latencies:
        assert effective == clock_offset_s
    result = solve_observations(session_observations(session, OPTIONS), OPTIONS)
    error = result.clock_offset_s - effective
    assert abs(error) < 3 * result.clock_offset_std_s and abs(error) < 0.005, (error, result.clock_offset_std_s)
