"""Qt-free click-to-mark logic: snap clicks to echoes, match and triangulate image marks,
draw sonar marks as elevation arcs in the left image.

Marks are ``oaworkstation.measures.marks.Mark`` records held in a
``measures.marks.MarkSet`` (the same model the calibration pipeline reads as
marks.json), plus the automatic candidates waiting for confirmation and the
3D read-out of each stereo mark.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np

from oaworkstation.live.models import Observable
from oaworkstation.measures.marks import CANDIDATE_TARGET_BASE, Mark, MarkSet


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
    from oaworkstation.measures.subpixel import peak_offset_2d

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
    _, score, _, (x, y) = cv2.minMaxLoc(res)
    dx, dy = peak_offset_2d(res, x, y)
    return (x_lo + x + half + dx, y0 + y + half + dy), float(score)


def stereo_mark(frame: Any, left_px: tuple[float, float], calibration: Any, target: int,
                snap_px: float = 20.0) -> tuple[Mark, Mark, np.ndarray, float]:
    """Left and right Marks of a click in the left image and its 3D point (left camera, m).

    A click on a cylinder top snaps to it: the top under the click is refined to
    its sub-pixel rim ellipse and found in the right image near its epipolar line
    (vision.cylinders.stereo_mark_pair: a local search, ~25 ms at VGA, so the UI
    thread does not stall as a whole-image detection would), then triangulated.
    Elsewhere the click is matched along the epipolar line by correlation and
    triangulated as clicked. Returns (left, right, point, match score).
    """
    from oaworkstation.geometry.triangulation import triangulate_stereo

    stamp = getattr(getattr(frame, "stamp", None), "monotonic_ns", None)
    idx = max(int(getattr(frame, "index", 0)), 0)
    click = (left_px[0], left_px[1])  # a tuple even when the caller passes a list
    try:
        from oaworkstation.vision.cylinders import stereo_mark_pair

        pair = stereo_mark_pair(frame.left, frame.right, click, calibration)
    except Exception:
        pair = None
    if pair is not None and math.hypot(pair[0].center[0] - left_px[0], pair[0].center[1] - left_px[1]) <= snap_px:
        cl, cr, xyz = pair
        ml = Mark(target=target, frame=idx, sensor="left", position=click, refined=cl.center,
                  source="clicked", stamp_ns=stamp)
        mr = Mark(target=target, frame=idx, sensor="right", position=cr.center, refined=cr.center,
                  source="clicked", score=1.0, stamp_ns=stamp)
        return ml, mr, np.asarray(xyz, float), 1.0
    right_px, score = match_right(frame.left, frame.right, left_px, calibration)
    point = triangulate_stereo(np.array([left_px]), np.array([right_px]), calibration.left,
                               calibration.right, calibration.rotation, calibration.translation_m)[0]
    ml = Mark(target=target, frame=idx, sensor="left", position=click, source="clicked", stamp_ns=stamp)
    mr = Mark(target=target, frame=idx, sensor="right", position=right_px, refined=right_px,
              source="clicked", score=score, stamp_ns=stamp)
    return ml, mr, point, score


DISPARITY_SIGMA_PX = 0.5  # a click's disparity error: p95 over 400 simulated clicks at 0.7-1.5 m


def stereo_depth_sigma_m(depth_m: float, calibration: Any, disparity_sigma_px: float = DISPARITY_SIGMA_PX) -> float:
    """Depth uncertainty of a stereo point: z^2 / (fx * baseline) per pixel of disparity.

    Shown beside the 3D read-out so the operator sees that depth, not the lateral
    position, is what a single stereo view knows least (~2 cm at 1.4 m at VGA).
    """
    return float(depth_m) ** 2 / (float(calibration.left.fx) * calibration.baseline_m) * float(disparity_sigma_px)


def stereo_candidates(frame: Any, calibration: Any) -> list[tuple[Mark, Mark, np.ndarray]]:
    """(left Mark, right Mark, point in the left camera frame) of each matched cylinder top
    (vision.cylinders: MSER tops with sub-pixel rims, matched on the epipolar line by size).

    The disparity of each pair comes from correlating the whole left top against the right
    image (vision.cylinders.correlate_in_right), as for a click: two independent ellipse
    fits err by up to ~2 px on far oblique tops, ~5 cm of depth per pixel at 1.4 m."""
    from oaworkstation.geometry.triangulation import triangulate_stereo
    from oaworkstation.vision.cylinders import correlate_in_right, detect_cylinder_tops, match_stereo

    left = detect_cylinder_tops(frame.left)
    right = detect_cylinder_tops(frame.right)
    out = []
    stamp = getattr(getattr(frame, "stamp", None), "monotonic_ns", None)
    idx = max(int(getattr(frame, "index", 0)), 0)
    for i, c in enumerate(match_stereo(left, right, calibration)):
        score = float(min(1.0, max(0.0, c.left.contrast / 100.0)))
        right_center: tuple[float, float] = (float(c.right.center[0]), float(c.right.center[1]))
        xyz = np.asarray(c.xyz_camera, float)
        matched = correlate_in_right(frame.left, frame.right, c.left, c.right.center, c.right)
        if matched is not None:
            right_center = (float(matched[0]), float(matched[1]))
            xyz = triangulate_stereo(np.array([c.left.center]), np.array([matched]), calibration.left,
                                     calibration.right, calibration.rotation, calibration.translation_m)[0]
        ml = Mark(target=CANDIDATE_TARGET_BASE + i, frame=idx, sensor="left", position=c.left.center, source="detected",
                  refined=c.left.center, score=score, stamp_ns=stamp)
        mr = Mark(target=CANDIDATE_TARGET_BASE + i, frame=idx, sensor="right", position=right_center,
                  source="detected", refined=right_center, score=score, stamp_ns=stamp)
        out.append((ml, mr, np.asarray(xyz, float)))
    return out


def detection_process_main() -> None:
    """Child entry of the candidate detector: ("frame", frame, calibration) in, candidates out."""
    import os
    import sys

    from oaworkstation.live.child_process import PipeConnection, run_below_the_ui

    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    run_below_the_ui()  # about half a second of decoding per frame: below the UI thread
    conn = PipeConnection(sys.stdin.buffer, out)
    conn.send(("ready", None))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            break
        if msg is None:
            break
        _, frame, calibration = msg
        try:
            conn.send(("candidates", stereo_candidates(frame, calibration)))
        except Exception as exc:
            conn.send(("failed", f"{type(exc).__name__}: {exc}"))
    conn.close()
