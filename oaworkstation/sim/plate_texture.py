"""Textures of the pool bottom: the printed plate (random pattern + coded targets) and the tank floor.

The plate carries a seeded multi-scale random pattern, as in the paper's pool
("a random pattern to support automatic approaches of image orientation"): blobs
from a few millimetres to a decimetre, so that feature matchers find texture at
every viewing distance. The 360 coded targets (sim/coded_targets.py) are drawn on
it at their world positions, and a faint contact shadow surrounds each cylinder.

Texel convention (shared with the renderer): texel (col, row) of a texture at
``px_per_m`` has its centre at ((col + 0.5), (row + 0.5)) / px_per_m metres in the
plane's own frame; rows run along +y. The plate's frame is the world frame (origin
at the plate corner); the floor texture's frame starts at the tank's min corner.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from oaworkstation.sim.coded_targets import draw_targets
from oaworkstation.sim.world import PoolWorld

# texture density per ZED2 mode: about the ground sample distance at 0.5 m range
PLATE_PX_PER_M = {"VGA": 1000.0, "HD": 1500.0, "FHD": 2000.0, "2K": 2000.0}
FLOOR_PX_PER_M = 100.0
PLATE_RIM_M = 0.004


@dataclass(frozen=True)
class PlanarTexture:
    """A BGR texture on a plane: ``bgr`` rows along the plane's y, ``px_per_m`` texels per metre."""

    bgr: np.ndarray
    px_per_m: float
    origin_world_xy: tuple[float, float] = (0.0, 0.0)

    @property
    def size_m(self) -> tuple[float, float]:
        h, w = self.bgr.shape[:2]
        return (w / self.px_per_m, h / self.px_per_m)


def _multiscale_noise(rng: np.random.Generator, shape: tuple[int, int], px_per_m: float,
                      scales_m: tuple[float, ...], weights: tuple[float, ...]) -> np.ndarray:
    """Sum of smooth random fields with the given feature sizes (upsampled white noise)."""
    h, w = shape
    acc = np.zeros((h, w), np.float32)
    for scale, weight in zip(scales_m, weights):
        gh = max(2, int(np.ceil(h / (scale * px_per_m))) + 2)
        gw = max(2, int(np.ceil(w / (scale * px_per_m))) + 2)
        grid = rng.standard_normal((gh, gw)).astype(np.float32)
        acc += weight * cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
    return acc


def make_plate_texture(world: PoolWorld, px_per_m: float = 1000.0) -> PlanarTexture:
    """The printed bottom plate with its coded targets (seeded by ``world.seed``)."""
    if not px_per_m > 0:
        raise ValueError(f"px_per_m must be positive, got {px_per_m}")
    w = int(round(world.plate_size_m[0] * px_per_m))
    h = int(round(world.plate_size_m[1] * px_per_m))
    rng = np.random.default_rng([int(world.seed), 7211])
    field = _multiscale_noise(rng, (h, w), px_per_m, (0.005, 0.013, 0.035, 0.11), (0.45, 0.7, 0.8, 0.35))
    field /= float(field.std()) + 1e-6
    grey = 150.0 + 62.0 * np.tanh(1.1 * field)  # mid-grey blobs: the black disks stand out
    tint = np.array([0.90, 0.95, 1.0], np.float32)  # a slightly warm print
    tex = np.clip(grey[..., None] * tint, 0, 255).astype(np.uint8)
    # plate rim: the dark cut edge of the panel
    rim = max(1, int(round(PLATE_RIM_M * px_per_m)))
    tex[:rim], tex[-rim:], tex[:, :rim], tex[:, -rim:] = 60, 60, 60, 60
    # contact shadows around the cylinders' bases (ambient occlusion)
    for cyl in world.cylinders:
        cx, cy = cyl.top_center_world[0], cyl.top_center_world[1]
        reach = cyl.radius_m + 0.03
        c0, c1 = max(0, int((cx - reach) * px_per_m)), min(w, int((cx + reach) * px_per_m) + 1)
        r0, r1 = max(0, int((cy - reach) * px_per_m)), min(h, int((cy + reach) * px_per_m) + 1)
        xs = (np.arange(c0, c1) + 0.5) / px_per_m - cx
        ys = (np.arange(r0, r1) + 0.5) / px_per_m - cy
        d = np.hypot(xs[None, :], ys[:, None]) - cyl.radius_m
        shade = 1.0 - 0.55 * np.exp(-np.clip(d, 0, None) / 0.006)
        tex[r0:r1, c0:c1] = (tex[r0:r1, c0:c1] * shade[..., None]).astype(np.uint8)
    t0 = world.coded_targets[0] if world.coded_targets else None
    if t0 is not None:
        ids, xyz = world.coded_target_array()
        draw_targets(tex, px_per_m, xyz[:, :2], ids, t0.dot_radius_m, t0.ring_inner_radius_m,
                     t0.ring_outer_radius_m, t0.disk_radius_m)
    return PlanarTexture(tex, float(px_per_m), (0.0, 0.0))


def make_floor_texture(world: PoolWorld, px_per_m: float = FLOOR_PX_PER_M) -> PlanarTexture:
    """The tank floor around the plate: a pale liner with soft dirt (smooth: no aliasing far away)."""
    w = int(round(world.tank_size_m[0] * px_per_m))
    h = int(round(world.tank_size_m[1] * px_per_m))
    rng = np.random.default_rng([int(world.seed), 9133])
    field = _multiscale_noise(rng, (h, w), px_per_m, (0.06, 0.25, 0.8), (0.3, 0.5, 0.6))
    field /= float(field.std()) + 1e-6
    base = np.array([190.0, 186.0, 172.0], np.float32)  # pale blue-grey PVC liner (BGR)
    tex: np.ndarray = base * (1.0 + 0.07 * field[..., None])  # float, then the uint8 texture
    tex = cv2.GaussianBlur(np.clip(tex, 0, 255).astype(np.uint8), (0, 0), 1.2)
    mx, my = world.tank_min_xy
    return PlanarTexture(tex, float(px_per_m), (float(mx), float(my)))


_CACHE: dict[tuple, PlanarTexture] = {}


def _world_key(world: PoolWorld) -> tuple:
    ids, xyz = world.coded_target_array()
    cyl = tuple((c.id, *np.round(c.top_center_world, 6), c.diameter_m) for c in world.cylinders)
    return (int(world.seed), tuple(world.plate_size_m), tuple(world.tank_size_m), cyl,
            hash(ids.tobytes()), hash(np.round(xyz, 6).tobytes()))


def plate_texture_for(world: PoolWorld, px_per_m: float) -> PlanarTexture:
    """Cached :func:`make_plate_texture` (renderers of one world share it)."""
    key = ("plate", float(px_per_m)) + _world_key(world)
    if key not in _CACHE:
        if len(_CACHE) > 6:
            _CACHE.clear()
        _CACHE[key] = make_plate_texture(world, px_per_m)
    return _CACHE[key]


def floor_texture_for(world: PoolWorld, px_per_m: float = FLOOR_PX_PER_M) -> PlanarTexture:
    key = ("floor", float(px_per_m)) + _world_key(world)
    if key not in _CACHE:
        if len(_CACHE) > 6:
            _CACHE.clear()
        _CACHE[key] = make_floor_texture(world, px_per_m)
    return _CACHE[key]
