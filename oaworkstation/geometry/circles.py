"""Points on a circle in 3-D: the rim of a disk given by centre, normal and radius.

The model's plain faces and the vision survey's disk projections both sample a
cylinder top's rim this way; one implementation keeps their point order the same.
"""

from __future__ import annotations

import numpy as np


def circle_points(centre: np.ndarray, unit_normal: np.ndarray, radius_m: float, n: int) -> np.ndarray:
    """``n`` points (n, 3) evenly round the circle, in the frame ``centre`` and ``unit_normal`` are given in.

    The in-plane axes are a = normal x X (normal x Y where the normal is along X) and
    b = normal x a; point k is at angle 2 pi k / n from a towards b. ``unit_normal`` is
    used as given (callers normalise), so a unit normal gives a circle of ``radius_m``.
    """
    a = np.cross(unit_normal, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.cross(unit_normal, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(unit_normal, a)
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return centre + radius_m * (np.cos(t)[:, None] * a + np.sin(t)[:, None] * b)
