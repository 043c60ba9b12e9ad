"""Outlines drawn in the 3D view: a camera's frustum, the sonar fan's footprint."""

from __future__ import annotations

import math

import numpy as np


def frustum_lines(camera_to_world: np.ndarray, size_m: float = 0.12, aspect: float = 16 / 9,
                  fov_deg: float = 90.0) -> tuple[np.ndarray, np.ndarray]:
    """A camera frustum (OpenCV camera: z forward) as line-set points and index pairs, world frame."""
    half_w = size_m * math.tan(math.radians(fov_deg) / 2)
    half_h = half_w / aspect
    corners_camera = np.array([[0, 0, 0], [-half_w, -half_h, size_m], [half_w, -half_h, size_m],
                               [half_w, half_h, size_m], [-half_w, half_h, size_m]], float)
    m = np.asarray(camera_to_world, float)
    corners_world = corners_camera @ m[:3, :3].T + m[:3, 3]
    lines = np.array([[0, 1], [0, 2], [0, 3], [0, 4], [1, 2], [2, 3], [3, 4], [4, 1]])
    return corners_world, lines


def fan_footprint_sonar(range_m: float, aperture_deg: float, n: int = 24) -> np.ndarray:
    """The fan's outline in the sonar frame's XY plane (S: X right, Y forward), closed."""
    half = math.radians(aperture_deg) / 2
    az = np.linspace(-half, half, n)
    arc = np.stack([range_m * np.sin(az), range_m * np.cos(az), np.zeros(n)], axis=1)
    return np.vstack([[0, 0, 0], arc, [0, 0, 0]])
