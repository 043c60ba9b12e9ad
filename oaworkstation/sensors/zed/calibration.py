"""ZED2 stereo calibration: factory SN<serial>.conf files, our JSON files, rectification.

Convention (OpenCV, docs/internals.md): ``x_right = R @ x_left + T`` with T in
metres, T ~ (-0.120, 0, 0) for the ZED2 (the right eye sits at +baseline along the
left camera's x axis).

Factory files (``SN<serial>.conf``, INI) hold per mode ``[LEFT_CAM_<res>]`` and
``[RIGHT_CAM_<res>]`` with fx fy cx cy k1 k2 (p1 p2 k3), and ``[STEREO]`` with
``Baseline`` (mm), ``TY``/``TZ`` (mm, one pair for all modes in older files, or
``TY_<res>``/``TZ_<res>`` per mode) and the per-mode rotation vector
``RX_<res>``, ``CV_<res>``, ``RZ_<res>`` (radians). We read them as
R = Rodrigues((RX, CV, RZ)) and T = (-Baseline, TY, TZ) / 1000; the
rectification test (tests/zed) checks that this puts matching points of the
simulated rig on the same row.

Our own file (JSON, kept in calib/) has exactly the keys ``oaw zed info`` prints
plus ``provenance`` and optional ``rms_*`` figures.
"""

from __future__ import annotations

import configparser
import json
import re
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from oaworkstation.fileio import write_json_atomic, write_text_atomic
from oaworkstation.geometry.camera import CameraIntrinsics
from oaworkstation.geometry.rotations import is_rotation
from oaworkstation.sensors.zed.types import (
    RESOLUTION_NAMES,
    resolution_from_size,
    resolution_size,
)

CALIBRATION_FORMAT = "oaworkstation.stereo_calibration"
CALIBRATION_SCHEMA_VERSION = 1
DEFAULT_CALIB_DIR = Path(__file__).resolve().parents[3] / "calib"
_CONF_INTRINSIC_KEYS = ("fx", "fy", "cx", "cy", "k1", "k2")
_CONF_OPTIONAL_KEYS = ("p1", "p2", "k3")


class CalibrationError(ValueError):
    """A calibration file that cannot be used; the message names the file and the key."""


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
    resolution: str = "VGA"
    provenance: dict = field(default_factory=dict)
    rms: dict = field(default_factory=dict)  # e.g. {"rms_reprojection_px": 0.31}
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
        self.rotation, self.translation_m = r, t

    # views --------------------------------------------------------------
    @property
    def image_size(self) -> tuple[int, int]:
        return self.left.size

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.translation_m))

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
        return d

    # other resolutions -------------------------------------------------------
    def for_resolution(self, resolution: str) -> "StereoCalibration":
        """This calibration at another ZED2 mode: the factory file's own entry when it has
        one, otherwise the intrinsics scaled with the image (HD and VGA are binned FHD)."""
        if resolution == self.resolution:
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
        maps = RectificationMaps(size, lm, rm, r1, r2, p1, p2, q, tuple(roi1), tuple(roi2))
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
        if res not in RESOLUTION_NAMES:
            raise CalibrationError(f"{source}: resolution {res!r} is not a ZED2 mode ({', '.join(RESOLUTION_NAMES)})")
        if resolution_size(res) != (w, h):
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
            try:
                vals = [float(d[k]) for k in ("fx", "fy", "cx", "cy")]
                dist = [float(v) for v in dist]
                if len(dist) != 5 or not np.all(np.isfinite(vals + dist)):
                    raise ValueError
                eyes.append(CameraIntrinsics(*vals, w, h, tuple(dist)))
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
            return cls(eyes[0], eyes[1], rot, trans, res, dict(data.get("provenance") or {}), rms)
        except CalibrationError as exc:
            raise CalibrationError(f"{source}: {exc}") from None


# --------------------------------------------------------------------------- factory .conf
def _conf_float(parser: configparser.ConfigParser, section: str, key: str, source: str,
                default: float | None = None) -> float:
    if not parser.has_section(section):
        raise CalibrationError(f"{source}: missing section [{section}]")
    if not parser.has_option(section, key):
        if default is not None:
            return default
        raise CalibrationError(f"{source}: [{section}] missing key {key!r}")
    raw = parser.get(section, key)
    try:
        value = float(raw)
    except ValueError:
        raise CalibrationError(f"{source}: [{section}] {key} = {raw!r} is not a number") from None
    if not np.isfinite(value):
        raise CalibrationError(f"{source}: [{section}] {key} = {raw!r} is not finite")
    return value


def _serial_from_name(path: Path) -> int | None:
    m = re.search(r"SN(\d+)", path.name, re.IGNORECASE)
    return int(m.group(1)) if m else None


def parse_factory_conf(text: str, source: str = "<conf>") -> dict[str, StereoCalibration]:
    """Parse a ZED SN<serial>.conf into one StereoCalibration per mode it holds (in air)."""
    import cv2

    parser = configparser.ConfigParser(strict=False, interpolation=None)  # keys are lower-cased
    text = text.lstrip("\ufeff").replace("\r\n", "\n")  # files saved on Windows: BOM, CRLF
    try:
        parser.read_string(text, source=source)
    except configparser.Error as exc:
        raise CalibrationError(f"{source}: not a ZED calibration file: {exc}".replace("\n", " ")) from None
    parser_sections = {s.upper(): s for s in parser.sections()}
    if "STEREO" not in parser_sections:
        raise CalibrationError(f"{source}: missing section [STEREO]")
    stereo = parser_sections["STEREO"]
    present = [r for r in RESOLUTION_NAMES
               if f"LEFT_CAM_{r}" in parser_sections or f"RIGHT_CAM_{r}" in parser_sections]
    if not present:
        raise CalibrationError(f"{source}: no [LEFT_CAM_<res>] section (res in {', '.join(RESOLUTION_NAMES)})")
    baseline_mm = _conf_float(parser, stereo, "baseline", source)
    single_ty = parser.has_option(stereo, "ty")
    single_tz = parser.has_option(stereo, "tz")
    serial = None
    misc = parser_sections.get("MISC")
    provenance = {"source": "ZED factory calibration (in air)", "file": Path(source).name, "medium": "air"}
    if misc and parser.has_option(misc, "sensor_id"):
        provenance["sensor_id"] = parser.get(misc, "sensor_id")
    serial = _serial_from_name(Path(source))
    if serial is not None:
        provenance["serial_number"] = serial
    out: dict[str, StereoCalibration] = {}
    for res in present:
        w, h = resolution_size(res)
        eyes = []
        for eye in ("LEFT", "RIGHT"):
            sec_name = f"{eye}_CAM_{res}"
            if sec_name not in parser_sections:
                raise CalibrationError(f"{source}: missing section [{sec_name}]")
            sec = parser_sections[sec_name]
            v = [_conf_float(parser, sec, k, source) for k in _CONF_INTRINSIC_KEYS]
            opt = [_conf_float(parser, sec, k, source, default=0.0) for k in _CONF_OPTIONAL_KEYS]
            fx, fy, cx, cy, k1, k2 = v
            p1, p2, k3 = opt
            try:
                eyes.append(CameraIntrinsics(fx, fy, cx, cy, w, h, (k1, k2, p1, p2, k3)))
            except ValueError as exc:
                raise CalibrationError(f"{source}: [{sec_name}] {exc}") from None
        ty = _conf_float(parser, stereo, "ty" if single_ty else f"ty_{res.lower()}", source)
        tz = _conf_float(parser, stereo, "tz" if single_tz else f"tz_{res.lower()}", source)
        rvec = np.array([_conf_float(parser, stereo, f"{k}_{res.lower()}", source) for k in ("rx", "cv", "rz")])
        rotation, _ = cv2.Rodrigues(rvec.reshape(3, 1))
        translation = np.array([-baseline_mm, ty, tz]) / 1000.0
        out[res] = StereoCalibration(eyes[0], eyes[1], rotation, translation, res, dict(provenance))
    for cal in out.values():
        cal.variants = {r: c for r, c in out.items() if r != cal.resolution}
    return out


def _num(value: float) -> str:
    return f"{float(value):.12g}"


def format_factory_conf(calibrations: dict[str, StereoCalibration], *, single_t: bool = False,
                        misc: dict | None = None) -> str:
    """Write a ZED-style SN<serial>.conf (the inverse of :func:`parse_factory_conf`).

    ``single_t`` selects the older layout with one TY/TZ for every mode. Used for
    the simulated camera's factory file and for tests of both layouts.
    """
    import cv2

    lines: list[str] = []
    for res in RESOLUTION_NAMES:
        if res not in calibrations:
            continue
        cal = calibrations[res]
        for eye, c in (("LEFT", cal.left), ("RIGHT", cal.right)):
            k1, k2, p1, p2, k3 = c.distortion
            lines += [f"[{eye}_CAM_{res}]", f"cx={_num(c.cx)}", f"cy={_num(c.cy)}", f"fx={_num(c.fx)}", f"fy={_num(c.fy)}",
                      f"k1={_num(k1)}", f"k2={_num(k2)}", f"p1={_num(p1)}", f"p2={_num(p2)}", f"k3={_num(k3)}", ""]
    first = calibrations[next(r for r in RESOLUTION_NAMES if r in calibrations)]
    lines += ["[STEREO]", f"Baseline={_num(-first.translation_m[0] * 1000.0)}"]
    if single_t:
        lines += [f"TY={_num(first.translation_m[1] * 1000.0)}", f"TZ={_num(first.translation_m[2] * 1000.0)}"]
    for res in RESOLUTION_NAMES:
        if res not in calibrations:
            continue
        cal = calibrations[res]
        rvec = cv2.Rodrigues(cal.rotation)[0].reshape(3)
        if not single_t:
            lines += [f"TY_{res}={_num(cal.translation_m[1] * 1000.0)}", f"TZ_{res}={_num(cal.translation_m[2] * 1000.0)}"]
        lines += [f"CV_{res}={_num(float(rvec[1]))}", f"RX_{res}={_num(float(rvec[0]))}", f"RZ_{res}={_num(float(rvec[2]))}"]
    lines.append("")
    if misc:
        lines += ["[MISC]"] + [f"{k}={v}" for k, v in misc.items()] + [""]
    return "\n".join(lines)


def write_factory_conf(path: str | Path, calibrations: dict[str, StereoCalibration], **kwargs: Any) -> Path:
    return write_text_atomic(path, format_factory_conf(calibrations, **kwargs), make_parents=True)


# --------------------------------------------------------------------------- loading any file
def load_calibration(path: str | Path, resolution: str | None = None) -> StereoCalibration:
    """Read a factory SN<serial>.conf or our JSON; ``resolution`` picks (or scales to) a mode.

    A bare file name that does not exist is looked up in calib/.
    """
    p = Path(path)
    if not p.exists() and not p.is_absolute() and (DEFAULT_CALIB_DIR / p).exists():
        p = DEFAULT_CALIB_DIR / p
    if resolution is not None and resolution not in RESOLUTION_NAMES:
        raise CalibrationError(f"resolution {resolution!r} is not a ZED2 mode ({', '.join(RESOLUTION_NAMES)})")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{p}: cannot read: {exc}") from None
    text = text.lstrip("\ufeff")
    stripped = text.lstrip()
    if p.suffix.lower() == ".json" or stripped.startswith("{"):
        try:
            data = json.loads(text)
        except ValueError as exc:
            raise CalibrationError(f"{p}: not valid JSON: {exc}") from None
        cal = StereoCalibration.from_dict(data, source=str(p))
        return cal if resolution is None else cal.for_resolution(resolution)
    cals = parse_factory_conf(text, source=str(p))
    res = resolution or ("VGA" if "VGA" in cals else next(iter(cals)))
    if res not in cals:
        raise CalibrationError(f"{p}: no [LEFT_CAM_{res}] section (file has {', '.join(cals)})")
    return cals[res]


def calibration_from_rig(rig, resolution: str = "VGA", *, underwater: bool = True,
                         source: str = "simulated ground truth") -> StereoCalibration:
    """The true calibration of a simulated rig (in water, or the factory in-air one)."""
    left, right = rig.underwater_intrinsics(resolution) if underwater else rig.factory_intrinsics(resolution)
    prov = {"source": source, "medium": "water" if underwater else "air",
            "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "serial_number": int(rig.serial_number)}
    return StereoCalibration(left, right, np.asarray(rig.stereo_rotation), np.asarray(rig.stereo_translation_m),
                             resolution, prov)


def factory_calibrations_from_rig(rig) -> dict[str, StereoCalibration]:
    return {res: calibration_from_rig(rig, res, underwater=False, source="ZED factory calibration (in air)")
            for res in RESOLUTION_NAMES}


def replace_provenance(cal: StereoCalibration, **provenance: Any) -> StereoCalibration:
    return replace(cal, provenance={**cal.provenance, **provenance})
