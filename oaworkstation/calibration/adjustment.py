"""The opto-acoustic seven-parameter adjustment with one unknown elevation per observation.

Model (geometry.md, eq. 2 corrected): X_C = lambda R(omega, phi, kappa) P_S(rho, alpha, delta) + T,
R = Rx(omega) Ry(phi) Rz(kappa), P_S from eq. 1.

Formulation. Every observation i has five observed quantities, range rho_i,
azimuth alpha_i and the target's camera coordinates X_i, all with a-priori
sigmas. It is the Gauss-Helmert model f(l, x) = 0 written in its equivalent
Gauss-Markov form: the true range, azimuth and the unknown elevation of each
observation are extra unknowns u_i = (rho_i, alpha_i, delta_i), and
    rho_obs = rho_i,  alpha_obs = alpha_i,  X_obs = lambda R P_S(u_i) + T.
That is 5 n observations for 7 + 3 n unknowns: 2 n - 7 degrees of freedom, the
same redundancy as geometry.md counts. The normal equations are block-sparse
(one 3 x 3 block per observation coupled to the 7 parameters); they are solved
by reducing the per-observation blocks onto the 7 x 7 system (Schur
complement), so the cost grows linearly with n and no dense (3n x 3n) matrix
is ever formed. Damped Gauss-Newton (Levenberg-Marquardt) iterates; the
elevations are held inside the vertical aperture (an active set: an elevation
that would leave it is fixed at the edge and released when the gradient points
back inside).

Starting values need no user input: a closed-form similarity (Umeyama/Horn,
scipy's Kabsch) of the elevation-0 points to the camera points, refined by
alternating elevations and similarity, from several elevation guesses; a
user-supplied start (any rotation) is tried as well and the lowest cost wins.

Statistics: s0^2 = v^T P v / r with its chi-square test, the covariance
f (J^T P J)^-1 of the parameters (the 7 x 7 block of the full inverse; f = s0^2,
or by default max(s0^2, 1) so that a fit better than the a-priori sigmas does not
shrink the stds; the aperture bound is not used to shrink them either),
standard deviations and the correlation matrix, residuals of every observed
quantity, redundancy numbers (diag Q_vv P), Baarda's w-test with iterative
rejection of the worst observation while it fails, the correlation of each
rotation angle with the elevations, and weak-geometry warnings that say which
kind of extra view would help.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
from scipy import stats as _stats
from scipy.spatial.transform import Rotation

from oaworkstation.calibration.observations import (
    CONVENTION_TEXT,
    MIN_TARGETS,
    Id,
    ObservationSet,
)
from oaworkstation.geometry.rotations import (
    OPENCV_FROM_PHOTOGRAMMETRIC,
    matrix_to_opk,
    opk_to_matrix,
    rot_x,
    rot_y,
    rot_z,
)
from oaworkstation.geometry.sonar import polar_to_sonar, sonar_to_polar
from oaworkstation.geometry.transforms import Transform

PARAMETER_NAMES = ("tx_m", "ty_m", "tz_m", "omega_deg", "phi_deg", "kappa_deg", "scale")
COMPONENTS = ("range", "azimuth", "x", "y", "z")
# internal radians -> reported degrees, per parameter
_TO_REPORTED = np.array([1.0, 1.0, 1.0, 180.0 / math.pi, 180.0 / math.pi, 180.0 / math.pi, 1.0])
ROTATION_IDX = (3, 4, 5)
SCALE_IDX = 6
# More global unknowns after the seven: the sonar-camera clock offset (s), then the effective
# elevation of the vertical beam's lower edge at which the plate's echo starts (rad), one per view
# with plate-onset rows (or one for all). Each is free only when the data can see it (moving rows
# with velocities; plate-onset rows of that view).
CLOCK_IDX = 7
ONSET_IDX = 8  # the first onset elevation
N_GLOBAL = 9  # with a single onset elevation


def _to_reported_all(n_global: int) -> np.ndarray:
    return np.concatenate([_TO_REPORTED, [1.0], np.full(n_global - 8, 180.0 / math.pi)])
VARIANCE_GROUPS = ("range", "azimuth", "target", "plate")


@dataclass
class CalibrationOptions:
    """How to weight, bound and test the adjustment (defaults = calibration settings)."""

    sigma_range_m: float = 0.004
    sigma_azimuth_deg: float = 0.3
    sigma_xyz_m: float = 0.003
    vertical_aperture_deg: float = 20.0
    fix_scale: bool = False
    bound_elevations: bool = True
    reject_outliers: bool = True
    critical_w: float = 3.29  # Baarda, alpha = 0.001 two-sided
    max_rejections: int | None = None  # None: up to 20 % of the observations
    batch_threshold: int = 1000  # above this many observations, one rejection per frame and round
    chi2_alpha: float = 0.05  # two-sided global test of the variance factor
    # Covariance factor: "conservative" = max(s0^2, 1): a fit better than the a-priori sigmas promise
    # does not shrink the stds (unmodelled systematic errors would look significant); "aposteriori"
    # = s0^2 always (geometry.md's plain formula).
    covariance_factor: str = "conservative"
    initial: Sequence[float] | dict | None = None  # 7 values in PARAMETER_NAMES order (degrees) or a dict
    multi_start: bool = True
    max_iterations: int = 200
    correlation_warning: float = 0.9
    # the eighth parameter: needs rows with velocity_xyz_m_s (moving frames)
    estimate_clock_offset: bool = False
    # the plate's echo onset per beam (ObservationSet.plate_onsets): a-priori range sigma of one onset
    use_plate_onsets: bool = True
    sigma_onset_m: float = 0.01
    # one edge elevation per view: the onset's effective elevation follows each view's grazing angles
    # and the plate's texture under it; one shared value turns that spread into a tilt bias
    onset_elevation_per_view: bool = True
    # Helmert/Foerstner variance component estimation per group (range, azimuth, target, plate)
    variance_components: bool = True
    vce_min_redundancy: float = 5.0  # a group with less redundancy keeps its a-priori sigma

    def __post_init__(self) -> None:
        for name in ("sigma_range_m", "sigma_azimuth_deg", "sigma_xyz_m", "vertical_aperture_deg", "critical_w",
                     "sigma_onset_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if self.covariance_factor not in ("conservative", "aposteriori"):
            raise ValueError(f"covariance_factor must be conservative or aposteriori, got {self.covariance_factor!r}")
        if not 0 < self.vertical_aperture_deg < 180:
            raise ValueError(f"vertical_aperture_deg must lie in (0, 180), got {self.vertical_aperture_deg}")

    @property
    def n_parameters(self) -> int:
        return 6 if self.fix_scale else 7

    def initial_vector(self) -> np.ndarray | None:
        """The user start as internal values (radians), or None."""
        if self.initial is None:
            return None
        if isinstance(self.initial, dict):
            try:
                v = np.array([float(self.initial[k]) if k in self.initial else (1.0 if k == "scale" else 0.0)
                              for k in PARAMETER_NAMES])
            except (TypeError, ValueError) as exc:
                raise ValueError(f"initial: {exc}") from None
        else:
            v = np.asarray(self.initial, dtype=float).reshape(-1)
            if v.size == 6:
                v = np.append(v, 1.0)
            if v.size != 7:
                raise ValueError(f"initial needs 7 values ({', '.join(PARAMETER_NAMES)}), got {v.size}")
        if not np.all(np.isfinite(v)) or v[SCALE_IDX] <= 0:
            raise ValueError("initial values must be finite with a positive scale")
        return v / _TO_REPORTED


@dataclass
class ObservationResult:
    """Everything the adjustment says about one row (including a rejected one)."""

    frame: Id
    target: Id
    range_m: float
    azimuth_deg: float
    xyz_m: np.ndarray
    elevation_deg: float
    elevation_std_deg: float
    residual_range_m: float
    residual_azimuth_deg: float
    residual_xyz_m: np.ndarray
    w_tests: np.ndarray  # (5,) range, azimuth, x, y, z
    redundancy: np.ndarray  # (5,)
    inside_aperture: bool
    at_bound: bool
    rejected: bool = False
    rejection_round: int | None = None

    @property
    def w_test(self) -> float:
        """The component with the largest |w| (signed)."""
        k = int(np.argmax(np.abs(self.w_tests)))
        return float(self.w_tests[k])

    @property
    def w_component(self) -> str:
        return COMPONENTS[int(np.argmax(np.abs(self.w_tests)))]


@dataclass(frozen=True)
class Rejection:
    round: int
    frame: Id
    target: Id
    component: str
    w_test: float
    residual: float  # of that component (m or deg)
    unit: str
    w_tests: tuple[float, ...] = ()  # all five components (range, azimuth, x, y, z)

    def text(self) -> str:
        all_w = ", ".join(f"{c} {w:+.2f}" for c, w in zip(COMPONENTS, self.w_tests))
        return (f"round {self.round}: rejected frame {self.frame}, target {self.target}: "
                f"w-test {self.w_test:+.2f} on {self.component} (residual {self.residual:+.4g} {self.unit})"
                + (f"; all w: {all_w}" if all_w else ""))


@dataclass(frozen=True)
class VarianceComponent:
    """One observation group's sigma as the data estimate it (Foerstner's iterative VCE).

    ``estimated`` = a_priori * sqrt(factor); its std from the chi-square spread of
    v'Pv over ``redundancy`` degrees of freedom, sigma / sqrt(2 r). ``estimable`` is
    False when the group has too little redundancy (it then keeps its a-priori sigma).
    """

    group: str
    unit: str
    a_priori: float
    estimated: float
    std: float
    factor: float
    redundancy: float
    n: int
    estimable: bool

    def to_json(self) -> dict[str, Any]:
        return {"unit": self.unit, "a_priori": self.a_priori, "estimated": self.estimated, "std": self.std,
                "factor": self.factor, "redundancy": self.redundancy, "observations": self.n,
                "estimable": self.estimable}


@dataclass
class PlateOnsetSummary:
    """What the plate-echo rows did in the adjustment."""

    used: int
    rejected: int
    frames: int
    onset_elevation_deg: float
    onset_elevation_std_deg: float
    rms_residual_m: float
    residuals_m: np.ndarray  # (used,)
    bearings_deg: np.ndarray  # (used,)
    frame_ids: list
    per_view_elevation_deg: dict = field(default_factory=dict)  # view -> its edge elevation (or "all")
    # lag-one correlation of neighbouring onset residuals within a view (the plate's texture under the
    # beam edge), and the factor it put on the parameters' stds (1: none found)
    residual_correlation: float = 0.0
    std_inflation: float = 1.0
    # the scatter of the views' apparent plate tilt (a random small rotation per view: the texture
    # under a fan-wide stretch of the beam edge), estimated from the residuals (0: none found)
    view_tilt_deg: float = 0.0
    # the sd of the tilt taken as shared by every view (SHARED_TILT_SHARE of the scatter's variance):
    # it cannot be seen in the residuals, so it is assumed, and it widens the rotation stds
    shared_tilt_deg: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return {"used": self.used, "rejected": self.rejected, "frames": self.frames,
                "onset_elevation_deg": {"value": self.onset_elevation_deg, "std": self.onset_elevation_std_deg},
                "per_view_elevation_deg": dict(self.per_view_elevation_deg),
                "rms_residual_m": self.rms_residual_m,
                "residual_correlation": self.residual_correlation, "std_inflation": self.std_inflation,
                "view_tilt_deg": self.view_tilt_deg, "shared_tilt_deg": self.shared_tilt_deg}


@dataclass
class CalibrationResult:
    """The estimate with its full statistics; :meth:`to_json` is calibration.json."""

    parameters: np.ndarray  # (7,) reported units: m, deg, unitless
    stds: np.ndarray  # (7,)
    covariance: np.ndarray  # (7, 7) reported units
    correlation: np.ndarray  # (7, 7)
    variance_factor: float  # s0^2
    dof: int
    chi2: float  # v^T P v with the a-priori sigmas
    chi2_bounds: tuple[float, float]
    chi2_test_passed: bool
    covariance_factor: float  # what (J'PJ)^-1 was multiplied by: s0^2, or max(s0^2, 1)
    observations: list[ObservationResult]
    rejections: list[Rejection]
    warnings: list[str]
    convention: str
    options: CalibrationOptions
    iterations: int
    converged: bool
    elevation_correlation: dict[str, float]  # rotation angle -> max |corr| with an elevation
    observation_set: ObservationSet | None = None
    notes: list[str] = field(default_factory=list)
    # the eighth parameter (None when not estimated) and the moving rows it rests on
    clock_offset_s: float | None = None
    clock_offset_std_s: float | None = None
    moving_observations: int = 0
    plate: PlateOnsetSummary | None = None
    variance_components: list[VarianceComponent] = field(default_factory=list)
    variance_components_used: bool = False  # the covariance (and estimate) come from the VCE weights
    variance_components_note: str = ""

    @property
    def sigma0(self) -> float:
        return math.sqrt(self.variance_factor)

    @property
    def n_used(self) -> int:
        return sum(not o.rejected for o in self.observations)

    def value(self, name: str) -> float:
        return float(self.parameters[PARAMETER_NAMES.index(name)])

    def std(self, name: str) -> float:
        return float(self.stds[PARAMETER_NAMES.index(name)])

    @property
    def sonar_to_camera(self) -> Transform:
        """In the result's camera convention."""
        p = self.parameters
        return Transform(opk_to_matrix(p[3], p[4], p[5], degrees=True), p[:3], p[6])

    def sonar_to_camera_opencv(self) -> Transform:
        t = self.sonar_to_camera
        if self.convention == "opencv":
            return t
        d = OPENCV_FROM_PHOTOGRAMMETRIC
        return Transform(d @ t.rotation, d @ t.translation, t.scale)

    def to_json(self) -> dict[str, Any]:
        """calibration.json: the keys other tools read (calibration_file.py adds sonar_to_camera_opencv and source)."""
        def num(x: float) -> float:
            return float(x) if math.isfinite(x) else None  # type: ignore[return-value]

        return {
            "parameters": {name: {"value": num(self.parameters[k]), "std": num(self.stds[k])}
                           for k, name in enumerate(PARAMETER_NAMES)},
            "sigma0": num(self.sigma0),
            "dof": int(self.dof),
            "chi2_test_passed": bool(self.chi2_test_passed),
            "correlation": [[num(c) for c in row] for row in self.correlation],
            "observations": [{
                "frame": o.frame, "target": o.target, "elevation_deg": num(o.elevation_deg),
                "residual_range_m": num(o.residual_range_m), "residual_azimuth_deg": num(o.residual_azimuth_deg),
                "w_test": num(o.w_test), "rejected": bool(o.rejected)} for o in self.observations],
            "warnings": list(self.warnings),
            "convention": CONVENTION_TEXT[self.convention],
            "variance_components": {v.group: v.to_json() for v in self.variance_components},
            "variance_components_used": bool(self.variance_components_used),
            "variance_components_note": self.variance_components_note,
            "clock_offset": {"estimated": self.clock_offset_s is not None,
                             "value_s": None if self.clock_offset_s is None else num(self.clock_offset_s),
                             "std_s": None if self.clock_offset_std_s is None else num(self.clock_offset_std_s),
                             "moving_observations": int(self.moving_observations)},
            "plate_onsets": self.plate.to_json() if self.plate is not None else
            {"used": 0, "rejected": 0, "frames": 0, "onset_elevation_deg": None, "rms_residual_m": None},
        }


# ---------------------------------------------------------------------------
# the model
# ---------------------------------------------------------------------------
def _rotation_with_derivatives(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R and its derivatives (3, 3, 3) by omega, phi, kappa."""
    om, ph, ka = g[3], g[4], g[5]
    rx, ry, rz = rot_x(om), rot_y(ph), rot_z(ka)
    c, s = math.cos(om), math.sin(om)
    drx = np.array([[0.0, 0.0, 0.0], [0.0, -s, -c], [0.0, c, -s]])
    c, s = math.cos(ph), math.sin(ph)
    dry = np.array([[-s, 0.0, c], [0.0, 0.0, 0.0], [-c, 0.0, -s]])
    c, s = math.cos(ka), math.sin(ka)
    drz = np.array([[-s, -c, 0.0], [c, -s, 0.0], [0.0, 0.0, 0.0]])
    r = rx @ ry @ rz
    d = np.stack([drx @ ry @ rz, rx @ dry @ rz, rx @ ry @ drz])
    return r, d


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _onset_arrays(observations: ObservationSet, sigma_onset_m: float,
                  per_view: bool = True) -> dict[str, np.ndarray]:
    rows = observations.plate_onsets
    m = len(rows)
    frames = sorted({str(p.frame) for p in rows}) if per_view else ["all"]
    column = {f: k for k, f in enumerate(frames)}
    normal = np.array([p.plane_normal for p in rows], dtype=float).reshape(m, 3)
    norm = np.linalg.norm(normal, axis=1) if m else np.zeros(0)
    return {"on_bearing_rad": np.radians([p.bearing_deg for p in rows]).astype(float).reshape(m),
            "on_range_m": np.array([p.range_m for p in rows], dtype=float).reshape(m),
            "on_normal": normal / np.where(norm > 0, norm, 1.0)[:, None],
            "on_offset_m": np.array([p.plane_offset_m for p in rows], dtype=float).reshape(m)
            / np.where(norm > 0, norm, 1.0),
            "on_sigma_m": np.array([sigma_onset_m if p.sigma_range_m is None else p.sigma_range_m for p in rows],
                                   dtype=float).reshape(m),
            "on_view": np.array([column[str(p.frame)] if per_view else 0 for p in rows], dtype=int).reshape(m),
            "on_n_views": np.array([max(len(frames), 1)]),
            "on_view_frames": np.array(frames, dtype=object)}


class _Problem:
    """Observed arrays and weights of the rows in use: target rows and plate-onset rows."""

    def __init__(self, arrays: dict[str, np.ndarray]):
        self.arrays = arrays
        self.rho = arrays["range_m"]
        self.alpha = arrays["azimuth_rad"]
        self.xyz = arrays["xyz_m"]
        self.s_r = arrays["sigma_range_m"]
        self.s_a = arrays["sigma_azimuth_rad"]
        self.cov_xyz = arrays["cov_xyz_m2"]
        self.vel = arrays.get("velocity_m_s", np.zeros_like(self.xyz))
        self.p_r = 1.0 / self.s_r ** 2
        self.p_a = 1.0 / self.s_a ** 2
        self.w_xyz = np.linalg.inv(self.cov_xyz)
        self.n = self.rho.size
        self.on_theta = arrays.get("on_bearing_rad", np.zeros(0))
        self.on_r = arrays.get("on_range_m", np.zeros(0))
        self.on_n = arrays.get("on_normal", np.zeros((0, 3)))
        self.on_d = arrays.get("on_offset_m", np.zeros(0))
        self.on_s = arrays.get("on_sigma_m", np.zeros(0))
        self.p_on = 1.0 / self.on_s ** 2 if self.on_s.size else np.zeros(0)
        self.m = self.on_r.size
        self.on_view = arrays.get("on_view", np.zeros(0, int))
        self.n_views = int(arrays.get("on_n_views", np.array([1]))[0])
        self.n_global = 8 + self.n_views

    _ROW_KEYS = ("range_m", "azimuth_rad", "xyz_m", "sigma_range_m", "sigma_azimuth_rad", "cov_xyz_m2",
                 "velocity_m_s")
    _ONSET_KEYS = ("on_bearing_rad", "on_range_m", "on_normal", "on_offset_m", "on_sigma_m", "on_view")
    _ONSET_CONSTANTS = ("on_n_views", "on_view_frames")

    def subset(self, keep: np.ndarray, keep_onsets: np.ndarray | None = None) -> "_Problem":
        a = {k: v[keep] for k, v in self.arrays.items() if k in self._ROW_KEYS}
        for k in self._ONSET_KEYS:
            if k in self.arrays:
                a[k] = self.arrays[k] if keep_onsets is None else self.arrays[k][keep_onsets]
        for k in self._ONSET_CONSTANTS:
            if k in self.arrays:
                a[k] = self.arrays[k]
        return _Problem(a)

    def reweighted(self, factors: dict[str, float]) -> "_Problem":
        """The same rows with each group's variances times its factor (VCE)."""
        a = dict(self.arrays)
        a["sigma_range_m"] = self.s_r * math.sqrt(factors.get("range", 1.0))
        a["sigma_azimuth_rad"] = self.s_a * math.sqrt(factors.get("azimuth", 1.0))
        a["cov_xyz_m2"] = self.cov_xyz * factors.get("target", 1.0)
        if self.m:
            a["on_sigma_m"] = self.on_s * math.sqrt(factors.get("plate", 1.0))
        return _Problem(a)

    def misclosure(self, g: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, ...]:
        """e = l - f(g, u): range (n,), azimuth (n,), xyz (n, 3), plate onsets (m,)."""
        r = opk_to_matrix(g[3], g[4], g[5])
        p = polar_to_sonar(u[:, 0], u[:, 1], u[:, 2])
        pred = g[6] * p @ r.T + g[:3] + g[CLOCK_IDX] * self.vel
        e_on = self.on_r - self.onset_model(g)[0] if self.m else np.zeros(0)
        return self.rho - u[:, 0], _wrap(self.alpha - u[:, 1]), self.xyz - pred, e_on

    def cost(self, e: tuple[np.ndarray, ...]) -> float:
        er, ea, e3, eo = e
        return float(np.sum(self.p_r * er ** 2) + np.sum(self.p_a * ea ** 2)
                     + np.einsum("ni,nij,nj->", e3, self.w_xyz, e3) + np.sum(self.p_on * eo ** 2))

    def onset_model(self, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted onset ranges (m,) and their Jacobian (m, n_global).

        The ray at bearing theta and the edge elevation delta_e, u = (cos d sin t, cos d cos t, sin d)
        in the sonar frame, meets the plane n . X = d (camera frame) where n . (lambda R r u + T) = d:
        r = (d - n . T) / (lambda n . R u).
        """
        r_mat, dr = _rotation_with_derivatives(g)
        lam = g[6]
        col = ONSET_IDX + self.on_view
        de = g[col]
        th = self.on_theta
        cd, sd = np.cos(de), np.sin(de)
        u = np.stack([cd * np.sin(th), cd * np.cos(th), sd], axis=1)
        du = np.stack([-sd * np.sin(th), -sd * np.cos(th), cd], axis=1)
        q = np.einsum("mi,mi->m", self.on_n, u @ r_mat.T)
        q = np.where(np.abs(q) > 1e-9, q, 1e-9)
        num = self.on_d - self.on_n @ g[:3]
        pred = num / (lam * q)
        jac = np.zeros((self.m, self.n_global))
        jac[:, :3] = -self.on_n / (lam * q)[:, None]
        fac = -num / (lam * q ** 2)
        for k in range(3):
            jac[:, 3 + k] = fac * np.einsum("mi,mi->m", self.on_n, u @ dr[k].T)
        jac[:, 6] = -pred / lam
        jac[np.arange(self.m), col] = fac * np.einsum("mi,mi->m", self.on_n, du @ r_mat.T)
        return pred, jac

    def jacobians(self, g: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Of the xyz rows: by the global unknowns A (n, 3, n_global) and by u_i B (n, 3, 3)."""
        r, dr = _rotation_with_derivatives(g)
        lam = g[6]
        rho, al, de = u[:, 0], u[:, 1], u[:, 2]
        ca, sa, cd, sd = np.cos(al), np.sin(al), np.cos(de), np.sin(de)
        p = np.stack([rho * cd * sa, rho * cd * ca, rho * sd], axis=1)
        n = p.shape[0]
        a = np.zeros((n, 3, self.n_global))
        a[:, :, :3] = np.eye(3)
        for k in range(3):
            a[:, :, 3 + k] = lam * p @ dr[k].T
        a[:, :, 6] = p @ r.T
        a[:, :, CLOCK_IDX] = self.vel
        dp = np.empty((n, 3, 3))  # columns: d/drho, d/dalpha, d/ddelta
        dp[:, :, 0] = np.stack([cd * sa, cd * ca, sd], axis=1)
        dp[:, :, 1] = np.stack([rho * cd * ca, -rho * cd * sa, np.zeros(n)], axis=1)
        dp[:, :, 2] = np.stack([-rho * sd * sa, -rho * sd * ca, rho * cd], axis=1)
        b = lam * np.einsum("ij,njk->nik", r, dp)
        return a, b


@dataclass
class _Normals:
    n_gg: np.ndarray
    n_gl: np.ndarray
    n_ll: np.ndarray
    b_g: np.ndarray
    b_l: np.ndarray
    a: np.ndarray
    b: np.ndarray
    a_on: np.ndarray  # (m, n_global) of the plate-onset rows


def _normals(pb: _Problem, g: np.ndarray, u: np.ndarray, e, free_g: np.ndarray,
             fixed_el: np.ndarray) -> _Normals:
    a, b = pb.jacobians(g, u)
    a[:, :, ~free_g] = 0.0
    b[fixed_el, :, 2] = 0.0
    er, ea, e3, eo = e
    wa = np.einsum("nij,njk->nik", pb.w_xyz, a)
    wb = np.einsum("nij,njk->nik", pb.w_xyz, b)
    n_gg = np.einsum("nji,njk->ik", a, wa)
    n_gl = np.einsum("nji,njk->nik", a, wb)
    n_ll = np.einsum("nji,njk->nik", b, wb)
    n_ll[:, 0, 0] += pb.p_r
    n_ll[:, 1, 1] += pb.p_a
    b_g = np.einsum("nji,nj->i", wa, e3)
    b_l = np.einsum("nji,nj->ni", wb, e3)
    b_l[:, 0] += pb.p_r * er
    b_l[:, 1] += pb.p_a * ea
    if pb.m:
        a_on = pb.onset_model(g)[1]
        a_on[:, ~free_g] = 0.0
        n_gg += a_on.T @ (pb.p_on[:, None] * a_on)
        b_g += a_on.T @ (pb.p_on * eo)
    else:
        a_on = np.zeros((0, pb.n_global))
    # fixed parameters and fixed elevations: identity rows, zero right-hand side
    for k in np.flatnonzero(~free_g):
        n_gg[k, :] = 0.0
        n_gg[:, k] = 0.0
        n_gg[k, k] = 1.0
    n_ll[fixed_el, 2, :] = 0.0
    n_ll[fixed_el, :, 2] = 0.0
    n_ll[fixed_el, 2, 2] = 1.0
    b_l[fixed_el, 2] = 0.0
    return _Normals(n_gg, n_gl, n_ll, b_g, b_l, a, b, a_on)


def _solve_step(nm: _Normals, mu: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Damped step (N + mu diag N) dx = b by reduction onto the global unknowns; also the predicted reduction."""
    n_ll = nm.n_ll.copy()
    n_gg = nm.n_gg.copy()
    idx = np.arange(3)
    d = np.arange(n_gg.shape[0])
    dl = nm.n_ll[:, idx, idx] * mu
    dgg = nm.n_gg[d, d] * mu
    n_ll[:, idx, idx] += dl
    n_gg[d, d] += dgg
    inv_ll = np.linalg.inv(n_ll)
    k = np.einsum("nij,njk->nik", nm.n_gl, inv_ll)  # N_gl N_ll^-1
    s = n_gg - np.einsum("nij,nkj->ik", k, nm.n_gl)
    rhs = nm.b_g - np.einsum("nij,nj->i", k, nm.b_l)
    dg = np.linalg.solve(s, rhs)
    du = np.einsum("nij,nj->ni", inv_ll, nm.b_l - np.einsum("nji,j->ni", nm.n_gl, dg))
    # reduction of e'Pe predicted by the linear model: dx'(b + mu D dx) (times 1: cost is e'Pe, b = J'Pe)
    pred = float(dg @ (nm.b_g + dgg * dg) + np.sum(du * (nm.b_l + dl * du)))
    return dg, du, pred


def _elevations_from(pb: _Problem, g: np.ndarray) -> np.ndarray:
    """Elevation of each target in the sonar frame of the transform g (its best single guess)."""
    r = opk_to_matrix(g[3], g[4], g[5])
    p_s = (pb.xyz - g[CLOCK_IDX] * pb.vel - g[:3]) @ r / g[6]
    return sonar_to_polar(p_s)[2]


@dataclass
class _Fit:
    g: np.ndarray
    u: np.ndarray
    fixed_el: np.ndarray
    cost: float
    iterations: int
    converged: bool


def _levenberg_marquardt(pb: _Problem, g0: np.ndarray, u0: np.ndarray, free_g: np.ndarray, half_ap: float | None,
                         max_iter: int, fixed_el: np.ndarray | None = None, mu0: float = 1e-3) -> _Fit:
    """Levenberg-Marquardt with Nielsen's damping update and an active set for the elevation bounds."""
    g, u = g0.copy(), u0.copy()
    if half_ap is not None:
        u[:, 2] = np.clip(u[:, 2], -half_ap, half_ap)
    fixed = np.zeros(pb.n, bool) if fixed_el is None else fixed_el.copy()
    if half_ap is not None:
        fixed |= np.abs(u[:, 2]) >= half_ap
    e = pb.misclosure(g, u)
    cost = pb.cost(e)
    mu, nu = mu0, 2.0
    converged = False
    it = 0
    nm = None
    for it in range(1, max_iter + 1):
        if nm is None:
            if half_ap is not None and fixed.any():
                # release elevations held at the edge whose gradient points back inside
                _, b_free = pb.jacobians(g, u)
                wb = np.einsum("nij,nj->ni", pb.w_xyz, e[2])
                grad = np.einsum("ni,ni->n", b_free[:, :, 2], wb)  # -d(cost/2)/d(delta)
                fixed &= ~(np.sign(u[:, 2]) * grad < 0)
            nm = _normals(pb, g, u, e, free_g, fixed)
        dg, du, pred = _solve_step(nm, mu)
        g_new, u_new = g + dg, u + du
        new_fixed = fixed.copy()
        if half_ap is not None:
            out = np.abs(u_new[:, 2]) > half_ap
            u_new[:, 2] = np.clip(u_new[:, 2], -half_ap, half_ap)
            new_fixed |= out
        if g_new[6] <= 0:
            mu, nu = mu * nu, nu * 2
            continue
        e_new = pb.misclosure(g_new, u_new)
        cost_new = pb.cost(e_new)
        gain = (cost - cost_new) / pred if pred > 0 else -1.0
        step_small = (np.max(np.abs(dg[:3])) < 1e-9 and np.max(np.abs(dg[3:])) < 1e-9
                      and (du.size == 0 or np.max(np.abs(du)) < 1e-9))
        if cost_new <= cost:
            rel = (cost - cost_new) / max(cost, 1e-300)
            g, u, e, fixed, cost = g_new, u_new, e_new, new_fixed, cost_new
            nm = None
            if gain > 0:
                mu *= max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3)
                nu = 2.0
            if step_small or (rel < 1e-11 and mu < 1e-3):
                converged = True
                break
        else:
            if step_small or mu > 1e12:
                converged = True  # no descent left at machine precision
                break
            mu, nu = mu * nu, nu * 2
    return _Fit(g, u, fixed, cost, it, converged)


def _similarity(src: np.ndarray, dst: np.ndarray, fix_scale: bool) -> tuple[np.ndarray, float, np.ndarray]:
    """dst ~ lam R src + t in closed form (Kabsch rotation, least-squares scale)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    a, b = dst - cd, src - cs
    rot, _ = Rotation.align_vectors(a, b)
    r = rot.as_matrix()
    lam = 1.0 if fix_scale else float(np.sum(a * (b @ r.T)) / max(np.sum(b * b), 1e-300))
    if lam <= 0:
        lam = 1.0
    return r, lam, cd - lam * r @ cs


def _full_vector(g7: np.ndarray, onset_elevation0: float, n_global: int = N_GLOBAL) -> np.ndarray:
    """The seven transform parameters followed by clock offset 0 and the onset elevations' start."""
    g = np.zeros(n_global)
    g[:7] = g7[:7]
    g[ONSET_IDX:] = onset_elevation0
    return g


def _closed_form_start(pb: _Problem, delta0: float, half_ap: float | None, fix_scale: bool,
                       onset_elevation0: float, iterations: int = 8) -> np.ndarray:
    """Similarity of the sonar points at assumed elevations, alternating with the elevations it implies."""
    delta = np.full(pb.n, delta0)
    g = _full_vector(np.array([0, 0, 0, 0, 0, 0, 1.0]), onset_elevation0, pb.n_global)
    for _ in range(iterations):
        r, lam, t = _similarity(polar_to_sonar(pb.rho, pb.alpha, delta), pb.xyz, fix_scale)
        g = _full_vector(np.concatenate([t, matrix_to_opk(r), [lam]]), onset_elevation0, pb.n_global)
        new = _elevations_from(pb, g)
        if half_ap is not None:
            new = np.clip(new, -half_ap, half_ap)
        if np.max(np.abs(new - delta)) < 1e-9:
            break
        delta = new
    return g


def _normalise_angles(g: np.ndarray) -> np.ndarray:
    out = g.copy()
    out[3:6] = matrix_to_opk(opk_to_matrix(g[3], g[4], g[5]))
    return out


def _free_globals(pb: _Problem, options: CalibrationOptions) -> np.ndarray:
    free_g = np.ones(pb.n_global, bool)
    free_g[SCALE_IDX] = not options.fix_scale
    free_g[CLOCK_IDX] = bool(options.estimate_clock_offset and np.any(np.abs(pb.vel) > 0))
    seen = np.zeros(pb.n_views, bool)
    seen[pb.on_view] = True
    free_g[ONSET_IDX:] = seen
    return free_g


def _fit(pb: _Problem, options: CalibrationOptions, warm: _Fit | None = None) -> _Fit:
    half_ap = math.radians(options.vertical_aperture_deg) / 2 if options.bound_elevations else None
    onset0 = -math.radians(options.vertical_aperture_deg) / 2
    free_g = _free_globals(pb, options)
    starts: list[tuple[np.ndarray, np.ndarray | None]] = []
    user = options.initial_vector()
    if warm is not None:
        starts.append((warm.g, warm.u))
    elif user is not None:
        if options.fix_scale:
            user[SCALE_IDX] = 1.0
        starts.append((_full_vector(user, onset0, pb.n_global), None))
    best: _Fit | None = None

    def run(g0: np.ndarray, u0: np.ndarray | None) -> None:
        nonlocal best
        if u0 is None:
            u0 = np.stack([pb.rho, pb.alpha, _elevations_from(pb, g0)], axis=1)
        f = _levenberg_marquardt(pb, g0, u0, free_g, half_ap, options.max_iterations,
                                 warm.fixed_el if warm is not None else None,
                                 mu0=1e-6 if warm is not None else 1e-3)
        if best is None or f.cost < best.cost * (1 - 1e-9):
            best = f

    for g0, u0 in starts:
        run(g0, u0)
    if warm is None and (user is None or options.multi_start):
        # closed-form starts; more elevation guesses only when the fit is poor (a wrong basin)
        run(_closed_form_start(pb, 0.0, half_ap, options.fix_scale, onset0), None)
        dof = max(2 * pb.n - options.n_parameters, 1)
        assert best is not None  # the run() just above kept its fit
        # a wrong basin misfits by centimetres (s0 >> 1); one gross error alone does not trigger this
        if options.multi_start and best.cost > 25.0 * (dof + pb.m):
            h = half_ap if half_ap is not None else math.radians(10.0)
            for d0 in (0.5 * h, -0.5 * h):
                run(_closed_form_start(pb, d0, half_ap, options.fix_scale, onset0), None)
    assert best is not None
    best.g = _normalise_angles(best.g)
    return best


# ---------------------------------------------------------------------------
# statistics
# ---------------------------------------------------------------------------
@dataclass
class _Stats:
    q_gg: np.ndarray  # cofactor (n_global, n_global), internal units
    cost: float
    dof: int
    v_r: np.ndarray
    v_a: np.ndarray
    v_xyz: np.ndarray
    w: np.ndarray  # (n, 5)
    redundancy: np.ndarray  # (n, 5)
    el_std: np.ndarray  # cofactor sqrt of each elevation (radians, unscaled)
    el_corr: np.ndarray  # (n, 3) correlation of omega, phi, kappa with each elevation
    v_on: np.ndarray  # (m,) plate-onset residuals (m)
    w_on: np.ndarray  # (m,)
    redundancy_on: np.ndarray  # (m,)


def _statistics(pb: _Problem, fit: _Fit, options: CalibrationOptions) -> _Stats:
    free_g = _free_globals(pb, options)
    e = pb.misclosure(fit.g, fit.u)
    # The aperture is an inequality: an elevation held at the edge is still an unknown for the
    # covariance (treating it as known would make the rotation stds falsely small).
    no_fixed = np.zeros(pb.n, bool)
    nm = _normals(pb, fit.g, fit.u, e, free_g, no_fixed)
    inv_ll = np.linalg.inv(nm.n_ll)
    k = np.einsum("nij,njk->nik", nm.n_gl, inv_ll)
    s = nm.n_gg - np.einsum("nij,nkj->ik", k, nm.n_gl)
    q_gg = np.linalg.inv(s)
    q_gg[~free_g, :] = 0.0
    q_gg[:, ~free_g] = 0.0
    q_gl = -np.einsum("ij,njk->nik", q_gg, k)  # (n, n_global, 3)
    kt = np.swapaxes(k, 1, 2)  # (n, 3, n_global)
    q_ll = inv_ll + kt @ q_gg @ k  # (n, 3, 3)
    n = pb.n
    # full 5 x (n_global + 3) Jacobian rows of each observation: [A | B]; J Q J' = C Q_gg C' + B N_ll^-1 B'
    # with C = A - B N_ll^-1 N_lg (the parameters' influence after the local unknowns adapt)
    a5 = np.zeros((n, 5, pb.n_global))
    a5[:, 2:, :] = nm.a
    b5 = np.zeros((n, 5, 3))
    b5[:, 0, 0] = 1.0
    b5[:, 1, 1] = 1.0
    b5[:, 2:, :] = nm.b
    c5 = a5 - b5 @ kt
    q_hat = c5 @ q_gg @ np.swapaxes(c5, 1, 2) + b5 @ inv_ll @ np.swapaxes(b5, 1, 2)
    q_l = np.zeros((n, 5, 5))
    q_l[:, 0, 0] = pb.s_r ** 2
    q_l[:, 1, 1] = pb.s_a ** 2
    q_l[:, 2:, 2:] = pb.cov_xyz
    p = np.zeros((n, 5, 5))
    p[:, 0, 0] = pb.p_r
    p[:, 1, 1] = pb.p_a
    p[:, 2:, 2:] = pb.w_xyz
    q_vv = q_l - q_hat
    redundancy = np.einsum("nii->ni", q_vv @ p)
    er, ea, e3, eo = e
    v = np.concatenate([-er[:, None], -ea[:, None], -e3], axis=1)  # v = adjusted - observed
    pv = np.einsum("nij,nj->ni", p, v)
    denom = np.einsum("nii->ni", p @ q_vv @ p)
    ok = denom > 1e-10 * np.einsum("nii->ni", p)
    w = np.where(ok, pv / np.sqrt(np.where(ok, denom, 1.0)), 0.0)
    # plate-onset rows have no local unknowns: Q_vv = Q_l - A Q_gg A'
    if pb.m:
        qv_on = pb.on_s ** 2 - np.einsum("mi,ij,mj->m", nm.a_on, q_gg, nm.a_on)
        red_on = qv_on * pb.p_on
        v_on = -eo
        ok_on = qv_on > 1e-10 * pb.on_s ** 2
        w_on = np.where(ok_on, v_on / np.sqrt(np.where(ok_on, qv_on, 1.0)), 0.0)
    else:
        v_on = w_on = red_on = np.zeros(0)
    n_free = int(free_g.sum())
    dof = 5 * n - (n_free + 3 * n) + pb.m
    el_var = q_ll[:, 2, 2]
    el_std = np.sqrt(np.maximum(el_var, 0.0))
    rot_std = np.sqrt(np.maximum(np.diag(q_gg)[3:6], 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        el_corr = q_gl[:, 3:6, 2] / (rot_std[None, :] * el_std[:, None])
    el_corr = np.nan_to_num(el_corr)
    return _Stats(q_gg, pb.cost(e), dof, v[:, 0], v[:, 1], v[:, 2:], w, redundancy, el_std, el_corr,
                  v_on, w_on, red_on)


def _group_sums(pb: _Problem, st: _Stats) -> dict[str, tuple[float, float, int]]:
    """v'Pv, redundancy and count of each variance group at the current weights."""
    vpv_xyz = float(np.einsum("ni,nij,nj->", st.v_xyz, pb.w_xyz, st.v_xyz))
    out = {"range": (float(np.sum(pb.p_r * st.v_r ** 2)), float(np.sum(st.redundancy[:, 0])), pb.n),
           "azimuth": (float(np.sum(pb.p_a * st.v_a ** 2)), float(np.sum(st.redundancy[:, 1])), pb.n),
           "target": (vpv_xyz, float(np.sum(st.redundancy[:, 2:])), pb.n)}
    if pb.m:
        out["plate"] = (float(np.sum(pb.p_on * st.v_on ** 2)), float(np.sum(st.redundancy_on)), pb.m)
    return out


def row_information(parameters: Sequence[float] | np.ndarray, xyz_camera: np.ndarray, cov_xyz_m2: np.ndarray,
                    sigma_range_m: np.ndarray | float, sigma_azimuth_deg: np.ndarray | float) -> np.ndarray:
    """Each row's block (n, 7, 7) of the parameters' normal matrix after its own unknowns are eliminated.

    Reported units (m, deg, scale), a-priori weights, the noise-free design: range, azimuth
    and elevation of each row follow from ``parameters`` (the model's Jacobian, as in the solve).
    What a planned station adds to the information of a calibration.
    """
    g = _full_vector(np.asarray(parameters, float).reshape(7) / _TO_REPORTED, 0.0)
    xyz = np.asarray(xyz_camera, float).reshape(-1, 3)
    n = len(xyz)
    r = opk_to_matrix(g[3], g[4], g[5])
    rho, al, de = sonar_to_polar((xyz - g[:3]) @ r / g[6])  # the sonar point the estimate predicts
    pb = _Problem({"range_m": rho, "azimuth_rad": al, "xyz_m": xyz,
                   "sigma_range_m": np.broadcast_to(np.asarray(sigma_range_m, float), (n,)).copy(),
                   "sigma_azimuth_rad": np.radians(np.broadcast_to(np.asarray(sigma_azimuth_deg, float), (n,))),
                   "cov_xyz_m2": np.broadcast_to(np.asarray(cov_xyz_m2, float), (n, 3, 3)).copy()})
    a, b = pb.jacobians(g, np.stack([rho, al, de], axis=1))
    a = a[:, :, :7]
    wa, wb = pb.w_xyz @ a, pb.w_xyz @ b
    n_gg = np.swapaxes(a, 1, 2) @ wa
    n_gl = np.swapaxes(a, 1, 2) @ wb
    n_ll = np.swapaxes(b, 1, 2) @ wb
    n_ll[:, 0, 0] += pb.p_r  # the range and azimuth are observed directly
    n_ll[:, 1, 1] += pb.p_a
    reduced = n_gg - n_gl @ np.linalg.solve(n_ll, np.swapaxes(n_gl, 1, 2))
    return reduced / np.outer(_TO_REPORTED, _TO_REPORTED)[None]  # internal -> reported units


def predicted_covariance(observations: ObservationSet, options: CalibrationOptions,
                         parameters: Sequence[float]) -> np.ndarray:
    """The 7 parameters' covariance (reported units, a-priori weights, factor 1) of a design.

    Each row's elevation comes from ``parameters`` (7 values in PARAMETER_NAMES order, degrees), so
    only the geometry of the rows matters: what a planned station would add. Plate-onset rows and the
    clock offset take part as in :func:`solve`.
    """
    arrays = observations.arrays(options.sigma_range_m, options.sigma_azimuth_deg, options.sigma_xyz_m)
    if options.use_plate_onsets and observations.plate_onsets:
        arrays.update(_onset_arrays(observations, options.sigma_onset_m, options.onset_elevation_per_view))
    pb = _Problem(arrays)
    g = _full_vector(np.asarray(parameters, dtype=float).reshape(7) / _TO_REPORTED,
                     -math.radians(options.vertical_aperture_deg) / 2, pb.n_global)
    u = np.stack([pb.rho, pb.alpha, _elevations_from(pb, g)], axis=1)
    st = _statistics(pb, _Fit(g, u, np.zeros(pb.n, bool), 0.0, 0, True), options)
    return st.q_gg[:7, :7] * np.outer(_TO_REPORTED, _TO_REPORTED)

# ---------------------------------------------------------------------------
# the solver
# ---------------------------------------------------------------------------
def solve(observations: ObservationSet, options: CalibrationOptions | None = None) -> CalibrationResult:
    """Adjust the 7 parameters (6 with fix_scale) with all statistics and w-test data snooping.

    Raises ObservationError when the set cannot be adjusted (too few targets or degrees of freedom).
    """
    options = options or CalibrationOptions()
    n_par = options.n_parameters
    observations.validate(n_parameters=n_par)
    arrays = observations.arrays(options.sigma_range_m, options.sigma_azimuth_deg, options.sigma_xyz_m)
    with_onsets = bool(options.use_plate_onsets and observations.plate_onsets)
    if with_onsets:
        arrays.update(_onset_arrays(observations, options.sigma_onset_m, options.onset_elevation_per_view))
    full = _Problem(arrays)
    n_all = full.n
    rows = observations.observations
    targets = np.array([str(o.target) for o in rows])
    keep = np.ones(n_all, bool)
    max_rej = options.max_rejections if options.max_rejections is not None else max(1, int(0.2 * n_all))
    rejections: list[Rejection] = []
    rejected_w: dict[int, np.ndarray] = {}
    warnings: list[str] = []
    fit = _fit(full, options)
    total_iter = fit.iterations
    stats = _statistics(full, fit, options)
    keep_on = np.ones(full.m, bool)
    if full.m and options.reject_outliers:
        # plate onsets: many weak rows from one extraction; drop every failing one per round
        for _ in range(5):
            bad = np.abs(stats.w_on) > options.critical_w
            if not bad.any() or int((~bad).sum()) < max(3, full.m // 2):
                break
            idx_on = np.flatnonzero(keep_on)
            keep_on[idx_on[bad]] = False
            fit = _fit(full.subset(keep, keep_on), options,
                       warm=_Fit(fit.g, fit.u, fit.fixed_el, fit.cost, 0, False))
            total_iter += fit.iterations
            stats = _statistics(full.subset(keep, keep_on), fit, options)
    frames_all = np.array([str(o.frame) for o in rows])
    round_no = 0
    while options.reject_outliers:
        idx_used = np.flatnonzero(keep)
        score = np.max(np.abs(stats.w), axis=1)
        order = np.argsort(-score)
        if score[order[0]] <= options.critical_w:
            break
        if len(idx_used) > options.batch_threshold:
            # Large sets: the worst failing observation of every frame in one round. Residuals of
            # different frames are correlated only through the 7 parameters, which one rejection
            # among thousands moves by O(1/n); rows of one frame are still rejected one at a time.
            picked, seen_frames = [], set()
            for k in order:
                if score[k] <= options.critical_w:
                    break
                f = frames_all[idx_used[k]]
                if f not in seen_frames:
                    seen_frames.add(f)
                    picked.append(int(k))
        else:
            picked = [int(order[0])]
        round_no += 1
        stop = False
        removed = []
        for worst in picked:
            row = int(idx_used[worst])
            comp = int(np.argmax(np.abs(stats.w[worst])))
            o = rows[row]
            trial = keep.copy()
            trial[row] = False
            n_left = int(trial.sum())
            enough = (len(set(targets[trial])) >= MIN_TARGETS and 2 * n_left - n_par >= 1)
            if len(rejections) >= max_rej or not enough:
                why = ("the rejection limit of %d is reached" % max_rej if enough
                       else "too few observations would remain")
                warnings.append(f"frame {o.frame}, target {o.target} fails the w-test ({stats.w[worst, comp]:+.2f} "
                                f"on {COMPONENTS[comp]}) but was kept: {why}; check it by hand")
                stop = True
                break
            res = [stats.v_r[worst], math.degrees(stats.v_a[worst]), *stats.v_xyz[worst]][comp]
            rejections.append(Rejection(round_no, o.frame, o.target, COMPONENTS[comp],
                                        float(stats.w[worst, comp]), float(res), "deg" if comp == 1 else "m",
                                        tuple(float(x) for x in stats.w[worst])))
            rejected_w[row] = stats.w[worst].copy()
            keep = trial
            removed.append(worst)
        if not removed:
            break
        pb = full.subset(keep, keep_on)
        mask_in_used = np.ones(len(idx_used), bool)
        mask_in_used[removed] = False
        warm = _Fit(fit.g, fit.u[mask_in_used], fit.fixed_el[mask_in_used], fit.cost, 0, False)
        fit = _fit(pb, options, warm=warm)
        total_iter += fit.iterations
        stats = _statistics(pb, fit, options)
        if stop:
            break
    pb = full.subset(keep, keep_on)
    vce = _variance_components(pb, fit, options) if options.variance_components else None
    return _assemble(observations, options, full, pb, keep, keep_on, fit, stats, rejections, rejected_w, warnings,
                     total_iter, vce)


@dataclass
class _VceOutcome:
    components: list[VarianceComponent]
    used: bool
    note: str
    fit: _Fit
    stats: _Stats
    problem: _Problem


_GROUP_UNITS = {"range": "m", "azimuth": "deg", "target": "m", "plate": "m"}


def _group_prior(pb: _Problem, group: str) -> float:
    """The group's typical a-priori sigma in reported units (the median over its rows)."""
    if group == "range":
        return float(np.median(pb.s_r))
    if group == "azimuth":
        return float(np.degrees(np.median(pb.s_a)))
    if group == "target":
        return float(np.median(np.sqrt(np.trace(pb.cov_xyz, axis1=1, axis2=2) / 3.0)))
    return float(np.median(pb.on_s))


def _variance_components(pb: _Problem, fit: _Fit, options: CalibrationOptions,
                         max_rounds: int = 30) -> _VceOutcome:
    """Foerstner's iterative variance component estimation: each group's factor f_k is updated by
    v_k'P_k v_k / r_k (r_k its share of the redundancy) and the adjustment re-run until every ratio is 1.

    The session is called consistent, and the VCE weights then give the estimate and its
    covariance, when it converges and every group has at least ``vce_min_redundancy``; otherwise the
    a-priori weights stay and the components are only reported.
    """
    factors = {g: 1.0 for g in VARIANCE_GROUPS if g != "plate" or pb.m}
    cur_pb, cur_fit = pb, fit
    st = _statistics(cur_pb, cur_fit, options)
    sums = _group_sums(cur_pb, st)
    estimable = {g: sums[g][1] >= options.vce_min_redundancy for g in factors}
    converged = False
    for _ in range(max_rounds):
        ratios = {g: (sums[g][0] / sums[g][1] if estimable[g] and sums[g][1] > 0 else 1.0) for g in factors}
        # converged when every ratio is within a tenth of the group's own relative std, sqrt(2 / r_k)
        # (and 1 % at least): weakly separable groups drift on slowly towards a fixed point
        if all(abs(r - 1.0) < max(0.01, 0.1 * math.sqrt(2.0 / max(sums[g][1], 1e-9)))
               for g, r in ratios.items()):
            converged = True
            break
        for g, r in ratios.items():
            factors[g] = float(np.clip(factors[g] * max(r, 1e-6), 1e-6, 1e6))
        cur_pb = pb.reweighted(factors)
        cur_fit = _fit(cur_pb, options, warm=cur_fit)
        st = _statistics(cur_pb, cur_fit, options)
        sums = _group_sums(cur_pb, st)
        if any(estimable[g] and sums[g][1] < options.vce_min_redundancy for g in factors):
            # a group losing its redundancy is being absorbed by the others: not separable here
            collapsed = [g for g in factors if estimable[g] and sums[g][1] < options.vce_min_redundancy]
            separable = False
            break
    else:
        collapsed, separable = [], True
    if converged:
        collapsed, separable = [], True
    comps = []
    for g, f in factors.items():
        prior = _group_prior(pb, g)
        red = sums[g][1]
        est = prior * math.sqrt(f)
        comps.append(VarianceComponent(g, _GROUP_UNITS[g], prior, est,
                                       est / math.sqrt(2 * red) if red > 0 else float("nan"), f, red, sums[g][2],
                                       bool(estimable[g])))
    bounded = any(f in (1e-6, 1e6) for f in factors.values())
    # groups without enough redundancy keep their a-priori sigma (factor 1); the others are estimated
    used = converged and separable and not bounded and any(estimable.values())
    kept = [g for g, e in estimable.items() if not e]
    if used:
        note = ("estimate and covariance from the variance components (converged"
                + (f"; {', '.join(kept)} kept at the a-priori sigma: too little redundancy)" if kept else ")"))
    elif not separable:
        note = ("variance components not separable in this design (the redundancy of " + ", ".join(collapsed)
                + " vanished while iterating): the a-priori sigmas were kept")
    elif not converged:
        note = "variance components did not converge: the a-priori sigmas were kept"
    elif not any(estimable.values()):
        note = "variance components reported only: too little redundancy in every group"
    else:
        note = "variance components at their bounds: the a-priori sigmas were kept"
    return _VceOutcome(comps, used, note, cur_fit, st, cur_pb)


MAX_ONSET_CORRELATION = 0.9
# The part of the views' apparent plate tilt that all views share, as a variance relative to the
# scatter between them. Why: every view's onsets run across the same plate (the beam edge crosses it
# from end to end), so the texture that tilts one view's onsets tilts the others' too; that shared
# tilt is absorbed by the rotation itself and leaves no trace in the residuals, so it cannot be
# estimated within one calibration. It is taken as large as the scatter that can be seen. Rendered
# Monte Carlo, a new plate texture per trial, 200 trials (bench_calibration.py --plate-only
# --rendered --edge-per-view): phi inside 3 sigma 97.0 % -> 98.5 % (error / std spread 1.24 -> 1.07)
# against the share weighted by the scatter estimate's reliability; 91.7 % without it (60 trials).
SHARED_TILT_SHARE = 1.0


def _correlated_onset_cofactor(pb: _Problem, fit: _Fit, st: _Stats, frames: list[str],
                               free_g: np.ndarray) -> tuple[np.ndarray, float, float, float]:
    """The parameters' cofactor matrix when the onsets of a view err together; that correlation at one
    beam's lag; the views' apparent plate tilt scatter (radians); and the share of it taken as common.

    Why: an onset's error comes mostly from the plate's texture under the beam edge. Neighbouring
    beams share it (bench_plate_onset.py: 0.6 at 8 beams, 0.4 at 16), and a patch as wide as the
    fan (one side of it over a brighter part of the plate) tilts the whole view's onsets as a
    rotation would; so the rows of one view are not independent and the plain cofactor matrix is
    too small (rendered Monte Carlo: omega and phi errors 1.1-2 x their stds). The estimate keeps
    its diagonal weights; its covariance is the sandwich Q A' P S P A Q with S the onset rows'
    covariance, C + s_t^2 (G + c J J'):
    - C, within a view in bearing order, the pooled autocorrelation of the standardised residuals at
      each lag, up to the first lag where it is no longer positive (slightly low: the fit absorbs
      part of it);
    - G = J_v J_v', J_v the view's rows' derivatives by the three rotation angles: each view's plane
      appears tilted by its own random small rotation of variance s_t^2 (its mean over the views is
      absorbed by the rotation itself, so the residuals show only the scatter about it). s_t^2 is
      the moment estimate from the residuals' projection on each view's J_v, with their exact
      expectation E[v v'] = (I - H) S (I - H) + H - H^2 (H = A Q A', whitened), clipped at 0;
    - c J J', J all views' rows by the three angles: a tilt that every view shares, of variance
      c s_t^2 (c = SHARED_TILT_SHARE), which the residuals cannot show.
    """
    z = st.v_on / pb.on_s
    m = z.size
    order_by_view: list[np.ndarray] = []
    for f in sorted(set(frames)):
        idx = np.flatnonzero(np.array(frames) == f)
        order_by_view.append(idx[np.argsort(pb.on_theta[idx])])
    a_on = pb.onset_model(fit.g)[1] / pb.on_s[:, None]  # whitened rows
    a_on[:, ~free_g] = 0.0
    g_rows = np.zeros((m, m))
    project = np.zeros((m, m))  # onto each view's tilt patterns
    for o in order_by_view:
        j = a_on[o][:, 3:6]
        g_rows[np.ix_(o, o)] = j @ j.T
        u, sv, _ = np.linalg.svd(j, full_matrices=False)
        basis = u[:, sv > 1e-6 * sv.max()] if sv.size and sv.max() > 0 else u[:, :0]
        project[np.ix_(o, o)] = basis @ basis.T
    # the neighbours' correlation from what the views' tilts leave: a fan-wide tilt would otherwise
    # pass for a long correlation and hide itself from its own estimate
    short = z - project @ z
    longest = max((o.size for o in order_by_view), default=0)
    den = sum(float(short[o] @ short[o]) for o in order_by_view)
    corr = np.zeros(max(longest, 1))
    corr[0] = 1.0
    for lag in range(1, longest):
        num = sum(float(short[o[:-lag]] @ short[o[lag:]]) for o in order_by_view if o.size > lag)
        r = num / den if den > 0 else 0.0
        if r <= 0.0:  # the correlation has died out: the rest is noise of the estimate
            break
        corr[lag] = min(r, MAX_ONSET_CORRELATION)
    rho = float(corr[1]) if longest > 1 else 0.0
    c_rows = np.zeros((m, m))
    for o in order_by_view:
        k = np.arange(o.size)
        c = corr[np.abs(k[:, None] - k[None, :])]
        w, vecs = np.linalg.eigh(c)  # an estimated correlation need not be positive definite
        c_rows[np.ix_(o, o)] = (vecs * np.maximum(w, 0.0)) @ vecs.T
    hat = a_on @ st.q_gg @ a_on.T
    resid = np.eye(m) - hat
    expected_noise = float(np.trace(project @ (resid @ c_rows @ resid + hat - hat @ hat)))
    gain = float(np.trace(project @ resid @ g_rows @ resid))
    tilt_var = max((float(z @ project @ z) - expected_noise) / gain, 0.0) if gain > 0 else 0.0
    # the views' shared tilt (see SHARED_TILT_SHARE): one rotation pattern over every view's rows
    share = SHARED_TILT_SHARE if tilt_var > 0 else 0.0
    j_all = a_on[:, 3:6]
    rows_cov = c_rows + tilt_var * (g_rows + share * (j_all @ j_all.T))
    if rho <= 0.0 and tilt_var == 0.0:
        return st.q_gg, 0.0, 0.0, 0.0
    extra = a_on.T @ (rows_cov - np.eye(m)) @ a_on
    return st.q_gg + st.q_gg @ extra @ st.q_gg, rho, math.sqrt(tilt_var), share


def _assemble(observations: ObservationSet, options: CalibrationOptions, full: _Problem, pb: _Problem,
              keep: np.ndarray, keep_on: np.ndarray, fit: _Fit, st: _Stats, rejections: list[Rejection],
              rejected_w: dict[int, np.ndarray], warnings: list[str], iterations: int,
              vce: _VceOutcome | None = None) -> CalibrationResult:
    # the global test always speaks of the a-priori sigmas
    s02 = st.cost / st.dof if st.dof > 0 else float("nan")
    lo = float(_stats.chi2.ppf(options.chi2_alpha / 2, st.dof))
    hi = float(_stats.chi2.ppf(1 - options.chi2_alpha / 2, st.dof))
    passed = bool(lo <= st.cost <= hi)
    chi2_apriori = st.cost
    if vce is not None and vce.used:
        fit, st, pb = vce.fit, vce.stats, vce.problem
        s02_final = st.cost / st.dof if st.dof > 0 else float("nan")
    else:
        s02_final = s02
    factor = max(s02_final, 1.0) if options.covariance_factor == "conservative" else s02_final
    to_reported = _to_reported_all(pb.n_global)
    q_gg, rho_on, tilt_on, share_on = st.q_gg, 0.0, 0.0, 0.0
    if pb.m:
        on_frames = [str(observations.plate_onsets[i].frame) for i in np.flatnonzero(keep_on)]
        q_gg, rho_on, tilt_on, share_on = _correlated_onset_cofactor(pb, fit, st, on_frames,
                                                                     _free_globals(pb, options))
    cov_all = factor * q_gg * np.outer(to_reported, to_reported)
    cov = cov_all[:7, :7]
    stds = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        corr = cov / np.outer(stds, stds)
    corr = np.nan_to_num(corr)
    np.fill_diagonal(corr, 1.0)
    params = fit.g[:7] * _TO_REPORTED
    free_g = _free_globals(pb, options)
    clock = float(fit.g[CLOCK_IDX]) if free_g[CLOCK_IDX] else None
    clock_std = float(math.sqrt(max(cov_all[CLOCK_IDX, CLOCK_IDX], 0.0))) if free_g[CLOCK_IDX] else None
    moving = int(np.sum(np.any(np.abs(pb.vel) > 0, axis=1)))
    plate = None
    if full.m:
        on_idx = np.flatnonzero(keep_on)
        cols = ONSET_IDX + np.flatnonzero(free_g[ONSET_IDX:])
        mean_w = np.zeros(pb.n_global)
        mean_w[cols] = 1.0 / max(cols.size, 1)
        names = list(pb.arrays.get("on_view_frames", ["all"]))
        plate = PlateOnsetSummary(
            used=int(keep_on.sum()), rejected=int((~keep_on).sum()),
            frames=len({observations.plate_onsets[i].frame for i in on_idx}),
            onset_elevation_deg=float(math.degrees(np.mean(fit.g[cols]))) if cols.size else float("nan"),
            onset_elevation_std_deg=float(math.sqrt(max(float(mean_w @ cov_all @ mean_w), 0.0))),
            per_view_elevation_deg={str(names[c - ONSET_IDX]): float(math.degrees(fit.g[c])) for c in cols},
            rms_residual_m=float(np.sqrt(np.mean(st.v_on ** 2))) if st.v_on.size else float("nan"),
            residuals_m=st.v_on.copy(),
            bearings_deg=np.array([observations.plate_onsets[i].bearing_deg for i in on_idx]),
            frame_ids=[observations.plate_onsets[i].frame for i in on_idx],
            residual_correlation=rho_on, view_tilt_deg=math.degrees(tilt_on),
            shared_tilt_deg=math.degrees(tilt_on) * math.sqrt(share_on),
            std_inflation=float(np.sqrt(np.max(np.diag(q_gg)[3:5] / np.maximum(np.diag(st.q_gg)[3:5], 1e-30)))))
    half_ap_deg = options.vertical_aperture_deg / 2
    # rejected rows: their elevation and residuals against the final transform
    el_all = np.degrees(_elevations_from(full, fit.g))
    r = opk_to_matrix(fit.g[3], fit.g[4], fit.g[5])
    p_s = (full.xyz - fit.g[CLOCK_IDX] * full.vel - fit.g[:3]) @ r / fit.g[6]
    rho_hat, az_hat, _ = sonar_to_polar(p_s)
    used_pos = {int(i): k for k, i in enumerate(np.flatnonzero(keep))}
    round_by_key = {(rj.frame, rj.target): rj.round for rj in rejections}
    round_of = {i: round_by_key[o.key] for i, o in enumerate(observations.observations) if o.key in round_by_key}
    results: list[ObservationResult] = []
    for i, o in enumerate(observations.observations):
        if i in used_pos:
            k = used_pos[i]
            el = math.degrees(fit.u[k, 2])
            results.append(ObservationResult(
                o.frame, o.target, o.range_m, o.azimuth_deg, np.asarray(o.xyz_m, float), el,
                math.degrees(st.el_std[k] * math.sqrt(max(factor, 0.0))), float(st.v_r[k]),
                math.degrees(st.v_a[k]), st.v_xyz[k].copy(), st.w[k].copy(), st.redundancy[k].copy(),
                bool(abs(el) <= half_ap_deg + 1e-9), bool(fit.fixed_el[k])))
        else:
            el = float(el_all[i])
            results.append(ObservationResult(
                o.frame, o.target, o.range_m, o.azimuth_deg, np.asarray(o.xyz_m, float), el, float("nan"),
                float(rho_hat[i] - o.range_m), math.degrees(float(_wrap(az_hat[i] - math.radians(o.azimuth_deg)))),
                np.full(3, np.nan), rejected_w[i], np.zeros(5), bool(abs(el) <= half_ap_deg + 1e-9), False,
                rejected=True, rejection_round=round_of.get(i)))
    el_corr_max = {name: float(np.max(np.abs(st.el_corr[:, j]))) if st.el_corr.size else 0.0
                   for j, name in enumerate(("omega", "phi", "kappa"))}
    result = CalibrationResult(
        parameters=params, stds=stds, covariance=cov, correlation=corr, variance_factor=s02, dof=st.dof,
        chi2=chi2_apriori, chi2_bounds=(lo, hi), chi2_test_passed=passed, covariance_factor=float(factor),
        observations=results,
        rejections=rejections, warnings=[], convention=observations.convention, options=options,
        iterations=iterations, converged=fit.converged, elevation_correlation=el_corr_max,
        observation_set=observations, notes=list(observations.notes),
        clock_offset_s=clock, clock_offset_std_s=clock_std, moving_observations=moving if clock is not None else 0,
        plate=plate, variance_components=vce.components if vce is not None else [],
        variance_components_used=bool(vce is not None and vce.used),
        variance_components_note=vce.note if vce is not None else "")
    if options.estimate_clock_offset and clock is None:
        result.notes.append("clock offset not estimated: no observation has a velocity (no moving frames)")
    result.warnings = geometry_warnings(result, pb) + warnings
    return result


# ---------------------------------------------------------------------------
# weak geometry
# ---------------------------------------------------------------------------
_VIEW_HINT = {
    "tilt": "views with the vehicle pitched up or down (tilt)",
    "height": "views from other heights above the targets",
    "azimuth": "views with the targets spread across the fan (azimuth spread)",
    "range": "views at other ranges (nearer and farther)",
}


def _hint(*kinds: str) -> str:
    return "add " + " and ".join(_VIEW_HINT[k] for k in kinds)


def _pair_hint(a: str, b: str) -> str:
    pair = {a, b}
    if "scale" in pair:
        return _hint("range")
    if pair & {"omega_deg"} or pair == {"ty_m", "tz_m"}:
        return _hint("tilt", "height")
    if pair & {"phi_deg"}:
        return _hint("azimuth", "tilt")
    if pair & {"kappa_deg", "tx_m"}:
        return _hint("azimuth")
    return _hint("tilt", "height", "azimuth", "range")


def geometry_warnings(result: CalibrationResult, pb: _Problem | None = None) -> list[str]:
    """Plain-language warnings, each naming the kind of extra view that would help."""
    out: list[str] = []
    opt = result.options
    if not result.converged:
        out.append("the adjustment did not converge within the iteration limit: the estimates are not reliable")
    if not result.chi2_test_passed:
        lo, hi = result.chi2_bounds
        side = "too optimistic (or the model does not fit: marks, target ids, camera-frame convention)" \
            if result.chi2 > hi else "too pessimistic"
        out.append(f"the variance factor test failed: s0^2 = {result.variance_factor:.3g} "
                   f"(chi-square {result.chi2:.1f} outside [{lo:.1f}, {hi:.1f}] for {result.dof} degrees of "
                   f"freedom): the a-priori sigmas (range {opt.sigma_range_m * 1000:g} mm, azimuth "
                   f"{opt.sigma_azimuth_deg:g} deg, target {opt.sigma_xyz_m * 1000:g} mm) look {side}")
    hints = {"omega": ("tilt", "height"), "phi": ("azimuth", "tilt"), "kappa": ("azimuth",)}
    for name, c in result.elevation_correlation.items():
        if c > opt.correlation_warning:
            out.append(f"{name} is strongly correlated with the unknown elevations (max |r| = {c:.2f}): "
                       f"{_hint(*hints[name])}, so that the targets lie at different elevations in the fan")
    names = PARAMETER_NAMES
    free = [k for k in range(7) if result.stds[k] > 0]
    for i_, a in enumerate(free):
        for b in free[i_ + 1:]:
            c = result.correlation[a, b]
            if abs(c) > opt.correlation_warning:
                out.append(f"{names[a]} and {names[b]} are strongly correlated (r = {c:+.2f}): "
                           f"{_pair_hint(names[a], names[b])}")
    for k in ROTATION_IDX:
        if result.stds[k] > 0.5:
            out.append(f"{names[k]} is weakly determined (std {result.stds[k]:.2f} deg > 0.5 deg): "
                       f"{_hint('tilt', 'height') if k != 5 else _hint('azimuth')}")
    for k in range(3):
        if result.stds[k] > 0.02:
            out.append(f"{names[k]} is weakly determined (std {result.stds[k] * 100:.1f} cm > 2 cm): "
                       f"{_hint('range', 'azimuth')}")
    used = [o for o in result.observations if not o.rejected]
    if used:
        el = np.array([o.elevation_deg for o in used])
        az = np.array([o.azimuth_deg for o in used])
        rg = np.array([o.range_m for o in used])
        if np.std(el) < 0.15 * opt.vertical_aperture_deg:
            out.append(f"the targets lie close to one elevation (std {np.std(el):.1f} deg of a "
                       f"{opt.vertical_aperture_deg:g} deg aperture): {_hint('tilt', 'height')}")
        if np.ptp(az) < 30.0:
            out.append(f"the azimuths span only {np.ptp(az):.0f} deg: {_hint('azimuth')}")
        if not opt.fix_scale and np.ptp(rg) < 0.25 * np.median(rg):
            out.append(f"the ranges span only {np.ptp(rg):.2f} m around {np.median(rg):.2f} m: "
                       f"{_hint('range')} (or fix the scale with --fix-scale if the sound speed is right)")
        n_frames = len({o.frame for o in used})
        if n_frames < 3:
            out.append(f"only {n_frames} sonar view(s) are used: {_hint('tilt', 'height', 'azimuth')}")
        for o in used:
            if o.at_bound:
                out.append(f"frame {o.frame}, target {o.target}: the elevation is held at the aperture edge "
                           f"({o.elevation_deg:+.1f} deg of +-{opt.vertical_aperture_deg / 2:g}): check the mark, "
                           f"the target id and the vertical aperture")
    for o in result.observations:
        if o.rejected and not o.inside_aperture:
            out.append(f"rejected frame {o.frame}, target {o.target} would lie at elevation "
                       f"{o.elevation_deg:+.1f} deg, outside the +-{opt.vertical_aperture_deg / 2:g} deg aperture")
    return out
