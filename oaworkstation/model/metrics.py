"""Surface error of a model against a known scene: a flat plate (z = 0) with cylinders on it.

Used by the tests and the benchmark on simulated surveys, where the truth is
known: the plate's extent, the cylinders' top centres, diameter and height.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SurfaceErrors:
    plate_rms_m: float
    plate_p95_m: float
    plate_vertices: int
    top_rms_m: float
    cylinder_heights_m: list[float]  # per cylinder, NaN where the mesh has no top
    coverage: float  # fraction of the seen plate area with mesh
    seen_area_m2: float

    def as_dict(self) -> dict:
        return {"plate_rms_mm": self.plate_rms_m * 1e3, "plate_p95_mm": self.plate_p95_m * 1e3,
                "plate_vertices": self.plate_vertices, "top_rms_mm": self.top_rms_m * 1e3,
                "cylinder_heights_mm": [h * 1e3 for h in self.cylinder_heights_m],
                "coverage": self.coverage, "seen_area_m2": self.seen_area_m2}


def _grid(xy: np.ndarray, plate_size: tuple[float, float], cell_m: float) -> np.ndarray:
    nx, ny = int(np.ceil(plate_size[0] / cell_m)), int(np.ceil(plate_size[1] / cell_m))
    occ = np.zeros((ny, nx), bool)
    ix = np.floor(xy[:, 0] / cell_m).astype(int)
    iy = np.floor(xy[:, 1] / cell_m).astype(int)
    ok = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    occ[iy[ok], ix[ok]] = True
    return occ


def seen_plate_cells(plate_size: tuple[float, float], camera_to_world: np.ndarray, K: np.ndarray,
                     image_size: tuple[int, int], max_range_m: float, cell_m: float = 0.01,
                     border_px: int = 0) -> np.ndarray:
    """(ny, nx) cells of the plate (z = 0) whose centre some camera sees within ``max_range_m``
    and inside its image (minus ``border_px`` on the left, where stereo has no disparity)."""
    nx, ny = int(np.ceil(plate_size[0] / cell_m)), int(np.ceil(plate_size[1] / cell_m))
    gx, gy = np.meshgrid((np.arange(nx) + 0.5) * cell_m, (np.arange(ny) + 0.5) * cell_m)
    pts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    seen = np.zeros(len(pts), bool)
    w, h = image_size
    for pose in np.asarray(camera_to_world, float).reshape(-1, 4, 4):
        world_to_camera = np.linalg.inv(pose)
        pc = pts @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
        z = pc[:, 2]
        ok = (z > 0.05) & (np.linalg.norm(pc, axis=1) <= max_range_m)
        u = K[0, 0] * pc[:, 0] / np.where(ok, z, 1) + K[0, 2]
        v = K[1, 1] * pc[:, 1] / np.where(ok, z, 1) + K[1, 2]
        seen |= ok & (u >= border_px) & (u < w) & (v >= 0) & (v < h)
    return seen.reshape(ny, nx)


def surface_errors(vertices: np.ndarray, plate_size: tuple[float, float], cylinder_tops: np.ndarray,
                   cylinder_diameter_m: float, seen_cells: np.ndarray | None = None, cell_m: float = 0.01
                   ) -> SurfaceErrors:
    """Errors of mesh vertices (n, 3) in the plate's frame: plate top z = 0, tops at ``cylinder_tops`` (m, 3).

    Plate vertices: inside the plate, farther than 1.5 radii from a cylinder axis
    (the walls and the fused skirt around them are not plate), within 5 cm of
    z = 0 (farther is another surface, not an error of this one).
    """
    v = np.asarray(vertices, float).reshape(-1, 3)
    tops = np.asarray(cylinder_tops, float).reshape(-1, 3)
    r = cylinder_diameter_m / 2
    inside = (v[:, 0] >= 0) & (v[:, 0] <= plate_size[0]) & (v[:, 1] >= 0) & (v[:, 1] <= plate_size[1])
    axis_dist = (np.min(np.linalg.norm(v[:, None, :2] - tops[None, :, :2], axis=2), axis=1) if len(tops)
                 else np.full(len(v), np.inf))
    plate = inside & (axis_dist > 1.5 * r) & (np.abs(v[:, 2]) < 0.05)
    err = np.abs(v[plate, 2])
    rms = float(np.sqrt(np.mean(err ** 2))) if err.size else float("nan")
    p95 = float(np.percentile(err, 95)) if err.size else float("nan")
    heights, top_err = [], []
    for top in tops:
        d = np.linalg.norm(v[:, :2] - top[:2], axis=1)
        on_top = (d < 0.6 * r) & (np.abs(v[:, 2] - top[2]) < 0.015)
        ring = (d > 1.6 * r) & (d < 2.6 * r) & (np.abs(v[:, 2]) < 0.015)
        if on_top.sum() < 5 or ring.sum() < 5:
            heights.append(float("nan"))
            continue
        heights.append(float(np.median(v[on_top, 2]) - np.median(v[ring, 2])))
        top_err.extend(v[on_top, 2] - top[2])
    top_rms = float(np.sqrt(np.mean(np.square(top_err)))) if top_err else float("nan")
    coverage, seen_area = float("nan"), 0.0
    if seen_cells is not None:
        occ = _grid(v[plate | (inside & (np.abs(v[:, 2]) < 0.05))][:, :2], plate_size, cell_m)
        occ = occ[: seen_cells.shape[0], : seen_cells.shape[1]]
        n_seen = int(seen_cells.sum())
        seen_area = n_seen * cell_m ** 2
        coverage = float((occ & seen_cells).sum() / n_seen) if n_seen else float("nan")
    return SurfaceErrors(rms, p95, int(plate.sum()), top_rms, heights, coverage, seen_area)
