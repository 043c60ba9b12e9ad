"""Stereo calibrations SLAM can run on, all reduced to a rectified pinhole pair.

Three inputs (issue: the image-folder CLI):
- our stereo_calibration.json (geometry/stereo.py's StereoCalibration; rectified here
  with OpenCV's stereoRectify, alpha 0);
- a folder with OpenCV's stereo_calib sample output, intrinsics.yml (M1 D1 M2 D2) and
  extrinsics.yml (R T; T in metres here);
- a KITTI calib.txt: rectified 3 x 4 projection rows P0 (left) and P1 (right), with or
  without the "P0:" labels; baseline = -P1[0,3] / P1[0,0].
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from oaworkstation.slam.window_ba import StereoIntrinsics


class CalibrationInputError(ValueError):
    """A calibration that cannot be used: the message names the file and what is wrong."""


@dataclass
class StereoRectifier:
    """The rectified pair SLAM sees, and how to get raw images (and poses) into and out of it."""

    intrinsics: StereoIntrinsics
    source: str
    image_size: tuple[int, int] | None  # (w, h) the calibration is for; None = not stated (KITTI)
    left_map: tuple[np.ndarray, np.ndarray] | None = None  # None: images already rectified
    right_map: tuple[np.ndarray, np.ndarray] | None = None
    rectified_from_left: np.ndarray = field(default_factory=lambda: np.eye(3))  # 3x3 R1: left camera -> rectified left

    def __post_init__(self) -> None:
        if self.rectified_from_left is None:
            self.rectified_from_left = np.eye(3)

    def check_size(self, width: int, height: int, image_name: str) -> None:
        if self.image_size is not None and (width, height) != tuple(self.image_size):
            raise CalibrationInputError(
                f"{image_name}: image is {width} x {height} but the calibration {self.source} is for "
                f"{self.image_size[0]} x {self.image_size[1]}")
        intr = self.intrinsics
        if self.image_size is None and not (0 < intr.cx < width and 0 < intr.cy < height):
            raise CalibrationInputError(
                f"{image_name}: image is {width} x {height} but the calibration {self.source} has its principal "
                f"point at ({intr.cx:.1f}, {intr.cy:.1f}): a calibration for another image size")

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.left_map is None:
            return left, right
        assert self.right_map is not None  # the two maps come together
        return (cv2.remap(left, *self.left_map, cv2.INTER_LINEAR), cv2.remap(right, *self.right_map, cv2.INTER_LINEAR))

    def left_to_rectified(self) -> np.ndarray:
        """4x4 left camera -> rectified left (R1, a pure rotation).

        rect_to_world @ left_to_rectified() is the left camera's camera_to_world.
        """
        t = np.eye(4)
        t[:3, :3] = self.rectified_from_left
        return t


def _rectifier_from_model(k1, d1, k2, d2, rotation, translation, size, source) -> StereoRectifier:
    w, h = size
    r1, r2, p1, p2, _q, _roi1, _roi2 = cv2.stereoRectify(k1, d1, k2, d2, (w, h), rotation, translation.reshape(3, 1),
                                                        flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0)
    lm = cv2.initUndistortRectifyMap(k1, d1, r1, p1, (w, h), cv2.CV_16SC2)
    rm = cv2.initUndistortRectifyMap(k2, d2, r2, p2, (w, h), cv2.CV_16SC2)
    baseline = float(-p2[0, 3] / p2[0, 0])
    intr = StereoIntrinsics(float(p1[0, 0]), float(p1[1, 1]), float(p1[0, 2]), float(p1[1, 2]), baseline, w, h)
    return StereoRectifier(intr, source, (w, h), lm, rm, r1)


def read_kitti_calib(path: Path) -> StereoRectifier:
    rows = []
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationInputError(f"{path}: cannot read ({exc})") from None
    labelled = {}
    for n, line in enumerate(lines, 1):
        text = line.strip()
        if not text:
            continue
        label = None
        if ":" in text:
            label, text = (s.strip() for s in text.split(":", 1))
        try:
            values = [float(v) for v in text.split()]
        except ValueError:
            raise CalibrationInputError(f"{path}: line {n}: not numbers") from None
        if label is not None:
            labelled[label] = (n, values)
        else:
            rows.append((n, values))
    if labelled:
        if "P0" not in labelled or "P1" not in labelled:
            raise CalibrationInputError(f"{path}: labelled KITTI calibration without P0 and P1 rows")
        rows = [labelled["P0"], labelled["P1"]]
    if len(rows) < 2:
        raise CalibrationInputError(f"{path}: expected two 3 x 4 projection rows (P0, P1), found {len(rows)}")
    mats = []
    for n, values in rows[:2]:
        if len(values) != 12:
            raise CalibrationInputError(f"{path}: line {n}: {len(values)} numbers, a 3 x 4 projection has 12")
        mats.append(np.array(values).reshape(3, 4))
    p0, p1 = mats
    if p0[0, 0] <= 0 or p1[0, 0] <= 0:
        raise CalibrationInputError(f"{path}: focal length must be positive")
    baseline = float(-(p1[0, 3] - p0[0, 3]) / p1[0, 0])
    if baseline <= 0:
        raise CalibrationInputError(f"{path}: P1 does not put the right camera to the right of P0 "
                                    f"(baseline {baseline:.4f} m)")
    intr = StereoIntrinsics(float(p0[0, 0]), float(p0[1, 1]), float(p0[0, 2]), float(p0[1, 2]), baseline, 0, 0)
    return StereoRectifier(intr, str(path), None)


def read_opencv_folder(folder: Path, image_size: tuple[int, int] | None) -> StereoRectifier:
    intr_path, extr_path = folder / "intrinsics.yml", folder / "extrinsics.yml"
    for p in (intr_path, extr_path):
        if not p.is_file():
            raise CalibrationInputError(f"{p}: missing (an OpenCV stereo_calib folder has intrinsics.yml and "
                                        "extrinsics.yml)")
    def node(fs, path, key):
        n = fs.getNode(key)
        if n.empty():
            raise CalibrationInputError(f"{path}: missing {key}")
        return np.asarray(n.mat(), np.float64)
    fs = cv2.FileStorage(str(intr_path), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise CalibrationInputError(f"{intr_path}: cannot read as an OpenCV YAML file")
    k1, d1, k2, d2 = (node(fs, intr_path, k) for k in ("M1", "D1", "M2", "D2"))
    fs.release()
    fs = cv2.FileStorage(str(extr_path), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise CalibrationInputError(f"{extr_path}: cannot read as an OpenCV YAML file")
    rotation, translation = node(fs, extr_path, "R"), node(fs, extr_path, "T").reshape(-1)
    fs.release()
    if k1.shape != (3, 3) or k2.shape != (3, 3) or rotation.shape != (3, 3) or translation.shape != (3,):
        raise CalibrationInputError(f"{folder}: M1/M2/R must be 3 x 3 and T three numbers")
    if image_size is None:
        raise CalibrationInputError(f"{folder}: the image size is needed to rectify")
    return _rectifier_from_model(k1, d1.reshape(-1), k2, d2.reshape(-1), rotation, translation, image_size, str(folder))


def read_stereo_json(path: Path) -> StereoRectifier:
    from oaworkstation.geometry.stereo import CalibrationError, StereoCalibration

    try:
        data = json.loads(path.read_text())
        cal = StereoCalibration.from_dict(data, source=str(path))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        if isinstance(exc, CalibrationError):
            raise CalibrationInputError(str(exc)) from None
        raise CalibrationInputError(f"{path}: cannot read as our stereo calibration JSON ({exc})") from None
    return rectifier_from_calibration(cal, str(path))


def rectifier_from_calibration(cal: Any, source: str) -> StereoRectifier:
    """The rectifier of our stereo calibration model (geometry.stereo.StereoCalibration)."""
    return _rectifier_from_model(cal.left.matrix, np.asarray(cal.left.dist_coeffs, float).reshape(-1),
                                 cal.right.matrix, np.asarray(cal.right.dist_coeffs, float).reshape(-1),
                                 cal.rotation, cal.translation_m, cal.image_size, source)


def load_stereo_calibration(path: str | Path, image_size: tuple[int, int] | None = None) -> StereoRectifier:
    """Any of the three formats, by what the path is (folder, .json, otherwise KITTI text)."""
    path = Path(path)
    if path.is_dir():
        return read_opencv_folder(path, image_size)
    if not path.exists():
        raise CalibrationInputError(f"{path}: no such file or folder")
    if path.suffix.lower() == ".json":
        return read_stereo_json(path)
    return read_kitti_calib(path)
