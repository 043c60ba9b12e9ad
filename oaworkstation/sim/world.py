"""The simulated pool of the seed paper's section 6: one ground truth for every sensor.

World frame W: x, y on the bottom plate, z up, origin at a plate corner. The
plate's top surface is the plane z = 0 and spans x in [0, 2.2], y in [0, 1.5].
The tank (4 m x 2 m, 1.2 m deep) is centred on the plate; its floor is also at
z = 0 and the water surface at z = 1.2. x is East, y is North (ENU), which is
how the simulated vehicle's NED attitude is derived.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

TANK_SIZE_M = (4.0, 2.0, 1.2)
PLATE_SIZE_M = (2.2, 1.5)
N_CODED_TARGETS = 360
CODED_GRID = (24, 15)  # 24 x 15 = 360 targets, evenly spread over the plate
CYLINDER_DIAMETER_M = 0.090
CYLINDER_HEIGHT_M = 0.020

# Default cylinder layout (x, y of the centre on the plate, metres): a spread
# that a 130-degree fan at 2 m range and the camera see at once from the
# stations of the pool-calibration preset.
# They stand on grid-cell corners so that they cover no coded target.
# The cluster is compact (about 0.4 m x 0.6 m) so that the 20-degree vertical
# aperture holds all five at once, as in the paper's Figure 9.
DEFAULT_CYLINDER_XY = ((12 * 2.2 / 24, 0.50), (10 * 2.2 / 24, 0.70), (14 * 2.2 / 24, 0.80),
                       (11 * 2.2 / 24, 1.00), (13 * 2.2 / 24, 1.10))


@dataclass(frozen=True)
class CodedTarget:
    """A printed circular coded target on the plate (flat, z = 0)."""

    id: int
    center_world: np.ndarray  # (3,)
    dot_radius_m: float = 0.007
    ring_inner_radius_m: float = 0.012
    ring_outer_radius_m: float = 0.019
    disk_radius_m: float = 0.022  # the black background disk


@dataclass(frozen=True)
class Cylinder:
    """An aluminium opto-acoustic target standing on the plate."""

    id: int
    top_center_world: np.ndarray  # (3,) centre of the top face
    diameter_m: float = CYLINDER_DIAMETER_M
    height_m: float = CYLINDER_HEIGHT_M

    @property
    def radius_m(self) -> float:
        return self.diameter_m / 2.0

    @property
    def base_center_world(self) -> np.ndarray:
        return self.top_center_world - np.array([0.0, 0.0, self.height_m])


@dataclass
class PoolWorld:
    """Geometry and appearance parameters of the pool; the texture is made lazily."""

    seed: int = 0
    coded_targets: list[CodedTarget] = field(default_factory=list)
    cylinders: list[Cylinder] = field(default_factory=list)
    tank_size_m: tuple[float, float, float] = TANK_SIZE_M
    plate_size_m: tuple[float, float] = PLATE_SIZE_M
    water_surface_z_m: float = TANK_SIZE_M[2]

    @property
    def tank_min_xy(self) -> np.ndarray:
        cx, cy = self.plate_size_m[0] / 2, self.plate_size_m[1] / 2
        return np.array([cx - self.tank_size_m[0] / 2, cy - self.tank_size_m[1] / 2])

    @property
    def tank_max_xy(self) -> np.ndarray:
        return self.tank_min_xy + np.array(self.tank_size_m[:2])

    @property
    def plate_center_world(self) -> np.ndarray:
        return np.array([self.plate_size_m[0] / 2, self.plate_size_m[1] / 2, 0.0])

    def cylinder(self, cylinder_id: int) -> Cylinder:
        for c in self.cylinders:
            if c.id == cylinder_id:
                return c
        raise KeyError(f"no cylinder with id {cylinder_id}")

    def coded_target_array(self) -> tuple[np.ndarray, np.ndarray]:
        """(ids (N,), centres (N, 3)) of the coded targets."""
        ids = np.array([t.id for t in self.coded_targets], dtype=int)
        xyz = np.array([t.center_world for t in self.coded_targets], dtype=float).reshape(-1, 3)
        return ids, xyz

    def cylinder_array(self) -> tuple[np.ndarray, np.ndarray]:
        ids = np.array([c.id for c in self.cylinders], dtype=int)
        xyz = np.array([c.top_center_world for c in self.cylinders], dtype=float).reshape(-1, 3)
        return ids, xyz

    def to_dict(self) -> dict:
        return {
            "frame": "world: x,y on the bottom plate (x East, y North), z up, origin at a plate corner",
            "tank_size_m": list(self.tank_size_m),
            "tank_min_xy_m": self.tank_min_xy.tolist(),
            "plate_size_m": list(self.plate_size_m),
            "water_surface_z_m": self.water_surface_z_m,
            "texture_seed": self.seed,
            "coded_targets": [{"id": t.id, "xyz": t.center_world.tolist(),
                               "dot_radius_m": t.dot_radius_m} for t in self.coded_targets],
            "cylinders": [{"id": c.id, "xyz": c.top_center_world.tolist(), "diameter_m": c.diameter_m,
                           "height_m": c.height_m, "xyz_is": "top centre"} for c in self.cylinders],
        }


def make_coded_targets(plate_size_m=PLATE_SIZE_M, grid=CODED_GRID) -> list[CodedTarget]:
    """360 targets on an even grid, ids 1..360 row by row from the origin corner."""
    nx, ny = grid
    xs = (np.arange(nx) + 0.5) * plate_size_m[0] / nx
    ys = (np.arange(ny) + 0.5) * plate_size_m[1] / ny
    targets = []
    for j, y in enumerate(ys):
        for i, x in enumerate(xs):
            targets.append(CodedTarget(id=1 + j * nx + i, center_world=np.array([x, y, 0.0])))
    return targets


def make_pool_world(seed: int = 0, cylinder_xy=DEFAULT_CYLINDER_XY) -> PoolWorld:
    """The paper's pool: plate, 360 coded targets and five cylinders at ``cylinder_xy``."""
    xy = np.asarray(cylinder_xy, dtype=float).reshape(-1, 2)
    if len(xy) < 1:
        raise ValueError("at least one cylinder is needed")
    for i, (x, y) in enumerate(xy):
        if not (0.05 <= x <= PLATE_SIZE_M[0] - 0.05 and 0.05 <= y <= PLATE_SIZE_M[1] - 0.05):
            raise ValueError(f"cylinder {i + 1} at ({x:.3f}, {y:.3f}) m is not on the plate")
    cylinders = [Cylinder(id=i + 1, top_center_world=np.array([x, y, CYLINDER_HEIGHT_M]))
                 for i, (x, y) in enumerate(xy)]
    return PoolWorld(seed=seed, coded_targets=make_coded_targets(), cylinders=cylinders)
