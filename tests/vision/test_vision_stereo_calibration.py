"""Underwater stereo calibration: maths on projected corners, the CLI on warped board images."""

import json

import cv2
import numpy as np
import pytest

from oaworkstation.cli import main
from oaworkstation.geometry.camera import CameraIntrinsics, project
from oaworkstation.geometry.rotations import opk_to_matrix
from oaworkstation.geometry.stereo import StereoCalibration
from oaworkstation.sim.rig import Rig
from oaworkstation.vision.stereo_calibration import (
    BoardSpec,
    CalibrationInputError,
    View,
    calibrate_stereo,
    select_views,
)


def _board_poses(rng, n, obj, inside):
    out = []
    while len(out) < n:
        rot = opk_to_matrix(*np.radians(rng.uniform(-35, 35, 3)))
        centre = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(0.5, 1.2)])
        pts = (obj - obj.mean(0)) @ rot.T + centre
        if inside(pts):
            out.append(pts)
    return out


def _synthetic_views(rig, n=40, noise_px=0.1, seed=0):
    left, right = rig.underwater_intrinsics("VGA")
    board = BoardSpec.parse("chessboard:9x6", 0.04)
    obj = board.object_points()
    rng = np.random.default_rng(seed)

    def proj(pts):
        return project(pts, left), project(rig.right_from_left.apply(pts), right)

    def inside(pts):
        pl, pr = proj(pts)
        both = np.vstack([pl, pr])
        return bool(np.all(np.isfinite(both)) and both.min() > 2 and both[:, 0].max() < 669 and both[:, 1].max() < 373)

    views = []
    for k, pts in enumerate(_board_poses(rng, n, obj, inside)):
        pl, pr = proj(pts)
        views.append(View(f"{k:03d}", np.arange(len(obj)), pl + rng.normal(0, noise_px, pl.shape),
                          pr + rng.normal(0, noise_px, pr.shape)))
    return board, views


def test_recovers_flat_port_model_from_factory_start():
    rig = Rig()
    true_l, true_r = rig.underwater_intrinsics("VGA")
    fl, fr = rig.factory_intrinsics("VGA")
    board, views = _synthetic_views(rig)
    init = StereoCalibration(fl, fr, np.eye(3), np.array([-0.12, 0.0, 0.0]))
    cal = calibrate_stereo(views, board, (672, 376), initial=init, max_views=25)
    assert len(cal.frames_used) == 25 and len(cal.per_frame) == 25
    for est, true in ((cal.left, true_l), (cal.right, true_r)):
        assert est.fx == pytest.approx(true.fx, rel=0.005) and est.fy == pytest.approx(true.fy, rel=0.005)
        assert abs(est.cx - true.cx) < 1.5 and abs(est.cy - true.cy) < 1.5
    assert abs(cal.baseline_m - 0.12) < 0.001
    assert np.allclose(cal.translation_m, rig.stereo_translation_m, atol=0.001)
    assert 0.1 < cal.rms_stereo < 0.2 and 0.1 < cal.rms_left < 0.2
    d = cal.to_dict()
    assert d["resolution"] == "VGA" and d["image_size"] == [672, 376]
    assert set(d["left"]) == {"fx", "fy", "cx", "cy", "distortion"}
    back = StereoCalibration.from_dict(json.loads(json.dumps(d)))
    assert back.left == cal.left and np.allclose(back.rotation, cal.rotation)
    assert back.rms["rms_stereo"] == pytest.approx(cal.rms_stereo)


def test_gross_view_is_rejected_and_selection_spreads():
    rig = Rig()
    board, views = _synthetic_views(rig, n=20, seed=3)
    bad = views[5]
    views[5] = View(bad.name, bad.ids, bad.left_px + np.random.default_rng(1).normal(0, 4, bad.left_px.shape),
                    bad.right_px)
    cal = calibrate_stereo(views, board, (672, 376))
    assert bad.name not in cal.frames_used
    assert any(s.startswith(bad.name + ": rejected") for s in cal.frames_skipped)
    chosen = select_views(views, board, (672, 376), max_views=6)
    centres = np.array([v.left_px.mean(axis=0) for v in chosen])
    assert np.ptp(centres[:, 0]) > 150  # spread across the image, not clustered
    with pytest.raises(CalibrationInputError, match="at least 3"):
        calibrate_stereo(views[:2], board, (672, 376))


@pytest.mark.parametrize("text, msg", [("grid:9x6", "chessboard"), ("chessboard:9", "two integers"),
                                       ("chessboard:1x6", "at least"), ("charuco:2x2", "at least")])
def test_bad_board_text(text, msg):
    with pytest.raises(CalibrationInputError, match=msg):
        BoardSpec.parse(text, 0.03)


def _warp_board_images(tmp_path, n=12):
    """Pinhole views of a printed chessboard, made by homography warps (no distortion)."""
    board = BoardSpec.parse("chessboard:7x5", 0.03)
    sq = 40  # px per square in the texture
    tex = np.full(((5 + 3) * sq, (7 + 3) * sq), 255, np.uint8)
    for j in range(6):
        for i in range(8):
            if (i + j) % 2 == 0:
                tex[sq // 2 + j * sq: sq // 2 + (j + 1) * sq, sq // 2 + i * sq: sq // 2 + (i + 1) * sq] = 0
    # texture px -> board metres: corner (0,0) of the inner grid is at texture (sq/2 + sq, sq/2 + sq)
    k = CameraIntrinsics(350.0, 350.0, 335.5, 187.5, 672, 376)
    rot_lr, t_lr = opk_to_matrix(0.001, -0.002, 0.0), np.array([-0.12, 0.0, 0.0])
    rng = np.random.default_rng(2)
    (tmp_path / "L").mkdir()
    (tmp_path / "R").mkdir()
    made = 0
    while made < n:
        rot = opk_to_matrix(*np.radians(rng.uniform(-30, 30, 3)))
        centre = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.05, 0.05), rng.uniform(0.45, 0.7)])
        s = 0.03 / sq
        tex_corners = np.array([[0, 0], [tex.shape[1], 0], [tex.shape[1], tex.shape[0]], [0, tex.shape[0]]], float)
        board_m = (tex_corners - 1.5 * sq) * s
        pts = np.c_[board_m, np.zeros(4)]
        pts = (pts - np.array([0.09, 0.06, 0])) @ rot.T + centre
        imgs = []
        for cam_pts in (pts, pts @ rot_lr.T + t_lr):
            px = project(cam_pts, k)
            h = cv2.getPerspectiveTransform(tex_corners.astype(np.float32), px.astype(np.float32))
            img = cv2.warpPerspective(tex, h, (672, 376), flags=cv2.INTER_AREA, borderValue=128)
            imgs.append(img)
        cv2.imwrite(str(tmp_path / "L" / f"{made:03d}.png"), imgs[0])
        cv2.imwrite(str(tmp_path / "R" / f"{made:03d}.png"), imgs[1])
        made += 1
    return board, k


def test_cli_calibrate_writes_the_zed_info_format(tmp_path):
    _, k = _warp_board_images(tmp_path, n=12)
    out = tmp_path / "out"
    rc = main(["stereo", "calibrate", "--left", str(tmp_path / "L" / "*.png"), "--right",
               str(tmp_path / "R" / "*.png"), "--board", "chessboard:7x5", "--square-size", "0.03",
               "--out", str(out), "--fix-k3"])
    assert rc == 0
    d = json.loads((out / "stereo_calibration.json").read_text())
    for key in ("resolution", "image_size", "left", "right", "rotation", "translation_m",
                "rms_left", "rms_right", "rms_stereo", "per_frame"):
        assert key in d
    assert d["left"]["fx"] == pytest.approx(350.0, rel=0.01)
    assert abs(np.linalg.norm(d["translation_m"]) - 0.12) < 0.003
    assert d["rms_stereo"] < 0.5 and len(d["per_frame"]) >= 10


def test_cli_bad_input_exit_2_nothing_written(tmp_path, capsys):
    out = tmp_path / "out"
    base = ["stereo", "calibrate", "--board", "chessboard:7x5", "--square-size", "0.03", "--out", str(out)]
    assert main(base + ["--left", str(tmp_path / "none*.png"), "--right", str(tmp_path / "x*.png")]) == 2
    assert "no image files" in capsys.readouterr().err
    (tmp_path / "a.png").write_bytes(b"not an image")
    assert main(base + ["--left", str(tmp_path / "a.png"), "--right", str(tmp_path / "a.png")]) == 2
    assert "cannot be read" in capsys.readouterr().err
    assert main(["stereo", "calibrate", "--board", "grid:3x3", "--square-size", "0.03", "--left", "x",
                 "--right", "y", "--out", str(out)]) == 2
    assert not out.exists()


@pytest.fixture(scope="module")
def rendered_board_views():
    """A chessboard floating in the simulated pool, rendered with the true flat-port optics."""
    from oaworkstation.geometry.transforms import Transform
    from oaworkstation.sim.scenario import PoolScenario
    from oaworkstation.sim.stereo_render import StereoRenderer, TexturedPlane

    sc = PoolScenario.from_preset("pool-calibration", seed=0, duration_s=30)
    renderer = StereoRenderer(sc.world, sc.rig, "VGA", seed=0)
    sq_px, cols, rows, sq = 40, 10, 7, 0.04  # squares of the printed board
    tex = np.full(((rows + 2) * sq_px, (cols + 2) * sq_px), 255, np.uint8)
    for j in range(rows):
        for i in range(cols):
            if (i + j) % 2 == 0:
                tex[(j + 1) * sq_px:(j + 2) * sq_px, (i + 1) * sq_px:(i + 2) * sq_px] = 0
    size = ((cols + 2) * sq, (rows + 2) * sq)
    camera_to_world = sc.camera_to_world(sc.trajectory.station_intervals()[0][1] + 0.5)
    rng = np.random.default_rng(0)
    lefts, rights = [], []
    for _ in range(12):
        rot = opk_to_matrix(*np.radians([rng.uniform(-35, 35), rng.uniform(-35, 35), rng.uniform(-20, 20)]))
        centre = np.array([rng.uniform(-0.12, 0.12), rng.uniform(-0.08, 0.08), rng.uniform(0.55, 0.85)])
        plane_to_camera = Transform(rot, centre - rot @ np.array([size[0] / 2, size[1] / 2, 0.0]))
        plane = TexturedPlane(tex, size, camera_to_world @ plane_to_camera)
        left, right = renderer.render(camera_to_world, extra_planes=[plane])
        lefts.append(left)
        rights.append(right)
    return sc.rig, lefts, rights


def test_rendered_flat_port_sequence_meets_the_acceptance(rendered_board_views):
    """Underwater stereo calibration: focal length within 0.5 % and baseline within 1 mm on simulated images."""
    from oaworkstation.vision.stereo_calibration import detect_views

    rig, lefts, rights = rendered_board_views
    board = BoardSpec.parse("chessboard:9x6", 0.04)
    views, skipped = detect_views(lefts, rights, board)
    assert len(views) >= 10, skipped
    fl, fr = rig.factory_intrinsics("VGA")
    cal = calibrate_stereo(views, board, (672, 376),
                           initial=StereoCalibration(fl, fr, np.eye(3), np.array([-0.12, 0.0, 0.0])))
    true_l, true_r = rig.underwater_intrinsics("VGA")
    for est, true in ((cal.left, true_l), (cal.right, true_r)):
        assert abs(est.fx / true.fx - 1) < 0.005 and abs(est.fy / true.fy - 1) < 0.005
    assert abs(cal.baseline_m - np.linalg.norm(rig.stereo_translation_m)) < 0.001
    assert cal.rms_stereo < 0.5 and all(f["rms_stereo"] < 1.0 for f in cal.per_frame)


def test_charuco_cli_from_factory_conf_on_rendered_images(tmp_path):
    """The ChArUco path (OpenCV 5 CharucoDetector), started from the factory SN.conf, through the CLI."""
    from oaworkstation.sensors.zed.calibration import factory_calibrations_from_rig, write_factory_conf
    from oaworkstation.sim.boards import charuco_texture, pose_in_front_of_camera
    from oaworkstation.sim.scenario import PoolScenario
    from oaworkstation.sim.stereo_render import StereoRenderer

    sc = PoolScenario.from_preset("pool-calibration", seed=0, duration_s=30)
    renderer = StereoRenderer(sc.world, sc.rig, "VGA", seed=1)
    board = charuco_texture(8, 6, 0.04, 0.03, px_per_m=2000.0)
    camera_to_world = sc.camera_to_world(sc.trajectory.station_intervals()[1][1] + 0.5)
    rng = np.random.default_rng(4)
    (tmp_path / "L").mkdir()
    (tmp_path / "R").mkdir()
    for k in range(12):
        pose = pose_in_front_of_camera(camera_to_world, board, rng.uniform(0.5, 0.8), rng.uniform(-35, 35),
                                       rng.uniform(-35, 35), rng.uniform(-20, 20),
                                       (rng.uniform(-0.1, 0.1), rng.uniform(-0.06, 0.06)))
        left, right = renderer.render(camera_to_world, extra_planes=[board.plane(pose)])
        cv2.imwrite(str(tmp_path / "L" / f"{k:02d}.png"), left)
        cv2.imwrite(str(tmp_path / "R" / f"{k:02d}.png"), right)
    conf = tmp_path / f"SN{sc.rig.serial_number}.conf"
    write_factory_conf(conf, factory_calibrations_from_rig(sc.rig))
    out = tmp_path / "calib"
    rc = main(["stereo", "calibrate", "--left", str(tmp_path / "L" / "*.png"), "--right",
               str(tmp_path / "R" / "*.png"), "--board", "charuco:8x6", "--square-size", "0.04",
               "--marker-size", "0.03", "--initial", str(conf), "--out", str(out)])
    assert rc == 0
    d = json.loads((out / "stereo_calibration.json").read_text())
    true_l, true_r = sc.rig.underwater_intrinsics("VGA")
    assert abs(d["left"]["fx"] / true_l.fx - 1) < 0.005 and abs(d["right"]["fy"] / true_r.fy - 1) < 0.005
    assert abs(np.linalg.norm(d["translation_m"]) - 0.12) < 0.001
    assert len(d["frames_used"]) >= 10 and d["board"]["kind"] == "charuco"


def _look_at(eye, target, roll):
    from oaworkstation.geometry.rotations import rot_z
    from oaworkstation.geometry.transforms import Transform

    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x = x / np.linalg.norm(x)
    return Transform(np.stack([x, np.cross(z, x), z], axis=1) @ rot_z(roll), eye)


def test_coded_target_plate_calibration(tmp_path):
    """The third calibration object: the pool plate's decoded coded targets (known coordinates)."""
    from oaworkstation.sim.scenario import PoolScenario
    from oaworkstation.sim.stereo_render import StereoRenderer
    from oaworkstation.vision.coded_plate import detect_coded_targets, read_plate
    from oaworkstation.vision.stereo_calibration import detect_views

    sc = PoolScenario.from_preset("pool-calibration", seed=0, duration_s=30)
    sc.write_ground_truth(tmp_path)
    plate = read_plate(tmp_path / "ground_truth" / "world.json")
    assert len(plate) == 360
    renderer = StereoRenderer(sc.world, sc.rig, "VGA", seed=0)
    rng = np.random.default_rng(0)
    lefts, rights, poses = [], [], []
    for _ in range(7):
        target = np.array([rng.uniform(0.5, 1.7), rng.uniform(0.4, 1.1), 0.0])
        az, tilt, dist = rng.uniform(-np.pi, np.pi), np.radians(rng.uniform(45, 80)), rng.uniform(0.45, 0.65)
        eye = target + dist * np.array([np.cos(tilt) * np.cos(az), np.cos(tilt) * np.sin(az), np.sin(tilt)])
        c2w = _look_at(eye, target, np.radians(rng.uniform(-20, 20)))
        left, right = renderer.render(c2w)
        lefts.append(left)
        rights.append(right)
        poses.append(c2w)
    # decoded ids sit where the plate's targets project: no misread code gets through
    det = detect_coded_targets(lefts[0], plate=plate)
    truth = renderer.project(np.array([plate[d.id] for d in det]), poses[0], "left")
    assert len(det) >= 10 and np.max(np.hypot(*(np.array([d.center for d in det]) - truth).T)) < 1.0
    board = BoardSpec.parse(f"coded:{tmp_path / 'ground_truth' / 'world.json'}", None)
    views, _ = detect_views(lefts, rights, board)
    assert len(views) >= 6
    fl, fr = sc.rig.factory_intrinsics("VGA")
    cal = calibrate_stereo(views, board, (672, 376),
                           initial=StereoCalibration(fl, fr, np.eye(3), np.array([-0.12, 0.0, 0.0])))
    true_l, true_r = sc.rig.underwater_intrinsics("VGA")
    assert abs(cal.left.fx / true_l.fx - 1) < 0.005 and abs(cal.right.fx / true_r.fx - 1) < 0.005
    assert abs(cal.baseline_m - 0.12) < 0.001 and cal.board["kind"] == "coded"
    with pytest.raises(CalibrationInputError, match="cannot read"):
        BoardSpec.parse(f"coded:{tmp_path / 'missing.json'}", None)
