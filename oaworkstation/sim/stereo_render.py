"""Stereo renderer of the simulated pool: ZED2 left/right images with the true in-water optics.

Public API: ``StereoRenderer(world, rig, resolution, *, seed, noise, backscatter)``
with ``.render(camera_to_world, extra_planes=(), motion=None) -> (left_bgr, right_bgr)``
and ``.project(points_world, camera_to_world, eye)`` (ground-truth pixels),
``.visible(points_world, camera_to_world, eye)`` (pixels and not-occluded flags);
``TexturedPlane`` (calibration boards, see sim/boards.py), ``MotionBlur``,
``WaterModel`` (the optical and sensor parameters).

Why this design: the simulator must drive the live GUI in real time (a VGA pair in
<= 20 ms on two cores), yet coded-target centroids must be exact to a fraction of a
pixel. Everything in the scene except the cylinders is planar, so each plane is
drawn as a homography from the cached undistorted pixel coordinates (the camera's
OpenCV distortion is inverted once per resolution, sim/render_rays.py) to texel
coordinates, sampled with one cv2.remap from a Gaussian pyramid packed in an atlas.
The plate's texel map is computed on a half-resolution grid and upsampled (it is
smooth: the interpolation error stays below 0.02 px); boards use the full grid.
Rendering is memory-bound, so full-resolution passes are kept few: the atlas is
BGRA (remap's fast path) and stacked so that any level's coordinates are one
per-pixel scale of the texel coordinates. Each pixel's pyramid level follows its
texel footprint (no aliasing far away, exact geometry close by); the level is
chosen stochastically between the two nearest with a fixed dither (seamless, one
texture fetch), or blended exactly with ``trilinear=True``. The cylinders are
intersected analytically (ray-cylinder side and top disk) only in their projected
bounding boxes, with 2 x 2 supersampled outlines. The tank's floor and walls carry a
used tank's detail (sim/plate_texture.py: what SLAM tracks when a survey's turn faces a
wall), so they are drawn like the plate: each wall is a plane with its own homography,
and the plate, floor and walls share one atlas, so each pixel's texel and level are found
for the face it sees and the whole tank is fetched with one remap. Only the water surface
seen from below (smooth: Snell's window) is ray cast on a coarse grid and upsampled.
The water (attenuation per colour channel, backscatter veil), vignetting and
signal-dependent noise are applied with look-up tables on quantised range and
intensity; without boards the range comes from the coarse ray cast (a
full-resolution range image exists only for boards' occlusion tests). The right
eye renders on a worker thread.

Frames: camera = OpenCV (x right, y down, z forward), left ZED2 camera; the right
camera is at ``camera_to_world @ rig.right_from_left.inverse()``. World: plate
corner origin, plate top z = 0 (see sim/world.py).
"""

from __future__ import annotations

import dataclasses
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from oaworkstation.geometry.camera import CameraIntrinsics, project
from oaworkstation.geometry.transforms import Transform
from oaworkstation.sim.plate_texture import (
    FLOOR_PX_PER_M,
    PLATE_PX_PER_M,
    WALL_PX_PER_M,
    PlanarTexture,
    WallStrip,
    floor_texture_for,
    plate_texture_for,
    wall_frames,
    wall_texture_for,
)
from oaworkstation.sim.render_rays import undistorted_pixel_grid
from oaworkstation.sim.rig import Rig
from oaworkstation.sim.world import PoolWorld
from oaworkstation.specs import ZED_RESOLUTIONS

MAX_RANGE_M = 8.0  # range look-up tables span 0..MAX_RANGE_M in 256 steps (3.1 cm)
_ANISO = 0.35  # pyramid level = isotropic footprint + this x log2(1 / cos(incidence))
_LOD_BIAS = -0.5  # mip-mapping over-blurs (the pyramid's Gaussian is wider than a pixel): sharpen
_BG_STEP = 8  # floor, walls and surface are ray cast every _BG_STEP pixels
_KERNEL3 = np.ones((3, 3), np.uint8)
_NEAR_Z = 0.01  # m: a cylinder's bounding-box corner nearer the camera plane than this is behind it


# ---------------------------------------------------------------------------------------------
# scene elements and parameters
@dataclass(frozen=True)
class WaterModel:
    """Optical water and sensor parameters (channels in B, G, R order).

    The image model is I = V (E J T(d) + B_inf (1 - exp(-b d))) + noise, with J the
    albedo (texture), E the downwelling light at the bottom, T(d) = exp(-c d) the
    direct transmission along the line of sight of length d, B_inf the veiling light
    and V the vignetting. Red fades first; far things take the blue-green water colour.
    """

    attenuation_per_m: tuple[float, float, float] = (0.14, 0.10, 0.60)
    downwelling_per_m: tuple[float, float, float] = (0.10, 0.07, 0.45)
    veil_bgr: tuple[float, float, float] = (158.0, 128.0, 50.0)
    backscatter_per_m: tuple[float, float, float] = (0.40, 0.38, 0.40)
    exposure: float = 1.0  # scene gain; the transmission table saturates at 1
    vignetting: float = 0.30  # relative illumination loss at the image corners
    read_noise_dn: float = 1.6
    shot_noise_dn2_per_dn: float = 0.05  # variance added per DN of signal


@dataclass(frozen=True)
class TexturedPlane:
    """A textured rectangle (e.g. a calibration board) in the scene.

    The plane is z = 0 of its own frame; x runs along the texture's width (columns),
    y along its height (rows), origin at the corner of texel (0, 0). ``size_m`` is
    the physical size (width, height) covered by the whole texture. The texture is
    seen from both sides and lit by the downwelling light.
    """

    texture_bgr: np.ndarray
    size_m: tuple[float, float]
    plane_to_world: Transform

    def __post_init__(self) -> None:
        tex = np.asarray(self.texture_bgr)
        if tex.dtype != np.uint8 or tex.ndim not in (2, 3):
            raise ValueError("texture_bgr must be a uint8 image (H, W) or (H, W, 3)")
        if tex.ndim == 2:
            tex = cv2.cvtColor(tex, cv2.COLOR_GRAY2BGR)
        if tex.shape[2] != 3:
            raise ValueError(f"texture_bgr must have 3 channels, got {tex.shape[2]}")
        w, h = (float(v) for v in self.size_m)
        if not (w > 0 and h > 0):
            raise ValueError(f"size_m must be positive, got {self.size_m}")
        if not isinstance(self.plane_to_world, Transform):
            object.__setattr__(self, "plane_to_world", Transform.from_matrix(np.asarray(self.plane_to_world)))
        object.__setattr__(self, "texture_bgr", np.ascontiguousarray(tex))
        object.__setattr__(self, "size_m", (w, h))

    def moved(self, plane_to_world: Transform) -> "TexturedPlane":
        """The same board at another pose (shares the texture and its cached pyramid)."""
        return TexturedPlane(self.texture_bgr, self.size_m, plane_to_world)

    @property
    def px_per_m(self) -> tuple[float, float]:
        h, w = self.texture_bgr.shape[:2]
        return (w / self.size_m[0], h / self.size_m[1])


@dataclass(frozen=True)
class MotionBlur:
    """Camera motion during the exposure.

    Either ``end_camera_to_world`` (the left camera's pose when the exposure ends; it
    starts at the pose given to render) or velocities (world linear velocity in m/s,
    camera-frame angular velocity in rad/s) with the exposure centred on the render
    pose. ``samples`` sub-frames are averaged.
    """

    end_camera_to_world: Transform | None = None
    linear_velocity_world: tuple[float, float, float] = (0.0, 0.0, 0.0)
    angular_velocity_camera: tuple[float, float, float] = (0.0, 0.0, 0.0)
    exposure_s: float = 0.02
    samples: int = 6

    def poses(self, camera_to_world: Transform) -> list[Transform]:
        n = int(self.samples)
        if n < 1:
            raise ValueError(f"motion blur needs at least one sample, got {self.samples}")
        fr = (np.arange(n) + 0.5) / n
        if self.end_camera_to_world is not None:
            end = self.end_camera_to_world
            if not isinstance(end, Transform):
                end = Transform.from_matrix(np.asarray(end, dtype=float))
            return [_interpolate_pose(camera_to_world, end, s) for s in fr]
        if not self.exposure_s >= 0:
            raise ValueError(f"exposure_s must be >= 0, got {self.exposure_s}")
        v = np.asarray(self.linear_velocity_world, float)
        w = np.asarray(self.angular_velocity_camera, float)
        out = []
        for s in fr:
            tau = (s - 0.5) * self.exposure_s
            rot = cv2.Rodrigues(w * tau)[0]
            out.append(Transform(camera_to_world.rotation @ rot, camera_to_world.translation + v * tau))
        return out


_POOL: tuple[int, ThreadPoolExecutor] | None = None
_POOL_LOCK = threading.Lock()


def _eye_pool() -> ThreadPoolExecutor:
    """One shared worker thread for the second eye of every renderer (one per process:
    a pool inherited through fork has no thread behind it and would never run a job)."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None or _POOL[0] != os.getpid():
            _POOL = (os.getpid(), ThreadPoolExecutor(max_workers=1, thread_name_prefix="stereo-eye"))
        return _POOL[1]


def _interpolate_pose(a: Transform, b: Transform, s: float) -> Transform:
    rel = a.rotation.T @ b.rotation
    rvec = cv2.Rodrigues(rel)[0].ravel()
    rot = a.rotation @ cv2.Rodrigues(rvec * s)[0]
    return Transform(rot, (1 - s) * a.translation + s * b.translation)


# ---------------------------------------------------------------------------------------------
# texture pyramids and trilinear sampling
def build_pyramid(bgr: np.ndarray, min_size: int = 8, max_levels: int = 12) -> list[np.ndarray]:
    """Gaussian pyramid; texel i of level l sits at level-0 coordinate i * 2**l (cv2.pyrDown)."""
    levels = [np.ascontiguousarray(bgr)]
    while min(levels[-1].shape[:2]) > min_size and len(levels) < max_levels:
        levels.append(cv2.pyrDown(levels[-1]))
    if len(levels) < 2:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


@dataclass
class MipAtlas:
    """All pyramid levels of one or more textures packed in one image, so one cv2.remap samples any
    level of any of them.

    The levels are stacked so that level l's texel (0, 0) of texture i sits at atlas pixel
    ``2**-l * origins[i]``: a level-0 texel coordinate u maps to ``2**-l * (u + origins[i])``
    (cv2.pyrDown centres level-l texel i on level-0 texel i * 2**l). Callers work in
    *shifted* texel coordinates u + origins[i] (folded into their homography for free), so
    the atlas coordinate of any level is a single per-pixel scale, with no per-level
    offset to look up and add; pixels of different textures can then share one remap (the
    scene's bottom, floor and walls do). Each level has a replicated border of ``PAD``
    texels so bilinear samples never bleed between levels or textures. The price is unused
    space: about 2.3x the level-0 texels of address space (np.zeros commits pages only where
    levels are written).
    """

    image: np.ndarray  # (H, W, 4) uint8 BGRA (alpha unused)
    origins: np.ndarray  # (n, 2) float32: texture i's level l texel (0, 0) is at 2**-l * origins[i]
    scales: np.ndarray  # (L,) float32 2**-l

    PAD = 2
    MAX_LEVELS = 8  # level 7 (1/128 resolution) is coarser than any footprint in a pool

    @classmethod
    def build(cls, bgr: np.ndarray) -> "MipAtlas":
        return cls.build_many([bgr])

    @classmethod
    def build_many(cls, textures: list[np.ndarray]) -> "MipAtlas":
        """One atlas of several textures side by side (each with the same number of levels)."""
        # stored as BGRA: cv2.remap has a vectorised 4-channel path that samples faster than
        # 3 channels, and this fetch dominates a plane's cost
        pyramids = [[cv2.cvtColor(lv, cv2.COLOR_BGR2BGRA if lv.ndim == 3 else cv2.COLOR_GRAY2BGRA)
                     for lv in build_pyramid(bgr, max_levels=cls.MAX_LEVELS)] for bgr in textures]
        n_levels = min(len(p) for p in pyramids)
        pyramids = [p[:n_levels] for p in pyramids]
        pad, top = cls.PAD, n_levels - 1
        step = 2 ** top
        # level l occupies rows [2**-l by - pad, 2**-l by + h_l + pad): level l + 1 ends above level
        # l when by / 2**(l + 1) >= h_(l+1) + 2 pad; by and each bx are multiples of 2**top so every
        # level starts on a whole pixel. Along x, texture i + 1 starts 2**(top + 1) pad texels after
        # texture i ends: at level l that leaves 2**(top + 1 - l) pad >= 2 pad pixels between them
        by = max([2 ** (i + 1) * (p[i + 1].shape[0] + 2 * pad) for p in pyramids for i in range(top)]
                 + [p[0].shape[0] + 2 * pad for p in pyramids])
        by = -(-by // step) * step
        bxs, bx = [], pad * step
        for p in pyramids:
            bxs.append(bx)
            bx = -(-(bx + p[0].shape[1] + 2 * pad * step) // step) * step
        height = by + max(p[0].shape[0] for p in pyramids) + pad
        width = bxs[-1] + pyramids[-1][0].shape[1] + pad
        if width >= 32767 or height >= 32767:
            raise ValueError(f"textures of {width} x {height} atlas texels are too large for cv2.remap")
        atlas = np.zeros((height, width, 4), np.uint8)
        for p, x_origin in zip(pyramids, bxs):
            for i, lv in enumerate(p):
                x0, y0 = (x_origin >> i) - pad, (by >> i) - pad
                padded = cv2.copyMakeBorder(lv, pad, pad, pad, pad, cv2.BORDER_REPLICATE)
                atlas[y0:y0 + padded.shape[0], x0:x0 + padded.shape[1]] = padded
        origins = np.array([[x, by] for x in bxs], np.float32)
        return cls(atlas, origins, (0.5 ** np.arange(n_levels)).astype(np.float32))

    @property
    def origin(self) -> np.ndarray:
        """The first texture's origin (an atlas of one texture)."""
        return self.origins[0]

    @property
    def n_levels(self) -> int:
        return len(self.scales)

    def shift(self, texture: int = 0) -> np.ndarray:
        """3 x 3 matrix taking level-0 texel coordinates of a texture to the shifted ones callers pass in."""
        ox, oy = (float(v) for v in self.origins[texture])
        return np.array([[1.0, 0.0, ox], [0.0, 1.0, oy], [0.0, 0.0, 1.0]])

    LEVEL_BIAS = 128  # index i of the biased tables means level clip(i - 128, 0, top)

    def _scale_table(self, bias: int) -> np.ndarray:
        """Look-up table (1, 256) float32: uint8 level index -> 2**-level."""
        key = f"_lut_cache_{bias}"
        cached = self.__dict__.get(key)
        if cached is None:
            lv = np.clip(np.arange(256) - bias, 0, self.n_levels - 1)
            cached = self.scales[lv].reshape(1, 256).astype(np.float32)
            self.__dict__[key] = cached
        return cached

    def coords(self, uvs: np.ndarray, level8: np.ndarray, bias: int = 0) -> np.ndarray:
        """Atlas coordinates (H, W, 2) float32 of shifted texel coordinates at uint8 levels.

        With ``bias`` the index is level + bias and indices below the bias clamp to level 0
        (so a caller can fold the clamp of magnified pixels into the table).
        """
        s = cv2.LUT(level8, self._scale_table(bias))
        return cv2.multiply(uvs, cv2.merge([s, s]))

    def _fetch(self, coords: np.ndarray) -> np.ndarray:
        """Bilinear samples (H, W, 3) BGR at atlas coordinates.

        The float map goes to cv2.remap as it is: with OpenCV 5 that path is vectorised and
        about 4 x faster than first turning the map into the fixed-point form (measured on a
        VGA frame of the tank: 1.0 against 3.8 ms on one thread), and exact rather than
        rounded to 1/32 texel.
        """
        return cv2.cvtColor(cv2.remap(self.image, coords, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE),
                            cv2.COLOR_BGRA2BGR)

    def sample_level_index(self, uvs: np.ndarray, index8: np.ndarray) -> np.ndarray:
        """Sample shifted coordinates with a per-pixel biased level index (level + LEVEL_BIAS, uint8)."""
        return self._fetch(self.coords(uvs, index8, self.LEVEL_BIAS))

    def sample(self, uvs: np.ndarray, lod: np.ndarray, dither: np.ndarray | None) -> np.ndarray:
        """Sample shifted coordinates at fractional pyramid level ``lod`` (float32, modified in place).

        With ``dither`` (a fixed uniform [0, 1) pattern) each pixel takes level
        floor(lod + dither): stochastic trilinear filtering with one remap and no seams
        between levels (the real-time path). Without it, the two nearest levels are
        blended (two remaps).
        """
        np.maximum(lod, 0.0, out=lod)
        if dither is not None:
            lod += dither
            level8 = cv2.convertScaleAbs(lod, alpha=1.0, beta=-0.5)  # floor (lod >= 0)
            return self._fetch(self.coords(uvs, level8))
        np.minimum(lod, self.n_levels - 1 - 1e-3, out=lod)
        lo = cv2.convertScaleAbs(lod, alpha=1.0, beta=-0.5)
        frac = lod - lo
        a = self._fetch(self.coords(uvs, lo))
        b = self._fetch(self.coords(uvs, lo + 1))
        return cv2.blendLinear(a, b, 1.0 - frac, frac)


_ATLASES: dict[tuple[int, ...], tuple[tuple[np.ndarray, ...], MipAtlas]] = {}


def atlas_of(*textures: np.ndarray) -> MipAtlas:
    """Cached MipAtlas of one or more texture arrays (keyed by identity; the arrays are kept alive)."""
    key = tuple(id(t) for t in textures)
    hit = _ATLASES.get(key)
    if hit is not None and all(a is b for a, b in zip(hit[0], textures)):
        return hit[1]
    if len(_ATLASES) > 16:
        _ATLASES.clear()
    atlas = MipAtlas.build_many(list(textures))
    _ATLASES[key] = (textures, atlas)
    return atlas


_LIT_WALLS: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def _lit_walls(strip: WallStrip, water: "WaterModel") -> np.ndarray:
    """The wall strip's albedo times its light, cached per texture and water.

    Downwelling light falls on a vertical wall at about 0.6 of its level on the floor and is
    exp(k z) brighter at height z than at the bottom (the water's look-up tables apply the
    bottom's level); the foot is darker (the corner's ambient occlusion). The light depends
    on the height alone, so it is baked into the texture's rows once, not applied per frame.
    """
    key = (id(strip.bgr), tuple(water.downwelling_per_m))
    hit = _LIT_WALLS.get(key)
    if hit is not None and hit[0] is strip.bgr:
        return hit[1]
    z = (np.arange(strip.bgr.shape[0], dtype=np.float32) + 0.5) / np.float32(strip.px_per_m)
    k_down = np.asarray(water.downwelling_per_m, np.float32)
    light = np.float32(0.6) * np.exp(k_down[None, :] * z[:, None])
    light *= (1.0 - 0.3 * np.exp(-z / np.float32(0.05)))[:, None]
    lit = np.clip(strip.bgr * light[:, None, :] + 0.5, 0, 255).astype(np.uint8)
    if len(_LIT_WALLS) > 8:
        _LIT_WALLS.clear()
    _LIT_WALLS[key] = (strip.bgr, lit)
    return lit


def _row_band(mask: np.ndarray, full: bool) -> tuple[int, int]:
    """Rows [r0, r1) holding every nonzero of a mask (so texture sampling skips empty rows)."""
    if full:
        return 0, mask.shape[0]
    rows = np.flatnonzero(mask.any(axis=1))
    return int(rows[0]), int(rows[-1]) + 1


def _texel_matrix(px_per_m: tuple[float, float], origin_xy=(0.0, 0.0)) -> np.ndarray:
    """Plane metres (x, y, 1) -> level-0 texel coordinates (texel centres at integers)."""
    sx, sy = px_per_m
    return np.array([[sx, 0.0, -sx * origin_xy[0] - 0.5], [0.0, sy, -sy * origin_xy[1] - 0.5],
                     [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------------------------------
# per-resolution camera caches
@dataclass
class _EyeCache:
    intr: CameraIntrinsics
    pts: np.ndarray  # (H, W, 2) float32 undistorted normalised coordinates of pixel centres
    xn: np.ndarray
    yn: np.ndarray
    nrm: np.ndarray  # |(xn, yn, 1)|: range along the ray = nrm * depth
    lod_base: np.ndarray  # 0.5 log2(pixel area in normalised units) + _ANISO log2(nrm)
    lod_base_dither: np.ndarray  # lod_base + a fixed uniform [0, 1) pattern (stochastic levels)
    vignette: np.ndarray  # (H, W, 3) uint8, 255 = no loss
    vignette_small: np.ndarray  # the same on the coarse grid (for the smooth water maps)
    bg_pts: np.ndarray  # (h, w, 3) float32 normalised rays every _BG_STEP pixels
    half_pts: np.ndarray  # (H/2 + 2, W/2 + 2, 2) float32 normalised coordinates of the half grid
    half_xn: np.ndarray
    half_yn: np.ndarray

    def upsample_half(self, a: np.ndarray) -> np.ndarray:
        """A half-grid map bilinearly resampled at every pixel (a cropped view, (H, W, ...)).

        Half-grid sample k sits at full-resolution coordinate 2 (k - 1) + 0.5, so a x2
        cv2.resize puts full-resolution pixel x at output x + 2; the one-sample apron keeps
        the borders interpolated rather than clamped (no half-pixel shift at the edges).
        """
        hh, hw = a.shape[:2]
        h, w = self.xn.shape
        return cv2.resize(a, (2 * hw, 2 * hh), interpolation=cv2.INTER_LINEAR)[2:2 + h, 2:2 + w]

    def half_rect(self, rect: tuple[int, int, int, int]) -> tuple[slice, slice]:
        """The half-grid samples behind full-resolution rows r0:r1, columns c0:c1 (all even)."""
        r0, r1, c0, c1 = rect
        return slice(r0 // 2, r1 // 2 + 2), slice(c0 // 2, c1 // 2 + 2)

    def upsample_half_rect(self, a: np.ndarray, rect: tuple[int, int, int, int]) -> np.ndarray:
        """:meth:`upsample_half` of the samples ``half_rect(rect)`` picked: the rectangle's pixels.

        Sample k of the cut-out sits at the rectangle's coordinate 2 (k - 1) + 0.5, as on the
        whole grid, because the rectangle starts on an even pixel.
        """
        r0, r1, c0, c1 = rect
        hh, hw = a.shape[:2]
        return cv2.resize(a, (2 * hw, 2 * hh), interpolation=cv2.INTER_LINEAR)[2:2 + r1 - r0, 2:2 + c1 - c0]


@lru_cache(maxsize=8)
def _eye_cache(intr: CameraIntrinsics, vignetting: float) -> _EyeCache:
    xn64, yn64 = undistorted_pixel_grid(intr)  # == geometry.camera.image_rays, much faster
    xn, yn = xn64.astype(np.float32), yn64.astype(np.float32)
    del xn64, yn64
    pts = np.ascontiguousarray(np.stack([xn, yn], axis=-1))
    nrm = np.sqrt(xn * xn + yn * yn + 1.0).astype(np.float32)
    gxu, gxv = np.gradient(xn, axis=1), np.gradient(xn, axis=0)
    gyu, gyv = np.gradient(yn, axis=1), np.gradient(yn, axis=0)
    area = np.abs(gxu * gyv - gxv * gyu)
    del gxu, gxv, gyu, gyv
    lod_base = (0.5 * np.log2(area) + _ANISO * np.log2(nrm)).astype(np.float32)
    dither = np.random.default_rng(20240611).random(xn.shape, dtype=np.float32)
    # vignetting: smooth radial fall-off reaching the requested loss in the corners
    u, v = np.meshgrid(np.arange(intr.width, dtype=np.float32) - np.float32(intr.cx),
                       np.arange(intr.height, dtype=np.float32) - np.float32(intr.cy))
    corner2 = max(intr.cx, intr.width - intr.cx) ** 2 + max(intr.cy, intr.height - intr.cy) ** 2
    gain = 1.0 - vignetting * ((u * u + v * v) / np.float32(corner2)) ** 1.5
    vig = cv2.merge([np.clip(gain * 255.0 + 0.5, 0, 255).astype(np.uint8)] * 3)
    small = (max(1, intr.width // _BG_STEP), max(1, intr.height // _BG_STEP))
    bx = cv2.resize(xn, small, interpolation=cv2.INTER_AREA)
    by = cv2.resize(yn, small, interpolation=cv2.INTER_AREA)
    bg = np.stack([bx, by, np.ones_like(bx)], axis=-1).astype(np.float32)
    vig_small = cv2.resize(vig, small, interpolation=cv2.INTER_AREA)
    # the half grid: plane texel maps are smooth (projective, times the gentle lens distortion),
    # so they are computed at a quarter of the pixels and upsampled with < 0.02 px error
    half = dataclasses.replace(intr, fx=intr.fx / 2, fy=intr.fy / 2, cx=(intr.cx - 0.5) / 2 + 1,
                               cy=(intr.cy - 0.5) / 2 + 1, width=intr.width // 2 + 2,
                               height=intr.height // 2 + 2)
    hx64, hy64 = undistorted_pixel_grid(half)
    hx, hy = hx64.astype(np.float32), hy64.astype(np.float32)
    hpts = np.ascontiguousarray(np.stack([hx, hy], axis=-1))
    return _EyeCache(intr, pts, xn, yn, nrm, lod_base, lod_base + dither, vig, vig_small, bg, hpts, hx, hy)


@dataclass
class _CoarseCast:
    """One eye's rays every _BG_STEP pixels hit against the tank (world frame, float32)."""

    rays: np.ndarray  # (h, w, 3) world directions with z_camera = 1
    origin: np.ndarray  # (3,) camera centre
    t: np.ndarray  # (h, w) ray parameter of the first hit (floor, wall or surface)
    n_ray: np.ndarray  # (h, w) |ray|
    on_wall: np.ndarray  # (h, w) bool
    range_m: np.ndarray  # (h, w) range of the hit, clipped to MAX_RANGE_M
    wall: np.ndarray  # (h, w) int8: the wall hit (its index in the strip, plate_texture.wall_frames), else -1


def _plane_texels(pts: np.ndarray, hp: np.ndarray, inv_w: np.ndarray) -> np.ndarray:
    """Texel coordinates (H, W, 2) float32 of normalised points through a plane homography.

    ``inv_w`` is 1 / (third row of hp . (x, y, 1)), which the caller has anyway, so an affine
    cv2.transform and one multiply do the work of cv2.perspectiveTransform, for less.
    """
    num = cv2.transform(pts, hp[:2])
    return cv2.multiply(num, cv2.merge([inv_w, inv_w]))


# ---------------------------------------------------------------------------------------------
class StereoRenderer:
    """Renders the ZED2's left and right images of the pool from a left-camera pose.

    ``resolution`` is a ZED2 mode of rig.ZED_RESOLUTIONS. Images follow the true
    in-water intrinsics ``rig.underwater_intrinsics(resolution)``. The noise of frame
    k is drawn from a generator seeded by (seed, k): two renderers with one seed
    produce identical sequences. ``trilinear=True`` blends pyramid levels exactly
    (two texture fetches, slower) instead of the real-time stochastic level choice;
    ``threads=True`` renders the right eye on a worker thread.
    """

    def __init__(self, world: PoolWorld, rig: Rig, resolution: str = "VGA", *, seed: int = 0,
                 noise: bool = True, backscatter: bool = True, water: WaterModel | None = None,
                 plate_px_per_m: float | None = None, trilinear: bool = False, threads: bool = True) -> None:
        if resolution not in ZED_RESOLUTIONS:
            raise ValueError(f"unknown ZED2 resolution {resolution!r}; choose one of "
                             f"{', '.join(ZED_RESOLUTIONS)}")
        self.world = world
        self.rig = rig
        self.resolution = resolution
        self.seed = int(seed)
        self.noise = bool(noise)
        self.backscatter = bool(backscatter)
        self.trilinear = bool(trilinear)
        self.threads = bool(threads)
        self.water = water or WaterModel()
        self.left_intrinsics, self.right_intrinsics = rig.underwater_intrinsics(resolution)
        self.image_size = self.left_intrinsics.size
        self._eyes = (_eye_cache(self.left_intrinsics, self.water.vignetting),
                      _eye_cache(self.right_intrinsics, self.water.vignetting))
        ppm = float(plate_px_per_m or PLATE_PX_PER_M[resolution])
        self._plate: PlanarTexture = plate_texture_for(world, ppm)
        self._floor: PlanarTexture = floor_texture_for(world, FLOOR_PX_PER_M[resolution])
        self._walls: WallStrip = wall_texture_for(world, WALL_PX_PER_M[resolution])
        # the plate (texture 0), the floor (1) and the lit walls (2) share one atlas, so that every
        # pixel of the tank is fetched by a single remap whatever face it sees
        self._scene_atlas = atlas_of(self._plate.bgr, self._floor.bgr, _lit_walls(self._walls, self.water))
        # plate metres -> the atlas's shifted texel coordinates (see MipAtlas)
        self._k_plate = self._scene_atlas.shift(0) @ _texel_matrix((self._plate.px_per_m,) * 2)
        ph, pw = self._plate.bgr.shape[:2]
        ox, oy = (float(v) for v in self._scene_atlas.origins[0])
        self._plate_in_texels = ((ox - 0.5, oy - 0.5), (ox + pw - 0.5, oy + ph - 0.5))
        # the tank floor's extent in the same coordinates (both lie in the plane z = 0)
        # the tank floor's extent in the same coordinates (both lie in the plane z = 0), and the walls'
        # rectangles below, grown by a texel: the half grid's interpolation could otherwise leave a
        # pixel on the seam between two faces in neither (the strip is continuous round the corners,
        # and a wall drawn a texel past the floor's edge is a 2 mm error)
        lo = self._k_plate @ np.array([*world.tank_min_xy, 1.0]) - 2.0
        hi = self._k_plate @ np.array([*world.tank_max_xy, 1.0]) + 2.0
        self._tank_in_plate_texels = (tuple(lo[:2]), tuple(hi[:2]))
        # the floor atlas's shifted texels are an affine map of the plate's (one plane, z = 0)
        self._k_floor = self._scene_atlas.shift(1) @ _texel_matrix((self._floor.px_per_m,) * 2,
                                                                  self._floor.origin_world_xy)
        self._plate_to_floor = (self._k_floor @ np.linalg.inv(self._k_plate))[:2].astype(np.float32)
        # a floor pixel's pyramid level is the plate's there plus log2 of the density ratio: when that
        # is a whole number (the default densities are in a ratio of 2) it is one integer subtraction
        ratio = float(np.log2(self._plate.px_per_m / self._floor.px_per_m))
        self._floor_level_step = int(round(ratio)) if abs(ratio - round(ratio)) < 1e-9 and ratio >= 0 else None
        # each wall: plane_to_world (x along the strip, y up, origin at its start corner), its plane
        # metres -> the strip atlas's shifted texels, and its rectangle there
        wp = self._walls.px_per_m
        wox, woy = (float(v) for v in self._scene_atlas.origins[2])
        self._wall_planes = []
        for (corner, along), start, length in zip(wall_frames(world), self._walls.starts_m, self._walls.lengths_m):
            up = np.array([0.0, 0.0, 1.0])
            rot = np.column_stack([along, up, np.cross(along, up)])
            k = self._scene_atlas.shift(2) @ _texel_matrix((wp, wp), (-start, 0.0))
            rect = ((wox + start * wp - 1.5, woy - 1.5),
                    (wox + (start + length) * wp + 0.5, woy + self._walls.height_m * wp + 0.5))
            self._wall_planes.append((Transform(rot, corner), k, rect))
        self._cyl_params = np.array([[*c.base_center_world, c.radius_m, c.height_m] for c in world.cylinders],
                                    float).reshape(-1, 5)
        self._cyl_corner_unit = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (0, 1)], float)
        self._frame = 0
        self._build_luts()
        self._noise_bank: tuple[np.ndarray, np.ndarray] | None = None
        if self.noise:
            n = self.image_size[0] * self.image_size[1] * 3
            bank = np.random.default_rng([self.seed, 55511]).standard_normal(n + n // 2 + 1, dtype=np.float32)
            q = np.clip(np.round(bank * 16.0), -127, 127).astype(np.int16)
            # the positive and negative halves as uint8 (one of them is 0 at each sample): the
            # noise is then added and subtracted with saturating uint8 arithmetic, which OpenCV
            # vectorises, instead of int16 products and a mixed-type add
            self._noise_bank = (np.maximum(q, 0).astype(np.uint8), np.maximum(-q, 0).astype(np.uint8))

    # -- water look-up tables ---------------------------------------------------------------
    def _build_luts(self) -> None:
        wm = self.water
        q = np.arange(256) / 255.0 * MAX_RANGE_M  # range of each index
        c = np.asarray(wm.attenuation_per_m)[None, :]
        e = np.exp(-np.asarray(wm.downwelling_per_m) * self.world.water_surface_z_m)[None, :]
        trans = np.exp(-c * q[:, None]) * e * wm.exposure
        self._lut_t = np.clip(trans * 255.0 + 0.5, 0, 255).astype(np.uint8).reshape(1, 256, 3)
        if self.backscatter:
            b = np.asarray(wm.veil_bgr)[None, :] * (1.0 - np.exp(-np.asarray(wm.backscatter_per_m)[None, :] * q[:, None]))
        else:
            b = np.zeros((256, 3))
        self._lut_b = np.clip(b + 0.5, 0, 255).astype(np.uint8).reshape(1, 256, 3)
        sig = np.sqrt(wm.read_noise_dn ** 2 + wm.shot_noise_dn2_per_dn * np.arange(256.0))
        self._lut_sigma = np.clip(sig * 16.0 + 0.5, 0, 255).astype(np.uint8)  # x16 fixed point

    # -- public API ---------------------------------------------------------------------------
    def render(self, camera_to_world: Transform, extra_planes=(), motion=None, *,
               frame_index: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(left_bgr, right_bgr) uint8 (H, W, 3) for the left camera at ``camera_to_world``.

        ``extra_planes``: TexturedPlane objects (calibration boards). ``motion``: None,
        a MotionBlur, or a Transform (left camera pose at the end of the exposure).
        ``frame_index`` picks the noise of frame k explicitly (default: the renderer's
        own count of render calls), so parallel workers can reproduce one sequence.
        """
        if not isinstance(camera_to_world, Transform):
            camera_to_world = Transform.from_matrix(np.asarray(camera_to_world, dtype=float))
        planes = tuple(extra_planes or ())
        for p in planes:
            if not isinstance(p, TexturedPlane):
                raise TypeError(f"extra_planes must hold TexturedPlane objects, got {type(p).__name__}")
        if motion is not None and isinstance(motion, Transform):
            motion = MotionBlur(end_camera_to_world=motion)
        if motion is not None and not isinstance(motion, MotionBlur):
            raise TypeError("motion must be None, a MotionBlur or a Transform (end pose)")
        if frame_index is not None:
            if isinstance(frame_index, bool) or int(frame_index) != frame_index or frame_index < 0:
                raise ValueError(f"frame_index must be a non-negative integer, got {frame_index!r}")
            self._frame = int(frame_index)
        frame = self._frame
        self._frame += 1
        poses = [camera_to_world] if motion is None else motion.poses(camera_to_world)
        if self.threads:
            # the right eye on a worker thread: numpy and OpenCV release the GIL
            right_job = _eye_pool().submit(self._eye_image, 1, poses, planes, frame)
            left = self._eye_image(0, poses, planes, frame)
            return left, right_job.result()
        return self._eye_image(0, poses, planes, frame), self._eye_image(1, poses, planes, frame)

    def _eye_image(self, eye: int, poses: list[Transform], planes, frame: int) -> np.ndarray:
        left_from_right = self.rig.right_from_left.inverse()
        if len(poses) == 1:
            img = self._render_eye(eye, poses[0] if eye == 0 else poses[0] @ left_from_right, planes)
        else:
            acc = np.zeros(self.image_size[::-1] + (3,), np.float32)
            for p in poses:
                acc += self._render_eye(eye, p if eye == 0 else p @ left_from_right, planes)
            img = np.clip(acc / len(poses) + 0.5, 0, 255).astype(np.uint8)
        if self.noise:
            img = self._add_noise(img, frame, eye)
        return img

    def project(self, points_world: np.ndarray, camera_to_world: Transform, eye: str = "left") -> np.ndarray:
        """Ground-truth pixels (N, 2) of world points in the left or right image."""
        if eye not in ("left", "right"):
            raise ValueError(f"eye must be 'left' or 'right', got {eye!r}")
        pose = camera_to_world if eye == "left" else camera_to_world @ self.rig.right_from_left.inverse()
        intr = self.left_intrinsics if eye == "left" else self.right_intrinsics
        return project(pose.inverse().apply(np.asarray(points_world, float).reshape(-1, 3)), intr)

    def visible(self, points_world: np.ndarray, camera_to_world: Transform, eye: str = "left",
                margin_px: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth for detectors: (pixels (N, 2), visible (N,) bool).

        A point is visible when it is in front of the camera, inside the image by
        ``margin_px`` and not hidden by a cylinder (points on a cylinder's own surface
        count as visible). Boards passed to render() are not considered.
        """
        pts = np.asarray(points_world, float).reshape(-1, 3)
        px = self.project(pts, camera_to_world, eye)
        pose = camera_to_world if eye == "left" else camera_to_world @ self.rig.right_from_left.inverse()
        intr = self.left_intrinsics if eye == "left" else self.right_intrinsics
        w, h = intr.size
        ok = np.all(np.isfinite(px), axis=1)
        ok &= (px[:, 0] >= margin_px - 0.5) & (px[:, 0] <= w - 0.5 - margin_px)
        ok &= (px[:, 1] >= margin_px - 0.5) & (px[:, 1] <= h - 0.5 - margin_px)
        o = pose.translation
        d = pts - o
        for c in self._cyl_params:
            hit, rng, _ = _cylinder_hit(o, d, c[:3], c[3], c[4])
            ok &= ~(hit & (rng < np.linalg.norm(d, axis=1) - 1e-6))
        return px, ok

    # -- one eye ------------------------------------------------------------------------------
    def _sample_plane(self, atlas: MipAtlas, cache: _EyeCache, uv: np.ndarray, r0: int, r1: int,
                      log_wz: np.ndarray, hp: np.ndarray, plane_distance: float,
                      cols: slice = slice(None)) -> np.ndarray:
        """Texture samples for rows r0:r1 (and ``cols``) at the pixels' pyramid levels.

        ``uv`` are the atlas's shifted texel coordinates and ``hp`` the homography giving
        them; see :meth:`_plane_level` for the level.
        """
        return self._fetch_level(atlas, uv, self._plane_level(cache, (slice(r0, r1), cols), log_wz, hp,
                                                              plane_distance))

    def _plane_level(self, cache: _EyeCache, region: tuple[slice, slice], log_wz: np.ndarray, hp: np.ndarray,
                     plane_distance: float) -> np.ndarray:
        """Each pixel's pyramid level in ``region`` (rows, columns) for a plane's homography ``hp``.

        The level follows the texel footprint: its area is |det hp| / wz**3 times the pixel's
        area in normalised units (the atlas's shift does not change the determinant), and
        _ANISO x log2(1 / cos(incidence)) leans towards the major axis. ``log_wz`` is the natural
        log of wz over the region. Real-time path: level = floor(lod + dither) as a biased uint8
        index computed in one pass (the clamp of magnified pixels to level 0 lives in the atlas
        tables); with ``trilinear`` the float level. Levels of several planes may be merged
        pixel by pixel and fetched at once (:meth:`_fetch_level`), as the walls are.
        """
        c1 = (0.5 * np.log2(abs(np.linalg.det(hp))) - _ANISO * np.log2(max(plane_distance, 1e-3))
              + _LOD_BIAS)
        k = -(1.5 + _ANISO) / np.log(2.0)
        if self.trilinear:
            lod: np.ndarray = cv2.scaleAdd(log_wz, k, cache.lod_base[region])  # float32, as lod_base
            lod += np.float32(c1)
            return lod
        x = cv2.scaleAdd(log_wz, k, cache.lod_base_dither[region])
        return cv2.convertScaleAbs(x, alpha=1.0, beta=c1 + MipAtlas.LEVEL_BIAS - 0.5)  # floor + bias

    def _fetch_level(self, atlas: MipAtlas, uv: np.ndarray, level: np.ndarray) -> np.ndarray:
        """Samples of shifted texel coordinates at :meth:`_plane_level`'s levels."""
        if self.trilinear:
            return atlas.sample(uv, level, None)
        return atlas.sample_level_index(uv, level)

    def _render_eye(self, eye: int, camera_to_world: Transform, planes) -> np.ndarray:
        """One eye's image: the tank's faces in one fetch, then cylinders, boards, water (_finish_eye).

        Every pixel's shifted texel coordinate and pyramid level are found for the face it sees
        (the bottom plane's plate or floor, or a wall) and the scene atlas is sampled once.
        """
        cache = self._eyes[eye]
        h, w = cache.xn.shape
        n_px = h * w
        world_to_camera = camera_to_world.inverse()
        # a full-resolution range image is needed only for boards (occlusion tests and the exact
        # water path at their edges); otherwise the water uses the coarse ray cast's range
        exact = bool(planes)
        coarse = self._coarse_cast(cache, camera_to_world)
        depth = cv2.resize(coarse.range_m, (w, h), interpolation=cv2.INTER_LINEAR) if exact else None
        uv = np.zeros((h, w, 2), np.float32)  # (the faces set every pixel they see; the rest stay cheap to fetch)
        level = np.zeros((h, w), np.float32 if self.trilinear else np.uint8)
        covered = np.zeros((h, w), np.uint8)  # pixels whose face has been found
        n_bottom = self._bottom_texels(cache, world_to_camera, uv, level, covered, depth)
        if n_bottom < n_px:
            self._wall_texels(cache, world_to_camera, coarse, uv, level, covered, depth)
        n_covered = n_px if n_bottom == n_px else cv2.countNonZero(covered)
        if n_covered == 0:  # nothing but the surface (cannot happen inside the closed tank)
            img = self._background(coarse, (w, h))
        else:
            r0, r1 = _row_band(covered, n_covered == n_px)
            faces = self._fetch_level(self._scene_atlas, uv[r0:r1], level[r0:r1])
            if n_covered == n_px:
                img = faces
            else:
                # the water surface seen from below (and any sliver that no coarse ray hit)
                img = self._background(coarse, (w, h))
                cv2.copyTo(faces, covered[r0:r1], img[r0:r1])
        return self._finish_eye(cache, camera_to_world, world_to_camera, planes, img, depth, coarse)

    def _bottom_texels(self, cache: _EyeCache, world_to_camera: Transform, uv: np.ndarray, level: np.ndarray, covered: np.ndarray, depth: np.ndarray | None) -> int:
        """Texels and levels of the pixels that see the bottom (the plate, else the floor); their count.

        The plane z = 0 is one homography from the normalised image coordinates, computed on the
        half grid and upsampled; the floor's texels are an affine map of the plate's.
        """
        h, w = cache.xn.shape
        wr, wt = world_to_camera.rotation, world_to_camera.translation
        # bottom plane z = 0: normalised (xn, yn, 1) -> (x, y, 1) / depth
        g = np.column_stack([wr[:, 0], wr[:, 1], wt])
        if abs(np.linalg.det(g)) < 1e-12:
            return 0  # the camera centre lies in the bottom plane: the plane is seen edge-on (invisible)
        ginv = np.linalg.inv(g)
        hp = self._k_plate @ ginv
        g0, g1, g2 = float(ginv[2, 0]), float(ginv[2, 1]), float(ginv[2, 2])
        wz_half = cv2.addWeighted(cache.half_xn, g0, cache.half_yn, g1, g2)
        safe_half = cv2.max(wz_half, 1e-6)
        uv_half = _plane_texels(cache.half_pts, hp, cv2.divide(1.0, safe_half))
        # samples behind the camera get texel coordinates far outside every rectangle: any pixel
        # interpolating one (weight >= 1/16) falls outside too, so the masks below need no
        # separate 'ahead' test and no pixel mixes both sides of the horizon
        uv_half[wz_half <= 1e-6] = -1e7
        uv_plate = cache.upsample_half(uv_half)
        on_plate = cv2.inRange(uv_plate, *self._plate_in_texels)
        floor_ok = cv2.inRange(uv_plate, *self._tank_in_plate_texels)  # plate included: it lies on the floor
        n_bottom = cv2.countNonZero(floor_ok)
        if not n_bottom:
            return 0
        n_plate = cv2.countNonZero(on_plate)
        full = n_bottom == h * w
        r0, r1 = _row_band(floor_ok, full)
        rows = slice(r0, r1)
        log_wz = cache.upsample_half(cv2.log(safe_half))[rows]
        distance = abs(float(world_to_camera.inverse().translation[2]))  # camera height over the bottom
        if n_plate == n_bottom:  # all plate
            uv[rows] = uv_plate[rows]
            level[rows] = self._plane_level(cache, (rows, slice(None)), log_wz, hp, distance)
        else:
            # the floor everywhere in the band, then the plate over it
            cv2.transform(uv_plate[rows], self._plate_to_floor, dst=uv[rows])
            if n_plate:
                cv2.copyTo(uv_plate[rows], on_plate[rows], uv[rows])
            if n_plate and self._floor_level_step is not None and not self.trilinear:
                level[rows] = self._plane_level(cache, (rows, slice(None)), log_wz, hp, distance)
                # (cv2's stubs omit the scalar operand OpenCV accepts)
                cv2.subtract(level[rows], self._floor_level_step, dst=level[rows],  # type: ignore[call-overload]
                             mask=cv2.subtract(floor_ok[rows], on_plate[rows]))
            else:
                level[rows] = self._plane_level(cache, (rows, slice(None)), log_wz, self._k_floor @ ginv, distance)
                if n_plate:
                    cv2.copyTo(self._plane_level(cache, (rows, slice(None)), log_wz, hp, distance), on_plate[rows],
                               level[rows])
        if full:
            covered[:] = 255
        else:
            covered[rows] = floor_ok[rows]
        if depth is not None:
            inv_wz = cv2.divide(1.0, cv2.max(cv2.addWeighted(cache.xn, g0, cache.yn, g1, g2), 1e-6))
            cv2.copyTo(cv2.multiply(cache.nrm, inv_wz), floor_ok, depth)
        return n_bottom

    def _wall_texels(self, cache: _EyeCache, world_to_camera: Transform, coarse: "_CoarseCast",
                     uv: np.ndarray, level: np.ndarray, covered: np.ndarray, depth: np.ndarray | None) -> None:
        """Texels and levels of the pixels that see a wall (each wall a plane of the strip texture).

        A wall is cast where the coarse rays hit it (their box grown by one coarse step), on
        the half grid like the bottom; its pixels are those whose texel falls in its rectangle
        (the tank is convex: a ray meets one face).
        """
        h, w = cache.xn.shape
        ch, cw = coarse.wall.shape
        for i, (plane_to_world, k, rect) in enumerate(self._wall_planes):
            hit = coarse.wall == i
            rows, cols = np.flatnonzero(hit.any(axis=1)), np.flatnonzero(hit.any(axis=0))
            if not rows.size:
                continue
            # coarse sample j covers pixels [j, j + 1) * _BG_STEP; one more step on each side, even bounds
            r0 = max(0, (int(rows[0]) - 1) * _BG_STEP) & ~1
            c0 = max(0, (int(cols[0]) - 1) * _BG_STEP) & ~1
            r1 = h if int(rows[-1]) >= ch - 2 else min(h, (int(rows[-1]) + 2) * _BG_STEP)
            c1 = w if int(cols[-1]) >= cw - 2 else min(w, (int(cols[-1]) + 2) * _BG_STEP)
            r1, c1 = min(h, r1 + (r1 & 1)), min(w, c1 + (c1 & 1))
            box = (r0, r1, c0, c1)
            plane_to_camera = world_to_camera @ plane_to_world
            pr, pt = plane_to_camera.rotation, plane_to_camera.translation
            gw = np.column_stack([pr[:, 0], pr[:, 1], pt])
            if abs(np.linalg.det(gw)) < 1e-12:
                continue  # the camera is in this wall's plane: seen edge-on
            ginv = np.linalg.inv(gw)
            hp = k @ ginv
            hr, hc = cache.half_rect(box)
            g0, g1, g2 = float(ginv[2, 0]), float(ginv[2, 1]), float(ginv[2, 2])
            wz_half = cv2.addWeighted(cache.half_xn[hr, hc], g0, cache.half_yn[hr, hc], g1, g2)
            safe_half = cv2.max(wz_half, 1e-6)
            uv_half = _plane_texels(np.ascontiguousarray(cache.half_pts[hr, hc]), hp, cv2.divide(1.0, safe_half))
            uv_half[wz_half <= 1e-6] = -1e7  # behind the camera: outside (see _bottom_texels)
            uv_wall = cache.upsample_half_rect(uv_half, box)
            mask = cv2.inRange(uv_wall, *rect)
            if not cv2.countNonZero(mask):
                continue
            log_wz = cache.upsample_half_rect(cv2.log(safe_half), box)
            region = (slice(r0, r1), slice(c0, c1))
            cv2.copyTo(uv_wall, mask, uv[region])
            cv2.copyTo(self._plane_level(cache, region, log_wz, hp, abs(float(pr[:, 2] @ pt))), mask, level[region])
            cv2.copyTo(mask, mask, covered[region])
            if depth is not None:
                wz = cv2.addWeighted(cache.xn[region], g0, cache.yn[region], g1, g2)
                cv2.copyTo(cv2.multiply(cache.nrm[region], cv2.divide(1.0, cv2.max(wz, 1e-6))), mask, depth[region])

    def _finish_eye(self, cache: _EyeCache, camera_to_world: Transform, world_to_camera: Transform,
                    planes, img: np.ndarray, depth: np.ndarray | None, coarse: "_CoarseCast") -> np.ndarray:
        """Cylinders and boards over the bottom and background, then the water and vignetting.

        ``depth`` (full-resolution range) is given only when there are boards to draw.
        """
        if self.world.cylinders:
            self._draw_cylinders(cache, camera_to_world, img, depth, coarse.range_m)
        boards_seen = False
        for plane in planes:
            assert depth is not None  # _render_eye computes the exact range whenever there are boards
            boards_seen |= self._draw_plane(cache, world_to_camera, plane, img, depth)
        # water: direct transmission and veiling light by range, then vignetting
        if boards_seen:
            assert depth is not None  # (as above: boards were drawn)
            # range jumps at a board's edge: the exact per-pixel path
            idx3 = cv2.merge([cv2.convertScaleAbs(depth, alpha=255.0 / MAX_RANGE_M)] * 3)
            lit = cv2.multiply(img, cv2.LUT(idx3, self._lut_t), scale=1.0 / 255.0)
            if self.backscatter:
                lit = cv2.add(lit, cv2.LUT(idx3, self._lut_b))
            return cv2.multiply(lit, cache.vignette, scale=1.0 / 255.0)
        # otherwise range is smooth (a cylinder stands only 2 cm proud of the plate): the
        # transmission x vignetting and veil x vignetting maps are made on the coarse grid, from
        # the coarse ray cast's range (cylinders folded into its block means) and upsampled
        h, w = img.shape[:2]
        idx3 = cv2.merge([cv2.convertScaleAbs(coarse.range_m, alpha=255.0 / MAX_RANGE_M)] * 3)
        gain = cv2.multiply(cv2.LUT(idx3, self._lut_t), cache.vignette_small, scale=1.0 / 255.0)
        out = cv2.multiply(img, cv2.resize(gain, (w, h), interpolation=cv2.INTER_LINEAR), scale=1.0 / 255.0)
        if self.backscatter:
            veil = cv2.multiply(cv2.LUT(idx3, self._lut_b), cache.vignette_small, scale=1.0 / 255.0)
            out = cv2.add(out, cv2.resize(veil, (w, h), interpolation=cv2.INTER_LINEAR))
        return out

    def _coarse_cast(self, cache: _EyeCache, camera_to_world: Transform) -> "_CoarseCast":
        """Rays every _BG_STEP pixels against the tank floor, walls and water surface.

        Their range also serves the smooth water model: the plate top and the tank floor
        are both z = 0, so it is exact there (the cylinders add their own, see
        _draw_cylinders).
        """
        world = self.world
        rays = cache.bg_pts @ camera_to_world.rotation.T.astype(np.float32)  # world directions (z_c = 1)
        o = camera_to_world.translation.astype(np.float32)
        dx, dy, dz = rays[..., 0], rays[..., 1], rays[..., 2]
        lo, hi = world.tank_min_xy.astype(np.float32), world.tank_max_xy.astype(np.float32)
        zs = np.float32(world.water_surface_z_m)
        big = np.float32(1e9)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            tx = np.where(dx > 0, hi[0] - o[0], lo[0] - o[0]) / dx
            ty = np.where(dy > 0, hi[1] - o[1], lo[1] - o[1]) / dy
            tz = np.where(dz > 0, zs - o[2], -o[2]) / dz  # surface or floor
        tx, ty, tz = (np.where(np.isfinite(t) & (t > 0), t, big) for t in (tx, ty, tz))
        t_wall = np.minimum(tx, ty)
        on_wall = t_wall < tz
        t = np.minimum(t_wall, tz)
        n_ray = np.sqrt(dx * dx + dy * dy + dz * dz)
        range_m = np.minimum(t * n_ray, np.float32(MAX_RANGE_M)).astype(np.float32)
        # strip order (plate_texture.wall_frames): y = min, x = max, y = max, x = min
        wall = np.where(tx < ty, np.where(dx > 0, 1, 3), np.where(dy > 0, 2, 0)).astype(np.int8)
        wall[~on_wall] = -1
        return _CoarseCast(rays, o, t, n_ray, on_wall, range_m, wall)

    def _background(self, coarse: "_CoarseCast", size: tuple[int, int]) -> np.ndarray:
        """The water surface seen from below and the walls' mean look along the coarse rays, upsampled.

        The walls and the floor are drawn over it at full resolution; it shows only where
        the surface is seen (smooth: Snell's window, a coarse grid suffices) and in slivers
        of a face that no coarse ray hits.
        """
        return self._walls_layer(coarse, size)

    def _walls_layer(self, coarse: "_CoarseCast", size: tuple[int, int]) -> np.ndarray:
        """Walls and the water surface along the coarse rays (the floor as plain liner), upsampled."""
        rays, o, t, n_ray, on_wall = coarse.rays, coarse.origin, coarse.t, coarse.n_ray, coarse.on_wall
        dz = rays[..., 2]
        zs = np.float32(self.world.water_surface_z_m)
        zc = np.clip(o[2] + rays[..., 2] * t, 0.0, zs)
        # walls: the pale liner, lit from above (brighter towards the surface), darker at the foot
        k_down = np.asarray(self.water.downwelling_per_m, np.float32)
        # downwelling light falls on a vertical wall at about 0.6 of its level on the floor; it is
        # exp(k zc) brighter at height zc than at the bottom (the LUTs apply the bottom's level)
        light = np.float32(0.6) * np.exp(k_down * zc[..., None])
        col = light * np.array([196.0, 192.0, 178.0], np.float32)
        col *= (1.0 - 0.3 * np.exp(-zc / np.float32(0.05)))[..., None]
        # surface from below: Snell's window bright, total internal reflection dimmer
        up = ~on_wall & (dz > 0)
        if up.any():
            inside = (dz / n_ray) > np.float32(np.cos(np.radians(48.6)))
            surf = np.where(inside[..., None], np.array([255.0, 250.0, 225.0], np.float32),
                            np.array([150.0, 140.0, 110.0], np.float32))
            col = np.where(up[..., None], surf, col)
        small = np.clip(col, 0, 255).astype(np.uint8)
        return cv2.resize(small, size, interpolation=cv2.INTER_LINEAR)

    def _draw_cylinders(self, cache: _EyeCache, camera_to_world: Transform, img: np.ndarray,
                        depth: np.ndarray | None, coarse_range: np.ndarray | None = None) -> None:
        """Analytic ray-cylinder intersection in each projected box, edges 2 x 2 supersampled.

        Pixel-centre rays of all boxes are intersected in one vectorised call; pixels
        at an outline (hit differs within 3 x 3) are then resampled with four sub-pixel
        rays each. Boxes are composited far to near so nearer cylinders cover farther ones.
        The boxes are small (a few thousand pixels), so the cost is the number of numpy
        calls rather than arithmetic: rays are float32 and each step is batched over boxes.
        The cylinders' range goes into ``depth`` (full resolution, when given) and into the
        block means of ``coarse_range`` (the _BG_STEP grid the smooth water model reads).
        """
        h, w = cache.xn.shape
        o = camera_to_world.translation
        rot = camera_to_world.rotation
        cyls = self._cyl_params  # (N, 5): base x, y, z, radius, height
        order = np.argsort(-np.linalg.norm(cyls[:, :3] - o, axis=1), kind="stable")
        # bounding-box corners of every cylinder, projected at once
        corners = (cyls[:, None, :3] + self._cyl_corner_unit[None] * cyls[:, None, [3, 3, 4]]).reshape(-1, 3)
        pc = (corners - o) @ rot  # world -> camera
        pc8 = pc.reshape(-1, 8, 3)  # per cylinder
        ahead = pc8[..., 2] > _NEAR_Z
        px = project(np.where(pc[:, 2:3] > _NEAR_Z, pc, np.array([0.0, 0.0, 1.0])), cache.intr).reshape(-1, 8, 2)
        lo = np.floor(px.min(axis=1)).astype(int) - 2  # (N, 2) column, row
        hi = np.ceil(px.max(axis=1)).astype(int) + 3
        any_ahead, all_ahead = ahead.any(axis=1), ahead.all(axis=1)
        boxes = []
        for i in order:
            if not any_ahead[i]:
                continue
            if not all_ahead[i]:
                box = _straddling_box(pc8[i], cache)
                if box is None:
                    continue
                c0, r0, c1, r1 = box
            else:
                c0, r0 = max(0, int(lo[i, 0])), max(0, int(lo[i, 1]))
                c1, r1 = min(w, int(hi[i, 0])), min(h, int(hi[i, 1]))
            if c1 - c0 >= 3 and r1 - r0 >= 3:
                boxes.append((r0, r1, c0, c1, i))
        if not boxes:
            return
        rot_t = rot.T.astype(np.float32)
        o32 = o.astype(np.float32)
        cyl32 = cyls.astype(np.float32)

        def cast(xs: np.ndarray, ys: np.ndarray, which: np.ndarray):
            d = np.stack([xs, ys, np.ones_like(xs)], axis=-1) @ rot_t  # world directions
            prm = cyl32[which]
            return _cylinder_hit(o32, d, prm[:, :3], prm[:, 3], prm[:, 4])

        # pass 1: pixel centres
        xs = [cache.xn[r0:r1, c0:c1].ravel() for r0, r1, c0, c1, _ in boxes]
        ys = [cache.yn[r0:r1, c0:c1].ravel() for r0, r1, c0, c1, _ in boxes]
        sizes = [x.size for x in xs]
        hit, rng, colour = cast(np.concatenate(xs), np.concatenate(ys),
                                np.repeat([b[4] for b in boxes], sizes))
        # pass 2: four sub-pixel rays at outline pixels (the box-centre Jacobian of the
        # normalised coordinates is exact enough over one pixel)
        sub = np.array([[-0.25, -0.25], [0.25, -0.25], [-0.25, 0.25], [0.25, 0.25]], np.float32)
        kernel = _KERNEL3
        per_box, ex, ey, ei = [], [], [], []
        start = 0
        for (r0, r1, c0, c1, i), bxs, bys, n in zip(boxes, xs, ys, sizes):
            shape = (r1 - r0, c1 - c0)
            m8 = hit[start:start + n].reshape(shape).view(np.uint8)
            rr, cc = np.nonzero(cv2.dilate(m8, kernel) != cv2.erode(m8, kernel))
            if rr.size:
                rm, cm = (r0 + r1) // 2, (c0 + c1) // 2
                xc, yc = cache.xn, cache.yn
                jx = np.array([xc[rm, cm + 1] - xc[rm, cm], xc[rm + 1, cm] - xc[rm, cm]])
                jy = np.array([yc[rm, cm + 1] - yc[rm, cm], yc[rm + 1, cm] - yc[rm, cm]])
                flat = rr * shape[1] + cc
                ex.append((bxs[flat][None, :] + (sub @ jx)[:, None]).ravel())  # (4, k): sub-ray major
                ey.append((bys[flat][None, :] + (sub @ jy)[:, None]).ravel())
                ei.append(np.full(4 * rr.size, i))
            per_box.append((start, n, shape, rr, cc))
            start += n
        if ex:
            shit, srng, scol = cast(np.concatenate(ex), np.concatenate(ey), np.concatenate(ei))
        s0 = 0
        for (r0, r1, c0, c1, _), (start, n, shape, rr, cc) in zip(boxes, per_box):
            box_hit = hit[start:start + n].reshape(shape)
            k = rr.size
            if not k and not box_hit.any():
                continue
            cov = box_hit.astype(np.float32)
            col = colour[start:start + n].reshape(shape + (3,))
            rg = rng[start:start + n].reshape(shape)
            if k:
                sh = shit[s0:s0 + 4 * k].reshape(4, k)
                sc = scol[s0:s0 + 4 * k].reshape(4, k, 3)
                sr = srng[s0:s0 + 4 * k].reshape(4, k)
                s0 += 4 * k
                nh = sh.sum(axis=0)
                safe = np.maximum(nh, 1).astype(np.float32)
                cov[rr, cc] = nh * np.float32(0.25)
                col[rr, cc] = np.where(sh[..., None], sc, 0.0).sum(axis=0) / safe[:, None]
                rg[rr, cc] = np.where(sh, sr, 0.0).sum(axis=0) / safe
            if not cov.any():
                continue
            # coverage-weighted blend over the scene (uint8 colours, float weights)
            img[r0:r1, c0:c1] = cv2.blendLinear(cv2.convertScaleAbs(col), img[r0:r1, c0:c1], cov, 1.0 - cov)
            m = cov > 0
            if depth is not None:
                dreg = depth[r0:r1, c0:c1]
                dreg[m] = rg[m] * cov[m] + dreg[m] * (1 - cov[m])
            if coarse_range is not None:
                # each covered pixel moves its block's mean range by cov (range - block range) / step**2
                ch, cw = coarse_range.shape
                rr_m, cc_m = np.nonzero(m)
                rb = np.minimum((rr_m + r0) // _BG_STEP, ch - 1)
                cb = np.minimum((cc_m + c0) // _BG_STEP, cw - 1)
                delta = cov[rr_m, cc_m] * (rg[rr_m, cc_m] - coarse_range[rb, cb])
                sums = np.bincount(rb * cw + cb, weights=delta, minlength=ch * cw).reshape(ch, cw)
                coarse_range += (sums * (1.0 / _BG_STEP ** 2)).astype(np.float32)

    def _draw_plane(self, cache: _EyeCache, world_to_camera: Transform, plane: TexturedPlane,
                    img: np.ndarray, depth: np.ndarray) -> bool:
        """Draw a board where it is nearer than the scene; True if any of it is visible."""
        h, w = cache.xn.shape
        plane_to_camera = world_to_camera @ plane.plane_to_world
        pr, pt = plane_to_camera.rotation, plane_to_camera.translation
        g = np.column_stack([pr[:, 0], pr[:, 1], pt])
        if abs(np.linalg.det(g)) < 1e-12:
            return False  # seen exactly edge-on
        ginv = np.linalg.inv(g)
        atlas = atlas_of(plane.texture_bgr)
        hp = atlas.shift() @ _texel_matrix(plane.px_per_m) @ ginv
        wz = cv2.addWeighted(cache.xn, float(ginv[2, 0]), cache.yn, float(ginv[2, 1]), float(ginv[2, 2]))
        th, tw = plane.texture_bgr.shape[:2]
        safe_wz = cv2.max(wz, 1e-6)
        inv_wz = cv2.divide(1.0, safe_wz)
        uv = _plane_texels(cache.pts, hp, inv_wz)  # shifted texel coordinates
        prange = cv2.multiply(cache.nrm, inv_wz)
        ox, oy = (float(v) for v in atlas.origin)
        vis = cv2.inRange(uv, (ox - 0.5, oy - 0.5), (ox + tw - 0.5, oy + th - 0.5))
        # cv2's stubs omit the scalar second operand that OpenCV's compare accepts
        vis = cv2.bitwise_and(vis, cv2.compare(wz, 1e-6, cv2.CMP_GT))  # type: ignore[call-overload]
        vis = cv2.bitwise_and(vis, cv2.compare(prange, depth, cv2.CMP_LT))
        if not cv2.countNonZero(vis):
            return False
        r0, r1 = _row_band(vis, False)
        sampled = self._sample_plane(atlas, cache, uv[r0:r1], r0, r1,
                                     cv2.log(safe_wz[r0:r1]), hp, abs(float(pr[:, 2] @ pt)))
        normal_world_z = abs(float(plane.plane_to_world.rotation[2, 2]))
        shade = 0.6 + 0.4 * normal_world_z  # lit from above by the downwelling light
        sampled = cv2.convertScaleAbs(sampled, alpha=shade)
        cv2.copyTo(sampled, vis[r0:r1], img[r0:r1])
        cv2.copyTo(prange[r0:r1], vis[r0:r1], depth[r0:r1])
        return True

    # -- sensor noise ---------------------------------------------------------------------------
    def _add_noise(self, img: np.ndarray, frame: int, eye: int) -> np.ndarray:
        """Read + shot noise: unit Gaussian samples (a seeded bank, per-frame offset) x sigma(I)."""
        n = img.size
        rng = np.random.default_rng([self.seed, int(frame), eye])
        off = int(rng.integers(0, n // 2))
        assert self._noise_bank is not None  # built in __init__ when noise is on, the only caller's case
        pos, neg = (b[off:off + n].reshape(img.shape) for b in self._noise_bank)
        sigma = cv2.LUT(img, self._lut_sigma)  # 16 x sigma(I), uint8
        # round(unit x 16 sigma / 256) with the sign split: equal to the signed product
        return cv2.subtract(cv2.add(img, cv2.multiply(pos, sigma, scale=1.0 / 256.0)),
                            cv2.multiply(neg, sigma, scale=1.0 / 256.0))


def _straddling_box(corners_camera: np.ndarray, cache: _EyeCache) -> tuple[int, int, int, int] | None:
    """Pixel box (c0, r0, c1, r1) of a bounding box that crosses the camera plane, or None.

    The part in front of z = _NEAR_Z is the hull of the corners in front and of the points
    where corner-to-corner segments cross that plane; its normalised-coordinate rectangle is
    looked up in the eye's undistorted grid (projecting through the lens model is not safe
    far off axis). Before, such a cylinder took the whole image (250k rays, 17 ms).
    """
    z = corners_camera[:, 2]
    front, back = corners_camera[z > _NEAR_Z], corners_camera[z <= _NEAR_Z]
    s = (_NEAR_Z - back[None, :, 2]) / (front[:, None, 2] - back[None, :, 2])  # (F, B)
    cut = back[None] + s[..., None] * (front[:, None] - back[None])
    pts = np.vstack([front, cut.reshape(-1, 3)])
    xy = pts[:, :2] / pts[:, 2:3]
    (x0, y0), (x1, y1) = xy.min(axis=0), xy.max(axis=0)
    inside = (cache.xn >= x0) & (cache.xn <= x1) & (cache.yn >= y0) & (cache.yn <= y1)
    rows, cols = np.flatnonzero(inside.any(axis=1)), np.flatnonzero(inside.any(axis=0))
    if not rows.size:
        return None
    h, w = cache.xn.shape
    return (max(0, int(cols[0]) - 2), max(0, int(rows[0]) - 2),
            min(w, int(cols[-1]) + 3), min(h, int(rows[-1]) + 3))


def _cylinder_hit(o: np.ndarray, d: np.ndarray, base: np.ndarray, radius, height):
    """First hit of rays o + t d (d: (N, 3)) with vertical cylinders (side + top disk).

    ``base`` (N, 3) or (3,), ``radius`` and ``height`` scalars or (N,): one cylinder per ray.
    Returns (hit bool, range along the ray in metres, colour BGR before the water). The
    arithmetic follows the dtype of ``d`` (the renderer passes float32: half the memory
    traffic, and ample for millimetre hits a metre away).
    """
    ft = np.float32 if np.asarray(d).dtype == np.float32 else np.float64
    d = np.asarray(d, ft)
    base = np.asarray(base, ft)
    radius, height = np.asarray(radius, ft), np.asarray(height, ft)
    ox, oy, oz = ft(o[0]) - base[..., 0], ft(o[1]) - base[..., 1], ft(o[2]) - base[..., 2]
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    r2 = radius * radius
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t_top = (height - oz) / dz
        xt, yt = ox + t_top * dx, oy + t_top * dy
        rt2 = xt * xt + yt * yt
        top_ok = (dz < 0) & (t_top > 0) & (rt2 <= r2)
        a = dx * dx + dy * dy
        b = ox * dx + oy * dy
        disc = b * b - a * (ox * ox + oy * oy - r2)
        t_side = (-b - np.sqrt(np.maximum(disc, 0))) / a
        zs = oz + t_side * dz
        side_ok = (disc >= 0) & (a > 0) & (t_side > 0) & (zs >= 0) & (zs <= height)
        is_top = top_ok & ~(side_ok & (t_side < t_top))
        hit = top_ok | side_ok
        dn = np.sqrt(a + dz * dz)
        rng = np.where(hit, np.where(is_top, t_top, t_side) * dn, 0.0).astype(ft)
        # side: diffuse downwelling light plus the mirrored plate below (a horizontal normal keeps
        # the view ray's downward component, so the side reflects the bright bottom)
        nx, ny = (ox + t_side * dx) / radius, (oy + t_side * dy) / radius
        down = np.clip(-dz / dn, 0.0, 1.0)
        rim = np.clip(1.0 + (dx * nx + dy * ny) / dn, 0.0, 1.0)  # grazing parts reflect more
        side = 75.0 + 70.0 * down + 45.0 * rim + 18.0 * np.clip(nx * 0.6 + ny * 0.8, 0, 1)
    # top: aluminium lit from above, a bright bevel at the rim (r > 0.93 radius)
    bevel = rt2 > ft(0.93 ** 2) * r2
    colour = np.empty(d.shape, ft)
    channels = ((222.0, 245.0, 1.0), (221.0, 245.0, 1.0), (214.0, 242.0, 0.97))  # (flat, bevel, side) B, G, R
    for ch, (flat, edge, side_gain) in enumerate(channels):
        colour[..., ch] = np.where(is_top, np.where(bevel, ft(edge), ft(flat)), side * ft(side_gain))
    return hit, rng, colour
