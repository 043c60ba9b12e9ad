"""The stereo camera model every part shares: both eyes' intrinsics, x_right = R x_left + T,
its JSON file and its rectification.

Convention (OpenCV, docs/internals.md): ``x_right = R @ x_left + T`` with T in
metres, T ~ (-0.120, 0, 0) for the ZED2 (the right eye sits at +baseline along the
left camera's x axis). The JSON file has exactly the keys ``oaw zed info`` prints
plus ``provenance``, optional ``rms_*`` figures and, for a calibration fitted from
board images, the fit's diagnostics (``fit``). Device formats (the ZED2's factory
SN<serial>.conf) are read in sensors/zed/calibration.py.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from oaworkstation.fileio import write_json_atomic
from oaworkstation.geometry.camera import CameraIntrinsics
from oaworkstation.geometry.rotations import is_rotation
from oaworkstation.specs import RESOLUTION_NAMES, resolution_from_size, resolution_size

CALIBRATION_FORMAT = "oaworkstation.stereo_calibration"
CALIBRATION_SCHEMA_VERSION = 1
FIT_KEYS = ("per_frame", "frames_used", "frames_skipped", "board")


class CalibrationError(ValueError):
    """A calibration file that cannot be used; the message names the file and the key."""


# A stereo pair's baseline is physically between a few millimetres and a couple of metres
# (ZED2 120 mm, ZED Mini 63 mm, KITTI's rig 0.54 m); outside that a file is damaged or in
# the wrong unit (metres given as millimetres), and depth from it would be nonsense.
MIN_BASELINE_M = 0.005
MAX_BASELINE_M = 2.0


def _rect(roi) -> tuple[int, int, int, int]:
    """OpenCV's valid-pixel rectangle (x, y, width, height) as a fixed-size tuple."""
    x, y, w, h = roi
    return (x, y, w, h)


@dataclass(frozen=True)
class RectificationMaps:
    """Everything ``cv2.stereoRectify`` + ``initUndistortRectifyMap`` give for one image size."""

    image_size: tuple[int, int]
    left_map: tuple[np.ndarray, np.ndarray]  # CV_16SC2 fixed-point maps (fast remap)
    right_map: tuple[np.ndarray, np.ndarray]
    rectify_left: np.ndarray  # R1: left camera -> rectified left
    rectify_right: np.ndarray  # R2
    projection_left: np.ndarray  # P1 (3x4)
    projection_right: np.ndarray  # P2 (3x4), P2[0, 3] = fx' * Tx'
    disparity_to_depth: np.ndarray  # Q (4x4)
    roi_left: tuple[int, int, int, int]
    roi_right: tuple[int, int, int, int]

    @property
    def baseline_m(self) -> float:
        return float(-self.projection_right[0, 3] / self.projection_right[0, 0])

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import cv2

        return (cv2.remap(left, *self.left_map, cv2.INTER_LINEAR),
                cv2.remap(right, *self.right_map, cv2.INTER_LINEAR))


@dataclass
class StereoCalibration:
    """Intrinsics of both eyes and the right-from-left extrinsics at one ZED2 mode."""

    left: CameraIntrinsics
    right: CameraIntrinsics
    rotation: np.ndarray  # R, right-from-left
    translation_m: np.ndarray  # T, right-from-left, metres
    resolution: str | None = None  # the ZED2 mode of the image size; None for another camera
    provenance: dict = field(default_factory=dict)
    rms: dict = field(default_factory=dict)  # e.g. {"rms_left": 0.14, "rms_right": 0.15, "rms_stereo": 0.16}
    fit: dict = field(default_factory=dict)  # a board calibration's diagnostics (per_frame, frames_used, ...)
    variants: dict = field(default_factory=dict, repr=False)  # other modes of a factory file
    _maps: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        r = np.asarray(self.rotation, dtype=float)
        t = np.asarray(self.translation_m, dtype=float).reshape(-1)
        if r.shape != (3, 3) or not is_rotation(r, tol=1e-6):
            raise CalibrationError(f"rotation must be a proper 3x3 rotation matrix, got {r.tolist()}")
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise CalibrationError(f"translation_m must be 3 finite numbers, got {t.tolist()}")
        if self.left.size != self.right.size:
            raise CalibrationError(f"left {self.left.size} and right {self.right.size} image sizes differ")
        baseline = float(np.linalg.norm(t))
        if not MIN_BASELINE_M <= baseline <= MAX_BASELINE_M:
            raise CalibrationError(f"translation_m {t.tolist()}: baseline {baseline:g} m is not a stereo baseline "
                                   f"({MIN_BASELINE_M:g}-{MAX_BASELINE_M:g} m)")
        self.rotation, self.translation_m = r, t
        if self.resolution is None:
            self.resolution = resolution_from_size(*self.left.size)

    # views --------------------------------------------------------------
    @property
    def image_size(self) -> tuple[int, int]:
        return self.left.size

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.translation_m))

    def _rms(self, key: str) -> float:
        return float(self.rms.get(key, float("nan")))

    @property
    def rms_left(self) -> float:
        return self._rms("rms_left")

    @property
    def rms_right(self) -> float:
        return self._rms("rms_right")

    @property
    def rms_stereo(self) -> float:
        return self._rms("rms_stereo")

    @property
    def per_frame(self) -> list[dict]:
        return list(self.fit.get("per_frame", []))

    @property
    def frames_used(self) -> list[str]:
        return list(self.fit.get("frames_used", []))

    @property
    def frames_skipped(self) -> list[str]:
        return list(self.fit.get("frames_skipped", []))

    @property
    def board(self) -> dict | None:
        return self.fit.get("board")

    def info_dict(self) -> dict:
        """The JSON `oaw zed info` prints (also the core of our calibration file)."""

        def eye(c: CameraIntrinsics) -> dict:
            return {"fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy, "distortion": list(c.distortion)}

        return {"resolution": self.resolution, "image_size": list(self.image_size),
                "left": eye(self.left), "right": eye(self.right),
                "rotation": self.rotation.tolist(), "translation_m": self.translation_m.tolist()}

    def to_dict(self) -> dict:
        d = {"format": CALIBRATION_FORMAT, "schema_version": CALIBRATION_SCHEMA_VERSION}
        d.update(self.info_dict())
        d["provenance"] = dict(self.provenance)
        d.update({k: float(v) for k, v in self.rms.items()})
        if self.fit:
            d.update({"baseline_m": self.baseline_m, **{k: self.fit[k] for k in FIT_KEYS if k in self.fit},
                      "extrinsics_convention": "x_right = R x_left + T (OpenCV), metres"})
        return d

    # other resolutions -------------------------------------------------------
    def for_resolution(self, resolution: str | None) -> "StereoCalibration":
        """This calibration at another ZED2 mode: the factory file's own entry when it has
        one, otherwise the intrinsics scaled with the image (HD and VGA are binned FHD)."""
        if resolution is None or resolution == self.resolution:
            return self
        if resolution in self.variants:
            return self.variants[resolution]
        w, h = resolution_size(resolution)
        return StereoCalibration(self.left.scaled(w, h), self.right.scaled(w, h), self.rotation,
                                 self.translation_m, resolution,
                                 {**self.provenance, "scaled_from": self.resolution}, dict(self.rms))

    # rectification ---------------------------------------------------------------
    def rectification_maps(self, resolution: str | None = None, alpha: float = 0.0) -> RectificationMaps:
        """stereoRectify + initUndistortRectifyMap, computed once per (resolution, alpha)."""
        import cv2

        res = resolution or self.resolution
        key = (res, float(alpha))
        if key in self._maps:
            return self._maps[key]
        cal = self.for_resolution(res)
        size = cal.image_size
        r1, r2, p1, p2, q, roi1, roi2 = cv2.stereoRectify(
            cal.left.matrix, cal.left.dist_coeffs, cal.right.matrix, cal.right.dist_coeffs, size,
            cal.rotation, cal.translation_m.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha)
        lm = cv2.initUndistortRectifyMap(cal.left.matrix, cal.left.dist_coeffs, r1, p1, size, cv2.CV_16SC2)
        rm = cv2.initUndistortRectifyMap(cal.right.matrix, cal.right.dist_coeffs, r2, p2, size, cv2.CV_16SC2)
        maps = RectificationMaps(size, lm, rm, r1, r2, p1, p2, q, _rect(roi1), _rect(roi2))
        self._maps[key] = maps
        return maps

    def rectify_points(self, pixels: np.ndarray, eye: str, resolution: str | None = None) -> np.ndarray:
        """Raw pixels (N, 2) of one eye -> pixels in the rectified image of that eye."""
        import cv2

        maps = self.rectification_maps(resolution)
        cal = self.for_resolution(resolution or self.resolution)
        intr, r, p = ((cal.left, maps.rectify_left, maps.projection_left) if eye == "left"
                      else (cal.right, maps.rectify_right, maps.projection_right))
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        out = cv2.undistortPoints(px, intr.matrix, intr.dist_coeffs, R=r, P=p,
                                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12))
        return out.reshape(-1, 2)

    # files -----------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write our JSON calibration file atomically (.part then rename)."""
        return write_json_atomic(path, self.to_dict(), make_parents=True)

    @classmethod
    def from_dict(cls, data: Any, source: str = "<dict>") -> "StereoCalibration":
        """Parse our calibration JSON; errors name the file and the key."""
        if not isinstance(data, dict):
            raise CalibrationError(f"{source}: expected a JSON object")
        version = data.get("schema_version", CALIBRATION_SCHEMA_VERSION)
        if not isinstance(version, int) or version > CALIBRATION_SCHEMA_VERSION:
            raise CalibrationError(f"{source}: schema_version {version!r} is newer than this software reads "
                                   f"({CALIBRATION_SCHEMA_VERSION})")
        for key in ("image_size", "left", "right", "rotation", "translation_m"):
            if key not in data:
                raise CalibrationError(f"{source}: missing key {key!r}")
        try:
            w, h = (int(v) for v in data["image_size"])
        except (TypeError, ValueError):
            raise CalibrationError(f"{source}: image_size must be [width, height], got {data['image_size']!r}") from None
        res = data.get("resolution") or resolution_from_size(w, h)
        if res is not None and res not in RESOLUTION_NAMES:
            raise CalibrationError(f"{source}: resolution {res!r} is not a ZED2 mode ({', '.join(RESOLUTION_NAMES)})")
        if res is not None and resolution_size(res) != (w, h):
            raise CalibrationError(f"{source}: image_size {[w, h]} does not match resolution {res} "
                                   f"{list(resolution_size(res))}")
        eyes = []
        for eye in ("left", "right"):
            d = data[eye]
            if not isinstance(d, dict):
                raise CalibrationError(f"{source}: {eye!r} must be an object")
            for key in ("fx", "fy", "cx", "cy"):
                if key not in d:
                    raise CalibrationError(f"{source}: missing key {eye}.{key}")
            dist = d.get("distortion", [0.0] * 5)
            for key in ("fx", "fy"):
                try:
                    focal = float(d[key])
                except (TypeError, ValueError):
                    continue  # reported below with the other fields
                if not focal > 0:
                    raise CalibrationError(f"{source}: {eye}.{key} = {focal:g}: a focal length must be positive "
                                           f"(pixels)")
            try:
                vals = [float(d[k]) for k in ("fx", "fy", "cx", "cy")]
                dist = [float(v) for v in dist]
                if len(dist) != 5 or not np.all(np.isfinite(vals + dist)):
                    raise ValueError
                fx, fy, cx, cy = vals
                k1, k2, t1, t2, k3 = dist  # OpenCV's (k1, k2, p1, p2, k3)
                eyes.append(CameraIntrinsics(fx, fy, cx, cy, w, h, (k1, k2, t1, t2, k3)))
            except (TypeError, ValueError):
                raise CalibrationError(f"{source}: {eye} needs finite fx, fy, cx, cy > 0 and 5 distortion "
                                       f"coefficients [k1, k2, p1, p2, k3]") from None
        try:
            rot = np.asarray(data["rotation"], dtype=float)
            trans = np.asarray(data["translation_m"], dtype=float)
        except (TypeError, ValueError):
            raise CalibrationError(f"{source}: rotation/translation_m must be numbers") from None
        rms = {k: float(v) for k, v in data.items() if k.startswith("rms_") and isinstance(v, (int, float))}
        try:
            fit = {k: data[k] for k in FIT_KEYS if k in data}
            return cls(eyes[0], eyes[1], rot, trans, res, dict(data.get("provenance") or {}), rms, fit=fit)
        except CalibrationError as exc:
            raise CalibrationError(f"{source}: {exc}") from None
