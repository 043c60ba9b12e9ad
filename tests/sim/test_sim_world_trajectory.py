"""The pool world, rig, trajectories, IMU and clocks: the one ground truth of every twin."""

import json

import numpy as np
import pytest

from oaworkstation.geometry.camera import project
from oaworkstation.geometry.rotations import matrix_to_opk
from oaworkstation.geometry.sonar import sonar_to_polar
from oaworkstation.sim.clock import SensorClock
from oaworkstation.sim.imu import ImuModel
from oaworkstation.sim.rig import Rig, paper_sonar_to_camera_opencv
from oaworkstation.sim.scenario import PoolScenario
from oaworkstation.sim.trajectory import (
    body_rotation_world,
    cylinders_visible,
    euler_from_body_rotation,
    read_camera_csv,
)
from oaworkstation.sim.world import make_pool_world
from oaworkstation.timebase import SessionEpoch


def test_world_is_the_papers_pool():
    w = make_pool_world()
    assert w.tank_size_m == (4.0, 2.0, 1.2) and w.plate_size_m == (2.2, 1.5)
    ids, xyz = w.coded_target_array()
    assert len(ids) == 360 and len(set(ids.tolist())) == 360
    assert np.all(xyz[:, :2] > 0) and np.all(xyz[:, 0] < 2.2) and np.all(xyz[:, 1] < 1.5)
    assert len(w.cylinders) == 5
    for c in w.cylinders:
        assert c.diameter_m == pytest.approx(0.09) and c.height_m == pytest.approx(0.02)
        # no cylinder hides a coded target
        d = np.linalg.norm(xyz[:, :2] - c.top_center_world[:2], axis=1)
        assert d.min() > c.radius_m + w.coded_targets[0].disk_radius_m
    with pytest.raises(ValueError, match="not on the plate"):
        make_pool_world(cylinder_xy=[(3.0, 0.5)])


def test_default_rig_is_table4_in_opencv():
    s2c = paper_sonar_to_camera_opencv()
    omega, phi, kappa = matrix_to_opk(s2c.rotation, degrees=True)
    assert omega == pytest.approx(90.30, abs=1e-9)
    assert phi == pytest.approx(0.01, abs=1e-9) and kappa == pytest.approx(-0.02, abs=1e-9)
    np.testing.assert_allclose(s2c.translation, [0.043, -0.164, -0.307])
    rig = Rig()
    left, right = rig.underwater_intrinsics("VGA")
    fl, _ = rig.factory_intrinsics("VGA")
    assert left.fx / fl.fx == pytest.approx(1.333)
    assert (left.width, left.height) == (672, 376)
    assert np.linalg.norm(rig.stereo_translation_m) == pytest.approx(0.120, abs=1e-3)
    # the camera looks forward and down, tilted by the rig
    cam_z_in_body = rig.camera_to_body.rotation[:, 2]
    assert np.degrees(np.arcsin(cam_z_in_body[2])) == pytest.approx(rig.tilt_down_deg)


def test_euler_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        r, p, y = rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-3, 3)
        back = euler_from_body_rotation(body_rotation_world(r, p, y)[0])
        assert back == pytest.approx((r, p, y), abs=1e-9)
    # yaw 0 = facing North = world +y; yaw 90 deg = East = +x
    np.testing.assert_allclose(body_rotation_world(0, 0, 0)[0][:, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(body_rotation_world(0, 0, np.pi / 2)[0][:, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(body_rotation_world(0, 0, 0)[0][:, 2], [0, 0, -1], atol=1e-12)  # z down


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_calibration_stations_see_all_cylinders_in_both_sensors(seed):
    sc = PoolScenario.from_preset("pool-calibration", seed=seed, duration_s=60)
    stations = sc.trajectory.station_intervals()
    assert len(stations) >= 6
    _, tops = sc.world.cylinder_array()
    left, right = sc.rig.underwater_intrinsics("VGA")
    heights, headings, pitches, dists = [], [], [], []
    for _, a, b in stations:
        t = (a + b) / 2
        assert sc.is_still(t)
        assert cylinders_visible(sc.world, sc.rig, sc.body_to_world(t))
        c2w = sc.camera_to_world(t)
        px = project(c2w.inverse().apply(tops), left)
        assert np.all((px > 0) & (px < [left.width, left.height]))
        rng, az, el = sonar_to_polar(sc.sonar_to_world(t).inverse().apply(tops))
        assert np.all(rng < 2.0) and np.all(np.abs(np.degrees(el)) < 10)
        heights.append(c2w.translation[2])
        headings.append(sc.attitude_rpy(t)[2])
        pitches.append(sc.attitude_rpy(t)[1])
        dists.append(np.linalg.norm(c2w.translation[:2] - tops[:, :2].mean(0)))
        # still: no motion within the station
        np.testing.assert_allclose(sc.camera_to_world(a + 0.1).matrix, sc.camera_to_world(b - 0.1).matrix)
    # varied in distance, heading, height and tilt
    assert np.ptp(heights) > 0.15 and np.ptp(dists) > 0.2
    assert np.ptp(np.unwrap(headings)) > np.radians(45) and np.ptp(pitches) > np.radians(4)


def test_presets_are_reproducible_and_seeded():
    a = PoolScenario.from_preset("pool-survey", seed=3)
    b = PoolScenario.from_preset("pool-survey", seed=3)
    c = PoolScenario.from_preset("pool-survey", seed=4)
    np.testing.assert_array_equal(a.camera_to_world_matrices([1.0, 20.0]), b.camera_to_world_matrices([1.0, 20.0]))
    assert not np.allclose(a.camera_to_world_matrices([20.0]), c.camera_to_world_matrices([20.0]))
    ap = PoolScenario.from_preset("approach", seed=0)
    t0, t1 = 0.5, ap.duration - 0.5
    top = ap.world.cylinder(1).top_center_world
    d0 = np.linalg.norm(ap.camera_to_world(t0).translation - top)
    d1 = np.linalg.norm(ap.camera_to_world(t1).translation - top)
    assert d1 < d0 - 0.8
    with pytest.raises(ValueError, match="unknown preset"):
        PoolScenario.from_preset("ocean")


def test_survey_stays_in_the_tank_and_under_water():
    sc = PoolScenario.from_preset("pool-survey", seed=0)
    ts = np.linspace(0, sc.duration, 400)
    m = sc.camera_to_world_matrices(ts)
    xy = m[:, :2, 3]
    assert np.all(xy > sc.world.tank_min_xy) and np.all(xy < sc.world.tank_max_xy)
    assert np.all(m[:, 2, 3] > 0.2) and np.all(m[:, 2, 3] < 1.2)
    assert all(0 < sc.depth_m(t) < 1.2 for t in ts[::20])


def test_imu_at_rest_reads_gravity_and_no_rotation():
    sc = PoolScenario.from_preset("pool-calibration", seed=0)
    _, a, b = sc.trajectory.station_intervals()[1]
    imu = ImuModel(sc.trajectory, seed=1)
    s = imu.sample(np.arange(a + 0.5, b - 0.5, 1 / 400))
    f = s.linear_acceleration.mean(axis=0)
    roll, pitch, _ = sc.attitude_rpy((a + b) / 2)
    # FRD accelerometer at rest measures -g along body z, tilted by roll and pitch
    expected = 9.80665 * np.array([np.sin(pitch), -np.sin(roll) * np.cos(pitch), -np.cos(roll) * np.cos(pitch)])
    np.testing.assert_allclose(f, expected, atol=0.08)
    assert np.linalg.norm(s.angular_velocity.mean(axis=0)) < 0.01
    assert s.linear_acceleration.std(axis=0).max() > 0.01  # noise present


def test_imu_gyro_follows_a_turn():
    sc = PoolScenario.from_preset("pool-survey", seed=0)
    ts = np.arange(5.0, 25.0, 1 / 400)
    imu = ImuModel(sc.trajectory, gyro_noise_std=0.0, gyro_bias_std=0.0, seed=0)
    s = imu.sample(ts)
    yaw = np.unwrap([sc.attitude_rpy(t)[2] for t in ts])
    roll = np.array([sc.attitude_rpy(t)[0] for t in ts])
    # with small roll/pitch the FRD z rate approximates the yaw rate
    dyaw = np.gradient(yaw, ts)
    mask = np.abs(roll) < 0.05
    assert np.corrcoef(s.angular_velocity[mask, 2], dyaw[mask])[0, 1] > 0.9


def test_sensor_clocks_model_latency_and_jitter():
    epoch = SessionEpoch(monotonic_ns=10_000_000_000, wall_ns=1_700_000_000_000_000_000)
    clock = SensorClock(epoch, latency_s=0.05, jitter_s=0.002, seed=0)
    stamps = [clock.stamp(t) for t in np.arange(0, 10, 0.1)]
    delays = np.array([(s.monotonic_ns - epoch.monotonic_ns) / 1e9 - t for s, t in zip(stamps, np.arange(0, 10, 0.1))])
    assert delays.min() >= 0.05 - 1e-9 and 0.0505 < delays.mean() < 0.055
    assert all(s.wall_ns - s.monotonic_ns == epoch.wall_ns - epoch.monotonic_ns for s in stamps)


def test_ground_truth_files(tmp_path):
    sc = PoolScenario.from_preset("pool-calibration", seed=2, duration_s=30)
    sc.write_ground_truth(tmp_path)
    world = json.loads((tmp_path / "ground_truth" / "world.json").read_text())
    assert len(world["coded_targets"]) == 360 and len(world["cylinders"]) == 5
    m = np.array(world["sonar_to_camera"]["matrix"])
    np.testing.assert_allclose(m, sc.rig.sonar_to_camera.matrix)
    assert world["sonar_to_camera"]["omega_deg"] == pytest.approx(90.3)
    ts, c2w = read_camera_csv(tmp_path / "ground_truth" / "trajectory.csv")
    assert ts[0] == 0 and ts[-1] == pytest.approx(30, abs=0.011)
    i = int(np.searchsorted(ts, 12.34))
    np.testing.assert_allclose(c2w[i], sc.camera_to_world(ts[i]).matrix, atol=1e-8)
