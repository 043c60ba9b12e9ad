"""Bundle Adjustment in the Large (BAL) problems: reading and the cost in BAL's own model.

Format (shared/data/bal/README.md, and the BAL project page): a header
``num_cameras num_points num_observations``; one line per observation
``camera point x y``; then 9 values per camera (Rodrigues rotation, translation,
f, k1, k2); then 3 per point. Projection: P = R X + t; p = -P / P.z;
r = f (1 + k1 |p|^2 + k2 |p|^4) p; residual = r - observation.
"""

from __future__ import annotations

import bz2
import gzip
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation


class BALFormatError(ValueError):
    """A BAL file that cannot be read as one: the message names the file and what is wrong."""


@dataclass
class BALProblem:
    """A BAL problem as arrays (the file's own numbering, 0-based)."""

    camera_index: np.ndarray  # (n_obs,) int
    point_index: np.ndarray  # (n_obs,) int
    observations: np.ndarray  # (n_obs, 2) pixels, BAL sign convention
    cameras: np.ndarray  # (n_cameras, 9): rodrigues(3), t(3), f, k1, k2
    points: np.ndarray  # (n_points, 3)

    @property
    def n_cameras(self) -> int:
        return int(self.cameras.shape[0])

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_observations(self) -> int:
        return int(self.observations.shape[0])

    def residuals(self, cameras: np.ndarray | None = None, points: np.ndarray | None = None) -> np.ndarray:
        """Reprojection residuals (n_obs, 2) in BAL's model, vectorised (an independent check of any solver)."""
        cams = self.cameras if cameras is None else cameras
        pts = self.points if points is None else points
        cam = cams[self.camera_index]
        rotated = Rotation.from_rotvec(cam[:, :3]).apply(pts[self.point_index])
        in_camera = rotated + cam[:, 3:6]
        p = -in_camera[:, :2] / in_camera[:, 2:3]
        r2 = np.sum(p * p, axis=1)
        distortion = 1.0 + cam[:, 7] * r2 + cam[:, 8] * r2 * r2
        return cam[:, 6:7] * distortion[:, None] * p - self.observations

    def cost(self, cameras: np.ndarray | None = None, points: np.ndarray | None = None) -> float:
        """0.5 x the sum of squared residuals (Ceres' definition of the cost)."""
        r = self.residuals(cameras, points)
        return 0.5 * float(np.sum(r * r))


def _open_text(path: Path) -> str:
    name = path.name.lower()
    try:
        if name.endswith(".bz2"):
            with bz2.open(path, "rt") as fh:
                return fh.read()
        if name.endswith(".gz"):
            with gzip.open(path, "rt") as fh:
                return fh.read()
        return path.read_text()
    except FileNotFoundError:
        raise BALFormatError(f"{path}: no such file") from None
    except (OSError, EOFError, UnicodeDecodeError) as exc:
        raise BALFormatError(f"{path}: cannot read ({exc})") from None


def read_bal(path: str | Path) -> BALProblem:
    """Read a BAL problem (.txt, .bz2 or .gz); any defect raises BALFormatError naming the file."""
    path = Path(path)
    text = _open_text(path)
    head, _, body = text.lstrip().partition("\n")
    fields = head.split()
    try:
        if len(fields) != 3:
            raise ValueError
        n_cameras, n_points, n_obs = (int(v) for v in fields)
        if n_cameras <= 0 or n_points <= 0 or n_obs <= 0:
            raise ValueError
    except ValueError:
        raise BALFormatError(
            f"{path}: bad header {head.strip()[:60]!r}: expected 'num_cameras num_points num_observations' "
            "(three positive integers)") from None
    try:
        values = np.array(body.split(), dtype=np.float64)
    except ValueError as exc:
        raise BALFormatError(f"{path}: a value is not a number ({exc})") from None
    expected = 4 * n_obs + 9 * n_cameras + 3 * n_points
    if values.size < expected:
        raise BALFormatError(
            f"{path}: truncated: {values.size} values after the header, the header promises {expected} "
            f"({n_obs} observations, {n_cameras} cameras, {n_points} points)")
    if values.size > expected:
        raise BALFormatError(f"{path}: {values.size - expected} values more than the header promises")
    obs = values[: 4 * n_obs].reshape(n_obs, 4)
    cameras = values[4 * n_obs: 4 * n_obs + 9 * n_cameras].reshape(n_cameras, 9).copy()
    points = values[4 * n_obs + 9 * n_cameras:].reshape(n_points, 3).copy()
    camera_index = obs[:, 0].astype(np.int64)
    point_index = obs[:, 1].astype(np.int64)
    if np.any(camera_index != obs[:, 0]) or np.any(point_index != obs[:, 1]):
        raise BALFormatError(f"{path}: an observation's camera or point index is not an integer")
    bad_cam = np.flatnonzero((camera_index < 0) | (camera_index >= n_cameras))
    if bad_cam.size:
        raise BALFormatError(f"{path}: observation {bad_cam[0] + 1}: camera index {camera_index[bad_cam[0]]} "
                             f"outside 0..{n_cameras - 1}")
    bad_pt = np.flatnonzero((point_index < 0) | (point_index >= n_points))
    if bad_pt.size:
        raise BALFormatError(f"{path}: observation {bad_pt[0] + 1}: point index {point_index[bad_pt[0]]} "
                             f"outside 0..{n_points - 1}")
    if not np.all(np.isfinite(values)):
        raise BALFormatError(f"{path}: a value is not finite")
    return BALProblem(camera_index, point_index, obs[:, 2:4].copy(), cameras, points)
