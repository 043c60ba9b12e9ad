"""The plate's echo onset, beam by beam: where a known plane enters the vertical beam.

Why: the sonar measures range and bearing only; its tilt over the plate (the
calibration's omega and phi) is seen weakly through the cylinder marks. The plate
(and the tank floor: the same plane) is known, and in each beam the range at which
that plane enters the lower edge of the vertical beam depends on the sonar's height
and tilt over it. This module measures that onset range per beam.

Model (what the adjustment uses): in beam k at bearing theta_k the onset r_k is where
the ray at (theta_k, delta_e) meets the plane, delta_e one effective lower-edge
elevation per sonar mode, nominally -aperture/2 (the -3 dB edge of the two-way
vertical pattern). With the plane n . X = -h in the sonar frame (n the unit normal
towards the sonar) the ray's direction d(theta, delta) gives r_k = h / (-n . d).
So 1 / r_k = a sin(theta_k) + b cos(theta_k) + c is linear in three numbers per ping
(``fit_onset_plane``); given delta_e they give the plane's normal and distance.

How the onset is measured (physics, not a threshold): after inverting the soft-knee
compression the image is power with TVG (r^2 spreading and absorption) removed. A
bottom element at elevation delta then returns, per range bin,
``P(r) = A B(delta) cos(delta) g^m / |dg/d delta|`` with g = -n . d (the sine of the
grazing angle, r = h / g), B the two-way vertical pattern (super-Gaussian, -3 dB at
+-aperture/2, as the simulator's ``vertical_pattern``), m = n_Lambert + 1 and
|dg/d delta| from dr/d delta: the echo's rising edge is B's lower flank stretched by
the range geometry, 5 to 50 cm long (on a speckle- and texture-free render this template
matches the beam's profile within 2 % across the edge). The expected plane (camera
survey + current calibration) gives each beam the template's shape; each beam, its power
averaged over ``pool_beams`` neighbours, fits only its own distance scale (its amplitude
profiled out) by maximum likelihood under fully developed speckle (exponential power
plus TVG'd noise), on a window from B = 3 % up the flank to +0.4 x the half aperture
(at most 1.5 x the onset, never past ``plate_end_m``). So the returned range is that of
the delta = -aperture/2 ray under the fitted template, whatever the grazing angle. The
sigma is the expected (Fisher) information of that fit, scaled by the ping's plane-fit
residuals. Beams are invalid when the edge falls outside the image, under
``min_range_m`` or beyond the plate's end, the echo is weak (SNR < 4), the beam's
likelihood is far worse than the ping's others, the data / model ratio shows a target's
bright echo, a shadow or a reflectivity step (plate edge), or the onset is off the
ping's robust (RANSAC + Tukey, 3 sigma) 1/r plane fit.

Figures (benchmarks/bench_plate_onset.py --pings 60: poses over the plate, heights
0.3-1.15 m, tilt 10-45 deg, roll +-10 deg, LF and HF, 4 speckle seeds, expected plane
off by 1.5 deg rms, plate_end_m from the outline, 8-bit samples; renderer of 2026-12-17
with the cylinder glint). HF / LF:
- onset error: median +1.4 / +3.3 mm, robust std 14 / 18 mm (1.2 / 1.6 % of the range),
  4 / 6 % of the valid beams beyond 5 cm; valid beams 56 / 39 % (LF's wide beams leave
  the plate); 0.2-0.3 s CPU per 512-beam ping.
- errors are correlated along the fan (0.98 next beam, 0.6 at 8, 0.4 at 16): the beam
  overlap and the plate's texture. Most of a ping's error is common to its beams and the
  same from ping to ping at one pose, so averaging pings at a station does not remove it.
- the effective edge elevation per ping (true plane, median over the beams) is
  -aperture/2 + 0.14 / +0.20 deg, scattering 0.30 / 0.45 deg from ping to ping; with a
  uniform plate (--no-texture) -0.02 / +0.03 deg scattering 0.12 / 0.20 deg: the
  simulated plate's texture (log-normal, sigma 0.45, 1-15 cm) is most of the error.
- no resolved dependence of delta_e on grazing angle, height, tilt or roll: trends over
  the spans -0.20..+0.10 deg with stds 0.15-0.2 deg (uniform plate: <= 0.1 deg except
  height, -0.10 +- 0.09 / -0.19 +- 0.15 deg over 0.3-1.1 m); per range bin the beams'
  median runs -0.1 deg under 0.7 m and +0.1..+0.3 deg at 0.7-1.5 m (texture; uniform
  plate within +-0.12 deg). No correction model is needed beyond the global delta_e.
- per-ping tilt from the onsets with the distance known (the camera's plate), delta_e
  global, every 16th valid beam: pitch std 0.36 / 0.49 deg, roll 1.0 / 0.78 deg (uniform
  plate 0.20 / 0.30 and 0.44 / 0.42); the returned sigmas then need x3.5 / x1.9 (pitch)
  and x2.2 / x1.8 (roll); every 32nd beam x2.2 / x1.2 and x1.7 / x1.2. Mean errors: pitch
  -0.04 / +0.06 deg, roll -0.20 / -0.56 deg (all beams; roll error grows with roll by
  +0.06 +- 0.02 per deg in HF, +0.02-0.03 on the uniform plate). With a per-ping edge
  elevation free, pitch is lost (std 9-14 deg): delta_e must be one global unknown.
- a pitch error of the expected plane moves the onsets by 0.07-0.10 of the truth's own
  change per degree: re-extracting with the adjusted calibration converges in 2 passes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.ndimage as ndi

from oaworkstation.geometry.sonar import polar_to_sonar
from oaworkstation.geometry.transforms import Transform

# --- the physics' constants -----------------------------------------------------------
NOMINAL_EXPONENT = 3.0          # m = Lambert exponent + 1 (plate: cos^2 -> 3; the floor's cos^3 is near enough)
WINDOW_LOW = -1.5               # fit window: elevations from -1.5 x the half aperture (B = 3 %; the toe below,
                                # where sidelobes or a truncated pattern differ from B, stays out) ...
WINDOW_HIGH = 0.4               # ... to +0.4 x (the rising edge and a stretch of the plateau)
WINDOW_CAP = 1.5                # ... and at most 1.5 x the onset range (the plate ends, the floor is darker)
MIN_WINDOW_BINS = 8
BEAM_CHUNK = 48
RANSAC_TRIALS = 300
OUTLIER_SIGMAS = 3.0
MISFIT_SPREADS = 6.0
BRIGHT_RATIO = 6.0              # smoothed data / model above this where the plane is lit: a target's echo
DARK_RATIO = 0.08               # ... below this: a shadow
STEP_RATIO = 2.0                # near / far half of the lit window beyond this: the plate's edge
MIN_SNR = 4.0                   # plateau power over the noise floor

POOL_BEAMS = 5                  # beams averaged in power around each (about one beam width at 512 beams)
BEAM_SCALES = np.geomspace(0.92, 1.08, 33)   # per-beam distance scale grid (0.5 % steps)

REASONS = ("", "outside image", "too weak", "misfit", "off plane", "no edge")


@dataclass(frozen=True)
class PlateOnsets:
    """Per-beam onsets of one ping and the plane they fit.

    ``range_m`` refers to ``edge_elevation_deg`` (-aperture/2); invalid beams carry
    NaN range and sigma and a ``reason``. The plane (``plane_normal_sonar``, unit,
    towards the sonar, and ``plane_distance_m``: n . X = -distance) is the ping's
    robust fit of the valid onsets with delta_e = edge_elevation_deg.
    """

    bearing_deg: np.ndarray
    range_m: np.ndarray
    sigma_m: np.ndarray
    valid: np.ndarray
    reason: np.ndarray
    edge_elevation_deg: float
    plane_normal_sonar: np.ndarray
    plane_distance_m: float
    exponent: float
    noise_power: float

    @property
    def n_valid(self) -> int:
        return int(np.count_nonzero(self.valid))


@dataclass(frozen=True)
class OnsetPlane:
    """The plane fitted to one ping's onsets: 1 / r = a sin(theta) + b cos(theta) + c."""

    coefficients: np.ndarray   # (a, b, c)
    covariance: np.ndarray     # (3, 3), scaled by the residuals' variance factor
    normal_sonar: np.ndarray   # unit normal towards the sonar, for the given delta_e
    distance_m: float
    inliers: np.ndarray        # bool over the input onsets
    variance_factor: float     # weighted residual sum / (n - 3)


# --- the geometry model ------------------------------------------------------------
def onset_ranges(bearing_deg: np.ndarray, normal_sonar: np.ndarray, distance_m: float,
                 elevation_deg: float) -> np.ndarray:
    """Range at which the ray (bearing, elevation) meets the plane n . X = -distance (NaN: never)."""
    n = _unit(normal_sonar, "normal_sonar")
    theta = np.radians(np.asarray(bearing_deg, dtype=float))
    d = math.radians(float(elevation_deg))
    down = -(n[0] * math.cos(d) * np.sin(theta) + n[1] * math.cos(d) * np.cos(theta) + n[2] * math.sin(d))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(down > 1e-9, float(distance_m) / down, np.nan)


def plane_from_coefficients(coefficients: np.ndarray, elevation_deg: float) -> tuple[np.ndarray, float]:
    """(a, b, c) of 1/r = a sin + b cos + c and delta_e -> (unit normal towards the sonar, distance)."""
    a, b, c = (float(v) for v in coefficients)
    d = math.radians(float(elevation_deg))
    cd, sd = math.cos(d), math.sin(d)
    if abs(sd) < 1e-9:
        raise ValueError("elevation_deg must not be 0: the edge ray's elevation separates distance and tilt")
    q = (a * a + b * b) / (cd * cd) + (c * c) / (sd * sd)
    if not q > 0:
        raise ValueError("the onset coefficients are all zero: no plane")
    h = 1.0 / math.sqrt(q)
    return np.array([-a * h / cd, -b * h / cd, -c * h / sd]), h


def fit_onset_plane(bearing_deg: np.ndarray, range_m: np.ndarray, sigma_m: np.ndarray | None,
                    elevation_deg: float, *, robust: bool = True, seed: int = 0) -> OnsetPlane:
    """Robust weighted fit of 1/r = a sin(theta) + b cos(theta) + c (RANSAC then Tukey IRLS).

    Why linear in 1/r: the onset in every beam is distance / (-n . d), and -n . d is linear
    in (sin theta, cos theta, 1) for a fixed edge elevation. Outliers (cylinder echoes,
    shadows, the wall) are those more than OUTLIER_SIGMAS robust spreads off.
    """
    theta = np.radians(np.asarray(bearing_deg, dtype=float))
    r = np.asarray(range_m, dtype=float)
    if r.shape != theta.shape:
        raise ValueError(f"range_m has shape {r.shape}, bearing_deg {theta.shape}: one onset per bearing")
    s = np.full_like(r, 0.01) if sigma_m is None else np.asarray(sigma_m, dtype=float)
    if s.shape != r.shape:
        raise ValueError(f"sigma_m has shape {s.shape}, range_m {r.shape}")
    ok = np.isfinite(r) & np.isfinite(s) & (r > 0) & (s > 0)
    if np.count_nonzero(ok) < 4:
        raise ValueError(f"fit_onset_plane needs at least 4 finite onsets, got {np.count_nonzero(ok)}")
    x = np.column_stack([np.sin(theta), np.cos(theta), np.ones_like(theta)])
    u = np.where(ok, 1.0 / np.where(ok, r, 1.0), np.nan)
    su = np.where(ok, s / np.where(ok, r, 1.0) ** 2, np.nan)  # sigma of 1/r
    idx = np.flatnonzero(ok)
    inl = ok.copy()
    if robust and idx.size >= 6:
        rng = np.random.default_rng(seed)
        tol = np.maximum(4.0 * su, 0.02 * u)
        best, best_n = None, -1
        for _ in range(RANSAC_TRIALS):
            pick = np.sort(rng.choice(idx, 3, replace=False))
            if theta[pick[2]] - theta[pick[0]] < 0.1 * (theta[idx[-1]] - theta[idx[0]] + 1e-12):
                continue
            try:
                coef = np.linalg.solve(x[pick], u[pick])
            except np.linalg.LinAlgError:
                continue
            cnt = int(np.count_nonzero(ok & (np.abs(x @ coef - u) < tol)))
            if cnt > best_n:
                best, best_n = coef, cnt
        if best is not None:
            inl = ok & (np.abs(x @ best - u) < tol)
    w = np.zeros_like(r)
    w[inl] = 1.0 / su[inl] ** 2
    coef = _wls(x, u, w)
    if robust:
        for _ in range(8):  # Tukey biweight on the normalised residuals, scale by MAD
            z = np.where(ok, (x @ coef - u) / su, np.inf)
            scale = max(1.4826 * float(np.median(np.abs(z[ok & inl]))), 1e-9) if np.any(ok & inl) else 1.0
            zz = z / (4.685 * scale)
            tw = np.where(np.abs(zz) < 1.0, (1.0 - zz * zz) ** 2, 0.0)
            w = np.where(ok, tw / su ** 2, 0.0)
            coef = _wls(x, u, w)
        z = np.where(ok, (x @ coef - u) / su, np.inf)
        scale = max(1.4826 * float(np.median(np.abs(z[ok]))), 1e-9)
        inl = ok & (np.abs(z) <= OUTLIER_SIGMAS * max(scale, 1.0))
        w = np.where(inl, 1.0 / su ** 2, 0.0)
        coef = _wls(x, u, w)
    res = (x @ coef - u)[inl]
    dof = max(np.count_nonzero(inl) - 3, 1)
    vf = float(np.sum(res * res * w[inl]) / dof)
    n_mat = (x[inl] * w[inl, None]).T @ x[inl]
    cov = np.linalg.inv(n_mat) * vf
    normal, dist = plane_from_coefficients(coef, elevation_deg)
    return OnsetPlane(coef, cov, normal, dist, inl, vf)


def plate_end_ranges(sonar_to_plate: Transform, bearings_deg: np.ndarray, plate_size_m: tuple[float, float],
                     vertical_aperture_deg: float) -> np.ndarray:
    """Per beam, the range of the first ray (lowest elevation first) that meets z = 0 off the plate.

    The plate frame: its top is z = 0, the plate covers [0, w] x [0, h]. This is the
    ``plate_end_m`` hint of ``extract_plate_onsets``: the fit window stops where the darker
    floor begins. inf where the beam stays on the plate.
    """
    half = float(vertical_aperture_deg) / 2.0
    deltas = np.radians(np.linspace(-1.6 * half, 1.6 * half, 161))
    theta = np.radians(np.asarray(bearings_deg, dtype=float))
    d_plate = polar_to_sonar(1.0, theta[:, None], deltas[None, :]) @ sonar_to_plate.rotation.T
    origin = np.asarray(sonar_to_plate.translation, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d_plate[..., 2] < -1e-9, -origin[2] / d_plate[..., 2], np.inf)
        x = origin[0] + t * d_plate[..., 0]
        y = origin[1] + t * d_plate[..., 1]
    off = np.isfinite(t) & ~((x >= 0) & (x <= plate_size_m[0]) & (y >= 0) & (y <= plate_size_m[1]))
    first = np.argmax(off, axis=1)
    return np.where(np.any(off, axis=1), t[np.arange(theta.size), first], np.inf)


# --- the extraction ------------------------------------------------------------------
def normal_from_tilt(pitch_deg: float, roll_deg: float) -> np.ndarray:
    """The plane's unit normal in S for a sonar pitched down by ``pitch`` and rolled by ``roll``."""
    p, r = math.radians(pitch_deg), math.radians(roll_deg)
    return np.array([-math.sin(r), -math.cos(r) * math.sin(p), math.cos(r) * math.cos(p)])


def tilt_from_normal(normal_sonar: np.ndarray) -> tuple[float, float]:
    """(pitch down, roll) in degrees of the sonar over the plane whose normal in S is given."""
    n = _unit(normal_sonar, "normal_sonar")
    return math.degrees(math.atan2(-n[1], n[2])), math.degrees(math.asin(float(np.clip(-n[0], -1.0, 1.0))))


def extract_plate_onsets(image: np.ndarray, bearings_deg: np.ndarray, range_resolution_m: float,
                         vertical_aperture_deg: float, expected_plane: tuple[np.ndarray, float], *,
                         min_range_m: float = 0.0, gate_m: float | None = None,
                         pool_beams: int = POOL_BEAMS, plate_end_m: np.ndarray | None = None) -> PlateOnsets:
    """Per-beam onset range of the plane z = 0 (plate / floor) in one ping.

    ``image`` (n_ranges, n_beams): bin i centred at (i + 0.5) * range_resolution_m;
    float in [0, 1] (the soft-knee amplitude 1 - exp(-a), a^2 = TVG'd power) or
    uint8/uint16 full-scale samples. ``expected_plane``: (unit normal towards the
    sonar, distance) in the sonar frame, from the camera's plate survey and the
    current calibration: it gives each beam the echo's shape (the edge length) and
    gates each onset (``gate_m``, default 10 % of the image's range). It is required:
    one ping's onsets fix only a sin + b cos + c, leaving tilt and distance free along
    one direction, and the echo's shape alone did not pin it down under speckle and
    texture (a search along that direction missed by 10-40 deg of tilt on 4 of 5 test
    poses). A tilt error of the expected plane biases the onsets by about 3.5 mm per
    degree at 1.5 m, a tenth of the onset's own change with tilt, so re-extracting
    with the updated calibration converges. ``min_range_m``: ignore the near field.
    ``plate_end_m`` (n_beams,): the range along each beam beyond which the ground is no
    longer the plate (from the plate's surveyed outline; inf where it does not end): the
    fit window stops there, since the floor beyond is darker and would pull the template.
    ``pool_beams``: beams averaged (in power) around each beam before its fit, about one
    horizontal beam width (neighbouring beams overlap, so this costs little resolution
    and halves the speckle's spread).
    """
    power, quant = _as_power(image)
    n_r, n_b = power.shape
    theta_deg = _check_bearings(bearings_deg, n_b)
    bin_m = _positive(range_resolution_m, "range_resolution_m")
    ap = _positive(vertical_aperture_deg, "vertical_aperture_deg")
    if not ap < 90.0:
        raise ValueError(f"vertical_aperture_deg must be in (0, 90), got {vertical_aperture_deg!r}")
    try:
        min_r = float(min_range_m)
    except (TypeError, ValueError):
        raise ValueError(f"min_range_m must be a number, got {min_range_m!r}") from None
    if not (math.isfinite(min_r) and min_r >= 0.0):
        raise ValueError(f"min_range_m must be a finite number >= 0, got {min_range_m!r}")
    if n_r < 4 * MIN_WINDOW_BINS:
        raise ValueError(f"image has {n_r} range bins; the onset needs at least {4 * MIN_WINDOW_BINS}")
    gate = None if gate_m is None else _positive(gate_m, "gate_m")
    if plate_end_m is None:
        plate_end = np.full(n_b, np.inf)
    else:
        plate_end = np.asarray(plate_end_m, dtype=float)
        if plate_end.shape != (n_b,) or np.any(np.isnan(plate_end)) or np.any(plate_end <= 0):
            raise ValueError(f"plate_end_m must be {n_b} ranges > 0 (one per beam, inf for none), "
                             f"got shape {plate_end.shape}")
    if not (isinstance(pool_beams, (int, np.integer)) and 1 <= int(pool_beams) <= max(1, n_b // 4)):
        raise ValueError(f"pool_beams must be an integer in 1..{max(1, n_b // 4)}, got {pool_beams!r}")
    if pool_beams > 1:
        power = ndi.uniform_filter1d(power, int(pool_beams), axis=1, mode="nearest")
    try:
        hn, hd = expected_plane
    except (TypeError, ValueError):
        raise ValueError("expected_plane must be (unit normal (3,), distance > 0)") from None
    hint = (_unit(hn, "expected_plane normal"), _positive(hd, "expected_plane distance"))
    half = math.radians(ap) / 2.0
    edge_deg = -ap / 2.0
    ranges = (np.arange(n_r) + 0.5) * bin_m
    theta = np.radians(theta_deg)
    ctx = _Context(power, ranges, theta, half, min_r, quant, plate_end)

    exponent = NOMINAL_EXPONENT
    normal, dist = hint
    ctx.noise = _noise_from_ranges(ctx, 0.8 * _ray_ranges(theta, normal, dist, -2.0 * half, ranges[-1]))
    r_on, sig, reason, nll_bin, snr = _fit_beams(ctx, normal, dist, exponent, BEAM_SCALES)
    good = reason == 0
    if np.count_nonzero(good) < 6:
        return _empty(theta_deg, edge_deg, "no edge")
    dev = nll_bin[good]
    med = float(np.median(dev))
    spread = 1.4826 * float(np.median(np.abs(dev - med))) + 1e-12
    reason[good & (nll_bin > med + MISFIT_SPREADS * spread)] = REASONS.index("misfit")
    reason[good & (snr < MIN_SNR)] = REASONS.index("too weak")
    use = reason == 0
    if np.count_nonzero(use) < 6:
        return _empty(theta_deg, edge_deg, "no edge")
    fit = fit_onset_plane(theta_deg[use], r_on[use], sig[use], edge_deg)
    off = np.zeros(n_b, bool)
    off[np.flatnonzero(use)[~fit.inliers]] = True
    reason[off] = REASONS.index("off plane")
    predicted = onset_ranges(theta_deg, hint[0], hint[1], edge_deg)
    g = 0.1 * ranges[-1] if gate is None else gate
    reason[(reason == 0) & ~(np.abs(r_on - predicted) <= g)] = REASONS.index("off plane")
    valid = reason == 0
    scale = math.sqrt(fit.variance_factor)
    return PlateOnsets(theta_deg.copy(), np.where(valid, r_on, np.nan), np.where(valid, sig * scale, np.nan),
                       valid, np.array([REASONS[i] for i in reason]), edge_deg, fit.normal_sonar,
                       float(fit.distance_m), float(exponent), float(ctx.noise))


@dataclass
class _Context:
    """One ping's data and settings, shared by the fitting steps."""

    power: np.ndarray
    ranges: np.ndarray
    theta: np.ndarray
    half: float
    min_r: float
    quant: float
    plate_end: np.ndarray
    noise: float = 1e-12

    @property
    def bin_m(self) -> float:
        return float(self.ranges[1] - self.ranges[0])


# --- the per-beam maximum likelihood -------------------------------------------------------
def _beam_geometry(theta: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per beam: g(delta) = rho cos(delta - phi) is the ray's downward cosine to the plane."""
    c = -(normal[0] * np.sin(theta) + normal[1] * np.cos(theta))
    s = -normal[2] * np.ones_like(theta)
    return np.hypot(c, s), np.arctan2(s, c)


def _ray_ranges(theta: np.ndarray, normal: np.ndarray, dist: float, delta: float, far: float) -> np.ndarray:
    """Range where the ray (theta, delta) meets the plane, ``far`` where it never does."""
    rho, phi = _beam_geometry(theta, normal)
    c = rho * np.cos(delta - phi)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(c > 1e-3, np.minimum(dist / c, far), far)


def _template(r: np.ndarray, h: np.ndarray, rho: np.ndarray, phi: np.ndarray, half: float,
              m: float) -> np.ndarray:
    """Expected TVG'd power (shape only) of the plane at ranges r, for distance scale h.

    delta(r) = phi + arccos(h / (rho r)) (rays beyond the foot of the plane in this beam);
    P = B(delta) cos(delta) g^m / |dg/d delta| with g = h / r and |dg/ddelta| = sqrt(rho^2 - g^2).
    """
    g = h / r
    ratio = np.minimum(g / rho, 0.999)
    delta = phi + np.arccos(ratio)
    x2 = (delta / half) ** 2
    b = np.exp(-math.log(2.0) * x2 * x2)
    slope = rho * np.sqrt(1.0 - ratio * ratio)
    return b * np.cos(delta) * np.power(g, m) / slope


def _windows(ctx: _Context, normal: np.ndarray, dist: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per beam: the fit window [i0, i1) in bins and the onset range of the edge ray."""
    far = float(ctx.ranges[-1])
    bin_m = float(ctx.ranges[1] - ctx.ranges[0])
    onset = _ray_ranges(ctx.theta, normal, dist, -ctx.half, np.inf)
    lo = _ray_ranges(ctx.theta, normal, dist, WINDOW_LOW * ctx.half, np.inf)
    hi = np.minimum(np.minimum(1.03 * _ray_ranges(ctx.theta, normal, dist, WINDOW_HIGH * ctx.half, np.inf),
                               WINDOW_CAP * onset), ctx.plate_end)
    i0 = np.clip(np.floor(np.maximum(np.where(np.isfinite(lo), lo, far), ctx.min_r) / bin_m), 0, ctx.ranges.size)
    i1 = np.clip(np.ceil(np.where(np.isfinite(hi), hi, far) / bin_m), 0, ctx.ranges.size)
    inside = (np.isfinite(onset) & (onset < 0.97 * far) & (onset > ctx.min_r + 2 * bin_m)
              & (onset * 1.15 < ctx.plate_end))  # some of the plateau must be on the plate
    i1 = np.where(inside, i1, i0)
    return i0.astype(np.int64), i1.astype(np.int64), onset


def _profile_nll(ctx: _Context, kb: np.ndarray, i0: np.ndarray, i1: np.ndarray, h: np.ndarray,
                 rho: np.ndarray, phi: np.ndarray, m: float) -> tuple[np.ndarray, ...]:
    """Negative log-likelihood per (beam, scale) with each beam's amplitude at its optimum.

    Fully developed speckle: power ~ exponential with mean A T(r) + noise r^2. ``h`` is
    (n_k, n_s) distances. Returns nll (n_k, n_s), the mean, the mask, data, amplitude, template.
    """
    a0, a1 = int(i0[kb].min()), int(i1[kb].max())
    rr = ctx.ranges[a0:a1]
    idx = np.arange(a0, a1)
    mask = (idx[None, :] >= i0[kb, None]) & (idx[None, :] < i1[kb, None])   # (n_k, n_w)
    y = ctx.power[a0:a1, kb].T
    nfl = ctx.noise * rr * rr
    tmpl = _template(rr[None, None, :], h[:, :, None], rho[kb, None, None], phi[kb, None, None], ctx.half, m)
    tmpl *= mask[:, None, :]
    amp = (np.sum(np.maximum(y - nfl, 0.0) * mask, axis=1)[:, None]
           / np.maximum(np.sum(tmpl, axis=2), 1e-300))
    resid = (y - nfl)[:, None, :]
    for _ in range(4):  # IRLS of the exponential (Gamma, identity link) likelihood for the amplitude
        mean = amp[:, :, None] * tmpl + nfl
        wt = tmpl / (mean * mean)
        amp = np.maximum(np.sum(wt * resid, axis=2) / np.maximum(np.sum(wt * tmpl, axis=2), 1e-300), 1e-30)
    mean = amp[:, :, None] * tmpl + nfl
    nll = np.sum(mask[:, None, :] * (np.log(mean) + y[:, None, :] / mean), axis=2)
    return nll, mean, mask, y, amp, tmpl


def _fit_beams(ctx: _Context, normal: np.ndarray, dist: float, m: float, scales: np.ndarray) -> tuple:
    """Per beam: its distance scale on a grid (the shape fixed) -> onset, sigma, reason, nll per bin, SNR."""
    n_b = ctx.theta.size
    rho, phi = _beam_geometry(ctx.theta, normal)
    i0, i1, onset = _windows(ctx, normal, dist)
    r_on = np.full(n_b, np.nan)
    sig = np.full(n_b, np.nan)
    nll_bin = np.full(n_b, np.nan)
    snr = np.full(n_b, np.nan)
    reason = np.full(n_b, REASONS.index("outside image"), dtype=np.int8)
    beams = np.flatnonzero(i1 - i0 >= MIN_WINDOW_BINS)
    u = np.log(scales)
    du = float(u[1] - u[0])
    for start in range(0, beams.size, BEAM_CHUNK):
        kb = beams[start:start + BEAM_CHUNK]
        h = dist * np.broadcast_to(scales, (kb.size, scales.size))
        nll, mean, mask, y, amp, tmpl = _profile_nll(ctx, kb, i0, i1, h, rho, phi, m)
        j = np.argmin(nll, axis=1)
        rows = np.arange(kb.size)
        interior = (j > 0) & (j < scales.size - 1)
        jc = np.clip(j, 1, scales.size - 2)
        f0, f1, f2 = nll[rows, jc - 1], nll[rows, jc], nll[rows, jc + 1]
        curv = (f0 - 2.0 * f1 + f2) / (du * du)
        pos = curv > 0
        safe = np.where(pos, curv, 1.0)
        shift = np.clip(np.where(pos, 0.5 * (f0 - f2) / (safe * du), 0.0), -du, du)
        r_hat = np.exp(u[jc] + shift) * onset[kb]
        ok = interior & pos
        r_on[kb] = np.where(ok, r_hat, np.nan)
        # the expected (Fisher) information of the log scale under the model, not the observed
        # curvature: weights that do not depend on this ping's speckle do not bias a weighted fit
        dm = (mean[rows, jc + 1] - mean[rows, jc - 1]) / (2.0 * du)
        info = np.sum(mask * (dm / mean[rows, jc]) ** 2, axis=1)
        sig[kb] = np.where(ok & (info > 0), r_hat / np.sqrt(np.where(info > 0, info, 1.0)), np.nan)
        reason[kb] = np.where(ok, 0, REASONS.index("no edge"))
        nb = np.count_nonzero(mask, axis=1)
        best = mean[rows, jc]
        # the likelihood per bin beyond its expectation under the model (E[log m + y/m] = log m + 1)
        nll_bin[kb] = (f1 - np.sum(mask * (np.log(best) + 1.0), axis=1)) / np.maximum(nb, 1)
        plateau = amp[rows, jc] * np.max(tmpl[rows, jc], axis=1)
        snr[kb] = plateau / (ctx.noise * np.where(ok, r_hat, onset[kb]) ** 2 + 1e-300)
        # a compact bright echo (a cylinder's top) or a dark stretch (its shadow) where the
        # plane should be bright: the ratio data / model, smoothed over ~2 cm
        t_best = tmpl[rows, jc]
        lit = mask & (t_best >= 0.3 * np.max(t_best, axis=1, keepdims=True))
        ratio = np.where(mask, y / best, 1.0)
        smooth = ndi.uniform_filter1d(ratio, max(3, int(round(0.02 / ctx.bin_m))), axis=1, mode="nearest")
        bright = np.max(np.where(lit, smooth, 0.0), axis=1) > BRIGHT_RATIO
        dark = np.min(np.where(lit, smooth, np.inf), axis=1) < DARK_RATIO
        # a step in reflectivity inside the window (the plate's edge onto the darker floor):
        # the data / model ratio of the lit bins' near half against their far half
        order = np.cumsum(lit, axis=1)
        n_lit = order[:, -1:]
        near = lit & (order <= n_lit / 2)
        far_ = lit & (order > n_lit / 2)
        m_near = np.sum(ratio * near, axis=1) / np.maximum(np.sum(near, axis=1), 1)
        m_far = np.sum(ratio * far_, axis=1) / np.maximum(np.sum(far_, axis=1), 1)
        step = np.maximum(m_near, m_far) > STEP_RATIO * np.maximum(np.minimum(m_near, m_far), 1e-12)
        reason[kb[ok & (bright | dark | step)]] = REASONS.index("misfit")
    return r_on, sig, reason, nll_bin, snr


# --- the noise floor ---------------------------------------------------------------------
def _noise_from_ranges(ctx: _Context, first: np.ndarray) -> float:
    """Receiver noise (before TVG) from the bins short of ``first`` (per beam)."""
    r = ctx.ranges
    sel = (r[:, None] < first[None, :]) & (r[:, None] >= max(ctx.min_r, 3 * (r[1] - r[0])))
    floor = max(ctx.quant * ctx.quant / 12.0 / float(r[-1]) ** 2, 1e-12)
    if np.count_nonzero(sel) < 50:
        return floor
    v = np.sort((ctx.power / (r[:, None] ** 2))[sel])
    v = v[: max(1, int(0.95 * v.size))]  # trim the brightest (targets, wall echoes)
    return float(max(np.mean(v), floor))


# --- input checks and small helpers -----------------------------------------------------------
def _as_power(image: np.ndarray) -> tuple[np.ndarray, float]:
    """Samples -> TVG'd power: invert the soft knee I = 1 - exp(-a), power = a^2."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy array (n_ranges, n_beams), got {type(image).__name__}")
    if image.ndim != 2 or image.shape[0] < 1 or image.shape[1] < 1:
        raise ValueError(f"image must be a non-empty 2-D array (n_ranges, n_beams), got shape {image.shape}")
    if image.dtype == np.uint8 or image.dtype == np.uint16:
        full = float(np.iinfo(image.dtype).max)
        x = image.astype(np.float64) / full
        quant = 1.0 / full
    elif np.issubdtype(image.dtype, np.floating):
        x = image.astype(np.float64)
        if not np.all(np.isfinite(x)) or x.min() < 0.0 or x.max() > 1.0:
            raise ValueError("image: float samples must be finite and in [0, 1]")
        quant = 0.0
    else:
        raise ValueError(f"image must be float in [0, 1], uint8 or uint16, got dtype {image.dtype}")
    if image.shape[1] < 6:
        raise ValueError(f"image has {image.shape[1]} beams; the plane fit needs at least 6")
    top = 1.0 - max(quant, 1e-6) / 2.0
    a = -np.log1p(-np.minimum(x, top))
    return a * a, quant


def _check_bearings(bearings_deg: np.ndarray, n_beams: int) -> np.ndarray:
    b = np.asarray(bearings_deg, dtype=float)
    if b.ndim != 1 or b.size != n_beams:
        raise ValueError(f"bearings_deg must have one bearing per beam (image column): {n_beams}, "
                         f"got shape {b.shape}")
    if not np.all(np.isfinite(b)) or np.any(np.diff(b) <= 0) or np.max(np.abs(b)) >= 90.0:
        raise ValueError("bearings_deg must be finite, strictly increasing and within (-90, 90) deg")
    return b


def _positive(value, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return v


def _unit(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.size != 3 or not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-9:
        raise ValueError(f"{name} must be a finite non-zero 3-vector, got {v!r}")
    return a / np.linalg.norm(a)


def _wls(x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
    sel = w > 0
    xs, us, ws = x[sel], u[sel], w[sel]
    return np.linalg.solve((xs * ws[:, None]).T @ xs, (xs * ws[:, None]).T @ us)


def _empty(theta_deg: np.ndarray, edge_deg: float, why: str) -> PlateOnsets:
    n = theta_deg.size
    return PlateOnsets(theta_deg.copy(), np.full(n, np.nan), np.full(n, np.nan), np.zeros(n, bool),
                       np.full(n, why), edge_deg, np.full(3, np.nan), float("nan"), float("nan"), float("nan"))


__all__ = ["PlateOnsets", "OnsetPlane", "extract_plate_onsets", "fit_onset_plane", "onset_ranges",
           "plane_from_coefficients", "normal_from_tilt", "tilt_from_normal", "plate_end_ranges"]
