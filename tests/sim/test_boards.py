"""Calibration board textures: corners where stated, detectable by OpenCV, rendered at the true pixels."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from oaworkstation.sim.boards import charuco_texture, chessboard_texture, pose_in_front_of_camera
from oaworkstation.sim.scenario import PoolScenario
from oaworkstation.sim.stereo_render import StereoRenderer

CRIT = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)


@pytest.fixture(scope="module")
def scenario() -> PoolScenario:
    return PoolScenario.from_preset("pool-survey", seed=1)


def test_chessboard_corners_are_where_the_texture_has_them():
    board = chessboard_texture(8, 5, 0.025, px_per_m=1237.0)  # squares not on whole texels
    # a symmetric blur keeps the saddle points where they are and lets cornerSubPix converge
    grey = cv2.GaussianBlur(cv2.cvtColor(board.texture_bgr, cv2.COLOR_BGR2GRAY), (0, 0), 1.5)
    found, corners = cv2.findChessboardCorners(grey, board.pattern_size)
    assert found
    corners = cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1), CRIT).reshape(-1, 2)
    expected = board.corners_board[:, :2] * np.array(grey.shape[::-1]) / np.array(board.size_m) - 0.5
    d = np.linalg.norm(corners[:, None] - expected[None], axis=2).min(axis=1)
    assert d.max() < 0.1  # the detector's own bias on a sharp print
    # exact: the texel straddling a vertical square edge is covered in proportion to its position
    raw = board.texture_bgr[..., 0].astype(float)
    ppm = raw.shape[1] / board.size_m[0]
    x_edge, y_row = board.corners_board[0, 0] * ppm - 0.5, board.corners_board[0, 1] * ppm - 0.5
    row = raw[int(round(y_row + 0.5 * board.square_m * ppm))]  # inside the square row below corner 0
    c = int(round(x_edge))  # texel c spans [c - 0.5, c + 0.5] in texel-centre coordinates
    white, black = row[c - 3], row[c + 3]
    black_fraction = (white - row[c]) / (white - black)
    crossing = c + 0.5 - black_fraction
    assert abs(crossing - x_edge) < 0.01
    assert board.corners_board.shape == (40, 3) and np.all(board.corners_board[:, 2] == 0)
    assert np.allclose(board.object_points_opencv[0], [0.025, 0.025, 0])


def test_charuco_board_matches_opencv_and_its_corners():
    board = charuco_texture(6, 4, 0.04, 0.03, px_per_m=1500.0)
    grey = cv2.GaussianBlur(cv2.cvtColor(board.texture_bgr, cv2.COLOR_BGR2GRAY), (0, 0), 1.5)
    det = cv2.aruco.CharucoDetector(board.charuco_board())
    corners, ids, _, _ = det.detectBoard(grey)
    assert ids is not None and len(ids) == 15
    corners = cv2.cornerSubPix(grey, corners, (7, 7), (-1, -1), CRIT)
    expected = board.corners_board[ids.ravel(), :2] * board.px_per_m - 0.5
    assert np.abs(corners.reshape(-1, 2) - expected).max() < 0.1


def test_rendered_boards_show_their_corners_at_the_projected_pixels(scenario):
    renderer = StereoRenderer(scenario.world, scenario.rig, "HD", seed=3)
    pose = scenario.camera_to_world(7.0)
    boards = [(chessboard_texture(9, 6, 0.03), 0.55, 20.0, -10.0),
              (charuco_texture(7, 5, 0.04, 0.03), 0.65, -15.0, 25.0)]
    for board, dist, tx, ty in boards:
        plane_to_world = pose_in_front_of_camera(pose, board, dist, tilt_x_deg=tx, tilt_y_deg=ty, roll_deg=4.0)
        left, right = renderer.render(pose, extra_planes=[board.plane(plane_to_world)])
        world_corners = board.corners_world(plane_to_world)
        for img, eye in ((left, "left"), (right, "right")):
            grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            truth = renderer.project(world_corners, pose, eye)
            if board.kind == "chessboard":
                found, c = cv2.findChessboardCorners(grey, board.pattern_size)
                assert found
                c = cv2.cornerSubPix(grey, c, (5, 5), (-1, -1), CRIT).reshape(-1, 2)
                err = np.linalg.norm(c[:, None] - truth[None], axis=2).min(axis=1)
            else:
                c, ids, _, _ = cv2.aruco.CharucoDetector(board.charuco_board()).detectBoard(grey)
                assert ids is not None and len(ids) >= 20
                c = cv2.cornerSubPix(grey, c, (5, 5), (-1, -1), CRIT).reshape(-1, 2)
                err = np.linalg.norm(c - truth[ids.ravel()], axis=1)
            assert np.median(err) < 0.2 and err.max() < 0.6, (board.kind, eye, err.max())


def test_bad_board_arguments_are_refused():
    with pytest.raises(ValueError, match="2 x 2"):
        chessboard_texture(1, 5, 0.03)
    with pytest.raises(ValueError, match="marker_m"):
        charuco_texture(5, 4, 0.04, 0.05)
    with pytest.raises(ValueError, match="too coarse"):
        charuco_texture(5, 4, 0.004, 0.003, px_per_m=1000.0)
    with pytest.raises(ValueError, match="ChArUco"):
        chessboard_texture(4, 3, 0.03).charuco_board()
