"""Opto-acoustic observations: one sonar measurement of a target paired with its camera-frame 3D.

One :class:`Observation` is the row of OBS.csv: in sonar frame ``frame`` target
``target`` was measured at (range, azimuth), and at the same instant the target
lay at ``xyz_m`` in the camera frame (from the photogrammetric survey). The
elevation is unknown; the adjustment estimates it.

:class:`ObservationSet` is what ``oaw calibrate`` solves: the rows, the camera
frame convention of ``xyz_m``, and provenance (the frames a session knows, the
sonar views to draw in the report). ``oaworkstation.workflows.calibrate_session.build_observations``
returns one of these; :meth:`ObservationSet.read_csv` reads one from OBS.csv.

Every error raised here is a :class:`ObservationError` naming the file and row,
so a CLI can show it and exit with status 2 before anything is written.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

REQUIRED_COLUMNS = ("frame", "target", "range_m", "azimuth_deg", "x_m", "y_m", "z_m")
OPTIONAL_COLUMNS = ("sigma_range_m", "sigma_azimuth_deg", "sigma_xyz_m")
# the target's apparent velocity in the camera frame (Observation.velocity_xyz_m_s): all three or none
VELOCITY_COLUMNS = ("vx_m_s", "vy_m_s", "vz_m_s")
CONVENTIONS = ("opencv", "photogrammetric")
CONVENTION_TEXT = {
    "opencv": "camera frame OpenCV (x right, y down, z forward), left ZED2 camera; "
              "sonar frame X right, Y forward, Z up; R = Rx(omega) Ry(phi) Rz(kappa) maps sonar to camera",
    "photogrammetric": "camera frame photogrammetric (x right, y up, z backward), left ZED2 camera; "
                       "sonar frame X right, Y forward, Z up; R = Rx(omega) Ry(phi) Rz(kappa) maps sonar to camera",
}
MIN_TARGETS = 4
MIN_DOF = 7


class ObservationError(ValueError):
    """Bad observations; the message names the file and row (or the reason)."""


Id = int | str


def parse_id(text: Any) -> Id:
    """Frame/target ids stay integers when they look like integers (JSON keeps them numeric)."""
    if isinstance(text, (int, np.integer)) and not isinstance(text, bool):
        return int(text)
    s = str(text).strip()
    try:
        return int(s)
    except ValueError:
        return s


@dataclass(frozen=True)
class Observation:
    """One target seen by the sonar in one frame, with its camera-frame coordinates.

    Sigmas left as None take the defaults of the adjustment options.
    ``cov_xyz_m2`` (3 x 3), when known (e.g. from triangulation), replaces
    ``sigma_xyz_m`` as the target coordinates' covariance.
    """

    frame: Id
    target: Id
    range_m: float
    azimuth_deg: float
    xyz_m: tuple[float, float, float]
    sigma_range_m: float | None = None
    sigma_azimuth_deg: float | None = None
    sigma_xyz_m: float | None = None
    cov_xyz_m2: np.ndarray | None = None
    source: str = ""  # e.g. "OBS.csv row 3" or "marks.json sonar mark 12"
    # d(xyz_m)/dt in the same camera frame at the ping's time (m/s): the target's apparent motion
    # while the vehicle moves. With it the adjustment can estimate the sonar-camera clock offset
    # (xyz_obs = lambda R P_S + T + offset * velocity); None or zeros: a still frame.
    velocity_xyz_m_s: tuple[float, float, float] | None = None
    time_s: float | None = None  # the ping's session time, for the report

    @property
    def key(self) -> tuple[Id, Id]:
        return (self.frame, self.target)


@dataclass(frozen=True)
class PlateOnset:
    """The range in one beam of one ping at which the plate's plane enters the vertical beam.

    The plane is known in the camera frame of ``frame`` (the set's convention):
    ``plane_normal . X = plane_offset_m`` with a unit normal. The onset is modelled as
    the range at which the ray at this bearing and the effective beam-edge elevation
    (a global unknown of the adjustment) meets the plane.
    """

    frame: Id
    bearing_deg: float
    range_m: float
    plane_normal: tuple[float, float, float]
    plane_offset_m: float
    sigma_range_m: float | None = None
    source: str = ""


@dataclass(frozen=True)
class SonarView:
    """A sonar image of one frame, for the report: the fan, the marks, the re-projected targets.

    ``intensity`` is (n_ranges, n_beams) with bin centres at (i + 0.5) * range_resolution_m;
    ``marks`` maps target id -> (range_m, azimuth_deg) as measured.
    """

    frame: Id
    intensity: np.ndarray
    bearings_deg: np.ndarray
    range_resolution_m: float
    marks: dict = field(default_factory=dict)
    title: str = ""


@dataclass
class ObservationSet:
    """The rows to adjust plus where they came from."""

    observations: list[Observation]
    convention: str = "opencv"
    source: str = ""
    frames: dict | None = None  # frame id -> provenance dict; None: frames are not listed
    sonar_views: list[SonarView] | None = None
    vertical_aperture_deg: float | None = None  # from the sonar mode, when the source knows it
    notes: list[str] = field(default_factory=list)
    plate_onsets: list[PlateOnset] = field(default_factory=list)  # the plate's echo onset, beam by beam

    def __post_init__(self) -> None:
        if self.convention not in CONVENTIONS:
            raise ObservationError(f"{self._where()}: camera frame convention {self.convention!r} "
                                   f"is not one of {', '.join(CONVENTIONS)}")
        self.observations = list(self.observations)

    def __len__(self) -> int:
        return len(self.observations)

    def _where(self) -> str:
        return self.source or "observations"

    # ------------------------------------------------------------------ views
    @property
    def targets(self) -> list[Id]:
        return sorted({o.target for o in self.observations}, key=str)

    @property
    def moving_frames(self) -> set:
        """Frames whose rows all carry a velocity (pings while the vehicle moved, for the clock offset)."""
        still = {o.frame for o in self.observations
                 if o.velocity_xyz_m_s is None or not np.any(np.abs(o.velocity_xyz_m_s) > 0)}
        return {o.frame for o in self.observations} - still

    @property
    def frame_ids(self) -> list[Id]:
        return sorted({o.frame for o in self.observations}, key=str)

    def arrays(self, sigma_range_m: float, sigma_azimuth_deg: float, sigma_xyz_m: float) -> dict[str, np.ndarray]:
        """Stacked arrays for the solver (angles in radians), per-row sigmas filled from the defaults."""
        n = len(self.observations)
        rng = np.array([o.range_m for o in self.observations], dtype=float)
        az = np.radians([o.azimuth_deg for o in self.observations]).astype(float).reshape(n)
        xyz = np.array([o.xyz_m for o in self.observations], dtype=float).reshape(n, 3)
        s_r = np.array([sigma_range_m if o.sigma_range_m is None else o.sigma_range_m
                        for o in self.observations], dtype=float)
        s_a = np.radians([sigma_azimuth_deg if o.sigma_azimuth_deg is None else o.sigma_azimuth_deg
                          for o in self.observations]).astype(float).reshape(n)
        cov = np.empty((n, 3, 3))
        for i, o in enumerate(self.observations):
            if o.cov_xyz_m2 is not None:
                cov[i] = np.asarray(o.cov_xyz_m2, dtype=float)
            else:
                s = sigma_xyz_m if o.sigma_xyz_m is None else o.sigma_xyz_m
                cov[i] = np.eye(3) * s * s
        vel = np.array([(0.0, 0.0, 0.0) if o.velocity_xyz_m_s is None else o.velocity_xyz_m_s
                        for o in self.observations], dtype=float).reshape(n, 3)
        return {"range_m": rng, "azimuth_rad": az, "xyz_m": xyz, "sigma_range_m": s_r,
                "sigma_azimuth_rad": s_a, "cov_xyz_m2": cov, "velocity_m_s": vel}

    def to_convention(self, convention: str) -> "ObservationSet":
        """The same rows with xyz (and its covariance) in the other camera frame (diag(1, -1, -1))."""
        if convention not in CONVENTIONS:
            raise ObservationError(f"camera frame convention {convention!r} is not one of {', '.join(CONVENTIONS)}")
        if convention == self.convention:
            return self
        d = np.diag([1.0, -1.0, -1.0])
        rows = [replace(o, xyz_m=(o.xyz_m[0], -o.xyz_m[1], -o.xyz_m[2]),
                        cov_xyz_m2=None if o.cov_xyz_m2 is None else d @ np.asarray(o.cov_xyz_m2) @ d,
                        velocity_xyz_m_s=None if o.velocity_xyz_m_s is None else
                        (o.velocity_xyz_m_s[0], -o.velocity_xyz_m_s[1], -o.velocity_xyz_m_s[2]))
                for o in self.observations]
        # n . X = d stays true with X' = D X and n' = D n (D is its own inverse)
        onsets = [replace(p, plane_normal=(p.plane_normal[0], -p.plane_normal[1], -p.plane_normal[2]))
                  for p in self.plate_onsets]
        return replace(self, observations=rows, convention=convention, plate_onsets=onsets)

    def subset(self, keep: Sequence[bool] | np.ndarray) -> "ObservationSet":
        keep = np.asarray(keep, dtype=bool)
        return replace(self, observations=[o for o, k in zip(self.observations, keep) if k])

    # ------------------------------------------------------------ validation
    def validate(self, min_targets: int = MIN_TARGETS, min_dof: int = MIN_DOF, n_parameters: int = 7) -> None:
        """Raise ObservationError naming the row or the reason when the set cannot be adjusted."""
        where = self._where()
        seen: dict[tuple[Id, Id], str] = {}
        for i, o in enumerate(self.observations):
            label = o.source or f"{where} observation {i + 1}"
            if str(o.frame).strip() == "":
                raise ObservationError(f"{label}: the frame is empty")
            if str(o.target).strip() == "":
                raise ObservationError(f"{label}: the target is empty")
            if self.frames is not None and o.frame not in self.frames:
                raise ObservationError(f"{label}: unknown frame {o.frame!r} (not among the "
                                       f"{len(self.frames)} frames of {where})")
            values = {"range_m": o.range_m, "azimuth_deg": o.azimuth_deg, "x_m": o.xyz_m[0],
                      "y_m": o.xyz_m[1], "z_m": o.xyz_m[2]}
            for name, v in values.items():
                if not math.isfinite(float(v)):
                    raise ObservationError(f"{label}: {name} is not a finite number ({v!r})")
            if o.range_m <= 0:
                raise ObservationError(f"{label}: range_m must be positive, got {o.range_m}")
            if abs(o.azimuth_deg) >= 90:
                raise ObservationError(f"{label}: azimuth_deg {o.azimuth_deg} lies outside (-90, 90) deg")
            for name in OPTIONAL_COLUMNS:
                v = getattr(o, name)
                if v is not None and not (math.isfinite(float(v)) and v > 0):
                    raise ObservationError(f"{label}: {name} must be a positive number, got {v!r}")
            if o.cov_xyz_m2 is not None:
                c = np.asarray(o.cov_xyz_m2, dtype=float)
                if c.shape != (3, 3) or not np.all(np.isfinite(c)) or not np.allclose(c, c.T) \
                        or np.linalg.eigvalsh(c).min() <= 0:
                    raise ObservationError(f"{label}: cov_xyz_m2 is not a 3 x 3 positive definite matrix")
            if o.key in seen:
                raise ObservationError(f"{label}: duplicates {seen[o.key]} (frame {o.frame}, target {o.target})")
            seen[o.key] = label
        targets = self.targets
        if len(targets) < min_targets:
            raise ObservationError(
                f"{where}: only {len(targets)} distinct target(s) ({', '.join(map(str, targets)) or 'none'}); "
                f"at least {min_targets} are needed")
        dof = 2 * len(self.observations) - n_parameters
        if dof < min_dof:
            raise ObservationError(
                f"{where}: {len(self.observations)} observations give {dof} degrees of freedom "
                f"(2 n - {n_parameters}); at least {min_dof} are needed, i.e. "
                f"{math.ceil((min_dof + n_parameters) / 2)} observations")

    # --------------------------------------------------------------- CSV I/O
    @classmethod
    def read_csv(cls, path: str | Path, convention: str = "opencv", *, validate: bool = True,
                 n_parameters: int = 7) -> "ObservationSet":
        """Read OBS.csv (header; frame,target,range_m,azimuth_deg,x_m,y_m,z_m [+ sigma columns]
        [+ vx_m_s,vy_m_s,vz_m_s: the target's velocity in the camera frame, for the clock offset;
        empty in a row of a still frame])."""
        path = Path(path)
        name = str(path)
        try:
            text = path.read_text(encoding="utf-8-sig")
        except FileNotFoundError:
            raise ObservationError(f"{name}: no such file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ObservationError(f"{name}: cannot be read ({exc})") from None
        reader = csv.reader(text.splitlines())
        try:
            header = next(reader)
        except StopIteration:
            raise ObservationError(f"{name}: the file is empty (a header with "
                                   f"{','.join(REQUIRED_COLUMNS)} is needed)") from None
        header = [h.strip() for h in header]
        missing = [c for c in REQUIRED_COLUMNS if c not in header]
        if missing:
            raise ObservationError(f"{name}: missing column(s) {', '.join(missing)} "
                                   f"(the header has: {', '.join(header) or 'nothing'})")
        dup_cols = sorted({h for h in header if header.count(h) > 1 and h})
        if dup_cols:
            raise ObservationError(f"{name}: column(s) {', '.join(dup_cols)} appear more than once in the header")
        col = {h: i for i, h in enumerate(header)}
        velocity_cols = [c for c in VELOCITY_COLUMNS if c in col]
        if velocity_cols and len(velocity_cols) != len(VELOCITY_COLUMNS):
            raise ObservationError(f"{name}: velocity column(s) {', '.join(velocity_cols)} without "
                                   f"{', '.join(c for c in VELOCITY_COLUMNS if c not in col)} (give all three or none)")
        observations: list[Observation] = []
        first_row_of: dict[tuple[Id, Id], int] = {}
        row_no = 0
        for line_no, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            row_no += 1
            label = f"{name} row {row_no} (line {line_no})"
            if len(row) != len(header):
                raise ObservationError(f"{label}: {len(row)} fields, the header has {len(header)}")

            def cell(c: str) -> str:
                return row[col[c]].strip()

            frame_s, target_s = cell("frame"), cell("target")
            if not frame_s:
                raise ObservationError(f"{label}: the frame is empty")
            if not target_s:
                raise ObservationError(f"{label}: the target is empty")
            values: dict[str, float] = {}
            for c in REQUIRED_COLUMNS[2:]:
                s = cell(c)
                if not s:
                    what = "no target coordinates" if c in ("x_m", "y_m", "z_m") else "no sonar measurement"
                    raise ObservationError(f"{label}: {c} is empty (frame {frame_s} has {what} "
                                           f"for target {target_s})")
                try:
                    v = float(s)
                except ValueError:
                    raise ObservationError(f"{label}: {c} is not a number ({s!r})") from None
                if not math.isfinite(v):
                    raise ObservationError(f"{label}: {c} is not a finite number ({s!r})")
                values[c] = v
            sig: dict[str, float | None] = {}
            for c in OPTIONAL_COLUMNS:
                s = cell(c) if c in col else ""
                if not s:
                    sig[c] = None
                    continue
                try:
                    v = float(s)
                except ValueError:
                    raise ObservationError(f"{label}: {c} is not a number ({s!r})") from None
                if not (math.isfinite(v) and v > 0):
                    raise ObservationError(f"{label}: {c} must be a positive number, got {s!r}")
                sig[c] = v
            velocity: tuple[float, float, float] | None = None
            if velocity_cols:
                texts = [cell(c) for c in VELOCITY_COLUMNS]
                if any(texts) and not all(texts):
                    raise ObservationError(f"{label}: {', '.join(c for c, t in zip(VELOCITY_COLUMNS, texts) if not t)} "
                                           f"empty while {', '.join(c for c, t in zip(VELOCITY_COLUMNS, texts) if t)} "
                                           f"given (all three or none)")
                if all(texts):
                    v3 = []
                    for c, t in zip(VELOCITY_COLUMNS, texts):
                        try:
                            v = float(t)
                        except ValueError:
                            raise ObservationError(f"{label}: {c} is not a number ({t!r})") from None
                        if not math.isfinite(v):
                            raise ObservationError(f"{label}: {c} is not a finite number ({t!r})")
                        v3.append(v)
                    velocity = (v3[0], v3[1], v3[2])
            frame, target = parse_id(frame_s), parse_id(target_s)
            key = (frame, target)
            if key in first_row_of:
                raise ObservationError(f"{label}: duplicate of row {first_row_of[key]} "
                                       f"(frame {frame}, target {target})")
            first_row_of[key] = row_no
            observations.append(Observation(
                frame=frame, target=target, range_m=values["range_m"], azimuth_deg=values["azimuth_deg"],
                xyz_m=(values["x_m"], values["y_m"], values["z_m"]),
                sigma_range_m=sig["sigma_range_m"], sigma_azimuth_deg=sig["sigma_azimuth_deg"],
                sigma_xyz_m=sig["sigma_xyz_m"], velocity_xyz_m_s=velocity, source=label))
        if not observations:
            raise ObservationError(f"{name}: no data rows after the header")
        obs = cls(observations, convention=convention, source=name)
        if validate:
            obs.validate(n_parameters=n_parameters)
        return obs

    def write_csv(self, path: str | Path) -> None:
        """Write OBS.csv atomically (with the sigma columns when any row has one, the velocity
        columns when any row has a velocity)."""
        path = Path(path)
        with_sigma = any(getattr(o, c) is not None for o in self.observations for c in OPTIONAL_COLUMNS)
        with_velocity = any(o.velocity_xyz_m_s is not None for o in self.observations)
        cols = (list(REQUIRED_COLUMNS) + (list(OPTIONAL_COLUMNS) if with_sigma else [])
                + (list(VELOCITY_COLUMNS) if with_velocity else []))
        part = path.with_name(path.name + ".part")
        with open(part, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            for o in self.observations:
                row = [o.frame, o.target, repr(float(o.range_m)), repr(float(o.azimuth_deg)),
                       *(repr(float(v)) for v in o.xyz_m)]
                if with_sigma:
                    row += ["" if getattr(o, c) is None else repr(float(getattr(o, c))) for c in OPTIONAL_COLUMNS]
                if with_velocity:
                    row += (["", "", ""] if o.velocity_xyz_m_s is None
                            else [repr(float(v)) for v in o.velocity_xyz_m_s])
                w.writerow(row)
        part.replace(path)


def observations_from_arrays(frames: Iterable, targets: Iterable, range_m, azimuth_deg, xyz_m,
                             convention: str = "opencv", source: str = "") -> ObservationSet:
    """Build a set from parallel arrays (simulators, tests)."""
    xyz = np.asarray(xyz_m, dtype=float).reshape(-1, 3)
    rows = [Observation(parse_id(f), parse_id(t), float(r), float(a), (float(p[0]), float(p[1]), float(p[2])),
                        source=f"{source or 'observations'} #{i + 1}")
            for i, (f, t, r, a, p) in enumerate(zip(frames, targets, np.asarray(range_m, float),
                                                    np.asarray(azimuth_deg, float), xyz))]
    return ObservationSet(rows, convention=convention, source=source)
