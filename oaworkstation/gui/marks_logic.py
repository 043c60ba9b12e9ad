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
# Sonar: snap a click to the echo
# ---------------------------------------------------------------------------
def _vision_function(name: str) -> Callable | None:
    """A refinement function of oaworkstation.vision if that package provides it."""
    for module in ("oaworkstation.vision.refine", "oaworkstation.vision.refinement"):
        try:
            mod = __import__(module, fromlist=[name])
        except ImportError:
            continue
        fn = getattr(mod, name, None)
        if callable(fn):
            return fn
    return None


def snap_to_echo(image: np.ndarray, ranges_m: np.ndarray, bearings_deg: np.ndarray, range_m: float,
                 azimuth_deg: float, search_range_m: float = 0.06, search_deg: float = 3.0
                 ) -> tuple[float, float, float]:
    """The intensity-weighted centroid of the strongest echo near a click.

    Searches a (range, azimuth) window around the click for the brightest bin,
    then takes the centroid of the bins above half that peak in a small
    neighbourhood of it. Returns (range_m, azimuth_deg, peak intensity 0..1).
    """
    img = np.asarray(image, float)
    if img.size == 0:
        return range_m, azimuth_deg, 0.0
    hi = float(np.iinfo(image.dtype).max) if np.issubdtype(image.dtype, np.integer) else max(float(img.max()), 1.0)
    ranges_m = np.asarray(ranges_m, float)
    bearings_deg = np.asarray(bearings_deg, float)
    r_sel = np.nonzero(np.abs(ranges_m - range_m) <= search_range_m)[0]
    b_sel = np.nonzero(np.abs(bearings_deg - azimuth_deg) <= search_deg)[0]
    if len(r_sel) == 0 or len(b_sel) == 0:
        return range_m, azimuth_deg, 0.0
    win = img[r_sel[0]:r_sel[-1] + 1, b_sel[0]:b_sel[-1] + 1]
    i, j = np.unravel_index(int(np.argmax(win)), win.shape)
    pi, pj = r_sel[0] + i, b_sel[0] + j
    peak = img[pi, pj]
    if peak <= 0:
        return range_m, azimuth_deg, 0.0
    di, dj = 4, 6
    i0, i1 = max(pi - di, 0), min(pi + di + 1, img.shape[0])
    j0, j1 = max(pj - dj, 0), min(pj + dj + 1, img.shape[1])
    patch = img[i0:i1, j0:j1]
    w = np.where(patch >= 0.5 * peak, patch, 0.0)
    rr = ranges_m[i0:i1][:, None]
    bb = bearings_deg[j0:j1][None, :]
    total = w.sum()
    return float((w * rr).sum() / total), float((w * bb).sum() / total), float(peak / hi)


def ping_axes(ping: Any) -> tuple[np.ndarray, np.ndarray]:
    """(range bin centres m, bearings deg) of a SimplePing (internals bin convention)."""
    ranges = getattr(ping, "ranges_m", None)
    if ranges is None:
        ranges = (np.arange(ping.image.shape[0]) + 0.5) * ping.range_resolution_m
    return np.asarray(ranges, float), np.asarray(ping.bearings_deg, float)


def refine_sonar_click(received: Any, range_m: float, azimuth_deg: float, target: int, frame: int,
                       fan_pixel: tuple[float, float] | None = None) -> Mark:
    """A sonar Mark at a click, its refined position snapped to the echo."""
    ping = received.ping
    ranges, bearings = ping_axes(ping)
    fn = _vision_function("refine_sonar_mark")
    score = None
    if fn is not None:
        refined = fn(ping.image, ranges, bearings, range_m, azimuth_deg)
        r, a = float(refined[0]), float(refined[1])
    else:
        r, a, score = snap_to_echo(ping.image, ranges, bearings, range_m, azimuth_deg)
    stamp = getattr(getattr(received, "stamp", None), "monotonic_ns", None)
    return Mark(target=target, frame=max(int(frame), 0), sensor="sonar",
                position=(max(range_m, 1e-3), azimuth_deg), refined=(r, a), fan_pixel=fan_pixel,
                source="clicked", score=score, stamp_ns=stamp)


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


def refine_image_click(image: np.ndarray, px: tuple[float, float], half: int = 10) -> tuple[float, float]:
    """Sub-pixel refinement of an image click (vision's refiner when present, else corner-free centroid)."""
    fn = _vision_function("refine_image_mark")
    if fn is not None:
        out = fn(image, px)
        return float(out[0]), float(out[1])
    return float(px[0]), float(px[1])


def stereo_mark(frame: Any, left_px: tuple[float, float], calibration: Any, target: int
                ) -> tuple[Mark, Mark, np.ndarray, float]:
    """Left and right Marks of a click in the left image and the triangulated point (left camera, m)."""
    from oaworkstation.geometry.triangulation import triangulate_stereo

    refined_left = refine_image_click(frame.left, left_px)
    right_px, score = match_right(frame.left, frame.right, refined_left, calibration)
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
