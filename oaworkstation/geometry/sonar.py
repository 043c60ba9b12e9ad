"""Forward-looking sonar geometry (seed paper eq. 1).

Sonar frame S: X right, Y forward (boresight), Z up, origin at the acoustic centre.
P_S = rho * (cos(delta) sin(alpha), cos(delta) cos(alpha), sin(delta)), with
range rho, azimuth alpha (positive towards +X, from +Y) and elevation delta
(positive up). The sonar measures rho and alpha; delta is lost.
"""

from __future__ import annotations

import numpy as np


def polar_to_sonar(range_m, azimuth_rad, elevation_rad) -> np.ndarray:
    """Eq. 1: (rho, alpha, delta) -> P_S, broadcasting; returns (..., 3)."""
    r = np.asarray(range_m, dtype=float)
    a = np.asarray(azimuth_rad, dtype=float)
    d = np.asarray(elevation_rad, dtype=float)
    cd = np.cos(d)
    return np.stack(np.broadcast_arrays(r * cd * np.sin(a), r * cd * np.cos(a), r * np.sin(d)), axis=-1)


def sonar_to_polar(points_sonar: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of eq. 1: P_S (..., 3) -> (range, azimuth, elevation) in metres and radians."""
    p = np.asarray(points_sonar, dtype=float)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    rng = np.sqrt(x * x + y * y + z * z)
    azimuth = np.arctan2(x, y)
    elevation = np.arctan2(z, np.hypot(x, y))
    return rng, azimuth, elevation


def fan_xy(range_m, azimuth_rad) -> tuple[np.ndarray, np.ndarray]:
    """Where a return is drawn in the fan image: (rho sin(alpha), rho cos(alpha))."""
    r = np.asarray(range_m, dtype=float)
    a = np.asarray(azimuth_rad, dtype=float)
    return r * np.sin(a), r * np.cos(a)


def elevation_arc(range_m: float, azimuth_rad: float, vertical_aperture_deg: float,
                  n: int = 21) -> np.ndarray:
    """The 3D arc (n, 3) in S of every point a (range, azimuth) measurement may be."""
    half = np.radians(vertical_aperture_deg) / 2.0
    return polar_to_sonar(range_m, azimuth_rad, np.linspace(-half, half, n))


def oculus_like_bearings(n_beams: int, aperture_deg: float) -> np.ndarray:
    """A bearing table (degrees) spaced like the Oculus': uniform in sin(bearing).

    The real captures are close to asin-spaced (equal steps in sin), which is what
    a uniformly spaced linear array's beamformer produces.
    """
    half = np.radians(aperture_deg) / 2.0
    s = np.linspace(-np.sin(half), np.sin(half), n_beams)
    return np.degrees(np.arcsin(s))
