"""Calibration boards for the simulated camera: chessboard and ChArUco textures with true corners.

A board is a :class:`BoardTexture`: the printed image, its physical size and the 3D
coordinates of its detectable corners in the board's own plane frame, which is the
frame of :class:`oaworkstation.sim.stereo_render.TexturedPlane` (z = 0 on the board,
x along the texture's columns, y along its rows, origin at the corner of texel (0, 0);
z = x cross y points into the board, away from a camera reading it). Put it in the scene
with ``board.plane(plane_to_world)`` and render it via ``extra_planes``; the ground
truth image corners are ``renderer.project(board.corners_world(plane_to_world), ...)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from oaworkstation.geometry.rotations import rot_x, rot_y, rot_z
from oaworkstation.geometry.transforms import Transform
from oaworkstation.sim.stereo_render import TexturedPlane


@dataclass(frozen=True)
class BoardTexture:
    """A printed board: texture, size, and corner coordinates (N, 3) in its plane frame."""

    kind: str  # "chessboard" or "charuco"
    texture_bgr: np.ndarray
    size_m: tuple[float, float]
    px_per_m: float
    corners_board: np.ndarray  # (N, 3) metres, z = 0
    corner_ids: np.ndarray  # (N,) int: row-major index (chessboard) or ChArUco corner id
    pattern_size: tuple[int, int]  # inner corners (cols, rows) or squares (cols, rows) for ChArUco
    square_m: float
    marker_m: float | None = None
    dictionary_id: int | None = None
    margin_m: float = 0.0

    def plane(self, plane_to_world: Transform) -> TexturedPlane:
        return TexturedPlane(self.texture_bgr, self.size_m, plane_to_world)

    def corners_world(self, plane_to_world: Transform) -> np.ndarray:
        return plane_to_world.apply(self.corners_board)

    def charuco_board(self) -> "cv2.aruco.CharucoBoard":
        """The OpenCV board object matching this texture (for cv2.aruco.CharucoDetector)."""
        if self.kind != "charuco":
            raise ValueError("only ChArUco boards have an OpenCV CharucoBoard")
        if self.dictionary_id is None or self.marker_m is None:
            raise ValueError("a ChArUco board texture needs its marker size and dictionary id")
        d = cv2.aruco.getPredefinedDictionary(self.dictionary_id)
        return cv2.aruco.CharucoBoard(self.pattern_size, self.square_m, self.marker_m, d)

    @property
    def object_points_opencv(self) -> np.ndarray:
        """Corners relative to the first square's outer corner (OpenCV's board frame)."""
        return self.corners_board - np.array([self.margin_m, self.margin_m, 0.0])


def _axis_fractions(n_texels: int, px_per_m: float, margin_m: float, square_m: float,
                    n_squares: int) -> tuple[np.ndarray, np.ndarray]:
    """Per texel: exact fraction of its extent on even / odd squares of the board (0 in the margin)."""
    def even_measure(x: np.ndarray) -> np.ndarray:
        # length of even-indexed squares within [0, x] along the board (x from the board's edge)
        xc = np.clip(x, 0.0, n_squares * square_m)
        k = np.minimum(np.floor(xc / square_m), n_squares)
        rem = xc - k * square_m
        return np.ceil(k / 2.0) * square_m + np.where(k % 2 == 0, rem, 0.0)

    edges = np.arange(n_texels + 1) / px_per_m - margin_m
    xc = np.clip(edges, 0.0, n_squares * square_m)
    even = np.diff(even_measure(edges)) * px_per_m
    inside = np.diff(xc) * px_per_m
    return even, inside - even


def chessboard_texture(inner_cols: int, inner_rows: int, square_m: float, px_per_m: float = 2000.0,
                       margin_m: float | None = None) -> BoardTexture:
    """A chessboard with ``inner_cols x inner_rows`` inner corners, exactly anti-aliased.

    The top-left square (next to texel (0, 0) after the white margin) is black. Inner
    corner (i, j) lies at (margin + (i + 1) * square, margin + (j + 1) * square);
    corners are listed row-major (i fastest), ids 0..N-1.
    """
    if inner_cols < 2 or inner_rows < 2:
        raise ValueError(f"a chessboard needs at least 2 x 2 inner corners, got {inner_cols} x {inner_rows}")
    if not (square_m > 0 and px_per_m > 0):
        raise ValueError("square_m and px_per_m must be positive")
    margin = square_m if margin_m is None else float(margin_m)
    if margin < 0:
        raise ValueError(f"margin_m must be >= 0, got {margin_m}")
    sq_x, sq_y = inner_cols + 1, inner_rows + 1
    width_m = sq_x * square_m + 2 * margin
    height_m = sq_y * square_m + 2 * margin
    w_px, h_px = int(round(width_m * px_per_m)), int(round(height_m * px_per_m))
    ppm_x, ppm_y = w_px / width_m, h_px / height_m
    ex, ox = _axis_fractions(w_px, ppm_x, margin, square_m, sq_x)
    ey, oy = _axis_fractions(h_px, ppm_y, margin, square_m, sq_y)
    black = ey[:, None] * ex[None, :] + oy[:, None] * ox[None, :]
    grey = np.clip(245.0 - 225.0 * black + 0.5, 0, 255).astype(np.uint8)
    i, j = np.meshgrid(np.arange(inner_cols), np.arange(inner_rows))
    corners = np.stack([margin + (i.ravel() + 1) * square_m, margin + (j.ravel() + 1) * square_m,
                        np.zeros(i.size)], axis=1)
    return BoardTexture("chessboard", cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), (width_m, height_m),
                        float(np.sqrt(ppm_x * ppm_y)), corners, np.arange(i.size), (inner_cols, inner_rows),
                        float(square_m), margin_m=margin)


def charuco_texture(squares_x: int, squares_y: int, square_m: float, marker_m: float,
                    dictionary_id: int = cv2.aruco.DICT_5X5_100, px_per_m: float = 2000.0,
                    margin_m: float | None = None) -> BoardTexture:
    """A ChArUco board drawn by OpenCV (cv2.aruco.CharucoBoard.generateImage).

    The square size in texels is rounded to an integer so that every square edge falls
    on a texel edge; ``px_per_m`` of the result is the exact density used. Corner ids
    are OpenCV's ChArUco ids (getChessboardCorners order).
    """
    if squares_x < 2 or squares_y < 2:
        raise ValueError(f"a ChArUco board needs at least 2 x 2 squares, got {squares_x} x {squares_y}")
    if not (0 < marker_m < square_m):
        raise ValueError(f"marker_m must be in (0, square_m), got {marker_m} for square {square_m}")
    sq_px = int(round(square_m * px_per_m))
    if sq_px < 8:
        raise ValueError(f"{px_per_m} px/m gives {sq_px} px per square: too coarse to draw markers")
    ppm = sq_px / square_m
    margin = square_m * 0.5 if margin_m is None else float(margin_m)
    m_px = int(round(margin * ppm))
    margin = m_px / ppm
    dictionary = cv2.aruco.getPredefinedDictionary(dictionary_id)
    board = cv2.aruco.CharucoBoard((squares_x, squares_y), square_m, marker_m, dictionary)
    img = board.generateImage((squares_x * sq_px, squares_y * sq_px), marginSize=0, borderBits=1)
    img = cv2.copyMakeBorder(img, m_px, m_px, m_px, m_px, cv2.BORDER_CONSTANT, value=255)
    corners = np.asarray(board.getChessboardCorners(), dtype=float).reshape(-1, 3)
    corners = corners + np.array([margin, margin, 0.0])
    h_px, w_px = img.shape[:2]
    return BoardTexture("charuco", cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), (w_px / ppm, h_px / ppm), float(ppm),
                        corners, np.arange(len(corners)), (squares_x, squares_y), float(square_m),
                        float(marker_m), int(dictionary_id), margin)


def pose_in_front_of_camera(camera_to_world: Transform, board: BoardTexture, distance_m: float,
                            tilt_x_deg: float = 0.0, tilt_y_deg: float = 0.0, roll_deg: float = 0.0,
                            offset_m: tuple[float, float] = (0.0, 0.0)) -> Transform:
    """plane_to_world of a board held facing the camera, its centre ``distance_m`` ahead.

    With no tilt the board's x is the camera's x and its y the camera's y (the board
    reads upright); tilts rotate it about its own centre; ``offset_m`` shifts the
    centre across the optical axis (camera x, y).
    """
    if not distance_m > 0:
        raise ValueError(f"distance_m must be positive, got {distance_m}")
    w, h = board.size_m
    rot = rot_z(np.radians(roll_deg)) @ rot_y(np.radians(tilt_y_deg)) @ rot_x(np.radians(tilt_x_deg))
    centre_cam = np.array([offset_m[0], offset_m[1], distance_m])
    plane_to_camera = Transform(rot, centre_cam - rot @ np.array([w / 2, h / 2, 0.0]))
    return camera_to_world @ plane_to_camera
