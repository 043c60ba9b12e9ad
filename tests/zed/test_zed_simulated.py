"""The simulated ZED2: record_simulated sessions (files, calibration, metadata), playback, live twin,
rectification of rendered images, and the 60 s "done when" session (slow) with its small twin."""

from __future__ import annotations

import time

import numpy as np
import pytest

from oaworkstation.live.cameras import open_camera
from oaworkstation.recording.session import Session, SessionWriter
from oaworkstation.recording.stereo_session import StereoSessionReader
from oaworkstation.sensors.zed.calibration import load_calibration
from oaworkstation.sensors.zed.simulated import SimulatedStereoCamera
from oaworkstation.sim.clock import SensorClock
from oaworkstation.sim.scenario import PoolScenario
from oaworkstation.sim.trajectory import GRAVITY_WORLD
from oaworkstation.timebase import SessionEpoch
from oaworkstation.workflows.simulate_stereo import record_simulated

EPOCH = SessionEpoch(10_000_000_000, 1_765_600_000_000_000_000)


def _simulate(root, duration=3.0, rate=5.0, seed=3, **kw):
    scenario = PoolScenario.from_preset("pool-calibration", seed=seed, duration_s=duration)
    session = SessionWriter(root, source="simulated", epoch=EPOCH)
    clock = SensorClock(EPOCH, latency_s=0.045, jitter_s=0.003, seed=11)
    result = record_simulated(scenario, session, rate_hz=rate, clock=clock, seed=seed, resolution="VGA", **kw)
    session.finish()
    return scenario, result


def _check_session(root, scenario, rate, seed=3) -> int:
    """Every frame: files, index stamps = clock.stamp(t_k), metadata complete and exact."""
    n = int(np.ceil(scenario.duration * rate - 1e-9))
    clock = SensorClock(EPOCH, latency_s=0.045, jitter_s=0.003, seed=11)
    expected = [clock.stamp(k / rate) for k in range(n)]
    reader = Session(root).stereo()
    assert len(reader) == n and reader.frame_indices.tolist() == list(range(n))
    assert [e.stamp for e in reader.entries] == expected
    count = 0
    for k, frame in enumerate(reader):
        md = frame.metadata
        assert frame.index == k and md["frame_index"] == k and frame.stamp == expected[k]
        assert md["timestamp_ns"] == {"monotonic": expected[k].monotonic_ns, "wall": expected[k].wall_ns}
        assert md["sim"]["t_s"] == pytest.approx(k / rate)
        np.testing.assert_allclose(md["sdk_pose"]["camera_to_world"], scenario.camera_to_world(k / rate).matrix,
                                   atol=1e-12)
        imu = md["imu"]
        assert len(imu["orientation_xyzw"]) == 4 and len(imu["linear_acceleration_mps2"]) == 3
        f_true = scenario.trajectory.acceleration_world([k / rate])[0] - GRAVITY_WORLD  # specific force
        # the vector in the IMU (camera) frame, f = R_camera_to_world^T f_world: a wrong frame, a
        # transposed rotation or a flipped sign is off by ~g in some component. Tolerance: bias
        # (0.02 m/s^2 std, 4 sigma) + white noise (0.03 m/s^2 std, 4 sigma) per component
        f_camera = scenario.camera_to_world(k / rate).rotation.T @ f_true
        np.testing.assert_allclose(imu["linear_acceleration_mps2"], f_camera, atol=0.2)
        # the orientation is camera-to-world: it maps the measured specific force back to f_world
        from scipy.spatial.transform import Rotation

        camera_to_world = Rotation.from_quat(imu["orientation_xyzw"]).as_matrix()
        np.testing.assert_allclose(camera_to_world @ np.asarray(imu["linear_acceleration_mps2"]), f_true, atol=0.2)
        assert set(md["temperatures_c"]) == {"imu", "left", "right"}
        assert md["camera"]["serial_number"] == scenario.rig.serial_number and md["camera"]["resolution"] == "VGA"
        assert md["exposure"]["exposure_time_s"] > 0
        assert frame.left.shape == (376, 672, 3) and frame.left.std() > 5  # a real picture, not blank
        count += 1
    assert not reader.skipped
    return count


def test_record_simulated_files_and_metadata(tmp_path):
    scenario, result = _simulate(tmp_path, duration=3.0, rate=5.0)
    assert result["frames"] == 15 and result["written"] == 15
    assert _check_session(tmp_path, scenario, 5.0) == 15
    session = Session(tmp_path)
    info = session.sensors["stereo"]
    assert info["kind"] == "stereo" and info["rate_hz"] == 5.0
    assert {k: info["files"][k] for k in ("index", "left", "right", "calibration")} == {
        "index": "stereo/index.csv", "left": "stereo/left", "right": "stereo/right",
        "calibration": "stereo/calibration.json"}
    cal = StereoSessionReader(tmp_path).calibration()
    uw_left, _ = scenario.rig.underwater_intrinsics("VGA")
    assert cal.left == uw_left and cal.provenance["source"] == "simulated ground truth"
    np.testing.assert_allclose(cal.rotation, scenario.rig.stereo_rotation)
    np.testing.assert_allclose(cal.translation_m, scenario.rig.stereo_translation_m)
    factory = load_calibration(tmp_path / "stereo" / "SN28145137.conf", "VGA")
    assert factory.left == scenario.rig.factory_intrinsics("VGA")[0]
    np.testing.assert_allclose(factory.translation_m, scenario.rig.stereo_translation_m, atol=1e-12)


def test_process_and_in_process_rendering_agree(tmp_path):
    _simulate(tmp_path / "a", duration=1.2, rate=5.0, parallel=False)
    _, res = _simulate(tmp_path / "b", duration=1.2, rate=5.0, parallel=True, workers=2)
    assert res["render"] == "2 processes"
    a, b = StereoSessionReader(tmp_path / "a"), StereoSessionReader(tmp_path / "b")
    for fa, fb in zip(a, b):
        assert np.array_equal(fa.left, fb.left) and np.array_equal(fa.right, fb.right)
        assert fa.metadata == fb.metadata


def test_playback_of_a_simulated_session(tmp_path):
    scenario, _ = _simulate(tmp_path, duration=2.0, rate=5.0)
    cam = open_camera("playback", session=tmp_path, speed=None)
    assert cam.resolution == "VGA" and cam.fps == 5.0 and cam.calibration().left.fx > 300
    reader = StereoSessionReader(tmp_path)
    with cam:
        for k in range(len(reader)):
            f = cam.grab(1.0)
            assert f.metadata == reader.metadata(k) and f.stamp == reader.entries[k].stamp


def test_rendered_pair_rectifies_onto_rows(tmp_path):
    """Image-level check: ORB matches of a rendered pair, rectified with the session's
    calibration.json, share a row (median |dy| < 0.5 px)."""
    import cv2

    scenario = PoolScenario.from_preset("pool-calibration", seed=2, duration_s=20)
    cam = SimulatedStereoCamera(scenario, "VGA", 15, seed=2, realtime=False, noise=False)
    cal = cam.calibration()
    maps = cal.rectification_maps()
    orb = cv2.ORB_create(1500)
    dys = []
    with cam:
        for _ in range(3):
            f = cam.grab(1.0)
            rl, rr = maps.rectify(f.left, f.right)
            kl, dl = orb.detectAndCompute(cv2.cvtColor(rl, cv2.COLOR_BGR2GRAY), None)
            kr, dr = orb.detectAndCompute(cv2.cvtColor(rr, cv2.COLOR_BGR2GRAY), None)
            matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(dl, dr)
            pl = np.array([kl[m.queryIdx].pt for m in matches])
            pr = np.array([kr[m.trainIdx].pt for m in matches])
            dx = pl[:, 0] - pr[:, 0]
            good = (dx > 0) & (dx < 150) & (np.abs(pl[:, 1] - pr[:, 1]) < 8)  # drop gross mismatches
            dys.append(pl[good, 1] - pr[good, 1])
    dy = np.concatenate(dys)
    assert len(dy) > 100
    assert abs(np.median(dy)) < 0.5 and np.median(np.abs(dy)) < 0.5


def test_live_twin_paced_on_live_time():
    scenario = PoolScenario.from_preset("pool-calibration", seed=0, duration_s=30)
    cam = open_camera("sim", scenario=scenario, resolution="VGA", fps=10, latency_s=0.02, jitter_s=0.0)
    with cam:
        frames = [cam.grab(2.0) for _ in range(4)]
    assert all(f is not None for f in frames)
    ts = [f.metadata["sim"]["t_s"] for f in frames]
    walls = np.array([f.stamp.wall_ns for f in frames]) * 1e-9
    # frames on the 10 Hz wall-clock grid, t = wall time modulo the duration, stamp = tick + latency:
    # every stamp minus the latency sits on a multiple of 0.1 s (jitter is 0), and consecutive frames
    # are whole ticks apart; a tick skipped on a loaded machine is allowed, but each one must be
    # a tick the camera reports as missed (not a frame off the grid)
    grid = (walls - 0.02) * 10.0
    np.testing.assert_allclose(grid, np.round(grid), atol=0.01)
    steps = np.round(np.diff(walls) / 0.1).astype(int)
    assert np.all(steps >= 1), steps
    assert int(np.sum(steps - 1)) <= cam.missed_ticks, (steps, cam.missed_ticks)
    for f, t in zip(frames, ts):
        assert t == pytest.approx(scenario.live_time(f.stamp.wall_ns * 1e-9 - 0.02), abs=1e-3)
        np.testing.assert_allclose(f.metadata["sdk_pose"]["camera_to_world"], scenario.camera_to_world(t).matrix)
        assert abs(f.stamp.wall_ns * 1e-9 - time.time()) < 5
    assert cam.info()["backend"] == "sim" and cam.calibration().baseline_m == pytest.approx(0.12, abs=1e-3)


def test_record_simulated_bad_input(tmp_path):
    scenario = PoolScenario.from_preset("pool-calibration", seed=0, duration_s=1)
    session = SessionWriter(tmp_path, source="simulated", epoch=EPOCH)
    with pytest.raises(ValueError, match="rate_hz"):
        record_simulated(scenario, session, rate_hz=0, clock=SensorClock(EPOCH), seed=0)
    with pytest.raises(ValueError, match="unknown ZED2 resolution"):
        record_simulated(scenario, session, rate_hz=5, clock=SensorClock(EPOCH), seed=0, resolution="4K")


def test_short_session_records_and_plays_back(tmp_path):
    """Small-scale twin of the 60 s check below (10 s at 5 fps)."""
    scenario, result = _simulate(tmp_path, duration=10.0, rate=5.0)
    assert _check_session(tmp_path, scenario, 5.0) == 50


@pytest.mark.slow
def test_60s_session_records_and_plays_back(tmp_path):
    """A simulated 60 s session records and plays back with every
    frame's metadata intact."""
    scenario, result = _simulate(tmp_path, duration=60.0, rate=5.0)
    assert result["frames"] == 300 and _check_session(tmp_path, scenario, 5.0) == 300
    cam = open_camera("playback", session=tmp_path, speed=None)
    reader = StereoSessionReader(tmp_path)
    with cam:
        for k in range(300):
            assert cam.grab(1.0).metadata == reader.metadata(k)
