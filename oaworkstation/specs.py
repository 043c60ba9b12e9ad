"""The sensors' datasheet figures: the ZED2's video modes and the Oculus M750d's modes.

Device code, the simulator and the processing read these from here; none of it
is simulation. Sources: the seed paper's Tables 1 (ZED2) and 2 (M750d).
"""

from __future__ import annotations

from dataclasses import dataclass

# ZED2 modes (seed Table 1): name -> (width, height, frame rates)
ZED_RESOLUTIONS: dict[str, tuple[int, int, tuple[int, ...]]] = {
    "2K": (2208, 1242, (15,)),
    "FHD": (1920, 1080, (15, 30)),
    "HD": (1280, 720, (15, 30, 60)),
    "VGA": (672, 376, (15, 30, 60, 100)),
}
RESOLUTION_NAMES: tuple[str, ...] = tuple(ZED_RESOLUTIONS)


def resolution_size(resolution: str) -> tuple[int, int]:
    """(width, height) of one eye in a ZED2 mode; a clear error for unknown names."""
    try:
        w, h, _ = ZED_RESOLUTIONS[resolution]
    except KeyError:
        raise ValueError(f"unknown ZED2 resolution {resolution!r}; choose one of {', '.join(RESOLUTION_NAMES)}") from None
    return w, h


def resolution_fps(resolution: str) -> tuple[int, ...]:
    resolution_size(resolution)
    return ZED_RESOLUTIONS[resolution][2]


def resolution_from_size(width: int, height: int) -> str | None:
    """The ZED2 mode whose single-eye size is (width, height), or None."""
    for name, (w, h, _) in ZED_RESOLUTIONS.items():
        if (w, h) == (int(width), int(height)):
            return name
    return None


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
