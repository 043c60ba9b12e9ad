"""Sub-pixel position of a sampled maximum: one formula for every refinement that needs it.

The stereo correlation peaks (click matching in the right image), the sonar echo
peak and a rim's steepest fall along a ray are all located to a fraction of a
sample by the parabola through the maximum and its two neighbours.
"""

from __future__ import annotations

import numpy as np


def parabola_peak_offset(a: float, b: float, c: float) -> float:
    """Vertex of the parabola through (-1, a), (0, b), (1, c), as an offset from 0.

    Only a true peak (negative curvature) moves the estimate, and never by more
    than half a sample: elsewhere (flat, or not a maximum) the offset is 0.
    """
    return float(parabola_peak_offsets(a, b, c))


def parabola_peak_offsets(a: np.ndarray | float, b: np.ndarray | float, c: np.ndarray | float) -> np.ndarray:
    """``parabola_peak_offset`` over arrays (element-wise): the formula itself."""
    a, b, c = (np.asarray(v, dtype=float) for v in (a, b, c))
    den = a - 2.0 * b + c
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.clip(0.5 * (a - c) / den, -0.5, 0.5)
    return np.where(den < 0, off, 0.0)


def peak_offset_2d(values: np.ndarray, x: int, y: int) -> tuple[float, float]:
    """(dx, dy) sub-sample offsets of the maximum at column x, row y of a 2D array.

    Each axis is refined on its own; on the array's border that axis stays at 0.
    """
    dx = dy = 0.0
    if 0 < x < values.shape[1] - 1:
        dx = parabola_peak_offset(values[y, x - 1], values[y, x], values[y, x + 1])
    if 0 < y < values.shape[0] - 1:
        dy = parabola_peak_offset(values[y - 1, x], values[y, x], values[y + 1, x])
    return dx, dy
