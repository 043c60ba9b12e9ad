"""View planning for the opto-acoustic calibration: where should the vehicle stop next?

A candidate station is a camera pose over the plate (the plate/world frame W: x East,
y North, z up, plate top at z = 0): the left camera's position, its heading (the optical
axis' azimuth, clockwise from +y North towards +x East, the way a pilot reads a compass)
and its tilt (the optical axis below the horizontal), roll zero. The grid is one a pilot
can fly: a few heights above the plate, distances from the target group, bearings all
around it, headings towards the group with offsets (so that the group falls across the
fan, not only on its centre line) and tilts from level to 45 deg down.

Forward model: at the current estimate of ``sonar_to_camera`` a target is predicted
observed when it lies in the fan (range within the sonar range, azimuth within the
horizontal and elevation within the vertical aperture, with margins) and in the left
image (it must be surveyed in that frame). Each predicted observation is a row of the
adjustment at the noise-free design: range, azimuth and elevation from the estimate. A
station is feasible when it is predicted to see the whole surveyed group (see
:func:`candidate_stations`). Only target rows are predicted: the plate-echo rows a new
station would add, and what moving between stations tells about the clock offset, are not.

Information. Every row has its own nuisance unknowns (true range, azimuth and the
elevation), so after eliminating them (the adjustment's Schur complement) each row adds
a 7 x 7 block to the parameters' normal matrix. The marginal information of the 7
parameters of the current set (``adjustment.predicted_covariance``, which also carries
whatever else the set holds: plate-echo rows, the clock offset) therefore grows by the
sum of the new rows' blocks: ``C_new = (C_now^-1 + sum dN)^-1``, exact to first order.

Criterion. The weakest std is judged per parameter kind against the calibration's goals
(translation 1 cm, rotation 0.3 deg, scale 0.01: the issue's targets and the paper's
lambda std), i.e. on the normalised covariance ``G^-1 C G^-1`` with G = diag(goals).
``"minimax"`` (default) picks the station that minimises the largest normalised std: the
quantity the operator is shown and the done-when line measures (minimax-variance, the
diagonal relative of E-optimality). ``"E"`` minimises the largest eigenvalue of the
normalised covariance (the worst direction, combinations of parameters included; it
bounds the minimax value from above). ``"D"`` minimises log det C (overall volume; it
favours the parameters that are already good as much as the weak ones). Suggestions are
chosen greedily, one after the other, each assuming the previous ones are flown.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Sequence

import numpy as np
from scipy.special import ndtr

from oaworkstation.calibration.adjustment import (
    PARAMETER_NAMES,
    CalibrationOptions,
    CalibrationResult,
    row_information,
)
from oaworkstation.calibration.observations import Id, Observation, ObservationSet
from oaworkstation.geometry.camera import CameraIntrinsics, project
from oaworkstation.geometry.outlines import fan_footprint_sonar
from oaworkstation.geometry.rotations import opk_to_matrix
from oaworkstation.geometry.sonar import sonar_to_polar
from oaworkstation.geometry.transforms import Transform
from oaworkstation.specs import SonarMode

CRITERIA = ("minimax", "E", "D")
# what "good" means per parameter kind: the std each parameter is judged against
GOAL_STDS = np.array([0.01, 0.01, 0.01, 0.3, 0.3, 0.3, 0.01])  # m, m, m, deg, deg, deg, scale
UNITS = ("m", "m", "m", "deg", "deg", "deg", "")


class PlanningError(ValueError):
    """The planner cannot suggest a station; the message says why."""


# ---------------------------------------------------------------------------
# stations
# ---------------------------------------------------------------------------
def camera_rotations(heading_deg: np.ndarray, tilt_deg: np.ndarray) -> np.ndarray:
    """camera_to_world rotations (n, 3, 3) of OpenCV cameras (x right, y down, z forward), roll zero."""
    h = np.radians(np.asarray(heading_deg, float).reshape(-1))
    t = np.radians(np.asarray(tilt_deg, float).reshape(-1))
    z = np.stack([np.sin(h) * np.cos(t), np.cos(h) * np.cos(t), -np.sin(t)], axis=1)  # optical axis
    x = np.stack([np.cos(h), -np.sin(h), np.zeros_like(h)], axis=1)  # right, horizontal
    y = np.cross(z, x)  # down
    return np.stack([x, y, z], axis=2)


def station_pose(position_m: Sequence[float], heading_deg: float, tilt_deg: float) -> Transform:
    """camera_to_world of one station."""
    return Transform(camera_rotations(np.array([heading_deg]), np.array([tilt_deg]))[0],
                     np.asarray(position_m, float))


def heading_tilt_of(camera_to_world: Transform) -> tuple[float, float]:
    """The heading and tilt (deg) of a camera pose's optical axis (roll ignored)."""
    z = camera_to_world.rotation[:, 2]
    heading = math.degrees(math.atan2(z[0], z[1])) % 360.0
    tilt = math.degrees(math.asin(float(np.clip(-z[2], -1.0, 1.0))))
    return heading, tilt


@dataclass(frozen=True)
class StationGrid:
    """The stations a pilot can fly around the target group (the candidate set)."""

    heights_m: tuple[float, ...] = (0.3, 0.5, 0.7, 0.9)  # camera above the plate
    distances_m: tuple[float, ...] = (1.0, 1.25, 1.5, 1.75, 2.0)  # horizontal, camera to the group's centre
    n_bearings: int = 16  # directions around the group
    heading_offsets_deg: tuple[float, ...] = (-30.0, -15.0, 0.0, 15.0, 30.0)  # from "towards the group"
    tilts_deg: tuple[float, ...] = (0.0, 15.0, 30.0, 45.0)  # optical axis below the horizontal
    xy_min_m: tuple[float, float] | None = None  # where the camera may be (e.g. the tank walls minus a margin)
    xy_max_m: tuple[float, float] | None = None

    def stations(self, centre_xy: Sequence[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions (n, 3), headings (n,), tilts (n,) of the grid around a group centre."""
        c = np.asarray(centre_xy, float).reshape(2)
        bearings = np.arange(self.n_bearings) * 2 * math.pi / self.n_bearings
        hz, d, b, off, tl = np.meshgrid(np.asarray(self.heights_m, float), np.asarray(self.distances_m, float),
                                        bearings, np.asarray(self.heading_offsets_deg, float),
                                        np.asarray(self.tilts_deg, float), indexing="ij")
        hz, d, b, off, tl = (a.reshape(-1) for a in (hz, d, b, off, tl))
        # the camera stands at distance d from the centre on bearing b (from North, clockwise)
        xy = c[None, :] + d[:, None] * np.stack([np.sin(b), np.cos(b)], axis=1)
        toward = np.degrees(np.arctan2(c[0] - xy[:, 0], c[1] - xy[:, 1]))
        keep = np.ones(len(hz), bool)
        if self.xy_min_m is not None:
            keep &= np.all(xy >= np.asarray(self.xy_min_m, float), axis=1)
        if self.xy_max_m is not None:
            keep &= np.all(xy <= np.asarray(self.xy_max_m, float), axis=1)
        pos = np.c_[xy, hz]
        return pos[keep], ((toward + off) % 360.0)[keep], tl[keep]


# ---------------------------------------------------------------------------
# the forward model
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class SensorModel:
    """What the rig can see: the sonar fan at the current sonar_to_camera, the left camera's image."""

    sonar_to_camera: Transform  # OpenCV camera frame
    range_m: float
    horizontal_aperture_deg: float
    vertical_aperture_deg: float
    camera: CameraIntrinsics
    min_range_m: float = 0.3
    range_margin_m: float = 0.05  # a target at the very edge of the range is not marked reliably
    azimuth_margin_deg: float = 5.0  # the fan's outer beams are weak
    elevation_margin_deg: float = 1.0  # the vertical beam pattern falls off at its edges
    image_margin_px: float = 20.0
    min_depth_m: float = 0.2  # nearer than this the stereo survey does not hold
    water_surface_z_m: float | None = None  # sonar and camera must stay below it (W: z up)
    # the estimate's covariance (7 x 7, reported units, OpenCV): with it each predicted target also
    # gets the chance that it really falls inside the fan (a weak omega moves the elevations by
    # degrees: a target planned at the beam's edge may be missed); its information is weighted by it
    parameter_covariance: np.ndarray | None = None

    @classmethod
    def for_mode(cls, mode: SonarMode, range_m: float, sonar_to_camera: Transform, camera: CameraIntrinsics,
                 **kw: Any) -> "SensorModel":
        """The fan of an M750d mode (datasheet apertures) at the range the sonar is set to."""
        if not (math.isfinite(range_m) and range_m > 0):
            raise PlanningError(f"the sonar range must be a positive number, got {range_m!r}")
        vertical = kw.pop("vertical_aperture_deg", None) or mode.vertical_aperture_deg
        return cls(sonar_to_camera, float(range_m), mode.horizontal_aperture_deg, vertical,
                   camera, min_range_m=max(mode.min_range_m, 0.3), **kw)


@dataclass
class Prediction:
    """The forward model on n stations x m targets."""

    visible: np.ndarray  # (n, m) bool: in the fan and in the image
    xyz_camera: np.ndarray  # (n, m, 3) the targets in each station's camera frame (OpenCV)
    range_m: np.ndarray  # (n, m)
    azimuth_deg: np.ndarray
    elevation_deg: np.ndarray
    in_fan: np.ndarray  # (n, m)
    in_image: np.ndarray  # (n, m)
    probability: np.ndarray  # (n, m) chance of observing it given the estimate's uncertainty (= visible without)


def _polar(parameters: np.ndarray, xyz_camera: np.ndarray) -> np.ndarray:
    """(3, n): range (m), azimuth and elevation (deg) of camera-frame points under 7 parameters."""
    p = np.asarray(parameters, float)
    r = opk_to_matrix(p[3], p[4], p[5], degrees=True)
    rng, az, el = sonar_to_polar((xyz_camera - p[:3]) @ r / p[6])
    return np.stack([rng, np.degrees(az), np.degrees(el)])


def predict(model: SensorModel, camera_to_world: np.ndarray, targets_world: np.ndarray) -> Prediction:
    """Which targets each station would observe, and where: ``camera_to_world`` (n, 4, 4), targets (m, 3)."""
    c2w = np.asarray(camera_to_world, float).reshape(-1, 4, 4)
    tw = np.asarray(targets_world, float).reshape(-1, 3)
    r, t = c2w[:, :3, :3], c2w[:, :3, 3]
    # world -> camera: R^T (X - t), per station
    xyz_c = np.einsum("nji,nmj->nmi", r, tw[None, :, :] - t[:, None, :])
    s2c = model.sonar_to_camera
    shape = xyz_c.shape[:2]
    params = np.array([*s2c.translation, *s2c.opk(degrees=True), s2c.scale])
    polar = _polar(params, xyz_c.reshape(-1, 3))  # (3, n m): range m, azimuth deg, elevation deg
    rng, az, el = (v.reshape(shape) for v in polar)
    limits = ((model.min_range_m, model.range_m - model.range_margin_m),
              (-(model.horizontal_aperture_deg / 2 - model.azimuth_margin_deg),
               model.horizontal_aperture_deg / 2 - model.azimuth_margin_deg),
              (-(model.vertical_aperture_deg / 2 - model.elevation_margin_deg),
               model.vertical_aperture_deg / 2 - model.elevation_margin_deg))
    in_fan = np.ones(shape, bool)
    for v, (lo, hi) in zip((rng, az, el), limits):
        in_fan &= (v >= lo) & (v <= hi)
    probability = in_fan.astype(float)
    if model.parameter_covariance is not None:
        # first-order std of range, azimuth and elevation from the estimate's covariance; the chance
        # that each stays inside its limits (independent Gaussians: a pragmatic approximation)
        jac = np.empty((7, *polar.shape))
        for k, step in enumerate((1e-4, 1e-4, 1e-4, 1e-3, 1e-3, 1e-3, 1e-5)):
            dp = np.zeros(7)
            dp[k] = step
            diff = _polar(params + dp, xyz_c.reshape(-1, 3)) - polar
            diff[1:] = (diff[1:] + 180.0) % 360.0 - 180.0
            jac[k] = diff / step
        cov = np.asarray(model.parameter_covariance, float)
        std = np.sqrt(np.maximum(np.einsum("kpn,kl,lpn->pn", jac, cov, jac), 0.0)).reshape(3, *shape)
        probability = np.ones(shape)
        for v, sd, (lo, hi) in zip((rng, az, el), std, limits):
            sd = np.maximum(sd, 1e-9)
            probability *= np.clip(ndtr((hi - v) / sd) - ndtr((lo - v) / sd), 0.0, 1.0)
    cam = model.camera
    z = xyz_c[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        # far off-axis points fold back through the distortion polynomial: gate the normalised coordinates
        near_axis = (np.abs(xyz_c[..., 0] / z) < 2.0) & (np.abs(xyz_c[..., 1] / z) < 2.0)
    px = project(xyz_c.reshape(-1, 3), cam).reshape(*shape, 2)
    m = model.image_margin_px
    with np.errstate(invalid="ignore"):
        in_image = ((z > model.min_depth_m) & near_axis & np.all(np.isfinite(px), axis=2)
                    & (px[..., 0] >= m) & (px[..., 0] <= cam.width - m)
                    & (px[..., 1] >= m) & (px[..., 1] <= cam.height - m))
    visible = in_fan & in_image
    if model.water_surface_z_m is not None:
        sonar_z = (c2w @ s2c.matrix)[:, 2, 3]
        below = (t[:, 2] < model.water_surface_z_m - 0.1) & (sonar_z < model.water_surface_z_m - 0.1)
        visible &= below[:, None]
        in_image = in_image & below[:, None]
    return Prediction(visible, xyz_c, rng, az, el, in_fan, in_image, probability * in_image)


# ---------------------------------------------------------------------------
# information of predicted rows
# ---------------------------------------------------------------------------
def parameters_opencv(result: CalibrationResult) -> np.ndarray:
    """The result's 7 parameters (m, deg, scale) in the OpenCV camera frame (the planner's frame)."""
    s2c = result.sonar_to_camera_opencv()
    return np.array([*s2c.translation, *s2c.opk(degrees=True), s2c.scale])


def transform_of(parameters: Sequence[float] | np.ndarray) -> Transform:
    """sonar_to_camera of 7 reported parameters (m, deg, scale)."""
    p = np.asarray(parameters, float)
    return Transform(opk_to_matrix(p[3], p[4], p[5], degrees=True), p[:3], p[6])


# ---------------------------------------------------------------------------
# the criterion
# ---------------------------------------------------------------------------
def criterion_values(covariances: np.ndarray, free: np.ndarray, criterion: str) -> np.ndarray:
    """The design criterion (smaller is better) of covariances (n, 7, 7) over the free parameters."""
    if criterion not in CRITERIA:
        raise PlanningError(f"criterion {criterion!r} is not one of {', '.join(CRITERIA)}")
    c = np.asarray(covariances, float)[:, free][:, :, free]
    g = GOAL_STDS[free]
    cn = c / np.outer(g, g)[None]
    if criterion == "minimax":
        return np.sqrt(np.max(np.einsum("nii->ni", cn), axis=1))
    if criterion == "E":
        return np.sqrt(np.linalg.eigvalsh(cn)[:, -1])
    sign, logdet = np.linalg.slogdet(cn)
    return np.where(sign > 0, logdet, np.inf)


def weakest_parameter(covariance: np.ndarray, free: np.ndarray) -> int:
    """The parameter whose std is largest against its goal."""
    ratio = np.sqrt(np.maximum(np.diag(covariance), 0.0)) / GOAL_STDS
    ratio[~free] = -1.0
    return int(np.argmax(ratio))


# ---------------------------------------------------------------------------
# the planner
# ---------------------------------------------------------------------------
@dataclass
class Candidates:
    """The grid's stations with what each would observe at the current estimate."""

    positions_m: np.ndarray  # (n, 3) camera in the plate frame
    headings_deg: np.ndarray  # (n,)
    tilts_deg: np.ndarray  # (n,)
    camera_to_world: np.ndarray  # (n, 4, 4)
    prediction: Prediction
    target_ids: list[Id]
    feasible: np.ndarray  # (n,) bool: enough targets predicted observed
    min_targets: int = 1  # how many that is

    def __len__(self) -> int:
        return len(self.headings_deg)

    def pose(self, k: int) -> Transform:
        return Transform.from_matrix(self.camera_to_world[k])

    def observed(self, k: int) -> list[Id]:
        return [t for t, v in zip(self.target_ids, self.prediction.visible[k]) if v]


def candidate_stations(model: SensorModel, targets_world: dict[Id, Sequence[float]],
                       grid: StationGrid | None = None, min_targets: int | None = None) -> Candidates:
    """The grid around the targets' centre and the forward model on it.

    ``min_targets``: a station is feasible when at least this many targets are predicted in
    both the fan and the image. None (default): every surveyed target, or, when no grid
    station sees them all, as many as the best station sees. Whole-group stations are what
    the paper flew, and they keep the plan robust: with a weak estimate (omega std of
    degrees) a target predicted near the beam's edge is often missed; measured on the
    replica (bench_planning, 100 seeds, variance components on), the planner beat random
    stations in 87 % of trials with 3 targets required, 92 % with 4 and 97 % with all 5.
    """
    grid = grid or StationGrid()
    if not targets_world:
        raise PlanningError("no target positions: the planner needs the surveyed targets in the plate frame")
    ids = list(targets_world)
    tw = np.array([np.asarray(targets_world[i], float).reshape(3) for i in ids])
    if not np.all(np.isfinite(tw)):
        raise PlanningError("a target position is not finite")
    pos, heading, tilt = grid.stations(tw[:, :2].mean(axis=0))
    c2w = np.tile(np.eye(4), (len(pos), 1, 1))
    c2w[:, :3, :3] = camera_rotations(heading, tilt)
    c2w[:, :3, 3] = pos
    pred = predict(model, c2w, tw)
    counts = pred.visible.sum(axis=1)
    need = min_targets if min_targets is not None else max(1, min(len(ids), int(counts.max(initial=0))))
    feasible = counts >= need
    return Candidates(pos, heading, tilt, c2w, pred, ids, feasible, int(need))


def candidate_information(candidates: Candidates, parameters: Sequence[float] | np.ndarray, options: CalibrationOptions,
                          target_covariances_world: dict[Id, np.ndarray] | None = None,
                          point_prediction_only: bool = False) -> np.ndarray:
    """Each candidate's added normal-matrix block (n, 7, 7): the sum over the targets it would observe,
    each weighted by its chance of being observed (``point_prediction_only``: only those predicted in)."""
    n, m = candidates.prediction.visible.shape
    xyz = candidates.prediction.xyz_camera.reshape(-1, 3)
    cov = np.tile(np.eye(3) * options.sigma_xyz_m ** 2, (n * m, 1, 1))
    if target_covariances_world:
        r = candidates.camera_to_world[:, :3, :3]  # world -> camera rotates by R^T
        for j, tid in enumerate(candidates.target_ids):
            cw = target_covariances_world.get(tid)
            if cw is not None:
                cov.reshape(n, m, 3, 3)[:, j] = np.swapaxes(r, 1, 2) @ np.asarray(cw, float) @ r
    info = row_information(parameters, xyz, cov, options.sigma_range_m, options.sigma_azimuth_deg)
    # expected information: each target's block times the chance that it is observed
    weight = candidates.prediction.probability * candidates.prediction.visible if point_prediction_only \
        else candidates.prediction.probability
    info = info.reshape(n, m, 7, 7) * weight[:, :, None, None]
    return info.sum(axis=1)


@dataclass
class Suggestion:
    """One station to fly next, with what it is predicted to do."""

    position_m: np.ndarray  # camera (left ZED2) in the plate frame
    heading_deg: float
    tilt_deg: float
    camera_to_world: Transform
    targets: list[Id]  # predicted observed
    weakest_parameter: str  # the weakest parameter before this station
    std_before: float  # its std (reported unit) before this station ...
    std_after: float  # ... and predicted after it
    unit: str
    stds_after: np.ndarray  # (7,) every parameter's predicted std after it
    criterion_after: float

    def to_json(self) -> dict[str, Any]:
        return {"position_m": [round(float(v), 4) for v in self.position_m],
                "heading_deg": round(float(self.heading_deg), 2), "tilt_deg": round(float(self.tilt_deg), 2),
                "camera_to_world": self.camera_to_world.matrix.tolist(),
                "targets": list(self.targets), "weakest_parameter": self.weakest_parameter,
                "std_before": float(self.std_before), "std_after": float(self.std_after), "unit": self.unit,
                "stds_after": {k: float(v) for k, v in zip(PARAMETER_NAMES, self.stds_after)},
                "criterion_after": float(self.criterion_after)}

    def text(self) -> str:
        f = 100.0 if self.unit == "m" else 1.0
        unit = "cm" if self.unit == "m" else self.unit
        x, y, z = self.position_m
        return (f"camera at ({x:.2f}, {y:.2f}, {z:.2f}) m over the plate, heading {self.heading_deg:.0f} deg, "
                f"tilt {self.tilt_deg:.0f} deg down, targets {', '.join(map(str, self.targets))}: "
                f"{self.weakest_parameter} {self.std_before * f:.3g} -> {self.std_after * f:.3g} {unit}".rstrip())


@dataclass
class Plan:
    """The next stations, chosen one after the other."""

    suggestions: list[Suggestion]
    criterion: str
    stds_now: np.ndarray  # (7,) predicted now (a-priori weights x the result's covariance factor)
    criterion_now: float
    covariance_factor: float
    n_candidates: int
    n_feasible: int
    notes: list[str] = field(default_factory=list)
    candidates: Candidates | None = None  # the grid and its forward model (not written to plan.json)
    model: SensorModel | None = None  # the forward model at the current estimate

    def fan_footprints_world(self) -> list[np.ndarray]:
        """Each suggestion's sonar fan outline (closed polyline, plate frame) at the current estimate."""
        if self.model is None:
            return []
        fan = fan_footprint_sonar(self.model.range_m, self.model.horizontal_aperture_deg)
        return [(s.camera_to_world @ self.model.sonar_to_camera).apply(fan) for s in self.suggestions]

    def to_json(self) -> dict[str, Any]:
        return {"criterion": self.criterion, "goal_stds": {k: float(v) for k, v in zip(PARAMETER_NAMES, GOAL_STDS)},
                "frame": "plate (world): x East, y North, z up, plate top z = 0; position = the left camera; "
                         "heading clockwise from +y (North); tilt = optical axis below the horizontal",
                "covariance_factor": float(self.covariance_factor),
                "stds_now": {k: float(v) for k, v in zip(PARAMETER_NAMES, self.stds_now)},
                "criterion_now": float(self.criterion_now), "candidates": int(self.n_candidates),
                "feasible_candidates": int(self.n_feasible),
                "suggestions": [s.to_json() for s in self.suggestions], "notes": list(self.notes)}


def _free_mask(options: CalibrationOptions) -> np.ndarray:
    free = np.ones(7, bool)
    free[6] = not options.fix_scale
    return free


def _covariances(base_info: np.ndarray, added: np.ndarray, free: np.ndarray) -> np.ndarray:
    """(n, 7, 7) covariances of base + each added block, zero rows/columns for fixed parameters."""
    h = (base_info[None] + added)[:, free][:, :, free]
    out = np.zeros((len(added), 7, 7))
    idx = np.flatnonzero(free)
    out[:, idx[:, None], idx[None, :]] = np.linalg.inv(h)
    return out


def choose_stations(base_covariance: np.ndarray, info: np.ndarray, feasible: np.ndarray, free: np.ndarray,
                    n: int = 3, criterion: str = "minimax") -> list[int]:
    """Greedy: the feasible candidate that most improves the criterion, n times in sequence."""
    base = np.asarray(base_covariance, float)
    h = np.zeros((7, 7))
    idx = np.flatnonzero(free)
    h[idx[:, None], idx[None, :]] = np.linalg.inv(base[free][:, free])
    chosen: list[int] = []
    allowed = np.asarray(feasible, bool).copy()
    for _ in range(n):
        cand = np.flatnonzero(allowed)
        if not len(cand):
            break
        values = criterion_values(_covariances(h, info[cand], free), free, criterion)
        best = int(cand[int(np.argmin(values))])
        chosen.append(best)
        allowed[best] = False  # a repeat of the same station is not a new suggestion
        h = h + info[best]
    return chosen


def weights_as_solved(observations: ObservationSet, result: CalibrationResult
                      ) -> tuple[ObservationSet, CalibrationOptions, float]:
    """The rows and options with the sigmas the result's covariance used, and the target group's
    variance factor: with variance components in use every group's a-priori variances are scaled
    by its estimated factor (the new rows will be marked by the same sonar and survey)."""
    options = result.options
    if not getattr(result, "variance_components_used", False):
        return observations, options, 1.0
    f = {v.group: float(v.factor) for v in getattr(result, "variance_components", []) if v.estimable}
    fr, fa, ft, fp = (math.sqrt(f.get(g, 1.0)) for g in ("range", "azimuth", "target", "plate"))
    rows = [replace(o, sigma_range_m=None if o.sigma_range_m is None else o.sigma_range_m * fr,
                    sigma_azimuth_deg=None if o.sigma_azimuth_deg is None else o.sigma_azimuth_deg * fa,
                    sigma_xyz_m=None if o.sigma_xyz_m is None else o.sigma_xyz_m * ft,
                    cov_xyz_m2=None if o.cov_xyz_m2 is None else np.asarray(o.cov_xyz_m2, float) * ft ** 2)
            for o in observations.observations]
    onsets = [replace(p, sigma_range_m=None if p.sigma_range_m is None else p.sigma_range_m * fp)
              for p in observations.plate_onsets]
    scaled = replace(options, sigma_range_m=options.sigma_range_m * fr,
                     sigma_azimuth_deg=options.sigma_azimuth_deg * fa, sigma_xyz_m=options.sigma_xyz_m * ft,
                     sigma_onset_m=options.sigma_onset_m * fp)
    return replace(observations, observations=rows, plate_onsets=onsets), scaled, ft ** 2


def plan_next_stations(observations: ObservationSet, result: CalibrationResult,
                       targets_world: dict[Id, Sequence[float]], mode: SonarMode, range_m: float,
                       camera: CameraIntrinsics, *, n_suggestions: int = 3, criterion: str = "minimax",
                       grid: StationGrid | None = None, min_targets: int | None = None,
                       target_covariances_world: dict[Id, np.ndarray] | None = None,
                       water_surface_z_m: float | None = None, expected_information: bool = False) -> Plan:
    """The next stations that most reduce the weakest std (see the module's docstring).

    ``expected_information``: weight each predicted target's information by its chance of
    falling inside the fan given the estimate's covariance, per target (measured on the replica,
    100 seeds, 3 targets required: 89 % wins against random, the point prediction 87 %; the
    whole-group feasibility does better, 97 %; off by default). The stds are the result's:
    a-priori weights (scaled by the variance components when the result used them) times the
    result's covariance factor.
    """
    from oaworkstation.calibration.adjustment import predicted_covariance

    if criterion not in CRITERIA:
        raise PlanningError(f"criterion {criterion!r} is not one of {', '.join(CRITERIA)}")
    params = parameters_opencv(result)
    used = observations.subset([not o.rejected for o in result.observations]) \
        if len(result.observations) == len(observations) else observations
    used, options, target_factor = weights_as_solved(used, result)
    if target_covariances_world and target_factor != 1.0:
        target_covariances_world = {k: np.asarray(v, float) * target_factor
                                    for k, v in target_covariances_world.items()}
    base: np.ndarray = np.asarray(predicted_covariance(used.to_convention("opencv"), options, list(params)),
                                  dtype=float)
    free = _free_mask(options)
    factor = float(result.covariance_factor) if math.isfinite(result.covariance_factor) else 1.0
    # the vertical aperture the adjustment bounded the elevations with (the mode's, unless overridden)
    model = SensorModel.for_mode(mode, range_m, transform_of(params), camera, water_surface_z_m=water_surface_z_m,
                                 parameter_covariance=base * factor if expected_information else None,
                                 vertical_aperture_deg=options.vertical_aperture_deg)
    cands = candidate_stations(model, targets_world, grid, min_targets)
    n_feasible = int(cands.feasible.sum())
    if not n_feasible:
        raise PlanningError(f"none of the {len(cands)} grid stations sees {cands.min_targets} target(s) in both the "
                            f"fan ({range_m:g} m, {model.horizontal_aperture_deg:g} x {model.vertical_aperture_deg:g} "
                            f"deg) and the image")
    info = candidate_information(cands, params, options, target_covariances_world)
    chosen = choose_stations(base, info, cands.feasible, free, n_suggestions, criterion)
    h = np.zeros((7, 7))
    idx = np.flatnonzero(free)
    h[idx[:, None], idx[None, :]] = np.linalg.inv(base[free][:, free])
    cov = base
    suggestions = []
    for k in chosen:
        weak = weakest_parameter(cov, free)
        h = h + info[k]
        new = _covariances(h, np.zeros((1, 7, 7)), free)[0]
        stds_after = np.sqrt(np.maximum(np.diag(new), 0.0) * factor)
        suggestions.append(Suggestion(
            cands.positions_m[k].copy(), float(cands.headings_deg[k]), float(cands.tilts_deg[k]), cands.pose(k),
            cands.observed(k), PARAMETER_NAMES[weak], math.sqrt(max(cov[weak, weak], 0.0) * factor),
            float(stds_after[weak]), UNITS[weak], stds_after,
            float(criterion_values(new[None] * factor, free, criterion)[0])))
        cov = new
    notes = []
    if cands.min_targets < len(cands.target_ids):
        notes.append(f"no grid station sees all {len(cands.target_ids)} targets: stations with "
                     f"{cands.min_targets} of them")
    if len(chosen) < n_suggestions:
        notes.append(f"only {len(chosen)} feasible station(s) on the grid")
    return Plan(suggestions, criterion, np.sqrt(np.maximum(np.diag(base), 0.0) * factor),
                float(criterion_values(base[None] * factor, free, criterion)[0]), factor, len(cands), n_feasible, notes,
                cands, model)


# ---------------------------------------------------------------------------
# simulated rows at planned stations (Monte Carlo checks of the planner)
# ---------------------------------------------------------------------------
def simulate_station_rows(true_model: SensorModel, targets_world: dict[Id, Sequence[float]],
                          camera_to_world: Sequence[Transform], rng: np.random.Generator, *,
                          sigma_range_m: float = 0.004, sigma_azimuth_deg: float = 0.3, sigma_xyz_m: float = 0.003,
                          first_frame: int = 1) -> list[Observation]:
    """Noisy rows (as the replica makes them) of the targets the true rig sees from these stations."""
    ids = list(targets_world)
    tw = np.array([np.asarray(targets_world[i], float).reshape(3) for i in ids])
    mats = np.array([c.matrix for c in camera_to_world]).reshape(-1, 4, 4)
    pred = predict(true_model, mats, tw)
    rows = []
    for j in range(len(mats)):
        for t in np.flatnonzero(pred.visible[j]):
            xyz = pred.xyz_camera[j, t] + rng.normal(0, sigma_xyz_m, 3)
            rows.append(Observation(
                frame=first_frame + j, target=ids[t], range_m=float(pred.range_m[j, t] + rng.normal(0, sigma_range_m)),
                azimuth_deg=float(pred.azimuth_deg[j, t] + rng.normal(0, sigma_azimuth_deg)),
                xyz_m=(float(xyz[0]), float(xyz[1]), float(xyz[2])),
                source=f"simulated station {first_frame + j} target {ids[t]}"))
    return rows
