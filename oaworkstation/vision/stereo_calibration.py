"""Underwater stereo calibration (seed paper 5.2, Dataset 1) from board images.

The flat-port housing is absorbed into the classic pinhole + Brown model, as
the paper does: calibrate each camera and the pair from images taken in
water, starting from the in-air factory values when they are given (they are
far off in focal length, x1.33, but the right shape).

Boards: an OpenCV chessboard (COLSxROWS inner corners) or a ChArUco board
(COLSxROWS squares; OpenCV 5's objdetect CharucoDetector). Views are chosen
to be well spread in image position, size and tilt before calibrating; the
result carries RMS reprojection errors per camera, for the pair and per frame.
Stereo extrinsics follow OpenCV: x_right = R x_left + T.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from oaworkstation.geometry.camera import CameraIntrinsics
from oaworkstation.geometry.stereo import StereoCalibration

BOARD_KINDS = ("chessboard", "charuco", "coded")
DEFAULT_DICTIONARY = "DICT_5X5_100"  # the simulator's boards (sim/boards.py) use it too
DEFAULT_MARKER_RATIO = 0.7  # ChArUco marker side / square side when not given


class CalibrationInputError(ValueError):
    """Bad calibration input (board text, images, too few views); the message says which."""


@dataclass(frozen=True)
class BoardSpec:
    """A planar calibration board; its frame has z = 0 on the board, origin at a corner."""

    kind: str
    cols: int  # chessboard: inner corners per row; charuco: squares per row
    rows: int
    square_size_m: float
    marker_size_m: float | None = None  # charuco only
    dictionary: str = DEFAULT_DICTIONARY  # charuco only
    legacy_pattern: bool = False
    plate_points: tuple | None = None  # coded only: ((id, (x, y, z)), ...) of the plate's targets

    def __post_init__(self) -> None:
        if self.kind not in BOARD_KINDS:
            raise CalibrationInputError(f"board kind {self.kind!r} is not one of {', '.join(BOARD_KINDS)}")
        if self.kind == "coded":
            if not self.plate_points or len(self.plate_points) < 6:
                raise CalibrationInputError("the coded-target plate needs the coordinates of at least 6 targets")
            return
        low = 2 if self.kind == "chessboard" else 3
        if self.cols < low or self.rows < low:
            raise CalibrationInputError(f"a {self.kind} needs at least {low}x{low}, got {self.cols}x{self.rows}")
        if not (self.square_size_m > 0 and np.isfinite(self.square_size_m)):
            raise CalibrationInputError(f"square size must be positive (metres), got {self.square_size_m}")
        if self.kind == "charuco":
            m = self.marker_size_m if self.marker_size_m is not None else DEFAULT_MARKER_RATIO * self.square_size_m
            if not 0 < m < self.square_size_m:
                raise CalibrationInputError(f"marker size {m} must be positive and smaller than the square")
            object.__setattr__(self, "marker_size_m", float(m))
            import cv2

            if not hasattr(cv2.aruco, self.dictionary):
                raise CalibrationInputError(f"unknown ArUco dictionary {self.dictionary!r}")

    @classmethod
    def coded_plate(cls, path: str | Path) -> "BoardSpec":
        """The coded-target plate from its target coordinates (world.json or CSV id,x_m,y_m[,z_m])."""
        from oaworkstation.vision.coded_plate import read_plate

        try:
            pts = read_plate(path)
        except ValueError as exc:
            raise CalibrationInputError(str(exc)) from None
        return cls("coded", 1, 1, 1.0, plate_points=tuple((int(k), tuple(map(float, v))) for k, v in sorted(pts.items())))

    @classmethod
    def parse(cls, text: str, square_size_m: float | None, marker_size_m: float | None = None,
              dictionary: str | None = None, legacy_pattern: bool = False) -> "BoardSpec":
        """'chessboard:9x6', 'charuco:8x6' or 'coded:PLATE' (PLATE: world.json or id,x_m,y_m CSV)."""
        kind, sep, dims = str(text).partition(":")
        kind = kind.strip().lower()
        if kind == "coded" and sep and dims:
            return cls.coded_plate(dims)
        if not sep or kind not in BOARD_KINDS or kind == "coded":
            raise CalibrationInputError(f"--board {text!r}: expected chessboard:COLSxROWS, charuco:COLSxROWS "
                                        f"or coded:PLATE_FILE")
        if square_size_m is None:
            raise CalibrationInputError(f"--board {text}: --square-size is needed")
        try:
            c, r = (int(v) for v in dims.lower().split("x"))
        except ValueError:
            raise CalibrationInputError(f"--board {text!r}: COLSxROWS must be two integers like 9x6") from None
        return cls(kind, c, r, float(square_size_m), marker_size_m, dictionary or DEFAULT_DICTIONARY,
                   legacy_pattern)

    @property
    def corner_grid(self) -> tuple[int, int]:
        """(cols, rows) of the chessboard corners the board provides."""
        return (self.cols, self.rows) if self.kind == "chessboard" else (self.cols - 1, self.rows - 1)

    def object_points(self) -> np.ndarray:
        """(N, 3) board-frame corner coordinates, id i at row i // cols, column i % cols
        (coded plate: row = target id, NaN where there is no target)."""
        if self.kind == "coded":
            assert self.plate_points is not None  # __post_init__ requires them for a coded plate
            n = max(k for k, _ in self.plate_points) + 1
            out = np.full((n, 3), np.nan)
            for k, p in self.plate_points:
                out[k] = p
            return out
        if self.kind == "charuco":
            return np.asarray(self.charuco_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
        c, r = self.corner_grid
        jj, ii = np.mgrid[0:r, 0:c]
        return np.stack([ii.ravel() * self.square_size_m, jj.ravel() * self.square_size_m,
                         np.zeros(c * r)], axis=1)

    def charuco_board(self):
        import cv2

        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_size_m, self.marker_size_m, dictionary)
        if self.legacy_pattern:
            board.setLegacyPattern(True)
        return board

    def detector(self) -> "BoardDetector":
        return BoardDetector(self)


class BoardDetector:
    """Finds board corners in a grey image: (ids (N,), pixels (N, 2)) or None."""

    def __init__(self, board: BoardSpec):
        import cv2

        self.board = board
        self._charuco = None
        self._plate = None
        if board.kind == "coded":
            assert board.plate_points is not None  # BoardSpec requires them for a coded plate
            self._plate = {k: np.asarray(p) for k, p in board.plate_points}
        if board.kind == "charuco":
            params = cv2.aruco.CharucoParameters()
            params.minMarkers = 2
            self._charuco = cv2.aruco.CharucoDetector(board.charuco_board(), params)

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        import cv2

        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if self._plate is not None:
            from oaworkstation.vision.coded_plate import detect_coded_targets

            det = detect_coded_targets(gray, plate=self._plate)
            if len(det) < 6:
                return None
            return np.array([d.id for d in det], dtype=int), np.array([d.center for d in det], dtype=np.float64)
        if self._charuco is not None:
            corners, ids, _, _ = self._charuco.detectBoard(gray)
            if ids is None or len(ids) < 6:
                return None
            return ids.reshape(-1).astype(int), corners.reshape(-1, 2).astype(np.float64)
        grid = self.board.corner_grid
        # flags by keyword: the third positional argument of both is the output array ``corners``
        ok, corners = cv2.findChessboardCornersSB(gray, grid, flags=cv2.CALIB_CB_NORMALIZE_IMAGE
                                                  | cv2.CALIB_CB_ACCURACY)
        if not ok:
            ok, corners = cv2.findChessboardCorners(gray, grid, flags=cv2.CALIB_CB_ADAPTIVE_THRESH
                                                    | cv2.CALIB_CB_NORMALIZE_IMAGE)
            if not ok:
                return None
            corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1),
                                       (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3))
        px = corners.reshape(-1, 2).astype(np.float64)
        return np.arange(len(px)), _reorder(px, grid)


def _reorder(px: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """OpenCV may return a symmetric chessboard's corners from either end; start with
    the corner nearest the image's top-left so left and right images agree."""
    c, r = grid
    g = px.reshape(r, c, 2)
    candidates = [g]
    candidates.append(g[::-1, ::-1])
    if c == r:
        candidates += [np.transpose(g, (1, 0, 2))[:, ::-1], np.transpose(g, (1, 0, 2))[::-1, :]]
    best = min(candidates, key=lambda a: float(a[0, 0, 0] + a[0, 0, 1]))
    return best.reshape(-1, 2)


@dataclass
class View:
    """Corners of one stereo frame: ids common to both images with their pixels."""

    name: str
    ids: np.ndarray
    left_px: np.ndarray
    right_px: np.ndarray


def read_gray_image(path: str | Path) -> np.ndarray:
    """Decode an image file to grayscale, refusing a damaged or cut JPEG with the file named.

    OpenCV decodes a JPEG cut short into a picture whose missing rows are grey,
    with only an unattributed libjpeg warning; a calibration would then fit the
    board to what is left. A JPEG must end with its EOI marker (FF D9).
    """
    import cv2

    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise CalibrationInputError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    if data[:2] == b"\xff\xd8" and b"\xff\xd9" not in data[-64:]:
        raise CalibrationInputError(f"{path}: truncated JPEG ({len(data)} bytes, no end-of-image marker)")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE) if data else None
    if image is None:
        raise CalibrationInputError(f"{path}: cannot be read as an image ({len(data)} bytes)")
    return image


def detect_views(left_images: Sequence, right_images: Sequence, board: BoardSpec,
                 names: Sequence[str] | None = None, min_corners: int = 8) -> tuple[list[View], list[str]]:
    """Detect the board in every stereo pair; images are arrays or paths.

    Returns (views, skipped) where skipped lists 'name: reason' for pairs not used.
    """

    if len(left_images) != len(right_images):
        raise CalibrationInputError(f"{len(left_images)} left images but {len(right_images)} right images")
    det = board.detector()
    views, skipped = [], []
    for k, (li, ri) in enumerate(zip(left_images, right_images)):
        name = names[k] if names is not None else (Path(li).name if isinstance(li, (str, Path)) else str(k))
        imgs = []
        for im in (li, ri):
            if isinstance(im, (str, Path)):
                im = read_gray_image(im)
            imgs.append(im)
        if imgs[0].shape[:2] != imgs[1].shape[:2]:
            raise CalibrationInputError(f"{name}: left and right images differ in size")
        a, b = det.detect(imgs[0]), det.detect(imgs[1])
        if a is None or b is None:
            skipped.append(f"{name}: board not found in the {'left' if a is None else 'right'} image")
            continue
        common, ia, ib = np.intersect1d(a[0], b[0], return_indices=True)
        if len(common) < min_corners:
            skipped.append(f"{name}: only {len(common)} corners seen in both images")
            continue
        views.append(View(name, common, a[1][ia], b[1][ib]))
    return views, skipped


def _view_features(view: View, board_xy: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """Where the whole board would be in the left image: centre, size and foreshortening."""
    import cv2

    w, h = image_size
    obj = board_xy[view.ids]
    hmat, _ = cv2.findHomography(obj, view.left_px, 0)
    if hmat is None:
        return np.array([view.left_px[:, 0].mean() / w, view.left_px[:, 1].mean() / h, 0, 0, 0])
    lo, hi = np.nanmin(board_xy[view.ids], axis=0), np.nanmax(board_xy[view.ids], axis=0)
    quad = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]], dtype=np.float64)
    q = cv2.perspectiveTransform(quad.reshape(-1, 1, 2), hmat).reshape(4, 2)
    diag = np.hypot(w, h)
    centre = q.mean(axis=0)
    edges = np.linalg.norm(np.roll(q, -1, axis=0) - q, axis=1)
    size = np.sqrt(abs(cv2.contourArea(q.astype(np.float32)))) / diag
    tilt_x = np.log(max(edges[1], 1e-6) / max(edges[3], 1e-6))  # right vs left edge
    tilt_y = np.log(max(edges[2], 1e-6) / max(edges[0], 1e-6))  # bottom vs top edge
    return np.array([centre[0] / w, centre[1] / h, 2 * size, tilt_x, tilt_y])


def select_views(views: list[View], board: BoardSpec, image_size: tuple[int, int],
                 max_views: int = 40) -> list[View]:
    """Well-spread views: farthest-point sampling in (position, size, tilt) space,
    starting from the view with the most corners."""
    if len(views) <= max_views:
        return list(views)
    board_xy = board.object_points()[:, :2]
    f = np.array([_view_features(v, board_xy, image_size) for v in views])
    f = (f - f.mean(axis=0)) / (f.std(axis=0) + 1e-9)
    chosen = [int(np.argmax([len(v.ids) for v in views]))]
    dist = np.linalg.norm(f - f[chosen[0]], axis=1)
    while len(chosen) < max_views:
        k = int(np.argmax(dist))
        chosen.append(k)
        dist = np.minimum(dist, np.linalg.norm(f - f[k], axis=1))
    return [views[k] for k in sorted(chosen)]


def calibrate_stereo(views: list[View], board: BoardSpec, image_size: tuple[int, int], *,
                     initial: StereoCalibration | None = None, max_views: int = 40,
                     fix_k3: bool = False, reject_factor: float = 3.0,
                     skipped: Sequence[str] = ()) -> StereoCalibration:
    """Calibrate both cameras then the pair (all refined jointly) from detected views.

    Views whose stereo RMS exceeds ``reject_factor`` x the median are dropped and
    the calibration is run again once (a misdetected board must not bend the model).
    """
    import cv2

    if len(views) < 3:
        raise CalibrationInputError(f"only {len(views)} stereo view(s) with the board in both images; "
                                    f"at least 3 are needed (more than 10 for a good calibration)")
    chosen = select_views(views, board, image_size, max_views)
    obj_all = board.object_points().astype(np.float32)
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-10)
    dropped: list[str] = []

    for attempt in range(2):
        obj = [obj_all[v.ids] for v in chosen]
        img_l = [v.left_px.astype(np.float32).reshape(-1, 1, 2) for v in chosen]
        img_r = [v.right_px.astype(np.float32).reshape(-1, 1, 2) for v in chosen]
        mono = []
        for imgs, init in ((img_l, initial.left if initial else None), (img_r, initial.right if initial else None)):
            if init is not None:
                k0, d0 = init.matrix.copy(), init.dist_coeffs.copy()
                f = flags | cv2.CALIB_USE_INTRINSIC_GUESS
            else:
                k0, d0, f = np.eye(3), np.zeros(5), flags
            rms, k, d, _, _, _, _, per_view = cv2.calibrateCameraExtended(
                obj, imgs, tuple(image_size), k0, d0, flags=f, criteria=crit)
            mono.append((float(rms), k, d.reshape(-1)[:5], per_view.reshape(-1)))
        (rms_l, kl, dl, _), (rms_r, kr, dr, _) = mono
        r0 = initial.rotation if initial is not None else np.eye(3)
        t0 = initial.translation_m.reshape(3, 1) if initial is not None else np.zeros((3, 1))
        out = cv2.stereoCalibrateExtended(
            obj, img_l, img_r, kl, dl, kr, dr, tuple(image_size), r0.copy(), t0.astype(np.float64).copy(),
            flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS, criteria=crit)
        rms_s, kl2, dl2, kr2, dr2, rot, t = out[0], out[1], out[2], out[3], out[4], out[5], out[6]
        per_view = np.asarray(out[11], dtype=float).reshape(len(chosen), 2)
        pv = np.sqrt((per_view ** 2).mean(axis=1))
        med = float(np.median(pv))
        bad = pv > max(reject_factor * med, 0.5) if attempt == 0 else np.zeros(len(chosen), bool)
        if bad.any() and len(chosen) - bad.sum() >= 3:
            dropped += [f"{v.name}: rejected, stereo RMS {e:.2f} px > {reject_factor:g} x median {med:.2f} px"
                        for v, e, b in zip(chosen, pv, bad) if b]
            chosen = [v for v, b in zip(chosen, bad) if not b]
            continue
        break

    w, h = image_size

    def intr(k: np.ndarray, d: np.ndarray) -> CameraIntrinsics:
        d = np.asarray(d, dtype=float).reshape(-1)[:5]
        k1, k2, p1, p2, k3 = np.pad(d, (0, 5 - len(d))).tolist()  # OpenCV's (k1, k2, p1, p2, k3), zero-padded
        return CameraIntrinsics(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), w, h,
                                (k1, k2, p1, p2, k3))

    left, right = intr(kl2, dl2), intr(kr2, dr2)
    tvecs = out[10]
    per_frame = []
    for v, e, tv in zip(chosen, per_view, tvecs):
        per_frame.append({"frame": v.name, "corners": int(len(v.ids)), "rms_left": float(e[0]),
                          "rms_right": float(e[1]), "rms_stereo": float(np.sqrt((e[0] ** 2 + e[1] ** 2) / 2)),
                          "distance_m": float(np.linalg.norm(np.asarray(tv).reshape(3)))})
    unused = [v.name for v in views if v not in chosen and not any(d.startswith(v.name + ":") for d in dropped)]
    board_info = ({"kind": "coded", "targets": len(board.plate_points or ())} if board.kind == "coded" else
                  {"kind": board.kind, "cols": board.cols, "rows": board.rows, "square_size_m": board.square_size_m,
                   **({"marker_size_m": board.marker_size_m, "dictionary": board.dictionary}
                      if board.kind == "charuco" else {})})
    return StereoCalibration(
        left, right, np.asarray(rot, float), np.asarray(t, float).reshape(3),
        provenance={"source": "oaw stereo calibrate", "medium": "water", "board": board_info,
                    "frames_used": len(chosen)},
        rms={"rms_left": rms_l, "rms_right": rms_r, "rms_stereo": float(rms_s)},
        fit={"per_frame": per_frame, "frames_used": [v.name for v in chosen],
             "frames_skipped": list(skipped) + dropped + [f"{n}: not needed (similar to a chosen view)"
                                                          for n in unused],
             "board": board_info})
