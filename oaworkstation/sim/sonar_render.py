"""Oculus M750d polar image rendered from the simulated pool (seed paper section 6).

The image is (n_ranges, n_beams): range bin i has its centre at
``(i + 0.5) * range_resolution_m`` and beam k looks along ``bearings_deg[k]``
(the asin-spaced table of ``geometry.sonar.oculus_like_bearings``).

How a ping is formed (all vectorised, no Python loop over pixels):

1. Rays. The fan is sampled on a grid of azimuth columns (uniform in sin(azimuth),
   a third of the beam width apart, as a line array forms its beams: these are the
   azimuth sub-samples within each beam, shared by neighbouring beams) times
   elevation rows over +-0.8 x the vertical aperture (0.3 degree apart). Each ray
   carries its solid angle and the two-way vertical beam pattern. This grid (as
   sines and cosines, separable in azimuth and elevation), the beam pattern
   matrix, the TVG curve and the pulse kernel depend only on the config and are
   cached; a ping only rotates the grid into the world.
2. First hit of each ray on the plate / tank floor (z = 0), the tank walls
   and the five cylinders (analytic ray-disk and ray-cylinder intersection).
   Cylinders are tested only for the rays inside their angular window, and those
   rays are re-cast 6 times finer in elevation so that the acoustic shadow edges
   are sharp. A ray blocked by a cylinder returns nothing from the plate behind
   it: that is the shadow.
3. Energy. A surface element returns ``B(delta) sigma0(theta) dA / r^4``;
   with ``dA = r^2 dOmega / cos(theta)`` a ray returns
   ``B dOmega sigma0 / (r^2 cos theta)``, times two-way absorption.
   ``sigma0 = mu * texture * cos^n(theta)`` (Lambert-like: n = 2 for the rough
   plate, 3 for the smoother tank floor, the plate brighter and its texture
   stronger; the machined cylinder sides weak). The texture is seeded by the
   world's seed (it belongs to the pool).
4. Range bins. A ray stands for its (elevation x azimuth) cell; its energy is
   spread uniformly over the cell's range extent, ``|dr/d delta| d delta`` and
   ``|dr/d alpha| d alpha`` added in quadrature on the local plane of the hit
   (the latter matters on the walls), accumulated exactly per bin with a second-difference
   splat and a cumulative sum. So no bin is skipped however steep the
   incidence: nothing aliases in range whatever the elevation step.
5. Cylinder tops: a strong scatterer distributed symmetrically over the top disk,
   integrated in closed form (see ``SonarRenderer._disk_echoes`` for why). With
   speckle on, a third of that energy is rim highlights summed coherently with the
   face and re-drawn every ping (glint, ``_glint_echo``): the automatic marks then
   err against the top centre by about 4 mm in range and 0.19 deg in azimuth (LF),
   as a real sensor's do (docs/sonar-echo-model.md). A weak ghost of each top via
   the water surface (``_surface_ghost``) is the multipath.
6. Beams: the column image is blurred along range by the pulse (Gaussian of
   FWHM = the datasheet range resolution) and summed across columns with the
   horizontal beam pattern (a sparse matrix). With speckle on, that sum is
   coherent over random-phase echoes (see ``_coherent_beams``, seeded). Then
   additive noise power, then TVG (20 log r + 2 alpha r, up to 5 m),
   the gain and a soft compression to [0, 1).

Limits: multipath only as the tops' surface ghosts (none for the plate or walls), no
water-surface echo, no horizontal sidelobes; a cylinder's top echo is not occluded by
another cylinder standing in front of it; the beams measure the azimuth of eq. 1, not
a line array's cone angle (sin = cos(elevation) sin(azimuth)).

Eyeballing: ``python -m oaworkstation.sim.sonar_render OUT.png [--station N]
[--mode HF] [--clean]`` renders one ping of the pool-calibration preset.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.ndimage as ndi
import scipy.sparse as sp

from oaworkstation.fileio import write_bytes_atomic
from oaworkstation.geometry.sonar import oculus_like_bearings
from oaworkstation.geometry.transforms import Transform
from oaworkstation.sim.world import PoolWorld
from oaworkstation.specs import M750D_HF, M750D_LF, M750D_MODES, SonarMode

# --- acoustic model constants (relative units; the image is normalised) -------------
PLATE_MU = 0.30           # plate backscatter strength (rough painted sheet: bright)
PLATE_EXPONENT = 2.0      # Lambert: sigma0 ~ cos^2
PLATE_TEXTURE_SIGMA = 0.45  # log-normal texture strength of the plate
FLOOR_MU = 0.10           # tank floor (smoother concrete/liner: darker)
FLOOR_EXPONENT = 3.0
FLOOR_TEXTURE_SIGMA = 0.30
WALL_MU = 0.12
WALL_EXPONENT = 3.0
CYLINDER_TOP_SIGMA = 4.0  # aluminium top/rim, per unit area: a strong, compact echo
CYLINDER_SIDE_MU = 0.03   # machined side: smooth metal, little diffuse return
CYLINDER_SIDE_EXPONENT = 2.0
NOISE_POWER = 4.0e-8      # additive receiver noise power (before TVG), relative units
REFERENCE_POWER = 3.3e-5   # power (after TVG, gain 50 %) that maps to amplitude 1
GAIN_DB_PER_PERCENT = 0.4  # gain_percent 0..100 -> -20..+20 dB around 50 %
VERTICAL_SPAN = 0.8       # elevation rays over +-0.8 x the vertical aperture
ELEVATION_STEP_DEG = 0.3
FINE_ELEVATION_FACTOR = 6
COLUMNS_PER_BEAMWIDTH = 3
NOISE_BANK_SIZE = 1 << 21
GEOMETRY_CACHE_SIZE = 8
TVG_MAX_RANGE_M = 5.0      # the TVG stops growing beyond this range
DISK_TAPER_SIGMA = 0.4    # Gaussian taper of the top-disk scatterers, in radii
GLINT_FRACTION = 0.33       # share of the top's echo energy in its rim highlights (glint); the face is steady
GLINT_RIM_HIGHLIGHTS = 8    # rim highlights summed coherently per ping
VERTICAL_SIDELOBE_ONE_WAY = 0.03  # one-way vertical sidelobe floor (-30 dB): multipath legs far off the lobe
SURFACE_REFLECTION = 0.9    # |R|^2 of the calm water surface (pressure release, a little roughness loss)


def absorption_db_per_m(frequency_hz: float) -> float:
    """Fresh-water absorption at MHz frequencies (viscous term ~4.9e-4 f_kHz^2 dB/km)."""
    f_khz = frequency_hz / 1e3
    return 4.9e-4 * f_khz * f_khz / 1e3


def _as_float(value, name: str) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"SonarRenderConfig.{name} must be a number, got {value!r}") from None


def _is_int(value) -> bool:
    try:
        return not isinstance(value, bool) and int(value) == value
    except (TypeError, ValueError):
        return False


@dataclass(frozen=True)
class SonarRenderConfig:
    """What the sonar is set to for one ping (hashable: the geometry cache key)."""

    mode: SonarMode = M750D_LF
    range_m: float = 2.0
    n_beams: int = 512
    n_ranges: int | None = None
    gain_percent: float = 50.0
    speckle: bool = True
    noise: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.mode, SonarMode):
            raise ValueError(f"SonarRenderConfig.mode must be a SonarMode (M750D_LF or M750D_HF), got {self.mode!r}")
        r = _as_float(self.range_m, "range_m")
        if not (math.isfinite(r) and self.mode.min_range_m <= r <= self.mode.max_range_m):
            raise ValueError(f"SonarRenderConfig.range_m = {self.range_m} m is outside the {self.mode.name} mode's "
                             f"{self.mode.min_range_m}..{self.mode.max_range_m} m")
        object.__setattr__(self, "range_m", r)
        if not _is_int(self.n_beams) or not 2 <= int(self.n_beams) <= 4096:
            raise ValueError(f"SonarRenderConfig.n_beams must be an integer in 2..4096, got {self.n_beams!r}")
        object.__setattr__(self, "n_beams", int(self.n_beams))
        if self.n_ranges is not None:
            if not _is_int(self.n_ranges) or not 2 <= int(self.n_ranges) <= 20000:
                raise ValueError(f"SonarRenderConfig.n_ranges must be None or an integer in 2..20000, "
                                 f"got {self.n_ranges!r}")
            object.__setattr__(self, "n_ranges", int(self.n_ranges))
        g = _as_float(self.gain_percent, "gain_percent")
        if not (math.isfinite(g) and 0.0 <= g <= 100.0):
            raise ValueError(f"SonarRenderConfig.gain_percent must be in 0..100, got {self.gain_percent!r}")
        object.__setattr__(self, "gain_percent", g)

    @property
    def resolved_n_ranges(self) -> int:
        """n_ranges, or the datasheet range resolution's count of bins over range_m."""
        if self.n_ranges is not None:
            return self.n_ranges
        return max(2, int(round(self.range_m / self.mode.range_resolution_m)))

    @property
    def range_resolution_m(self) -> float:
        return self.range_m / self.resolved_n_ranges


@dataclass
class SonarImage:
    """One rendered ping: intensity (n_ranges, n_beams) float32 in [0, 1]."""

    intensity: np.ndarray
    bearings_deg: np.ndarray
    range_resolution_m: float
    mode: SonarMode = field(default=M750D_LF)

    @property
    def n_ranges(self) -> int:
        return int(self.intensity.shape[0])

    @property
    def n_beams(self) -> int:
        return int(self.intensity.shape[1])

    @property
    def range_m(self) -> float:
        return self.n_ranges * self.range_resolution_m

    @property
    def ranges_m(self) -> np.ndarray:
        """Bin centres: (i + 0.5) * range_resolution_m."""
        return (np.arange(self.n_ranges) + 0.5) * self.range_resolution_m

    def samples(self, bits: int = 8) -> np.ndarray:
        """The image as the sonar would send it: uint8 / uint16 / uint32 full scale."""
        dtypes = {8: np.uint8, 16: np.uint16, 32: np.uint32}
        if bits not in dtypes:
            raise ValueError(f"bits must be 8, 16 or 32, got {bits!r}")
        full = float(2 ** bits - 1)
        x = np.clip(self.intensity.astype(np.float64), 0.0, 1.0) * full
        return np.rint(x).astype(dtypes[bits])


# --- config-only geometry (cached) -------------------------------------------------
@dataclass
class _FanGeometry:
    n_ranges: int
    bin_m: float
    bearings_deg: np.ndarray
    col_sin: np.ndarray          # (n_cols,) sin(azimuth) of each column, uniform
    col_step: float              # spacing in sin(azimuth)
    col_alpha: np.ndarray        # (n_cols,) azimuth, rad
    delta: np.ndarray            # (n_elev,) elevation rows, rad
    d_delta: float
    ray_col: np.ndarray          # (n_cols * n_elev,) column of each ray; ray index = column * n_elev + row
    col_sa: np.ndarray           # (n_cols,) sin / cos of the column azimuths, d(azimuth) per column
    col_ca: np.ndarray
    col_dalpha: np.ndarray
    sin_delta: np.ndarray        # (n_elev,) sin / cos of the elevation rows
    cos_delta: np.ndarray
    ray_weight: np.ndarray       # (n_cols * n_elev,) B_v(delta) * dOmega
    beam_matrix: sp.csr_matrix   # (n_beams, n_cols): horizontal two-way beam pattern (power)
    beam_matrix_amp: sp.csr_matrix  # its entrywise square root: the coherent (amplitude) beamformer
    amp_kernel_gain: float       # normalises the amplitude pulse kernel so its square sums to 1
    tvg: np.ndarray              # (n_ranges,) 20 log r + 2 alpha r, on power
    blur_sigma_bins: float
    absorption_np_per_m: float   # two-way power loss exponent: exp(-k r)
    beam_sin: np.ndarray         # (n_beams,) sin(bearing), uniform (asin-spaced table)
    beam_bw_sin: float           # two-way -3 dB beam width at broadside, in sin(azimuth)
    beam_gain: float             # directivity factor of the mode (1 deg / beam width)

    @property
    def n_cols(self) -> int:
        return int(self.col_sin.size)

    @property
    def n_elev(self) -> int:
        return int(self.delta.size)


def vertical_pattern(delta_rad: np.ndarray | float, vertical_aperture_deg: float) -> np.ndarray:
    """Two-way vertical beam pattern: flat-topped (super-Gaussian), -3 dB at +-aperture/2."""
    half = math.radians(vertical_aperture_deg) / 2.0
    x2 = (np.asarray(delta_rad) / half) ** 2
    return np.exp(-math.log(2.0) * x2 * x2)


def _horizontal_pattern(ds: np.ndarray, fwhm_sin: float) -> np.ndarray:
    """Two-way horizontal pattern of a line array vs. sin(azimuth) offset (Gaussian main lobe)."""
    return np.exp(-4.0 * math.log(2.0) * (ds / fwhm_sin) ** 2)


def _build_geometry(config: SonarRenderConfig) -> _FanGeometry:
    mode = config.mode
    n_ranges = config.resolved_n_ranges
    bin_m = config.range_m / n_ranges
    bearings = oculus_like_bearings(config.n_beams, mode.horizontal_aperture_deg)

    bw = math.radians(mode.angular_resolution_deg)  # two-way -3 dB width at broadside, in sin space
    half = math.radians(mode.horizontal_aperture_deg) / 2.0
    s_max = min(math.sin(half) + 2.0 * bw, 0.999)
    n_cols = int(math.ceil(2.0 * s_max / (bw / COLUMNS_PER_BEAMWIDTH))) + 1
    col_sin = np.linspace(-s_max, s_max, n_cols)
    col_step = float(col_sin[1] - col_sin[0])
    col_alpha = np.arcsin(col_sin)

    span = 2.0 * VERTICAL_SPAN * math.radians(mode.vertical_aperture_deg)
    n_elev = int(math.ceil(span / math.radians(ELEVATION_STEP_DEG)))
    d_delta = span / n_elev
    delta = -span / 2.0 + (np.arange(n_elev) + 0.5) * d_delta

    # ray (column c, row e) looks along cos(delta_e) (sin a_c X + cos a_c Y) + sin(delta_e) Z in S
    d_alpha = col_step / np.cos(col_alpha)  # uniform in sin -> d alpha = d s / cos alpha
    weight = (vertical_pattern(delta, mode.vertical_aperture_deg)[None, :] * np.cos(delta)[None, :]
              * d_delta * d_alpha[:, None]).reshape(-1)
    ray_col = np.repeat(np.arange(n_cols), n_elev)

    # horizontal beam pattern: beam k sums the columns near sin(bearing_k)
    beam_sin = np.sin(np.radians(bearings))
    reach = int(math.ceil(1.6 * bw / col_step))
    centre = np.rint((beam_sin - col_sin[0]) / col_step).astype(int)
    offs = np.arange(-reach, reach + 1)
    cols = centre[:, None] + offs[None, :]
    valid = (cols >= 0) & (cols < n_cols)
    cols_c = np.clip(cols, 0, n_cols - 1)
    # x (1 deg / beam width): the narrower HF beam has the higher directivity gain, so
    # the bottom (an extended target) looks as bright in both modes
    beam_gain = 1.0 / mode.angular_resolution_deg
    vals = _horizontal_pattern(col_sin[cols_c] - beam_sin[:, None], bw) * valid * beam_gain
    rows = np.repeat(np.arange(config.n_beams), offs.size)
    beam_matrix = sp.csr_matrix((vals.ravel().astype(np.float32), (rows, cols_c.ravel())),
                                shape=(config.n_beams, n_cols))
    beam_matrix.eliminate_zeros()
    beam_matrix_amp = beam_matrix.copy()
    beam_matrix_amp.data = np.sqrt(beam_matrix_amp.data)

    r = (np.arange(n_ranges) + 0.5) * bin_m
    alpha_db = absorption_db_per_m(mode.frequency_hz)
    # capped like a real receiver's TVG (else beyond the tank the noise would be amplified to white)
    r_tvg = np.minimum(r, TVG_MAX_RANGE_M)
    tvg = r_tvg * r_tvg * 10.0 ** (2.0 * alpha_db * r_tvg / 10.0)
    blur_sigma = (mode.range_resolution_m / bin_m) / (2.0 * math.sqrt(2.0 * math.log(2.0)))
    # the amplitude kernel is a unit-sum Gaussian of sigma sqrt(2) blur_sigma (gaussian_filter1d);
    # its square must sum to 1 like the power kernel: scale by sqrt(1 / sum(k^2))
    if blur_sigma > 0.05:
        imp = np.zeros(64)
        imp[32] = 1.0
        k = ndi.gaussian_filter1d(imp, math.sqrt(2.0) * blur_sigma, mode="constant", truncate=3.0)
        amp_gain = float(1.0 / math.sqrt(np.sum(k * k)))
    else:
        amp_gain = 1.0

    return _FanGeometry(
        n_ranges=n_ranges, bin_m=bin_m, bearings_deg=bearings, col_sin=col_sin, col_step=col_step,
        col_alpha=col_alpha, delta=delta, d_delta=d_delta, ray_col=ray_col, col_sa=np.sin(col_alpha),
        col_ca=np.cos(col_alpha), col_dalpha=d_alpha, sin_delta=np.sin(delta), cos_delta=np.cos(delta),
        ray_weight=weight, beam_matrix=beam_matrix, beam_matrix_amp=beam_matrix_amp, amp_kernel_gain=amp_gain,
        tvg=tvg, blur_sigma_bins=blur_sigma,
        absorption_np_per_m=2.0 * alpha_db * math.log(10.0) / 10.0,
        beam_sin=beam_sin, beam_bw_sin=bw, beam_gain=beam_gain)


# --- backscatter texture of the bottom (part of the world) ---------------------------
@dataclass
class _Texture:
    """Log-normal backscatter-strength field on a regular grid over world xy."""

    origin_xy: np.ndarray
    cell_m: float
    values: np.ndarray  # (nx, ny) multiplicative strength, mean ~1

    def lookup(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        i = np.clip(((x - self.origin_xy[0]) / self.cell_m).astype(np.intp), 0, self.values.shape[0] - 1)
        j = np.clip(((y - self.origin_xy[1]) / self.cell_m).astype(np.intp), 0, self.values.shape[1] - 1)
        return self.values[i, j]


def _make_texture(rng: np.random.Generator, origin_xy, size_xy, cell_m: float, sigma_log: float) -> _Texture:
    nx = int(math.ceil(size_xy[0] / cell_m))
    ny = int(math.ceil(size_xy[1] / cell_m))
    field_ = np.zeros((nx, ny))
    for scale_m, amp in ((0.01, 0.5), (0.04, 1.0), (0.15, 0.8)):  # grain, patches, large-scale variation
        n = ndi.gaussian_filter(rng.standard_normal((nx, ny)), scale_m / cell_m, mode="wrap")
        field_ += amp * n / max(float(n.std()), 1e-12)
    field_ /= float(field_.std())
    values = np.exp(sigma_log * field_ - 0.5 * sigma_log ** 2)
    return _Texture(np.asarray(origin_xy, dtype=float), cell_m, values.astype(np.float64))


# --- the renderer -----------------------------------------------------------------
@dataclass
class _Hits:
    """First hits of the rays that returned something: their indices, range, strip extent, energy."""

    index: np.ndarray
    t: np.ndarray
    extent: np.ndarray
    energy: np.ndarray


class SonarRenderer:
    """Renders Oculus M750d pings of a PoolWorld; speckle/noise seeded by ``seed``.

    Two renderers with the same world and seed produce the same sequence of images
    for the same sequence of poses and configs (each ping draws fresh speckle); with
    ``speckle=False, noise=False`` the image depends on the pose and config only.
    Everything that depends only on the config is built once per config and kept
    (a few configs at most). Not thread-safe: one renderer per thread.
    """

    def __init__(self, world: PoolWorld, seed: int = 0) -> None:
        self.world = world
        self.seed = int(seed)
        self._rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x50A4]))
        # a bank of unit-mean exponential variates; each ping reads speckle and noise at
        # random offsets (drawing ~0.6 M fresh variates a ping would cost ~2 ms)
        self._bank = self._rng.standard_exponential(NOISE_BANK_SIZE, dtype=np.float32)
        self._bank_normal = self._rng.standard_normal(NOISE_BANK_SIZE, dtype=np.float32)
        tex_rng = np.random.default_rng(np.random.SeedSequence([int(world.seed), 0x7E47]))
        self._plate_tex = _make_texture(tex_rng, (0.0, 0.0), world.plate_size_m, 0.005, PLATE_TEXTURE_SIGMA)
        self._floor_tex = _make_texture(tex_rng, world.tank_min_xy, world.tank_size_m[:2], 0.01,
                                        FLOOR_TEXTURE_SIGMA)
        ids, tops = world.cylinder_array()
        self._cyl_top = tops.reshape(-1, 3)
        self._cyl_r = np.array([c.radius_m for c in world.cylinders], dtype=float)
        self._cyl_h = np.array([c.height_m for c in world.cylinders], dtype=float)
        self._geometry: dict[tuple, _FanGeometry] = {}

    def _from_bank(self, bank: np.ndarray, shape: tuple[int, int], draw) -> np.ndarray:
        n = shape[0] * shape[1]
        if n > bank.size // 2:
            return draw(shape, dtype=np.float32)
        off = int(self._rng.integers(0, bank.size - n))
        return bank[off:off + n].reshape(shape).copy()

    def _exponential(self, shape: tuple[int, int]) -> np.ndarray:
        """Unit-mean exponential variates of ``shape`` (a fresh copy, from the seeded bank)."""
        return self._from_bank(self._bank, shape, self._rng.standard_exponential)

    def _normal(self, shape: tuple[int, int]) -> np.ndarray:
        """Standard normal variates of ``shape`` (a fresh copy, from the seeded bank)."""
        return self._from_bank(self._bank_normal, shape, self._rng.standard_normal)

    # geometry cache ---------------------------------------------------------------
    def geometry(self, config: SonarRenderConfig) -> _FanGeometry:
        """The config-only part of a ping (ray grid, beam pattern, TVG), built once per config."""
        key = (config.mode, config.range_m, config.n_beams, config.resolved_n_ranges)
        g = self._geometry.pop(key, None)
        if g is None:
            g = _build_geometry(config)
            while len(self._geometry) >= GEOMETRY_CACHE_SIZE:  # e.g. a range slider: drop the oldest
                self._geometry.pop(next(iter(self._geometry)))
        self._geometry[key] = g  # most recently used last
        return g

    # ray tracing ------------------------------------------------------------------
    def _trace(self, origin: np.ndarray, dirs: np.ndarray, derivs, weight: np.ndarray, max_range: float,
               absorb: float, keep: np.ndarray | None = None, occluders: tuple | None = None) -> _Hits:
        """First hit of rays (world frame) on the bottom and walls, or on ``occluders``.

        ``derivs(index, axis) -> (n.ddir, n.adir)``: the change of direction across the
        ray's elevation and azimuth cell along the world axis ``axis`` (the normal of the
        hit plane), for the rays ``index``; they give the strip's range extent on the
        local plane of the hit. ``occluders``: per-ray cylinder hits (t, n.d, n.dd, n.da, top?) from
        ``_cylinder_hits``; a ray that meets a cylinder first returns nothing from the
        plate behind it (the shadow). Rays that escape (water surface), fall beyond
        ``max_range`` or are not in ``keep`` are dropped: the result is compacted and
        ``index`` says which rays remain.
        """
        w = self.world
        ox, oy, oz = origin
        dx, dy, dz = dirs[:, 0], dirs[:, 1], dirs[:, 2]
        xmin, ymin = w.tank_min_xy
        xmax, ymax = w.tank_max_xy
        with np.errstate(divide="ignore", invalid="ignore"):
            # the sonar is inside the tank, so each bound has the sign of its direction
            tx = np.abs((np.where(dx > 0, xmax, xmin) - ox) / dx)
            ty = np.abs((np.where(dy > 0, ymax, ymin) - oy) / dy)
            tz = np.abs((np.where(dz > 0, w.water_surface_z_m, 0.0) - oz) / dz)
        t_wall = np.minimum(tx, ty)
        hit_floor = (dz < 0) & (tz <= t_wall)
        t = np.where(hit_floor, tz, t_wall)
        alive = hit_floor | (t_wall < tz)  # otherwise the ray leaves through the water surface
        if occluders is not None:
            blocked_all = occluders[0] < np.where(alive, t, np.inf)
            t = np.where(blocked_all, occluders[0], t)
            alive |= blocked_all
        alive &= t < max_range
        if keep is not None:
            alive &= keep
        index = np.flatnonzero(alive)
        t = t[index]
        hit_floor = hit_floor[index]
        d = dirs[index]
        wall_x = (tx <= ty)[index]
        # n . d, n . dd, n . da for the hit surface's normal (z for the floor, x or y for a wall)
        axis = np.where(hit_floor, 2, np.where(wall_x, 0, 1))
        nd = d[np.arange(index.size), axis]
        ndd, nda = derivs(index, axis)
        px = ox + t * d[:, 0]
        py = oy + t * d[:, 1]
        plate_w, plate_h = w.plate_size_m
        on_plate = hit_floor & (px >= 0.0) & (px <= plate_w) & (py >= 0.0) & (py <= plate_h)
        on_floor = hit_floor & ~on_plate
        mu = np.where(on_plate, PLATE_MU, np.where(on_floor, FLOOR_MU, WALL_MU))
        expo = np.where(on_plate, PLATE_EXPONENT, np.where(on_floor, FLOOR_EXPONENT, WALL_EXPONENT))
        tex = np.ones(index.size)
        tex[on_plate] = self._plate_tex.lookup(px[on_plate], py[on_plate])
        tex[on_floor] = self._floor_tex.lookup(px[on_floor], py[on_floor])

        if occluders is not None:
            blocked = blocked_all[index]
            c_nd, c_ndd, c_nda, top_hit = (a[index] for a in occluders[1:])
            nd = np.where(blocked, c_nd, nd)
            ndd = np.where(blocked, c_ndd, ndd)
            nda = np.where(blocked, c_nda, nda)
            # the top disk's echo is the closed-form model (_disk_echoes); the side returns weakly
            mu = np.where(blocked, np.where(top_hit, 0.0, CYLINDER_SIDE_MU), mu)
            expo = np.where(blocked, CYLINDER_SIDE_EXPONENT, expo)
            tex = np.where(blocked, 1.0, tex)

        cos_inc = np.clip(np.abs(nd), 1e-6, 1.0)
        # sigma0 / cos(theta) = mu cos^(n - 1): integer powers, cheaper than a float pow
        lambert = np.ones_like(cos_inc)
        for p in range(1, int(expo.max(initial=1.0))):
            lambert *= np.where(expo > p, cos_inc, 1.0)
        energy = weight[index] * mu * tex * lambert * np.exp(-absorb * t) / (t * t)
        extent = t / cos_inc * np.hypot(ndd, nda)
        return _Hits(index, t, extent, energy)

    def _cylinder_hits(self, origin: np.ndarray, dirs: np.ndarray, ddirs: np.ndarray, adirs: np.ndarray,
                       candidates: np.ndarray) -> tuple:
        """Nearest ray-cylinder hit (top disk or side) per ray: t, n.d, n.dd, n.da, top?

        ``candidates`` (n_rays, m) bool: the cylinders whose angular window holds the
        ray; only those (ray, cylinder) pairs are intersected.
        """
        n = dirs.shape[0]
        t_best = np.full(n, np.inf)
        out = [t_best, np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, bool)]
        ray, cyl = np.nonzero(candidates)
        if ray.size == 0:
            return tuple(out)
        c = self._cyl_top[cyl]
        rad = self._cyl_r[cyl]
        z_top = c[:, 2]
        z_base = z_top - self._cyl_h[cyl]
        ox = origin[0] - c[:, 0]
        oy = origin[1] - c[:, 1]
        oz = origin[2]
        d = dirs[ray]
        dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
        inf = np.inf
        with np.errstate(divide="ignore", invalid="ignore"):
            t_top = np.where(dz < -1e-12, (z_top - oz) / dz, inf)
            top_ok = (t_top > 0) & ((ox + t_top * dx) ** 2 + (oy + t_top * dy) ** 2 <= rad * rad)
            t_top = np.where(top_ok, t_top, inf)
            a = dx * dx + dy * dy
            b = 2.0 * (dx * ox + dy * oy)
            cc = ox * ox + oy * oy - rad * rad
            disc = b * b - 4.0 * a * cc
            t_side = np.where(disc >= 0.0, (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a), inf)
            z_side = oz + t_side * dz
            side_ok = (t_side > 0) & (z_side >= z_base) & (z_side <= z_top)
            t_side = np.where(side_ok, t_side, inf)
        top = t_top <= t_side
        t_pair = np.minimum(t_top, t_side)
        hit = np.isfinite(t_pair)
        if not np.any(hit):
            return tuple(out)
        ray, cyl, t_pair, top, d = ray[hit], cyl[hit], t_pair[hit], top[hit], d[hit]
        ox, oy, rad = ox[hit], oy[hit], rad[hit]
        # nearest pair per ray (another cylinder may stand in front)
        order = np.lexsort((t_pair, ray))
        first = order[np.unique(ray[order], return_index=True)[1]]
        ray, t_pair, top, d = ray[first], t_pair[first], top[first], d[first]
        nx = (ox[first] + t_pair * d[:, 0]) / rad[first]  # side normal: radial, horizontal
        ny = (oy[first] + t_pair * d[:, 1]) / rad[first]

        def dot(v: np.ndarray) -> np.ndarray:
            return np.where(top, v[:, 2], nx * v[:, 0] + ny * v[:, 1])

        t_best[ray] = t_pair
        out[1][ray] = dot(d)
        out[2][ray] = dot(ddirs[ray])
        out[3][ray] = dot(adirs[ray])
        out[4][ray] = top
        return tuple(out)

    def _cylinder_windows(self, g: _FanGeometry, world_to_sonar: Transform) -> np.ndarray:
        """(m, n_cols, n_elev) cells whose rays may hit each cylinder (angular box + margin)."""
        m = self._cyl_top.shape[0]
        mask = np.zeros((m, g.n_cols, g.n_elev), dtype=bool)
        ang = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
        ring = np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (16, 2)
        for j, (top, r, h) in enumerate(zip(self._cyl_top, self._cyl_r, self._cyl_h)):
            rims = [np.column_stack([top[0] + 1.05 * r * ring[:, 0], top[1] + 1.05 * r * ring[:, 1],
                                     np.full(16, z)]) for z in (top[2], top[2] - h)]
            ps = world_to_sonar.apply(np.vstack(rims))
            rng_ = np.linalg.norm(ps, axis=1)
            if np.any(rng_ < 1e-3) or np.any(ps[:, 1] <= 0):
                continue  # at or behind the sonar's plane: outside the fan
            s = ps[:, 0] / np.hypot(ps[:, 0], ps[:, 1])
            el = np.arcsin(np.clip(ps[:, 2] / rng_, -1, 1))
            c0 = int(np.floor((s.min() - g.col_sin[0]) / g.col_step)) - 1
            c1 = int(np.ceil((s.max() - g.col_sin[0]) / g.col_step)) + 1
            e0 = int(np.floor((el.min() - g.delta[0]) / g.d_delta)) - 1
            e1 = int(np.ceil((el.max() - g.delta[0]) / g.d_delta)) + 1
            c0, c1 = max(c0, 0), min(c1, g.n_cols - 1)
            e0, e1 = max(e0, 0), min(e1, g.n_elev - 1)
            if c0 <= c1 and e0 <= e1:
                mask[j, c0:c1 + 1, e0:e1 + 1] = True
        return mask

    # rendering --------------------------------------------------------------------
    def render(self, sonar_to_world: Transform, config: SonarRenderConfig | None = None) -> SonarImage:
        """One ping seen from ``sonar_to_world`` (S: X right, Y forward, Z up)."""
        config = SonarRenderConfig() if config is None else config
        if not isinstance(config, SonarRenderConfig):
            raise TypeError(f"config must be a SonarRenderConfig, got {type(config).__name__}")
        if not isinstance(sonar_to_world, Transform):
            raise TypeError(f"sonar_to_world must be a Transform, got {type(sonar_to_world).__name__}")
        g = self.geometry(config)
        origin = np.asarray(sonar_to_world.translation, dtype=float)
        w = self.world
        lo, hi = w.tank_min_xy, w.tank_max_xy
        if not (lo[0] < origin[0] < hi[0] and lo[1] < origin[1] < hi[1] and 0.0 < origin[2] < w.water_surface_z_m):
            raise ValueError(f"sonar_to_world puts the sonar at {np.round(origin, 3).tolist()} m, "
                             f"outside the water of the tank")
        rot = sonar_to_world.rotation
        world_to_sonar = Transform(rot.T, -(rot.T @ origin))
        max_range = config.range_m + g.bin_m

        # coarse pass: every ray but those near cylinders, which are re-cast finer below
        windows = self._cylinder_windows(g, world_to_sonar)  # (m, n_cols, n_elev)
        mask = windows.any(axis=0)
        # world directions from the cached separable grid: d = cos(delta) h(alpha) + sin(delta) z_S
        x_s, y_s, z_s = rot[:, 0], rot[:, 1], rot[:, 2]
        h = g.col_sa[:, None] * x_s + g.col_ca[:, None] * y_s  # (n_cols, 3)
        h_da = (g.col_ca[:, None] * x_s - g.col_sa[:, None] * y_s) * g.col_dalpha[:, None]
        dirs = (g.cos_delta[None, :, None] * h[:, None, :] + g.sin_delta[None, :, None] * z_s).reshape(-1, 3)

        def coarse_derivs(index: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            c, e = np.divmod(index, g.n_elev)
            dd = (g.cos_delta[e] * z_s[axis] - g.sin_delta[e] * h[c, axis]) * g.d_delta
            return dd, g.cos_delta[e] * h_da[c, axis]

        hits = self._trace(origin, dirs, coarse_derivs, g.ray_weight, max_range, g.absorption_np_per_m,
                           keep=~mask.reshape(-1))
        strips = [(g.ray_col[hits.index], hits.t, hits.extent, hits.energy)]

        # fine pass inside the cylinders' angular windows, with the cylinders
        cells = np.flatnonzero(mask.reshape(-1))
        if cells.size:
            k = FINE_ELEVATION_FACTOR
            ci, ei = np.divmod(cells, g.n_elev)
            sub = (np.arange(k) + 0.5) / k - 0.5
            delta = (g.delta[ei][:, None] + sub[None, :] * g.d_delta).reshape(-1)
            alpha = np.repeat(g.col_alpha[ci], k)
            d_alpha = g.col_step / np.cos(alpha)
            step = g.d_delta / k
            cd, sd, sa, ca = np.cos(delta), np.sin(delta), np.sin(alpha), np.cos(alpha)
            fd = np.column_stack([cd * sa, cd * ca, sd]) @ rot.T
            fdd = np.column_stack([-sd * sa * step, -sd * ca * step, cd * step]) @ rot.T
            fda = np.column_stack([cd * ca * d_alpha, -cd * sa * d_alpha, np.zeros_like(cd)]) @ rot.T
            fw = vertical_pattern(delta, config.mode.vertical_aperture_deg) * cd * step * d_alpha
            candidates = np.repeat(windows.reshape(windows.shape[0], -1)[:, cells].T, k, axis=0)
            occ = self._cylinder_hits(origin, fd, fdd, fda, candidates)
            fh = self._trace(origin, fd, lambda i, ax: (fdd[i, ax], fda[i, ax]), fw, max_range,
                             g.absorption_np_per_m, occluders=occ)
            strips.append((np.repeat(ci, k)[fh.index], fh.t, fh.extent, fh.energy))

        column_power = self._accumulate(g, strips)  # (n_cols, n_ranges) float32
        if config.speckle:
            beams = self._coherent_beams(g, column_power)
        else:  # the expected power: the pulse (range resolution of the datasheet) and the beam pattern
            if g.blur_sigma_bins > 0.05:  # linear, so blurring the columns = blurring the beams
                column_power = ndi.gaussian_filter1d(column_power, g.blur_sigma_bins, axis=1, mode="constant",
                                                     truncate=3.0)
            beams = np.asarray(g.beam_matrix @ column_power)  # (n_beams, n_ranges)
        beams += self._disk_echoes(g, config, world_to_sonar, origin)  # the pulse is in their variance
        if config.noise:
            noise = self._exponential(beams.shape)
            noise *= np.float32(NOISE_POWER)
            beams += noise
        gain = 10.0 ** ((config.gain_percent - 50.0) * GAIN_DB_PER_PERCENT / 10.0)
        np.maximum(beams, 0.0, out=beams)
        beams *= (g.tvg * (gain / REFERENCE_POWER)).astype(np.float32)[None, :]
        np.sqrt(beams, out=beams)  # amplitude
        # soft knee 1 - exp(-a): monotonic, so peaks stay where they are. numpy's float32 exp is
        # vectorised, its expm1 is not (512 x 500: 1.4 against 6.7 ms); 1 - exp(-a) differs from
        # -expm1(-a) by < 2e-7, a hundredth of a 16-bit step
        np.negative(beams, out=beams)
        np.exp(beams, out=beams)
        np.subtract(np.float32(1.0), beams, out=beams)
        return SonarImage(np.ascontiguousarray(beams.T), g.bearings_deg.copy(), g.bin_m, config.mode)

    def _coherent_beams(self, g: _FanGeometry, column_power: np.ndarray) -> np.ndarray:
        """Speckle as the sonar makes it: a coherent sum of random-phase echoes.

        Each (column, bin) cell returns a circular complex Gaussian echo whose mean
        power is the cell's power; the pulse (amplitude kernel, the square root of the
        power kernel) and the beamformer (amplitude pattern, the square root of the
        two-way power pattern) sum them coherently, and the beam's power is |sum|^2.
        So the speckle is fully developed (exponential power), correlated over
        neighbouring beams as the beam overlap dictates and nearly white in range at
        the datasheet resolution, as in the real Oculus capture; its mean is exactly
        the speckle-free image.
        """
        amp = np.sqrt(column_power * np.float32(0.5))
        parts = []
        for _ in range(2):  # real and imaginary parts
            f = self._normal(column_power.shape)
            f *= amp
            if g.blur_sigma_bins > 0.05:
                f = ndi.gaussian_filter1d(f, math.sqrt(2.0) * g.blur_sigma_bins, axis=1, mode="constant",
                                          truncate=3.0)
                f *= np.float32(g.amp_kernel_gain)
            parts.append(np.asarray(g.beam_matrix_amp @ f))
        re, im = parts
        re *= re
        im *= im
        re += im
        return re

    def _disk_echoes(self, g: _FanGeometry, config: SonarRenderConfig, world_to_sonar: Transform,
                     origin: np.ndarray) -> np.ndarray:
        """(n_beams, n_ranges) echoes of the cylinders' top disks, their pulse included.

        Why this model: the calibration uses a cylinder's top centre as the target
        point and the operator/detector marks the middle of the blob, so the echo's
        expected power must be symmetric about the top centre's (range, azimuth). A
        single near-edge glint (the rim facing the sonar) would put the echo
        R cos(grazing), about 35 mm or 9 range bins, short of the top centre and bias
        the calibration's translation by as much. At 1-2 m a 90 mm aluminium disk is a
        few beams wide and ~20 bins deep. Its echo has two parts, both symmetric about
        the centre in expectation:

        - the face (``1 - GLINT_FRACTION`` of the energy): machined flat, smooth at the
          wavelength scale, one rigid reflector: its echo keeps its shape from ping to
          ping. A strong scatterer distributed over the disk with a Gaussian taper in
          radius (sigma = ``DISK_TAPER_SIGMA`` R), integrated in closed form: the disk's
          Gaussian, mapped into (range, sin azimuth) by the Jacobian at the top centre,
          is a 2-D Gaussian there; the horizontal beam pattern (Gaussian in sin
          azimuth) and the pulse add their variances.
        - the rim (``GLINT_FRACTION``): a few highlights (edge diffraction, chamfer,
          burrs) whose relative phases change with any sub-millimetre move of the
          vehicle: glint. With speckle on they are discrete scatterers summed
          coherently with the face (``_glint_echo``), so the blob's shape and the marked
          centre wander from ping to ping around the top centre, as on a real sensor.
          Its mean over pings is a blurred ring of the rim's energy: as symmetric, and
          within ~R^2 / (4 r) = 0.3 mm of the centre in range (the distance is convex).
        - without speckle (the reference image the geometry tests check) the glint is
          left out and the face carries the top's whole energy: one Gaussian blob
          peaking and centred exactly on the top centre, with the same total energy.

        A weak surface-bounce ghost of each top (``_surface_ghost``) is added in both cases.
        """
        out = np.zeros((config.n_beams, g.n_ranges), dtype=np.float32)
        rot_ws = world_to_sonar.rotation
        sigma_b = g.beam_bw_sin / (2.0 * math.sqrt(2.0 * math.log(2.0)))
        sigma_p = g.blur_sigma_bins * g.bin_m  # the pulse's power envelope, in metres
        aperture = config.mode.vertical_aperture_deg
        for top, rad in zip(self._cyl_top, self._cyl_r):
            if origin[2] <= top[2]:
                continue  # the top is seen only from above
            q = world_to_sonar.apply(top)
            r_c = float(np.linalg.norm(q))
            h = math.hypot(q[0], q[1])
            if q[1] <= 0 or h < 1e-9 or r_c >= config.range_m + 5 * rad:
                continue
            delta_c = math.atan2(q[2], h)
            if abs(delta_c) > VERTICAL_SPAN * math.radians(aperture):
                continue
            s_c = q[0] / h
            area = 2.0 * math.pi * (DISK_TAPER_SIGMA * rad) ** 2  # integral of the taper over the plane
            # the top's energy without the vertical pattern: spreading, absorption, directivity
            e0 = CYLINDER_TOP_SIGMA * area / r_c ** 4 * math.exp(-g.absorption_np_per_m * r_c) * g.beam_gain
            # the image of energy 1 at a point: the unit-sum pulse over bins x the beam pattern
            # (peak 1); the Gaussian density of _gaussian_echo integrates to 1 over (range, sin)
            scale = g.bin_m * math.sqrt(2.0 * math.pi) * sigma_b
            mean_power = e0 * float(vertical_pattern(delta_c, aperture)) * scale
            # Jacobian of (range, sin azimuth) w.r.t. world (x, y) on the disk
            dq = rot_ws[:, :2]  # dq/d(x, y)
            dr = (q / r_c) @ dq
            ds = np.array([q[1] ** 2, -q[0] * q[1], 0.0]) / h ** 3 @ dq
            jac = np.vstack([dr, ds])
            blur = np.diag([sigma_p ** 2, sigma_b ** 2])  # the pulse and the beam
            cov_face = (DISK_TAPER_SIGMA * rad) ** 2 * (jac @ jac.T) + blur
            self._surface_ghost(out, g, config, world_to_sonar, top, r_c, delta_c, mean_power, cov_face)
            if config.speckle:
                # a point of energy 1 images to unit-sum pulse x peak-1 beam: rim power without the scale
                self._glint_echo(out, g, config, world_to_sonar, top, rad, mean_power / scale,
                                 (1.0 - GLINT_FRACTION) * mean_power, cov_face, sigma_b, sigma_p)
            else:
                self._gaussian_echo(out, g, r_c, s_c, cov_face, mean_power)
        return out

    @staticmethod
    def _gaussian_density(r_c: float, s_c: float, cov: np.ndarray, bins: np.ndarray, beam_sin: np.ndarray,
                          power: float = 1.0) -> np.ndarray:
        """The 2-D Gaussian density N((r_c, s_c), cov) on (beams, bins), raised to ``power``.

        ``power`` 0.5 gives the amplitude of the closed-form echo without a square root pass.
        """
        c00, c01, c11 = float(cov[0, 0]), float(cov[0, 1]), float(cov[1, 1])
        det = c00 * c11 - c01 * c01
        k = -0.5 * power / det  # exponent: k (c11 dr^2 - 2 c01 dr ds + c00 ds^2)
        dr_ = bins - r_c
        ds_ = beam_sin - s_c
        quad = np.multiply.outer(ds_ * (-2.0 * k * c01), dr_)
        quad += (k * c11) * dr_ * dr_
        quad += ((k * c00) * ds_ * ds_)[:, None]
        np.exp(quad, out=quad)
        quad *= (2.0 * math.pi * math.sqrt(det)) ** -power
        return quad

    @staticmethod
    def _window(g: _FanGeometry, r_lo: float, r_hi: float, s_lo: float, s_hi: float) -> tuple[int, int, int, int]:
        """Bins i0..i1 and beams k0..k1 (inclusive) covering [r_lo, r_hi] x [s_lo, s_hi]; empty if i0 > i1."""
        step = g.beam_sin[1] - g.beam_sin[0]
        i0 = max(int(math.floor(r_lo / g.bin_m)), 0)
        i1 = min(int(math.ceil(r_hi / g.bin_m)), g.n_ranges - 1)
        k0 = max(int(math.floor((s_lo - g.beam_sin[0]) / step)), 0)
        k1 = min(int(math.ceil((s_hi - g.beam_sin[0]) / step)), g.beam_sin.size - 1)
        return (i0, i1, k0, k1) if k0 <= k1 else (1, 0, 0, 0)

    def _gaussian_echo(self, out: np.ndarray, g: _FanGeometry, r_c: float, s_c: float, cov: np.ndarray,
                       power: float, reach: float = 4.5) -> None:
        """Add ``power`` x the 2-D Gaussian density N((r_c, s_c), cov), over +-``reach`` sigma."""
        sr, ss = reach * math.sqrt(cov[0, 0]), reach * math.sqrt(cov[1, 1])
        i0, i1, k0, k1 = self._window(g, r_c - sr, r_c + sr, s_c - ss, s_c + ss)
        if i0 > i1:
            return
        bins = (np.arange(i0, i1 + 1) + 0.5) * g.bin_m
        density = self._gaussian_density(r_c, s_c, cov, bins, g.beam_sin[k0:k1 + 1])
        out[k0:k1 + 1, i0:i1 + 1] += (power * density).astype(np.float32)

    @staticmethod
    def _top_points_in_sonar(world_to_sonar: Transform, top: np.ndarray,
                             xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Range and sin(azimuth) of points on the top's plane at world offsets ``xy`` (n, 2) from its centre."""
        pts = np.column_stack([top[0] + xy[:, 0], top[1] + xy[:, 1], np.full(xy.shape[0], top[2])])
        q = world_to_sonar.apply(pts)
        return np.linalg.norm(q, axis=1), q[:, 0] / np.hypot(q[:, 0], q[:, 1])

    @staticmethod
    def _point_fields(g: _FanGeometry, r: np.ndarray, s: np.ndarray, bins: np.ndarray, beam_sin: np.ndarray,
                      sigma_b: float, sigma_p: float) -> tuple[np.ndarray, np.ndarray]:
        """Amplitude images of point scatterers: (n_beams, n) beam pattern and (n, n_bins) pulse.

        Their squares are the two-way power beam pattern (peak 1) and the unit-sum power
        pulse P(x) = bin / (sqrt(2 pi) sigma_p) exp(-x^2 / (2 sigma_p^2)).
        """
        pulse = math.sqrt(g.bin_m / (math.sqrt(2.0 * math.pi) * sigma_p)) * np.exp(
            -0.25 * ((bins[None, :] - r[:, None]) / sigma_p) ** 2)
        beam = np.exp(-0.25 * ((beam_sin[:, None] - s[None, :]) / sigma_b) ** 2)
        return beam, pulse

    def _glint_echo(self, out: np.ndarray, g: _FanGeometry, config: SonarRenderConfig, world_to_sonar: Transform,
                    top: np.ndarray, rad: float, glint_power: float, steady_power: float, cov_face: np.ndarray,
                    sigma_b: float, sigma_p: float) -> None:
        """One ping of a top: the steady face plus the rim's glint, summed coherently (see ``_disk_echoes``).

        The face is the closed-form image as a field with one common random phase. The
        rim is ``GLINT_RIM_HIGHLIGHTS`` point scatterers at random angles on the rim with
        complex Gaussian amplitudes, re-drawn every ping: at a 1-2 mm wavelength a
        sub-millimetre move (or a few tenths of a degree of turn across the 9 cm top)
        changes their two-way phases relative to each other and to the face by more than
        pi, so consecutive pings see independent interference. Each highlight carries its
        share of the top's energy (spreading and vertical pattern at the top centre) and is
        imaged through the amplitude pulse (sigma sqrt(2) sigma_p in range) and the
        amplitude beam pattern (sigma sqrt(2) sigma_b in sin azimuth). The beam's power
        is |face + rim|^2 (Rician: a steady and a random part); its mean is the face's
        image plus the rim's.
        """
        rng = self._rng
        n = GLINT_RIM_HIGHLIGHTS
        phi = rng.uniform(0.0, 2.0 * math.pi, n)
        r, s = self._top_points_in_sonar(world_to_sonar, top, rad * np.column_stack([np.cos(phi), np.sin(phi)]))
        q_c = world_to_sonar.apply(top)
        r_c = float(np.linalg.norm(q_c))
        s_c = float(q_c[0] / math.hypot(q_c[0], q_c[1]))
        # spreading and the vertical pattern at the top centre, as for the face: the mean stays
        # symmetric about it (the 1 / r^4 gradient across the rim would move the mark ~0.5 mm nearer)
        power = GLINT_FRACTION / n * glint_power
        amp = math.sqrt(power * 0.5) * rng.standard_normal((2, n))  # real and imaginary parts
        sa_p, sa_b = math.sqrt(2.0) * sigma_p, math.sqrt(2.0) * sigma_b  # amplitude envelopes
        sr, ss = 4.5 * math.sqrt(cov_face[0, 0]), 4.5 * math.sqrt(cov_face[1, 1])  # the face's window
        i0, i1, k0, k1 = self._window(g, min(r.min() - 4.0 * sa_p, r_c - sr), max(r.max() + 4.0 * sa_p, r_c + sr),
                                      min(s.min() - 4.0 * sa_b, s_c - ss), max(s.max() + 4.0 * sa_b, s_c + ss))
        if i0 > i1:
            return
        bins = (np.arange(i0, i1 + 1) + 0.5) * g.bin_m
        beam_sin = g.beam_sin[k0:k1 + 1]
        beam, pulse = self._point_fields(g, r, s, bins, beam_sin, sigma_b, sigma_p)
        pulse = pulse.astype(np.float32)
        face = self._gaussian_density(r_c, s_c, cov_face, bins, beam_sin, 0.5).astype(np.float32)
        phase = rng.uniform(0.0, 2.0 * math.pi)
        block = out[k0:k1 + 1, i0:i1 + 1]
        for part, turn in zip(amp, (math.cos(phase), math.sin(phase))):  # real, then imaginary
            f = (beam * part[None, :]).astype(np.float32) @ pulse
            f += np.float32(math.sqrt(steady_power) * turn) * face
            f *= f
            block += f

    def _surface_ghost(self, out: np.ndarray, g: _FanGeometry, config: SonarRenderConfig, world_to_sonar: Transform,
                       top: np.ndarray, r_direct: float, delta_direct: float, direct_power: float,
                       cov: np.ndarray) -> None:
        """A weak multipath ghost of a top: out via the water surface, back direct (and the reverse).

        Both mixed paths are (r_direct + r_mirror) / 2 long (r_mirror: to the top's
        mirror image above the surface) and arrive once from the top's and once from
        the mirror's direction. Each leg is weighted by the one-way vertical pattern at
        its elevation; the leg towards the surface is far outside the main lobe and sees
        the sidelobe floor (``VERTICAL_SIDELOBE_ONE_WAY``). The calm surface reflects
        with |R|^2 = ``SURFACE_REFLECTION``, spreading is 1 / (r_d^2 r_m^2) instead of
        1 / r_d^4. The ghost is the top's closed-form blob (same extent) at the ghost's
        range; with speckle its power fluctuates (exponential: many paths, no steady one).
        The surface-surface path (at r_mirror) sees two sidelobe legs and is left out.
        """
        mirror = np.array([top[0], top[1], 2.0 * self.world.water_surface_z_m - top[2]])
        qm = world_to_sonar.apply(mirror)
        r_m = float(np.linalg.norm(qm))
        r_g = 0.5 * (r_direct + r_m)
        if r_g >= config.range_m + 0.1:
            return
        aperture = config.mode.vertical_aperture_deg
        b_direct = float(vertical_pattern(delta_direct, aperture))
        if b_direct <= 0.0:
            return
        delta_m = math.atan2(qm[2], math.hypot(qm[0], qm[1]))
        one_way_mirror = max(math.sqrt(float(vertical_pattern(delta_m, aperture))), VERTICAL_SIDELOBE_ONE_WAY)
        # direct_power carries the two-way pattern at delta_direct: keep one way of it
        power = (direct_power / math.sqrt(b_direct) * one_way_mirror * SURFACE_REFLECTION * (r_direct / r_m) ** 2
                 * math.exp(-g.absorption_np_per_m * (r_g - r_direct)))
        for q in (world_to_sonar.apply(top), qm):  # received from the top's, then the mirror's direction
            if q[1] <= 0:
                continue
            f = float(self._rng.standard_exponential()) if config.speckle else 1.0
            # weak: +-3.5 sigma holds all of it that shows above the bottom
            self._gaussian_echo(out, g, r_g, q[0] / math.hypot(q[0], q[1]), cov, power * f, reach=3.5)

    @staticmethod
    def _accumulate(g: _FanGeometry, strips: list[tuple]) -> np.ndarray:
        """Spread each strip's energy uniformly over [t - ext/2, t + ext/2] into range bins.

        Exact per-bin integrals via a second-difference splat (two ramps per strip)
        followed by one cumulative sum along range. Returns (n_cols, n_ranges) float32.
        """
        n = g.n_ranges
        width = n + 3
        cols = np.concatenate([s[0] for s in strips]).astype(np.intp)
        t = np.concatenate([s[1] for s in strips])
        ext = np.maximum(np.concatenate([s[2] for s in strips]), g.bin_m)
        e = np.concatenate([s[3] for s in strips])
        inv = 1.0 / g.bin_m
        u0 = (t - 0.5 * ext) * inv
        u1 = (t + 0.5 * ext) * inv
        keep = (e > 0) & (u0 < n) & (u1 > 0)
        cols, u0, u1, e = cols[keep], u0[keep], u1[keep], e[keep]
        dens = e / (u1 - u0)
        u = np.concatenate([np.clip(u0, 0.0, n + 1.0), np.clip(u1, 0.0, n + 1.0)])
        dd = np.concatenate([dens, -dens])
        m = np.floor(u).astype(np.intp)
        f = u - m
        idx = np.tile(cols * width, 2) + m
        vf = dd * f
        d2 = np.bincount(np.concatenate([idx, idx + 1]), weights=np.concatenate([dd - vf, vf]),
                         minlength=g.n_cols * width).reshape(g.n_cols, width)
        # the second cumulative sum would give the integral of the density at bin edges;
        # bin energies are its first difference, which is the first cumulative sum itself
        np.cumsum(d2, axis=1, out=d2)
        power = d2[:, :n].astype(np.float32)
        np.maximum(power, 0.0, out=power)
        return power


# --- eyeballing -------------------------------------------------------------------
def save_png(image: SonarImage, path: str | Path) -> Path:
    """Write the polar image as PNG (far range at the top, beam 0 on the left).

    The fan drawing is the workstation's (sonar/fan.FanMapper, as the GUI and
    scripts/make_sonar_image.py draw it), so the simulator has no mapper of its own.
    """
    import cv2

    path = Path(path)
    pixels = np.rint(np.clip(image.intensity[::-1], 0, 1) * 255).astype(np.uint8)
    ok, buf = cv2.imencode(".png", pixels)
    if not ok:
        raise OSError(f"could not encode {path} as PNG")
    return write_bytes_atomic(path, buf.tobytes())


def main(argv: list[str] | None = None) -> int:
    """python -m oaworkstation.sim.sonar_render OUT.png [--station N] [--mode HF]: the polar image."""
    from oaworkstation.sim.scenario import PoolScenario

    p = argparse.ArgumentParser(description="Render one simulated M750d ping as a PNG for eyeballing")
    p.add_argument("out", type=Path)
    p.add_argument("--preset", default="pool-calibration")
    p.add_argument("--station", type=int, default=0)
    p.add_argument("--mode", choices=("LF", "HF"), default="LF")
    p.add_argument("--range", type=float, default=2.0, dest="range_m")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gain", type=float, default=50.0)
    p.add_argument("--clean", action="store_true", help="no speckle and no noise")
    a = p.parse_args(argv)
    sc = PoolScenario.from_preset(a.preset, seed=a.seed)
    intervals = sc.trajectory.station_intervals()
    if intervals:
        _, t0, t1 = intervals[a.station % len(intervals)]
        t = 0.5 * (t0 + t1)
    else:
        t = 0.0
    cfg = SonarRenderConfig(mode=M750D_HF if a.mode == "HF" else M750D_LF, range_m=a.range_m,
                            gain_percent=a.gain, speckle=not a.clean, noise=not a.clean)
    img = SonarRenderer(sc.world, seed=a.seed).render(sc.sonar_to_world(t), cfg)
    print(save_png(img, a.out))
    return 0


__all__ = ["SonarRenderer", "SonarRenderConfig", "SonarImage", "save_png",
           "vertical_pattern", "absorption_db_per_m", "M750D_LF", "M750D_HF", "M750D_MODES"]

if __name__ == "__main__":
    raise SystemExit(main())
