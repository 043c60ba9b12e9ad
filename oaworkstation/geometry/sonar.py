"""Forward-looking sonar geometry (seed paper eq. 1).

Sonar frame S: X right, Y forward (boresight), Z up, origin at the acoustic centre.
P_S = rho * (cos(delta) sin(alpha), cos(delta) cos(alpha), sin(delta)), with
range rho, azimuth alpha (positive towards +X, from +Y) and elevation delta
(positive up). The sonar measures rho and alpha; delta is lost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SonarMode:
    """Datasheet figures of one Oculus M750d operating mode (seed Table 2)."""

    name: str
    master_mode: int  # Oculus masterMode: 1 low frequency, 2 high frequency
    frequency_hz: float
    horizontal_aperture_deg: float
    vertical_aperture_deg: float
    max_range_m: float
    min_range_m: float
    range_resolution_m: float
    angular_resolution_deg: float
    beam_separation_deg: float


M750D_LF = SonarMode("LF", 1, 750e3, 130.0, 20.0, 120.0, 0.1, 0.004, 1.0, 0.25)
M750D_HF = SonarMode("HF", 2, 1.2e6, 70.0, 12.0, 40.0, 0.1, 0.0025, 0.6, 0.16)
M750D_MODES = {1: M750D_LF, 2: M750D_HF}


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
