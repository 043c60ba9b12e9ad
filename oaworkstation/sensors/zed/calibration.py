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

Our own file (JSON; the shipped ones are in oaworkstation/resources/calib) has exactly the keys ``oaw zed info`` prints
plus ``provenance`` and optional ``rms_*`` figures.
"""

from __future__ import annotations

import configparser
import json
import re
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from oaworkstation.fileio import write_text_atomic
from oaworkstation.geometry.camera import CameraIntrinsics
from oaworkstation.geometry.stereo import MAX_BASELINE_M, MIN_BASELINE_M, CalibrationError, StereoCalibration
from oaworkstation.settings.paths import shipped_calib_dir
from oaworkstation.specs import RESOLUTION_NAMES, resolution_size

DEFAULT_CALIB_DIR = shipped_calib_dir()  # the calibrations that ship with the workstation
_CONF_INTRINSIC_KEYS = ("fx", "fy", "cx", "cy", "k1", "k2")
_CONF_OPTIONAL_KEYS = ("p1", "p2", "k3")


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
    if not MIN_BASELINE_M * 1000.0 <= abs(baseline_mm) <= MAX_BASELINE_M * 1000.0:
        raise CalibrationError(f"{source}: [STEREO] Baseline = {baseline_mm:g} mm is not a stereo baseline "
                               f"({MIN_BASELINE_M * 1000:g}-{MAX_BASELINE_M * 1000:g} mm; the ZED2's is 120)")
    single_ty = parser.has_option(stereo, "ty")
    single_tz = parser.has_option(stereo, "tz")
    serial = None
    misc = parser_sections.get("MISC")
    provenance: dict[str, str | int] = {"source": "ZED factory calibration (in air)", "file": Path(source).name,
                                        "medium": "air"}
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
            for key, value in (("fx", fx), ("fy", fy)):
                if not value > 0:
                    raise CalibrationError(f"{source}: [{sec_name}] {key} = {value:g}: a focal length must be "
                                           f"positive (pixels)")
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

    A bare file name that does not exist is looked up among the shipped calibrations.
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
