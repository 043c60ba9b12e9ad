"""The SLAM package's parts: calibration readers, trajectory files, the window BA, the plate datum, sessions."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from oaworkstation.slam.calibration import CalibrationInputError, load_stereo_calibration
from oaworkstation.slam.datum import plate_from_slam_world, plate_pose_from_targets
from oaworkstation.slam.system import Keyframe, SlamParams, StereoSLAM
from oaworkstation.slam.trajectory_io import read_ground_truth, read_tum, write_kitti_poses, write_tum
from oaworkstation.slam.window_ba import (
    BAObservations,
    ControlObservations,
    StereoIntrinsics,
    adjust_stereo_keyframes,
)


def _poses(n, seed=0):
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.3, (n, 3))).as_matrix()
    poses[:, :3, 3] = rng.normal(0, 2, (n, 3))
    return poses


def test_tum_and_kitti_round_trip(tmp_path):
    poses = _poses(7)
    times = np.arange(7) * 0.5 + 100
    write_tum(tmp_path / "a.tum", times, poses)
    t, p = read_tum(tmp_path / "a.tum")
    assert np.allclose(t, times) and np.allclose(p, poses, atol=1e-8)
    write_kitti_poses(tmp_path / "a.txt", poses)
    t2, p2 = read_ground_truth(tmp_path / "a.txt", times)
    assert np.allclose(p2, poses, atol=1e-8) and np.allclose(t2, times)


def test_kitti_calib_labelled_and_bare_agree(shared_data, tmp_path):
    bare = load_stereo_calibration(shared_data / "kitti" / "calib.txt").intrinsics
    rows = (shared_data / "kitti" / "calib.txt").read_text().split("\n")[:2]
    (tmp_path / "calib.txt").write_text(f"P0: {rows[0]}\nP1: {rows[1]}\nP2: {rows[0]}\n")
    labelled = load_stereo_calibration(tmp_path / "calib.txt").intrinsics
    assert labelled == bare
    assert bare.fx == pytest.approx(707.0912) and bare.baseline_m == pytest.approx(0.5372, abs=1e-4)
    (tmp_path / "bad.txt").write_text("1 2 3\n4 5 6\n")
    with pytest.raises(CalibrationInputError, match="bad.txt: line 1: 3 numbers"):
        load_stereo_calibration(tmp_path / "bad.txt")


def test_opencv_folder_and_our_json_rectify_alike(tmp_path):
    from oaworkstation.sensors.zed.calibration import calibration_from_rig
    from oaworkstation.sim.rig import Rig

    cal = calibration_from_rig(Rig(), "VGA")
    cal.save(tmp_path / "cal.json")
    folder = tmp_path / "opencv"
    folder.mkdir()
    fs = cv2.FileStorage(str(folder / "intrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    for key, value in (("M1", cal.left.matrix), ("D1", np.asarray(cal.left.dist_coeffs, float).reshape(1, -1)),
                       ("M2", cal.right.matrix), ("D2", np.asarray(cal.right.dist_coeffs, float).reshape(1, -1))):
        fs.write(key, value)
    fs.release()
    fs = cv2.FileStorage(str(folder / "extrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("R", cal.rotation)
    fs.write("T", cal.translation_m.reshape(3, 1))
    fs.release()
    from_json = load_stereo_calibration(tmp_path / "cal.json")
    from_folder = load_stereo_calibration(folder, (672, 376))
    assert from_json.intrinsics == from_folder.intrinsics
    assert from_json.intrinsics.baseline_m == pytest.approx(np.linalg.norm(cal.translation_m), rel=1e-6)
    (folder / "extrinsics.yml").unlink()
    with pytest.raises(CalibrationInputError, match="extrinsics.yml: missing"):
        load_stereo_calibration(folder, (672, 376))


def test_window_ba_recovers_poses_with_older_keyframes_fixed():
    rng = np.random.default_rng(1)
    intr, points, truth, obs = _stereo_scene(rng, mono_every=3)
    obs.left_px[5, 0] += 40.0  # one gross outlier: the robust loss must shrug it off
    start = {k: p.copy() for k, p in truth.items()}
    for k in range(2, 8):
        start[k][:3, 3] += rng.normal(0, 0.03, 3)
    noisy = {i: x + rng.normal(0, 0.05, 3) for i, x in points.items()}
    result = adjust_stereo_keyframes(intr, start, noisy, obs, fixed={0, 1}, max_iterations=20)
    assert np.allclose(result.world_to_camera[0], truth[0]) and np.allclose(result.world_to_camera[1], truth[1])
    worst = max(np.linalg.norm(result.world_to_camera[k][:3, 3] - truth[k][:3, 3]) for k in truth)
    assert worst < 0.005
    assert result.final_cost < 0.01 * result.initial_cost


def _stereo_scene(rng, n_keyframes=8, n_points=250, noise_px=0.3, mono_every=0):
    """Points seen by keyframes moving along a gentle arc; every ``mono_every``-th point has no
    right-image match (NaN), as unmatched sightings do."""
    intr = StereoIntrinsics(500, 500, 320, 240, 0.12, 640, 480)
    points = {i: np.array([rng.uniform(-2, 2), rng.uniform(-1.5, 1.5), rng.uniform(3, 6)]) for i in range(n_points)}
    truth = {}
    for k in range(n_keyframes):
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_rotvec([0.01 * k, 0.03 * k, 0]).as_matrix()
        pose[:3, 3] = [-0.15 * k, 0.02 * k, 0.05 * k]
        truth[k] = pose
    rows = []
    for k, pose in truth.items():
        for i, x in points.items():
            c = pose[:3, :3] @ x + pose[:3, 3]
            u, v, ur = 500 * c[0] / c[2] + 320, 500 * c[1] / c[2] + 240, 500 * (c[0] - 0.12) / c[2] + 320
            if 0 < u < 640 and 0 < v < 480:
                left = (u + rng.normal(0, noise_px), v + rng.normal(0, noise_px))
                right = np.nan if mono_every and i % mono_every == 0 else ur + rng.normal(0, noise_px)
                rows.append((k, i, *left, right))
    rows = np.array(rows)
    obs = BAObservations(rows[:, 0].astype(int), rows[:, 1].astype(int), rows[:, 2:4].copy(), rows[:, 4].copy())
    return intr, points, truth, obs


def _project(pose, xyz):
    c = xyz @ pose[:3, :3].T + pose[:3, 3]
    return c[:, :2] / c[:, 2:] * 500 + [320, 240]


def test_control_points_tie_the_window_to_the_world():
    """Known points (held constant, their own sigma) fix every keyframe's absolute pose with none held;
    with only the first keyframe held the start's error stays where it was."""
    rng = np.random.default_rng(1)
    intr, points, truth, obs = _stereo_scene(rng)
    targets = np.column_stack([rng.uniform(-1.5, 1.5, 30), rng.uniform(-1, 1, 30), np.full(30, 4.0)])
    rows = [(k, *x, *(_project(truth[k], x[None])[0] + rng.normal(0, 0.1, 2))) for k in (0, 3, 6) for x in targets]
    crow = np.array(rows)
    control = ControlObservations(crow[:, 0].astype(int), crow[:, 1:4], crow[:, 4:6], sigma_px=0.1)
    start = {k: p.copy() for k, p in truth.items()}
    for k in start:
        start[k][:3, 3] += rng.normal(0, 0.03, 3)
    noisy = {i: x + rng.normal(0, 0.05, 3) for i, x in points.items()}
    tied = adjust_stereo_keyframes(intr, start, noisy, obs, fixed=set(), max_iterations=30, control=control)
    held = adjust_stereo_keyframes(intr, start, noisy, obs, fixed={0}, max_iterations=30)
    assert tied.extra["control"] == 90
    tied_err = [np.linalg.norm(tied.world_to_camera[k][:3, 3] - truth[k][:3, 3]) for k in truth]
    held_err = [np.linalg.norm(held.world_to_camera[k][:3, 3] - truth[k][:3, 3]) for k in truth]
    assert max(tied_err) < 0.008, tied_err  # 30 targets on a plane 4 m away: ~5 mm along the view
    assert min(held_err) > 0.02  # the first keyframe's offset carried along: no tie to the world


def _keyframe(kf_id, point_ids):
    n = len(point_ids)
    return Keyframe(kf_id, kf_id, float(kf_id), np.eye(4), np.asarray(point_ids, np.int64), np.zeros((n, 2)),
                    np.full(n, np.nan))


def test_whole_map_adjustment_cuts_long_tracks_and_revisits_join_the_old_piece():
    slam = StereoSLAM(StereoIntrinsics(500, 500, 320, 240, 0.12, 640, 480), SlamParams(global_track_keyframes=4))
    use = [_keyframe(k, [7, 8] if k < 10 else [8]) for k in range(12)]
    use[11].point_ids = np.array([8, 7])  # kf 11 sees point 7 again: a revisit of kf 1
    use[11].left_px, use[11].right_x = np.zeros((2, 2)), np.full(2, np.nan)
    use[11].revisit_of, use[11].revisit_from = 1, 1
    obs = slam._observations(use)
    pieces, original = slam._split_tracks(use, obs, 4)
    piece_of = {(int(k), int(p)): int(q) for k, p, q in zip(obs.keyframe, obs.point, pieces.point)}
    assert [piece_of[(k, 7)] for k in (0, 3)] == [piece_of[(0, 7)]] * 2  # keyframes 0-3: one piece
    assert piece_of[(4, 7)] != piece_of[(3, 7)] and piece_of[(8, 8)] != piece_of[(4, 8)]
    assert piece_of[(11, 7)] == piece_of[(1, 7)]  # the revisit joins the piece of the keyframe it matched
    assert original[piece_of[(11, 7)]] == 7 and original[piece_of[(9, 8)]] == 8
    assert len(set(piece_of.values())) == 3 + 3  # point 7: kf 0-3, 4-7, 8-9; point 8: kf 0-3, 4-7, 8-11


def _drifted_there_and_back(seed, n_kf=24, per_kf=15, noise_px=1.0):
    """A camera 1.1 m along a wall and back, each point tracked over 4 keyframes (1 px noise, a weak
    chain), the starting poses a random walk off the truth; the last keyframe sees the first one's
    points again (0.3 px, left eye only: what a revisit adds)."""
    rng = np.random.default_rng(seed)
    xs = np.r_[np.linspace(0, 1.1, n_kf // 2), np.linspace(1.1, 0, n_kf // 2)]
    truth = [np.eye(4) for _ in xs]
    for pose, x in zip(truth, xs):
        pose[0, 3] = -x
    slam = StereoSLAM(StereoIntrinsics(500, 500, 320, 240, 0.12, 640, 480))

    def see(k, xyz, noise):
        c = xyz + truth[k][:3, 3]
        u, v, ur = 500 * c[0] / c[2] + 320, 500 * c[1] / c[2] + 240, 500 * (c[0] - 0.12) / c[2] + 320
        return (u + rng.normal(0, noise), v + rng.normal(0, noise), ur + rng.normal(0, noise)) \
            if 0 < u < 640 and 0 < v < 480 else None

    sightings: dict[int, list] = {k: [] for k in range(n_kf)}
    first_points, pid = [], 0
    for k in range(n_kf):
        for _ in range(60 if k == 0 else per_kf):
            xyz = np.array([xs[k] + rng.uniform(-1.2, 1.2), rng.uniform(-0.9, 0.9), rng.uniform(2.5, 3.5)])
            slam.points[pid] = xyz + rng.normal(0, 0.01, 3)
            if k == 0:
                first_points.append((pid, xyz))
            for j in range(k, min(k + 4, n_kf)):
                seen = see(j, xyz, noise_px)
                if seen is not None:
                    sightings[j].append((pid, *seen))
            pid += 1
    walk = np.cumsum(rng.normal(0, 0.004, (n_kf, 3)), axis=0)
    walk[0] = 0.0
    for k in range(n_kf):
        rows = np.array(sightings[k])
        start = truth[k].copy()
        start[:3, 3] -= walk[k]
        slam.keyframes.append(Keyframe(k, k, float(k), start, rows[:, 0].astype(np.int64), rows[:, 1:3], rows[:, 3]))
    again = [(p, *see(n_kf - 1, xyz, 0.3)[:2]) for p, xyz in first_points if see(n_kf - 1, xyz, 0.0) is not None]
    return slam, truth, np.array(again)


def test_a_revisit_closes_the_loop_through_the_whole_map_adjustment():
    """The loop closure's mechanism: the revisit's sightings join the first keyframe's pieces of track,
    so the adjustment pulls the end back (unmarked, they would be a piece of their own, left out)."""
    base, truth, again = _drifted_there_and_back(seed=1)
    end = {}
    for mode in ("no revisit", "revisit", "unmarked"):
        slam = StereoSLAM(base.intr)
        slam.keyframes = [Keyframe(kf.id, kf.frame_index, kf.time_s, kf.world_to_camera.copy(), kf.point_ids.copy(),
                                   kf.left_px.copy(), kf.right_x.copy()) for kf in base.keyframes]
        slam.points = dict(base.points)
        last = slam.keyframes[-1]
        if mode != "no revisit":
            if mode == "revisit":
                last.revisit_of, last.revisit_from = 0, last.point_ids.size
            last.point_ids = np.r_[last.point_ids, again[:, 0].astype(np.int64)]
            last.left_px = np.vstack([last.left_px, again[:, 1:3]])
            last.right_x = np.r_[last.right_x, np.full(len(again), np.nan)]
        slam._adjust(slam.keyframes, {0}, 30)
        end[mode] = float(np.linalg.norm(np.linalg.inv(last.world_to_camera)[:3, 3] - np.linalg.inv(truth[-1])[:3, 3]))
    assert end["revisit"] < 0.3 * end["no revisit"], end  # measured 2.9 mm against 44 mm
    assert end["unmarked"] == pytest.approx(end["no revisit"], abs=1e-6)


def test_gauge_frees_the_parts_that_control_points_reach():
    slam = StereoSLAM(StereoIntrinsics(500, 500, 320, 240, 0.12, 640, 480))
    use = [_keyframe(0, [1, 2]), _keyframe(1, [2, 3]), _keyframe(2, [10, 11]), _keyframe(3, [11, 12])]
    use[2].anchored = True  # a restart after a loss: its own part of the map
    obs = slam._observations(use)
    control = ControlObservations(np.full(6, 1), np.zeros((6, 3)), np.zeros((6, 2)))
    assert slam._gauge(use, obs, {0}, None) == {0, 2}
    assert slam._gauge(use, obs, {0}, control) == {2}  # kf 0-1 are tied by kf 1's targets
    control.keyframe[:] = 3
    assert slam._gauge(use, obs, {0}, control) == {0}  # the restart's part is tied, the first part held


def test_plate_datum_from_decoded_targets():
    rng = np.random.default_rng(2)
    k = np.array([[400.0, 0, 336], [0, 400.0, 188], [0, 0, 1]])
    layout_ids = np.arange(1, 61)
    layout_xyz = np.column_stack([np.repeat(np.arange(10), 6) * 0.09, np.tile(np.arange(6), 10) * 0.09, np.zeros(60)])
    plate_to_camera = np.eye(4)
    plate_to_camera[:3, :3] = Rotation.from_euler("xyz", [150, 10, 5], degrees=True).as_matrix()
    plate_to_camera[:3, 3] = [-0.4, 0.1, 1.2]
    cam = layout_xyz @ plate_to_camera[:3, :3].T + plate_to_camera[:3, 3]
    px = cam[:, :2] / cam[:, 2:] * 400 + [336, 188] + rng.normal(0, 0.1, (60, 2))
    seen = rng.permutation(60)[:25]
    datum = plate_pose_from_targets(layout_ids[seen], px[seen], layout_ids, layout_xyz, k)
    assert datum is not None and datum.targets == 25 and datum.rms_px < 0.3
    assert np.allclose(datum.plate_to_camera[:3, 3], plate_to_camera[:3, 3], atol=2e-3)
    world_to_camera = np.eye(4)  # SLAM world = this keyframe's camera
    slam_to_plate = plate_from_slam_world(datum, world_to_camera)
    assert np.allclose(slam_to_plate @ plate_to_camera, np.eye(4), atol=2e-3)
    assert plate_pose_from_targets(layout_ids[seen[:5]], px[seen[:5]], layout_ids, layout_xyz, k) is None


@pytest.fixture(scope="module")
def short_session(tmp_path_factory):
    """A 3 s simulated session at 15 fps: the first 3 s of the 2-minute plate survey."""
    from oaworkstation.settings import Settings
    from oaworkstation.sim.scenario import PoolScenario, plate_survey_scenario
    from oaworkstation.sim.trajectory import Trajectory
    from oaworkstation.workflows.simulate_session import _write_session

    full = plate_survey_scenario(seed=0, duration_s=120.0)
    tr = full.trajectory
    keep = tr.t <= 3.0
    short = Trajectory(t=tr.t[keep], position_world=tr.position_world[keep], rpy=tr.rpy[keep],
                       station=tr.station[keep], name=tr.name)
    scenario = PoolScenario(world=full.world, rig=full.rig, trajectory=short, preset=full.preset)
    settings = Settings()
    settings.set("sim.stereo_rate_hz", 15.0)
    root = tmp_path_factory.mktemp("session") / "s"
    _write_session(root, scenario, preset=scenario.preset, seed=0, resolution="VGA", sensors=["stereo"],
                   settings=settings)
    return root


def test_oaw_slam_on_a_simulated_session(short_session, tmp_path, oaw, capsys):
    out = tmp_path / "out"
    assert oaw("oaworkstation.commands.slam", ["slam", str(short_session), "--out", str(out), "--global"]) == 0
    summary = json.loads((out / "slam.json").read_text())
    from oaworkstation.recording.session import Session

    assert summary["frames"] == len(Session(short_session).stereo()) and summary["lost_events"] == 0
    assert summary["datum"].startswith("coded plate")
    assert summary["ate_rmse_m"] < 0.01  # the session's own ground truth, used without --ground-truth


def test_camera_poses_for_the_calibration(short_session):
    from oaworkstation.recording.session import Session
    from oaworkstation.workflows.slam_session import slam_camera_poses

    poses = slam_camera_poses(short_session)
    reader = Session(short_session).stereo()
    assert sorted(poses) == sorted(int(i) for i in reader.frame_indices)
    ts, truth = Session(short_session).ground_truth_trajectory()
    md = reader.metadata(len(reader) - 1)
    t_true = md["sim"]["t_s"]
    gt = truth[int(np.argmin(np.abs(ts - t_true)))]
    assert np.linalg.norm(poses[int(reader.frame_indices[-1])][:3, 3] - gt[:3, 3]) < 0.02  # in the plate frame


def test_session_errors(tmp_path, oaw, capsys):
    (tmp_path / "empty").mkdir()
    assert oaw("oaworkstation.commands.slam", ["slam", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "empty" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()
