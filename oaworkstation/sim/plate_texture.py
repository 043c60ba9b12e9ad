"""Textures of the pool: the printed plate (random pattern + coded targets), the tank floor and walls.

The plate carries a seeded multi-scale random pattern, as in the paper's pool
("a random pattern to support automatic approaches of image orientation"): blobs
from a few millimetres to a decimetre, so that feature matchers find texture at
every viewing distance. The 360 coded targets (sim/coded_targets.py) are drawn on
it at their world positions, and a faint contact shadow surrounds each cylinder.

The tank around it looks like a used test tank, not a uniform surface (see the section
"the tank" below): a survey's heading turns face a wall or the far floor for seconds, and
visual SLAM needs there what a real tank shows, detail from millimetres to decimetres.

Texel convention (shared with the renderer): texel (col, row) of a texture at
``px_per_m`` has its centre at ((col + 0.5), (row + 0.5)) / px_per_m metres in the
plane's own frame; rows run along +y. The plate's frame is the world frame (origin
at the plate corner); the floor texture's frame starts at the tank's min corner; the
walls' strip runs along the perimeter with its rows up the walls (:class:`WallStrip`).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar, cast

import cv2
import numpy as np

from oaworkstation.sim import coded_targets, texture_store
from oaworkstation.sim.coded_targets import draw_targets
from oaworkstation.sim.world import PoolWorld

# texture density per ZED2 mode: about the ground sample distance at 0.5 m range
PLATE_PX_PER_M = {"VGA": 1000.0, "HD": 1500.0, "FHD": 2000.0, "2K": 2000.0}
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


# ---------------------------------------------------------------------------------------------
# the tank: a used test tank's floor and walls
#
# A real test tank is not a uniform surface: its liner shows welded panel seams, fixings along
# them, stains and grime in patches with soft but definite edges, algae towards the corners and
# the waterline, sediment specks, scuffs, a drain and an inlet. The detail spans millimetres to
# decimetres (what a camera at 0.3-2 m resolves) with a moderate contrast (tens of per cent of
# the liner's brightness, never the printed black and white of the plate), so visual odometry
# finds corners on it while the coded-target and cylinder detectors find nothing: no black disks,
# no bright uniform blobs. Values below are albedo gains around 1 on the liner's colour.

# 2 mm texels at VGA (the floor: half the plate's density up to HD, see the renderer's level step). The
# walls come within 0.3 m (a VGA pixel: 0.9 mm) only at a turn's end; 1 mm texels there measured no better
# for SLAM on the pool-survey and cost 4 x the memory (a renderer's peak RSS 850 MB against 280 MB before)
FLOOR_PX_PER_M = {"VGA": 500.0, "HD": 750.0, "FHD": 750.0, "2K": 750.0}
WALL_PX_PER_M = {"VGA": 500.0, "HD": 750.0, "FHD": 750.0, "2K": 750.0}
LINER_BGR = (190.0, 186.0, 172.0)  # pale blue-grey PVC liner
_GRIME_BGR = np.array([0.78, 0.84, 0.90], np.float32)  # brown-grey dirt (a gain per channel)
_ALGAE_BGR = np.array([0.74, 0.90, 0.70], np.float32)  # green film


def _soft_patches(field: np.ndarray, cover: float, edge: float) -> np.ndarray:
    """Patches of a unit-variance field covering about ``cover`` of the area, edges ``edge`` sigma wide."""
    thr = float(np.quantile(field[::7, ::7], 1.0 - cover))
    return (0.5 + 0.5 * np.tanh((field - thr) / edge)).astype(np.float32)


def _unit(field: np.ndarray) -> np.ndarray:
    field -= float(field.mean())
    field /= float(field.std()) + 1e-6
    return field


def _marks(rng: np.random.Generator, shape: tuple[int, int], px_per_m: float, area_m2: float) -> np.ndarray:
    """Specks and scuffs as a signed gain offset (H, W) float32: mostly darker, some lighter."""
    h, w = shape
    dark = np.zeros(shape, np.uint8)
    light = np.zeros(shape, np.uint8)
    # sediment specks and pits: 0.6-3 mm radius, up to 40 % darker (the plate's disks are 22 mm and black)
    n = int(180 * area_m2)
    xy = rng.uniform((0, 0), (w, h), (n, 2))
    radius = np.clip(rng.lognormal(np.log(1.3e-3 * px_per_m), 0.45, n), 1.0, 3e-3 * px_per_m)
    value = rng.uniform(40, 100, n)
    is_light = rng.random(n) < 0.25
    for (x, y), r, v, lt in zip(xy, radius, value, is_light):
        cv2.circle(light if lt else dark, (int(x * 16), int(y * 16)), int(r * 16), int(v * (0.6 if lt else 1.0)),
                   -1, cv2.LINE_AA, 4)
    # scuffs: short curved strokes 3-20 cm long, 1-3 mm wide
    n = int(14 * area_m2)
    for _ in range(n):
        k = int(rng.integers(3, 7))
        length = rng.uniform(0.03, 0.2) * px_per_m
        heading = rng.uniform(0, 2 * np.pi) + np.cumsum(rng.normal(0, 0.35, k))
        steps = np.stack([np.cos(heading), np.sin(heading)], 1) * (length / k)
        pts = rng.uniform((0, 0), (w, h)) + np.cumsum(steps, 0)
        width = max(1, int(round(rng.uniform(1e-3, 3e-3) * px_per_m)))
        target = light if rng.random() < 0.4 else dark
        cv2.polylines(target, [np.round(pts * 16).astype(np.int32).reshape(-1, 1, 2)], False,
                      int(rng.uniform(30, 70)), width, cv2.LINE_AA, 4)
    return cv2.subtract(light, dark, dtype=cv2.CV_32F) * np.float32(1.0 / 255.0)


def _seam(gain: np.ndarray, axis: int, pos_px: float, px_per_m: float) -> None:
    """A welded liner seam across the texture at ``pos_px`` along ``axis`` (0: a row, 1: a column).

    The overlap is a 12 mm band a little lighter than the liner, with the dark line of its edge's
    shadow (2 mm) on one side and a faint weld line on the other.
    """
    n = gain.shape[axis]
    centre = np.arange(n, dtype=np.float32) + 0.5
    d = (centre - pos_px) / np.float32(px_per_m)  # metres across the seam
    profile = (0.06 * ((d > -0.006) & (d < 0.006)) - 0.28 * np.exp(-(((d - 0.007) / 0.0012) ** 2))
               - 0.10 * np.exp(-(((d + 0.006) / 0.0008) ** 2))).astype(np.float32)
    if axis == 0:
        gain *= 1.0 + profile[:, None]
    else:
        gain *= 1.0 + profile[None, :]


def _fixings(gain: np.ndarray, centres_px: np.ndarray, px_per_m: float) -> None:
    """Stainless bolt heads (5 mm radius): a dull grey face with a darker rim and a small highlight."""
    r = 0.005 * px_per_m
    reach = int(np.ceil(2.2 * r))
    h, w = gain.shape
    offs = np.arange(-reach, reach + 1, dtype=np.float32)
    for cx, cy in centres_px:
        c0, r0 = int(cx) - reach, int(cy) - reach
        if c0 < 0 or r0 < 0 or c0 + 2 * reach + 1 > w or r0 + 2 * reach + 1 > h:
            continue
        dx = offs[None, :] + (c0 + reach + 0.5 - cx)
        dy = offs[:, None] + (r0 + reach + 0.5 - cy)
        rho = np.hypot(dx, dy) / r
        face = np.clip(1.5 * (1.0 - rho) + 0.5, 0, 1)  # 1 inside, 0 outside, a soft edge
        rim = np.exp(-((rho - 1.0) / 0.18) ** 2)
        shine = np.exp(-(((dx + 0.3 * r) ** 2 + (dy + 0.3 * r) ** 2) / (0.3 * r) ** 2))
        patch = face * 0.82 + (1 - face) * 1.0 - 0.25 * rim + 0.12 * shine
        gain[r0:r0 + 2 * reach + 1, c0:c0 + 2 * reach + 1] *= patch.astype(np.float32)


def _grille(gain: np.ndarray, x0: float, y0: float, size_px: tuple[float, float], px_per_m: float,
            slots_along: int) -> None:
    """A flush grate (drain or inlet): a grey frame with dark slots ``slots_along`` axis (0: rows, 1: cols)."""
    w, h = size_px
    c0, r0 = int(round(x0)), int(round(y0))
    c1, r1 = min(gain.shape[1], int(round(x0 + w))), min(gain.shape[0], int(round(y0 + h)))
    if c1 <= c0 or r1 <= r0:
        return
    region = gain[r0:r1, c0:c1]
    region *= 0.78  # the grate's metal, duller than the liner
    frame = max(2, int(round(0.012 * px_per_m)))
    pitch = 0.022 * px_per_m
    slot = 0.009 * px_per_m
    hh, ww = region.shape
    inner_r = slice(frame, hh - frame)
    inner_c = slice(frame, ww - frame)
    along = np.arange(ww if slots_along == 1 else hh, dtype=np.float32) - frame
    in_slot = (np.mod(along, pitch) < slot) & (along > 0) & (along < (ww if slots_along == 1 else hh) - 2 * frame)
    shade = np.where(in_slot, np.float32(0.45), np.float32(1.0))
    if slots_along == 1:
        region[inner_r, :] *= shade[None, :]
    else:
        region[:, inner_c] *= shade[:, None]
    region[:frame] *= 0.9  # the frame's edge catches less light on one side
    region[:, :frame] *= 0.9


COARSE_PX_PER_M = 200.0  # features of 1 cm and more are made at 5 mm texels and upsampled (set-up time)


def _coarse_shape(shape: tuple[int, int], px_per_m: float) -> tuple[tuple[int, int], float]:
    """The texel grid (and its density) on which a texture's broad features are made."""
    k = max(1, int(px_per_m // COARSE_PX_PER_M))
    return (-(-shape[0] // k), -(-shape[1] // k)), px_per_m / k


def _upsample(a: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A coarse-grid field at the texture's full size (texel centres aligned, edges clamped)."""
    h, w = shape
    k = -(-h // a.shape[0])
    big = cv2.resize(a, (a.shape[1] * k, a.shape[0] * k), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(big[:h, :w])


def _liner(rng: np.random.Generator, shape: tuple[int, int], px_per_m: float,
           stretch: tuple[float, float] = (1.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """(gain (H, W), grime cover (H, W)) of a used liner: mottle, stains, patchy grime, marks.

    ``stretch`` (x, y) lengthens the noise's features along an axis (walls: runs of grime down
    the wall). The fine grain and the marks are made at full density, the broader fields on a
    coarse grid (:data:`COARSE_PX_PER_M`).
    """
    sx, sy = stretch
    cshape, cppm = _coarse_shape(shape, px_per_m)

    def field(grid_shape, ppm, scales, weights):
        h, w = grid_shape
        acc = np.zeros(grid_shape, np.float32)
        for scale, weight in zip(scales, weights):
            gh = max(2, int(np.ceil(h / (scale * sy * ppm))) + 2)
            gw = max(2, int(np.ceil(w / (scale * sx * ppm))) + 2)
            grid = rng.standard_normal((gh, gw)).astype(np.float32)
            acc += weight * cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        return _unit(acc)

    mottle = field(shape, px_per_m, (0.002, 0.005), (0.5, 0.7))  # the liner's own fine grain and dust
    broad = (0.06 * field(cshape, cppm, (0.25, 0.9), (0.6, 0.8))  # broad uneven cleaning
             - 0.16 * _soft_patches(field(cshape, cppm, (0.012, 0.03, 0.09, 0.3), (0.35, 0.6, 0.8, 0.6)), 0.30, 0.35)
             + 0.02 * field(cshape, cppm, (0.012,), (1.0,)))
    grime = _soft_patches(field(cshape, cppm, (0.015, 0.05, 0.2), (0.35, 0.8, 0.7)), 0.15, 0.3)
    gain = cv2.addWeighted(_upsample(broad.astype(np.float32), shape), 1.0, mottle, 0.035, 1.0)
    gain += _marks(rng, shape, px_per_m, shape[0] * shape[1] / px_per_m ** 2)
    return gain, _upsample(grime, shape)


def _compose(gain: np.ndarray, grime: np.ndarray, algae: np.ndarray) -> np.ndarray:
    """BGR uint8 from the liner gain, the grime cover (brown, darker) and the algae cover (green)."""
    g = cv2.GaussianBlur(gain, (0, 0), 0.6)  # a real surface has no texel-sharp steps
    channels = []
    for c in range(3):
        # liner x gain x (1 - grime (1 - grime colour)) x (1 - algae (1 - algae colour)), per channel
        tint = cv2.multiply(cv2.addWeighted(grime, -float(1.0 - _GRIME_BGR[c] * 0.85), grime, 0.0, 1.0),
                            cv2.addWeighted(algae, -float(1.0 - _ALGAE_BGR[c] * 0.9), algae, 0.0, 1.0))
        channels.append(cv2.multiply(g, tint, scale=float(LINER_BGR[c])))
    return cv2.convertScaleAbs(cv2.merge(channels))  # rounds and saturates to 0..255


def make_floor_texture(world: PoolWorld, px_per_m: float = FLOOR_PX_PER_M["VGA"]) -> PlanarTexture:
    """The tank floor (the plate lies on it): a used liner seeded by ``world.seed``.

    Seams every 1.2-1.6 m across the tank's length, algae towards the walls, one drain
    outside the plate. The texture's frame starts at the tank's min corner.
    """
    if not px_per_m > 0:
        raise ValueError(f"px_per_m must be positive, got {px_per_m}")
    sx, sy = world.tank_size_m[0], world.tank_size_m[1]
    w, h = int(round(sx * px_per_m)), int(round(sy * px_per_m))
    rng = np.random.default_rng([int(world.seed), 9133])
    gain, grime = _liner(rng, (h, w), px_per_m)
    x = float(rng.uniform(0.3, 0.9))
    while x < sx - 0.2:
        _seam(gain, 1, x * px_per_m, px_per_m)
        x += float(rng.uniform(1.2, 1.6))
    _seam(gain, 0, float(rng.uniform(0.35, 0.65)) * sy * px_per_m, px_per_m)
    # algae: thicker within a few decimetres of the walls, in patches
    xs = (np.arange(w, dtype=np.float32) + 0.5) / px_per_m
    ys = (np.arange(h, dtype=np.float32) + 0.5) / px_per_m
    to_wall = np.minimum(np.minimum(xs, sx - xs)[None, :], np.minimum(ys, sy - ys)[:, None])
    near = np.exp(-to_wall / 0.25).astype(np.float32)
    cshape, cppm = _coarse_shape((h, w), px_per_m)
    algae_field = _unit(_multiscale_noise(rng, cshape, cppm, (0.015, 0.05, 0.15), (0.4, 0.7, 0.7)))
    algae = _upsample(_soft_patches(algae_field + 2.5 * cv2.resize(near, cshape[::-1]), 0.10, 0.4), (h, w))
    # a drain in the floor outside the plate, on the wider side of it along x
    mx, my = world.tank_min_xy
    px0, px1 = -float(mx), world.plate_size_m[0] - float(mx)  # the plate's x extent in texture metres
    left_room, right_room = px0, sx - px1
    size = 0.2
    if max(left_room, right_room) > size + 0.15:
        cx = px0 * 0.5 if left_room > right_room else px1 + right_room * 0.5
        cy = float(rng.uniform(0.25, sy - 0.25 - size))
        _grille(gain, (cx - size / 2) * px_per_m, cy * px_per_m, (size * px_per_m, size * px_per_m), px_per_m, 1)
    tex = _compose(gain, grime, algae)
    return PlanarTexture(tex, float(px_per_m), (float(mx), float(my)))


@dataclass(frozen=True)
class WallStrip:
    """The four walls unrolled into one texture, ``bgr`` rows along height (row 0 at the floor).

    The strip runs along the perimeter from the tank's min corner: the wall y = min (+x), the
    wall x = max (+y), y = max (-x), x = min (-y); ``starts_m`` holds each wall's start along the
    strip, so that the texture is continuous round the corners.
    """

    bgr: np.ndarray
    px_per_m: float
    starts_m: tuple[float, float, float, float]
    lengths_m: tuple[float, float, float, float]
    height_m: float


def wall_frames(world: PoolWorld) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each wall's (start corner xyz, unit direction along the strip) in the world, strip order."""
    (x0, y0), (x1, y1) = world.tank_min_xy, world.tank_max_xy
    corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    out = []
    for i, (cx, cy) in enumerate(corners):
        nx, ny = corners[(i + 1) % 4]
        d = np.array([nx - cx, ny - cy, 0.0])
        out.append((np.array([cx, cy, 0.0]), d / np.linalg.norm(d)))
    return out


def make_wall_texture(world: PoolWorld, px_per_m: float = WALL_PX_PER_M["VGA"]) -> WallStrip:
    """The tank's walls: a used liner with vertical panel seams and their fixings, grime runs, sediment
    at the foot, a biofilm band under the waterline, algae patches low down and one inlet grille."""
    if not px_per_m > 0:
        raise ValueError(f"px_per_m must be positive, got {px_per_m}")
    lengths = [float(world.tank_size_m[0]), float(world.tank_size_m[1])] * 2
    starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    height = float(world.water_surface_z_m)
    w, h = int(round(sum(lengths) * px_per_m)), int(round(height * px_per_m))
    rng = np.random.default_rng([int(world.seed), 4421])
    gain, grime = _liner(rng, (h, w), px_per_m, stretch=(0.7, 1.8))
    z = (np.arange(h, dtype=np.float32) + 0.5) / px_per_m
    edge = _unit(_multiscale_noise(rng, (1, w), px_per_m, (0.03, 0.12), (0.5, 0.8)))[0]
    # sediment at the foot (up to ~12 cm, a ragged top) and the biofilm band under the waterline
    foot_rows = slice(0, min(h, int(0.3 * px_per_m)))  # the rows they reach (float32: set-up time)
    foot = 0.5 - 0.5 * np.tanh((z[foot_rows, None] - (np.float32(0.08) + np.float32(0.03) * edge[None, :]))
                               / np.float32(0.024))
    grime[foot_rows] = np.minimum(grime[foot_rows] + np.float32(0.8) * foot, np.float32(1.0))
    band_rows = slice(max(0, h - int(0.3 * px_per_m)), h)
    band_low = np.float32(height - 0.09) + np.float32(0.025) * np.roll(edge, w // 3)[None, :]
    band = 0.5 + 0.5 * np.tanh((z[band_rows, None] - band_low) / np.float32(0.016))
    grime[band_rows] = np.minimum(grime[band_rows] + np.float32(0.6) * band, np.float32(1.0))
    # panel seams: vertical every 0.9-1.2 m plus one at every corner, fixings down each
    seams = []
    for s0, length in zip(starts, lengths):
        seams.append(s0 + 0.004)
        x = s0 + float(rng.uniform(0.4, 0.8))
        while x < s0 + length - 0.3:
            seams.append(x)
            x += float(rng.uniform(0.9, 1.2))
    bolts = []
    for x in seams:
        _seam(gain, 1, x * px_per_m, px_per_m)
        zb = float(rng.uniform(0.08, 0.2))
        while zb < height - 0.05:
            bolts.append((x * px_per_m + 0.016 * px_per_m, zb * px_per_m))
            zb += float(rng.uniform(0.18, 0.26))
    _seam(gain, 0, float(rng.uniform(0.45, 0.75)) * px_per_m, px_per_m)
    _fixings(gain, np.asarray(bolts, float).reshape(-1, 2), px_per_m)
    cshape, cppm = _coarse_shape((h, w), px_per_m)
    algae_field = _unit(_multiscale_noise(rng, cshape, cppm, (0.02, 0.06, 0.2), (0.4, 0.7, 0.7)))
    zc = (np.arange(cshape[0], dtype=np.float32) + 0.5) / np.float32(cppm)
    algae = _upsample(_soft_patches(algae_field - 2.0 * zc[:, None] / height, 0.10, 0.35), (h, w))
    # an inlet grille on one of the long walls, half-way up
    wall = int(rng.choice([0, 2]))
    gx = starts[wall] + float(rng.uniform(0.5, lengths[wall] - 0.7))
    _grille(gain, gx * px_per_m, float(rng.uniform(0.4, 0.7)) * px_per_m,
            (0.24 * px_per_m, 0.12 * px_per_m), px_per_m, 0)
    tex = _compose(gain, grime, algae)
    return WallStrip(tex, float(px_per_m), tuple(float(v) for v in starts),  # type: ignore[arg-type]
                     tuple(lengths), height)  # type: ignore[arg-type]


_CACHE: dict[tuple, PlanarTexture | WallStrip] = {}
_DRAWING_SOURCES = (__file__, coded_targets.__file__ or "")  # what the stored textures' keys hash
_T = TypeVar("_T", PlanarTexture, WallStrip)


def _world_key(world: PoolWorld) -> tuple:
    """What a world's textures depend on, stable across processes (the disk cache's key too)."""
    ids, xyz = world.coded_target_array()
    cyl = tuple((c.id, *(float(v) for v in np.round(c.top_center_world, 6)), float(c.diameter_m))
                for c in world.cylinders)
    targets = hashlib.sha1(np.ascontiguousarray(ids).tobytes() + np.round(xyz, 6).tobytes()).hexdigest()
    return (int(world.seed), tuple(float(v) for v in world.plate_size_m),
            tuple(float(v) for v in world.tank_size_m), cyl, targets)


def _cached(kind: str, world: PoolWorld, px_per_m: float, make: Callable[[PoolWorld, float], _T],
            cls: type[_T]) -> _T:
    """``make(world, px_per_m)``, kept in the one shared cache under ``kind`` (bounded: cleared past 8)
    and on disk between runs (sim/texture_store.py)."""
    key = (kind, float(px_per_m)) + _world_key(world)
    if key not in _CACHE:
        if len(_CACHE) > 8:
            _CACHE.clear()
        drawing = texture_store.fingerprint(_DRAWING_SOURCES)
        stored_key = key + (drawing,)
        texture = texture_store.load(kind, stored_key, cls) if drawing else None
        if texture is None:
            texture = make(world, px_per_m)
            if drawing:
                texture_store.store(kind, stored_key, texture)
        _CACHE[key] = texture
    return cast(_T, _CACHE[key])


def plate_texture_for(world: PoolWorld, px_per_m: float) -> PlanarTexture:
    """Cached :func:`make_plate_texture` (renderers of one world share it)."""
    return _cached("plate", world, px_per_m, make_plate_texture, PlanarTexture)


def floor_texture_for(world: PoolWorld, px_per_m: float = FLOOR_PX_PER_M["VGA"]) -> PlanarTexture:
    """Cached :func:`make_floor_texture`."""
    return _cached("floor", world, px_per_m, make_floor_texture, PlanarTexture)


def wall_texture_for(world: PoolWorld, px_per_m: float = WALL_PX_PER_M["VGA"]) -> WallStrip:
    """Cached :func:`make_wall_texture`."""
    return _cached("walls", world, px_per_m, make_wall_texture, WallStrip)
