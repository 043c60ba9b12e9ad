"""Plain faces (the cylinders' tops) known in the model's world frame, and their pixels in any keyframe.

SGBM finds no disparity inside a uniform face; what it returns there is its rim
smeared inwards, between the face and the surface behind it. The model fills a
detected face as a plane (model/depth.fill_parallel_plane), but on keyframes where
the face was not filled (not detected, cut by the image's edge, its right-image fit
rejected) those smeared depths lie behind the face. A TSDF voxel is only updated
where it is within the truncation band of a pixel's depth, so the voxels under a
face deeper than the band (a 2 cm top with 3 mm voxels: a 12 mm band) hear only
from those wrong pixels, which call them free space: a second, false surface
forms inside the solid, under the top. The faces found by the fills are
therefore kept here, in the world frame, and on every keyframe the pixels that
see a known face are fused only where that keyframe filled the face itself.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from oaworkstation.geometry.circles import circle_points


@dataclass(eq=False)  # faces are compared by identity (numpy fields)
class PlainFace:
    """A disk in the world frame: centre (m), unit normal, radius (m), the fills averaged into it."""

    centre_world: np.ndarray
    normal_world: np.ndarray
    radius_m: float
    fills: int = 1

    def add(self, centre_world: np.ndarray, normal_world: np.ndarray, radius_m: float) -> None:
        """Average one more fill's disk into this one (running means; the normal's sign aligned)."""
        n = self.fills
        normal = np.asarray(normal_world, float)
        if float(normal @ self.normal_world) < 0:
            normal = -normal
        self.centre_world = (self.centre_world * n + np.asarray(centre_world, float)) / (n + 1)
        mean_normal = self.normal_world * n + normal
        self.normal_world = mean_normal / np.linalg.norm(mean_normal)
        self.radius_m = (self.radius_m * n + float(radius_m)) / (n + 1)
        self.fills = n + 1


class PlainFaces:
    """The faces the keyframes' fills found, merged by position (a fill within half a radius of a face is it)."""

    def __init__(self, min_fills: int = 3) -> None:
        self.min_fills = int(min_fills)
        self.faces: list[PlainFace] = []

    def add(self, centre_world: np.ndarray, normal_world: np.ndarray, radius_m: float) -> PlainFace:
        """One fill's disk: averaged into the face it lies on, else a new face; returns that face.

        A face's first fills can be far apart (a depth error moves the centre along the ray),
        so two faces begun for one top are merged once their means come close.
        """
        c = np.asarray(centre_world, float)
        face = self._nearest(c, float(radius_m))
        if face is None:
            n = np.asarray(normal_world, float)
            face = PlainFace(c, n / np.linalg.norm(n), float(radius_m))
            self.faces.append(face)
            return face
        face.add(c, normal_world, radius_m)
        other = self._nearest(face.centre_world, face.radius_m, exclude=face)
        if other is not None:  # the two means met: one face
            total = face.fills + other.fills
            sign = 1.0 if float(face.normal_world @ other.normal_world) >= 0 else -1.0
            normal = face.normal_world * face.fills + sign * other.normal_world * other.fills
            face.centre_world = (face.centre_world * face.fills + other.centre_world * other.fills) / total
            face.normal_world = normal / np.linalg.norm(normal)
            face.radius_m = (face.radius_m * face.fills + other.radius_m * other.fills) / total
            face.fills = total
            self.faces = [f for f in self.faces if f is not other]
        return face

    def _nearest(self, centre: np.ndarray, radius_m: float, exclude: PlainFace | None = None) -> PlainFace | None:
        """The face nearest ``centre`` if within half a radius of it (the larger of the two radii)."""
        best, best_d = None, np.inf
        for f in self.faces:
            if f is exclude:
                continue
            d = float(np.linalg.norm(f.centre_world - centre))
            if d < 0.5 * max(f.radius_m, radius_m) and d < best_d:
                best, best_d = f, d
        return best

    def known(self) -> list[PlainFace]:
        """Faces filled at least ``min_fills`` times (one odd fill of something else clears nothing)."""
        return [f for f in self.faces if f.fills >= self.min_fills]


def disk_in_camera(centre_px: tuple[float, float], disparity_px: float, surround_plane: np.ndarray,
                   major_px: float, K: np.ndarray, baseline_m: float) -> tuple[np.ndarray, np.ndarray, float]:
    """(centre, unit normal, radius) in the rectified camera of a face filled at ``centre_px`` with
    ``disparity_px``, parallel to the surroundings' disparity plane d = a u + b v + c.

    A plane n.X = h has d = f B / h (n . ray), ray = ((u - cx) / fx, (v - cy) / fy, 1): so
    n is along (a fx, b fy, c + a cx + b cy). The radius is half the major axis at the
    centre's depth (a disk's major axis is its unforeshortened diameter).
    """
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    u, v = centre_px
    z = fx * baseline_m / float(disparity_px)
    centre = np.array([(u - cx) / fx * z, (v - cy) / fy * z, z])
    a, b, c = (float(x) for x in surround_plane)
    normal = np.array([a * fx, b * fy, c + a * cx + b * cy])
    return centre, normal / np.linalg.norm(normal), 0.5 * float(major_px) * z / fx


def face_mask(face: PlainFace, world_to_camera: np.ndarray, K: np.ndarray, image_size: tuple[int, int],
              scale: float = 1.0, points: int = 48) -> tuple[tuple[slice, slice], np.ndarray] | None:
    """The pixels that see ``face`` (its disk grown by ``scale``) in a camera: (window, bool mask in it),
    None where the disk is behind the camera or outside the image."""
    w, h = image_size
    rim_world = circle_points(face.centre_world, face.normal_world, scale * face.radius_m, points)
    pc = rim_world @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
    if np.any(pc[:, 2] <= 1e-3):
        return None
    uv = pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + K[:2, 2]
    x0, y0 = max(int(np.floor(uv[:, 0].min())), 0), max(int(np.floor(uv[:, 1].min())), 0)
    x1, y1 = min(int(np.ceil(uv[:, 0].max())) + 1, w), min(int(np.ceil(uv[:, 1].max())) + 1, h)
    if x1 <= x0 or y1 <= y0:
        return None
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    # sub-pixel vertices (4 fractional bits): the rim to a sixteenth of a pixel
    poly = np.round((uv - [x0, y0]) * 16).astype(np.int32)
    cv2.fillConvexPoly(mask, poly, 1, lineType=cv2.LINE_8, shift=4)
    return (slice(y0, y1), slice(x0, x1)), mask.astype(bool)


def clear_unfilled_faces(depth_m: np.ndarray, camera_to_world: np.ndarray, K: np.ndarray, faces: list[PlainFace],
                         filled_here: Sequence[tuple[PlainFace, tuple[slice, slice], np.ndarray]] = (),
                         scale: float = 1.0) -> int:
    """Zero the depth (in place) of every pixel that sees one of ``faces`` and that this keyframe did not
    fill itself (``filled_here``: (face, window, mask) of its own fills); returns the pixels cleared.

    A filled face keeps its plane; its rim band outside the fill (the fill covers 0.9 of the
    ellipse) and every unfilled face lose SGBM's smeared depths (the module docstring).
    """
    h, w = depth_m.shape
    world_to_camera = np.linalg.inv(np.asarray(camera_to_world, float))
    cleared = 0
    for face in faces:
        found = face_mask(face, world_to_camera, K, (w, h), scale)
        if found is None:
            continue
        (ys, xs), mask = found
        mask = mask.copy()
        for _, (fy, fx), fill in filled_here:
            # this keyframe's own fills are kept (of whichever face they were merged into)
            oy0, oy1 = max(ys.start, fy.start), min(ys.stop, fy.stop)
            ox0, ox1 = max(xs.start, fx.start), min(xs.stop, fx.stop)
            if oy1 > oy0 and ox1 > ox0:
                mask[oy0 - ys.start:oy1 - ys.start, ox0 - xs.start:ox1 - xs.start] &= \
                    ~fill[oy0 - fy.start:oy1 - fy.start, ox0 - fx.start:ox1 - fx.start]
        part = depth_m[ys, xs]
        hit = mask & (part > 0)
        cleared += int(hit.sum())
        part[hit] = 0.0
    return cleared
