"""The simulated BlueROV2 sensor rig: ZED2 (left camera = camera frame) and M750d sonar.

Frames: body B is FRD (x forward, y right, z down); camera C is OpenCV's (x
right, y down, z forward); sonar S is eq. 1's (X right, Y forward, Z up).
The default sonar_to_camera is the seed paper's Table 4 converted from the
photogrammetric camera frame to OpenCV's: R_cv = diag(1,-1,-1) R_ph, which
turns omega -89.70 deg into +90.30 deg, and T_cv = (4.3, -16.4, -30.7) cm.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TypedDict

import numpy as np

from oaworkstation.geometry.camera import CameraIntrinsics
from oaworkstation.geometry.rotations import OPENCV_FROM_PHOTOGRAMMETRIC, opk_to_matrix, rot_y
from oaworkstation.geometry.transforms import Transform
from oaworkstation.specs import ZED_RESOLUTIONS

# Typical in-air ZED2 factory intrinsics per mode (left, right): fx, fy, cx, cy, k1, k2, p1, p2, k3.
# 2K and FHD are crops of the same pixel pitch; HD and VGA are 2x2 and 4x4 binned.
FACTORY_INTRINSICS = {
    "2K": ((1058.9, 1058.6, 1109.3, 634.2, -0.0415, 0.0102, 0.0002, -0.0001, -0.0049),
           (1059.8, 1059.5, 1102.6, 629.8, -0.0409, 0.0098, 0.0001, 0.0002, -0.0047)),
    "FHD": ((1058.9, 1058.6, 965.3, 553.2, -0.0415, 0.0102, 0.0002, -0.0001, -0.0049),
            (1059.8, 1059.5, 958.6, 548.8, -0.0409, 0.0098, 0.0001, 0.0002, -0.0047)),
    "HD": ((529.5, 529.3, 645.1, 364.6, -0.0415, 0.0102, 0.0002, -0.0001, -0.0049),
           (529.9, 529.8, 641.8, 362.4, -0.0409, 0.0098, 0.0001, 0.0002, -0.0047)),
    "VGA": ((264.7, 264.6, 338.5, 186.3, -0.0415, 0.0102, 0.0002, -0.0001, -0.0049),
            (264.9, 264.9, 336.9, 185.2, -0.0409, 0.0098, 0.0001, 0.0002, -0.0047)),
}

WATER_REFRACTIVE_INDEX = 1.333
# Flat-port distortion in water: pincushion that the in-air barrel does not cancel.
UNDERWATER_DISTORTION = ((0.105, 0.030, 0.0003, -0.0002, 0.0), (0.098, 0.034, 0.0001, 0.0003, 0.0))

ZED2_BASELINE_M = 0.120

class OpkPose(TypedDict):
    """A similarity transform as the paper tabulates it: omega, phi, kappa (degrees), translation, scale."""

    omega_deg: float
    phi_deg: float
    kappa_deg: float
    translation_m: tuple[float, float, float]
    scale: float


# Paper Table 4, photogrammetric camera frame.
PAPER_SONAR_TO_CAMERA_PHOTOGRAMMETRIC: OpkPose = {
    "omega_deg": -89.70, "phi_deg": 0.01, "kappa_deg": -0.02,
    "translation_m": (0.043, 0.164, 0.307), "scale": 1.0,
}


def paper_sonar_to_camera_opencv() -> Transform:
    p = PAPER_SONAR_TO_CAMERA_PHOTOGRAMMETRIC
    r_ph = opk_to_matrix(p["omega_deg"], p["phi_deg"], p["kappa_deg"], degrees=True)
    r_cv = OPENCV_FROM_PHOTOGRAMMETRIC @ r_ph
    t_cv = OPENCV_FROM_PHOTOGRAMMETRIC @ np.asarray(p["translation_m"])
    return Transform(r_cv, t_cv, p["scale"])


def intrinsics_from_tuple(values, width: int, height: int) -> CameraIntrinsics:
    fx, fy, cx, cy, *dist = values
    return CameraIntrinsics(fx, fy, cx, cy, width, height, tuple(dist))


def _camera_to_body(tilt_down_deg: float, position_body_m) -> Transform:
    # Untilted camera: z along body x (forward), x along body y (right), y along body z (down).
    r0 = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    return Transform(rot_y(-np.radians(tilt_down_deg)) @ r0, position_body_m)


@dataclass
class Rig:
    """Everything rigidly mounted on the vehicle, with its true calibration."""

    tilt_down_deg: float = 30.0
    camera_position_body_m: tuple[float, float, float] = (0.22, -0.06, 0.08)
    sonar_to_camera: Transform = field(default_factory=paper_sonar_to_camera_opencv)
    # x_right = R x_left + T (OpenCV); right eye at +baseline along the left camera's x.
    stereo_rotation: np.ndarray = field(
        default_factory=lambda: opk_to_matrix(0.0021, -0.0034, 0.0012))
    stereo_translation_m: np.ndarray = field(
        default_factory=lambda: np.array([-ZED2_BASELINE_M, 0.00021, -0.00043]))
    focal_scale_in_water: float = WATER_REFRACTIVE_INDEX
    serial_number: int = 28145137

    @property
    def camera_to_body(self) -> Transform:
        return _camera_to_body(self.tilt_down_deg, self.camera_position_body_m)

    @property
    def sonar_to_body(self) -> Transform:
        return self.camera_to_body @ self.sonar_to_camera

    @property
    def right_from_left(self) -> Transform:
        return Transform(self.stereo_rotation, self.stereo_translation_m)

    def factory_intrinsics(self, resolution: str = "VGA") -> tuple[CameraIntrinsics, CameraIntrinsics]:
        """In-air intrinsics (what a factory SN<serial>.conf holds)."""
        w, h, _ = ZED_RESOLUTIONS[resolution]
        left, right = FACTORY_INTRINSICS[resolution]
        return intrinsics_from_tuple(left, w, h), intrinsics_from_tuple(right, w, h)

    def underwater_intrinsics(self, resolution: str = "VGA") -> tuple[CameraIntrinsics, CameraIntrinsics]:
        """True in-water intrinsics: focal x n_water, flat-port pincushion distortion."""
        w, h, _ = ZED_RESOLUTIONS[resolution]
        out = []
        for values, dist in zip(FACTORY_INTRINSICS[resolution], UNDERWATER_DISTORTION):
            fx, fy, cx, cy = values[:4]
            s = self.focal_scale_in_water
            out.append(CameraIntrinsics(fx * s, fy * s, cx, cy, w, h, dist))
        return out[0], out[1]

    def to_dict(self, resolution: str = "VGA") -> dict:
        left, right = self.underwater_intrinsics(resolution)
        fl, fr = self.factory_intrinsics(resolution)
        s2c = self.sonar_to_camera
        omega, phi, kappa = s2c.opk(degrees=True)
        return {
            "camera_frame": "opencv (x right, y down, z forward); left ZED2 camera",
            "sonar_frame": "X right, Y forward (boresight), Z up",
            "sonar_to_camera": {
                "matrix": s2c.matrix.tolist(),
                "omega_deg": omega, "phi_deg": phi, "kappa_deg": kappa,
                "translation_m": s2c.translation.tolist(), "scale": s2c.scale,
            },
            "camera_to_body": self.camera_to_body.matrix.tolist(),
            "tilt_down_deg": self.tilt_down_deg,
            "camera": {
                "model": "ZED2", "serial_number": self.serial_number, "resolution": resolution,
                "image_size": [left.width, left.height],
                "left": left.to_dict(), "right": right.to_dict(),
                "factory_left": fl.to_dict(), "factory_right": fr.to_dict(),
                "rotation": self.stereo_rotation.tolist(),
                "translation_m": list(map(float, self.stereo_translation_m)),
            },
        }
