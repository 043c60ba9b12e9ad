"""calibration.json: its one writer and its one reader, and the installed (active) copy.

The file is ``CalibrationResult.to_json()`` plus ``sonar_to_camera_opencv`` (the
transform the workstation applies, in the OpenCV camera frame, whatever the
convention of the parameters). Readers take that key when present and fall back
to the parameters and their convention for files written before it existed.
"""

from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from oaworkstation.fileio import write_json_atomic
from oaworkstation.geometry.rotations import OPENCV_FROM_PHOTOGRAMMETRIC, opk_to_matrix
from oaworkstation.geometry.transforms import Transform
from oaworkstation.settings.paths import user_calib_dir

ACTIVE_FILE = "opto_acoustic.json"


class CalibrationFileError(ValueError):
    """A calibration.json that cannot be used; the message names the file and the key."""


def calibration_json(result: Any, *, source: str | None = None) -> dict:
    """The content of calibration.json for one solved calibration."""
    data = result.to_json()
    data["sonar_to_camera_opencv"] = result.sonar_to_camera_opencv().to_dict()
    if source is not None:
        data["source"] = source
    return data


def write_calibration_json(result: Any, path: str | Path, *, source: str | None = None) -> Path:
    return write_json_atomic(path, calibration_json(result, source=source), indent=2, trailing_newline=True)


def read_sonar_to_camera(path: str | Path) -> Transform:
    """sonar_to_camera (OpenCV camera frame) from a calibration.json; errors name the file and key."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise CalibrationFileError(f"{p}: cannot read the opto-acoustic calibration: {exc}") from None
    if not isinstance(data, dict):
        raise CalibrationFileError(f"{p}: expected a JSON object")
    if "sonar_to_camera_opencv" in data:
        try:
            return Transform.from_dict(data["sonar_to_camera_opencv"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationFileError(f"{p}: sonar_to_camera_opencv: missing or bad value ({exc})") from None
    try:
        par = {k: float(v["value"]) for k, v in data["parameters"].items()}
        t = np.array([par["tx_m"], par["ty_m"], par["tz_m"]])
        r = opk_to_matrix(par["omega_deg"], par["phi_deg"], par["kappa_deg"], degrees=True)
        scale = par.get("scale", 1.0)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise CalibrationFileError(f"{p}: parameters: missing or bad value ({exc})") from None
    if str(data.get("convention", "")).startswith("camera frame photogrammetric"):
        d = OPENCV_FROM_PHOTOGRAMMETRIC
        r, t = d @ r, d @ t
    return Transform(r, t, scale)


def active_calibration_path() -> Path:
    """The calibration the workstation applies at start-up (made so by `oaw calibrate --install`)."""
    return user_calib_dir() / ACTIVE_FILE


def install_calibration(calibration_file: str | Path) -> Path:
    """Make a calibration.json the active one: checked, stamped and copied into the user's folder."""
    src = Path(calibration_file)
    read_sonar_to_camera(src)  # refuse what the workstation could not apply
    data = json.loads(src.read_text(encoding="utf-8"))
    data.setdefault("source", str(src.resolve()))
    data["installed_utc"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    return write_json_atomic(active_calibration_path(), data, indent=2, trailing_newline=True, make_parents=True)
