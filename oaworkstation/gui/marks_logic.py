"""Qt-free click-to-mark logic: snap clicks to echoes, match and triangulate image marks,
draw sonar marks as elevation arcs in the left image.

Marks are ``oaworkstation.vision.marks.Mark`` records held in a
``vision.marks.MarkSet`` (the same model the calibration pipeline reads as
marks.json), plus the automatic candidates waiting for confirmation and the
3D read-out of each stereo mark.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any, Callable

import numpy as np

from oaworkstation.geometry.sonar import elevation_arc
from oaworkstation.gui.models import Observable
from oaworkstation.vision.marks import Mark, MarkSet


class LiveMarks(Observable):
    """Marks (confirmed) and candidates (detected, unconfirmed) per sensor; notifies (sensor,)."""

    def __init__(self, markset: MarkSet | None = None) -> None:
        super().__init__()
        self.markset = markset or MarkSet()
        self._candidates: dict[str, list[Mark]] = {"sonar": [], "left": [], "right": []}
        self.points_camera: dict[tuple, np.ndarray] = {}  # stereo mark key -> 3D point, left camera frame

    def marks(self, sensor: str) -> list[Mark]:
        return self.markset.select(sensor=sensor)

    def candidates(self, sensor: str) -> list[Mark]:
        return list(self._candidates.get(sensor, []))

    def next_target(self, sensor: str) -> int:
        """Each click marks a new target id for its sensor unless the caller chooses one."""
        used = [m.target for m in self.markset.select(sensor=sensor)]
        return (max(used) + 1) if used else 1

    def add(self, mark: Mark, point_camera: np.ndarray | None = None) -> Mark:
        self.markset.add(mark)
        if point_camera is not None:
            self.points_camera[mark.key] = np.asarray(point_camera, float)
        self.notify(mark.sensor)
        return mark

    def set_candidates(self, sensor: str, marks: list[Mark]) -> None:
        self._candidates[sensor] = list(marks)
        self.notify(sensor)

    def confirm_candidate(self, sensor: str, index: int) -> Mark:
        cands = self._candidates[sensor]
        m = cands.pop(index)
        return self.add(replace(m, confirmed=True))

    def clear(self) -> None:
        self.markset.marks.clear()
        self.points_camera.clear()
        for k in self._candidates:
            self._candidates[k] = []
        for s in ("sonar", "left", "right"):
            self.notify(s)


# ---------------------------------------------------------------------------
# Stereo: refine, match in the right image, triangulate
# ---------------------------------------------------------------------------
def _gray(img: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img


def match_right(left: np.ndarray, right: np.ndarray, left_px: tuple[float, float], calibration: Any,
                half: int = 28, max_disparity: int = 256) -> tuple[tuple[float, float], float]:
    """The right-image pixel of a left-image point, by normalised cross-correlation.

    Searches along the epipolar line (from the stereo calibration: the right
    camera's ray of the left pixel at depths 0.2 .. 20 m) with a patch around
    the left point; sub-pixel by a parabola through the correlation peak.
    Returns (right pixel, correlation score).
    """
    import cv2

    from oaworkstation.geometry.camera import pixel_rays, project

    gl, gr = _gray(left), _gray(right)
    h, w = gl.shape
    u, v = float(left_px[0]), float(left_px[1])
    ray = pixel_rays(np.array([[u, v]]), calibration.left)[0]
    depths = np.geomspace(0.2, 20.0, 64)
    pts_left = ray[None, :] / ray[2] * depths[:, None]
    pts_right = pts_left @ np.asarray(calibration.rotation).T + np.asarray(calibration.translation_m)
    line = project(pts_right, calibration.right)
    ui, vi = int(round(u)), int(round(v))
    if not (half <= ui < w - half and half <= vi < h - half):
        raise ValueError(f"the mark at ({u:.0f}, {v:.0f}) is too close to the image border to match")
    templ = gl[vi - half:vi + half + 1, ui - half:ui + half + 1]
    vr = float(np.median(line[:, 1]))
    vr_i = int(round(vr))
    band = 4
    y0, y1 = max(vr_i - half - band, 0), min(vr_i + half + band + 1, h)
    x_lo = int(max(np.floor(line[:, 0].min()) - half - 2, 0))
    x_hi = int(min(np.ceil(line[:, 0].max()) + half + 3, w))
    strip = gr[y0:y1, x_lo:x_hi]
    if strip.shape[0] < templ.shape[0] or strip.shape[1] < templ.shape[1]:
        raise ValueError("the epipolar line of the mark leaves the right image")
    res = cv2.matchTemplate(strip, templ, cv2.TM_CCOEFF_NORMED)
    _, score, _, loc = cv2.minMaxLoc(res)
    x, y = loc
    dx = dy = 0.0
    if 0 < x < res.shape[1] - 1:
        a, b, c = res[y, x - 1], res[y, x], res[y, x + 1]
        den = a - 2 * b + c
        dx = 0.5 * (a - c) / den if den != 0 else 0.0
    if 0 < y < res.shape[0] - 1:
        a, b, c = res[y - 1, x], res[y, x], res[y + 1, x]
        den = a - 2 * b + c
        dy = 0.5 * (a - c) / den if den != 0 else 0.0
    return (x_lo + x + half + dx, y0 + y + half + dy), float(score)


def refine_image_click(image: np.ndarray, px: tuple[float, float], size_px: float = 40.0,
                       max_shift_px: float = 25.0) -> tuple[tuple[float, float], float | None]:
    """A click snapped to the centre of the cylinder top under it (vision.cylinders' sub-pixel
    rim ellipse); the click itself when no top is there. Returns (pixel, major axis or None)."""
    from oaworkstation.vision.cylinders import refine_ellipse

    try:
        ell = refine_ellipse(image, (float(px[0]), float(px[1])), size_px)
    except (ValueError, np.linalg.LinAlgError):
        ell = None
    if ell is not None and math.hypot(ell.center[0] - px[0], ell.center[1] - px[1]) <= max_shift_px:
        return (float(ell.center[0]), float(ell.center[1])), float(ell.major_px)
    return (float(px[0]), float(px[1])), None


def stereo_mark(frame: Any, left_px: tuple[float, float], calibration: Any, target: int
                ) -> tuple[Mark, Mark, np.ndarray, float]:
    """Left and right Marks of a click in the left image and the triangulated point (left camera, m)."""
    from oaworkstation.geometry.triangulation import triangulate_stereo

    refined_left, size = refine_image_click(frame.left, left_px)
    right_px, score = match_right(frame.left, frame.right, refined_left, calibration)
    if size is not None:  # the same top in the right image: refine its rim too
        right_px, _ = refine_image_click(frame.right, right_px, size, max_shift_px=6.0)
    point = triangulate_stereo(np.array([refined_left]), np.array([right_px]), calibration.left,
                               calibration.right, calibration.rotation, calibration.translation_m)[0]
    stamp = getattr(getattr(frame, "stamp", None), "monotonic_ns", None)
    idx = max(int(getattr(frame, "index", 0)), 0)
    ml = Mark(target=target, frame=idx, sensor="left", position=tuple(left_px), refined=refined_left,
              source="clicked", stamp_ns=stamp)
    mr = Mark(target=target, frame=idx, sensor="right", position=tuple(right_px), refined=right_px,
              source="clicked", score=score, stamp_ns=stamp)
    return ml, mr, point, score


def elevation_arc_pixels(range_m: float, azimuth_deg: float, sonar_to_camera: Any, intrinsics: Any,
                         vertical_aperture_deg: float, n: int = 31) -> np.ndarray:
    """The left-image polyline (n, 2) of every point a sonar (range, azimuth) may be.

    The opto-acoustic fusion of the paper: the sonar loses the elevation, so a
    mark is an arc in 3D; with the calibrated sonar_to_camera it projects to a
    curve in the left image. Points behind the camera are dropped.
    """
    from oaworkstation.geometry.camera import project

    arc_sonar = elevation_arc(range_m, math.radians(azimuth_deg), vertical_aperture_deg, n)
    arc_camera = sonar_to_camera.apply(arc_sonar)
    front = arc_camera[:, 2] > 1e-3
    if not front.any():
        return np.zeros((0, 2))
    return project(arc_camera[front], intrinsics)
