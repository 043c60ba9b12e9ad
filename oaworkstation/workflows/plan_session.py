"""The next calibration stations of a session: session + solved calibration -> planner inputs -> plan.

The planner (calibration/planning.py) takes plain records: the observation set and the
result, the targets' positions in the plate frame, the sonar mode and range and the left
camera's intrinsics. This module finds them in a session:
- the targets: each used row's camera-frame target put into the plate frame through its
  frame's survey pose (``ObservationSet.frames[frame]["camera_to_world"]``, the left camera,
  OpenCV), averaged per target, with the survey covariance rotated alike;
- the sonar's mode (datasheet apertures) and range: from the session's first ping;
- the camera: the session's stereo calibration (left eye, at the frames' resolution);
- the tank (simulated sessions): walls and water surface from ground_truth/world.json.
An OBS.csv has no poses, hence no plate frame: it cannot be planned for.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from oaworkstation.calibration.planning import Plan, PlanningError, StationGrid, plan_next_stations
from oaworkstation.geometry.rotations import OPENCV_FROM_PHOTOGRAMMETRIC
from oaworkstation.specs import M750D_MODES

TANK_WALL_MARGIN_M = 0.3  # the vehicle is larger than its camera


def targets_in_plate_frame(observations: Any, result: Any = None) -> tuple[dict, dict]:
    """Target id -> plate-frame position (3,) and covariance (3, 3), from the rows and their frames' poses."""
    frames = observations.frames
    if not frames:
        raise PlanningError(f"{observations.source or 'the observations'}: no camera poses of the frames (an "
                            f"OBS.csv has none): the plate frame is unknown, so no station can be planned")
    flip = OPENCV_FROM_PHOTOGRAMMETRIC if observations.convention == "photogrammetric" else np.eye(3)
    rejected = set()
    if result is not None:
        rejected = {(o.frame, o.target) for o in result.observations if o.rejected}
    points: dict = {}
    covs: dict = {}
    for o in observations.observations:
        info = frames.get(o.frame)
        if o.key in rejected or not info or "camera_to_world" not in info:
            continue
        m = np.asarray(info["camera_to_world"], float)
        xyz_c = flip @ np.asarray(o.xyz_m, float)
        points.setdefault(o.target, []).append(m[:3, :3] @ xyz_c + m[:3, 3])
        if o.cov_xyz_m2 is not None:
            c = flip @ np.asarray(o.cov_xyz_m2, float) @ flip.T
            covs.setdefault(o.target, []).append(m[:3, :3] @ c @ m[:3, :3].T)
    if not points:
        raise PlanningError(f"{observations.source or 'the observations'}: no row has a frame with a camera pose")
    targets = {t: np.mean(p, axis=0) for t, p in points.items()}
    cov = {t: np.mean(c, axis=0) for t, c in covs.items()}
    return targets, cov


def session_sonar(session: Any) -> tuple[Any, float]:
    """The sonar mode (M750d datasheet) and range of the session's first ping."""
    for rp in session.sonar_pings():
        mode = M750D_MODES.get(int(rp.ping.master_mode))
        if mode is None:
            raise PlanningError(f"{session.file('sonar', 'log')}: sonar mode {rp.ping.master_mode} is not an M750d mode")
        return mode, float(rp.ping.range_m)
    raise PlanningError(f"{session.file('sonar', 'log')}: no sonar pings")


def session_camera(session: Any) -> Any:
    """The left camera's intrinsics at the frames' resolution."""
    from oaworkstation.geometry.stereo import CalibrationError

    stereo = session.stereo()
    try:
        cal = stereo.calibration()
        res = ((stereo.metadata(0) if len(stereo) else {}).get("camera") or {}).get("resolution")
        if res and getattr(cal, "resolution", res) != res:
            cal = cal.for_resolution(res)
    except CalibrationError as exc:
        raise PlanningError(f"stereo calibration: {exc}") from None
    return cal.left


def session_grid(session: Any) -> tuple[StationGrid, float | None, list[str]]:
    """The station grid inside the tank's walls and the water surface, when the session knows them."""
    world = session.ground_truth() or {}
    notes = []
    if "tank_min_xy_m" in world and "tank_size_m" in world:
        lo = np.asarray(world["tank_min_xy_m"], float)
        hi = lo + np.asarray(world["tank_size_m"][:2], float)
        grid = StationGrid(xy_min_m=tuple(lo + TANK_WALL_MARGIN_M), xy_max_m=tuple(hi - TANK_WALL_MARGIN_M))
        notes.append(f"stations kept {TANK_WALL_MARGIN_M:g} m inside the tank walls of ground_truth/world.json")
    else:
        grid = StationGrid()
        notes.append("the tank's walls are unknown (not a simulated session): check that the stations are free")
    surface = world.get("water_surface_z_m")
    return grid, (float(surface) if surface is not None else None), notes


def plan_session(session_root: str | Path, result: Any, *, n_suggestions: int = 3,
                 criterion: str = "minimax") -> Plan:
    """The next ``n_suggestions`` stations for a session solved into ``result``."""
    from oaworkstation.recording.session import Session, SessionError

    obs = result.observation_set
    if obs is None:
        raise PlanningError("the calibration result carries no observation set")
    try:
        session = Session(session_root)
    except SessionError as exc:
        raise PlanningError(str(exc)) from None
    targets, covs = targets_in_plate_frame(obs, result)
    mode, range_m = session_sonar(session)
    camera = session_camera(session)
    grid, surface, notes = session_grid(session)
    plan = plan_next_stations(obs, result, targets, mode, range_m, camera, n_suggestions=n_suggestions,
                              criterion=criterion, grid=grid, target_covariances_world=covs,
                              water_surface_z_m=surface)
    pose_note = next((n for n in obs.notes if n.startswith("poses:")), None)
    plan.notes = notes + ([f"plate frame from the survey {pose_note}"] if pose_note else []) + plan.notes
    return plan


def plan_lines(plan: Plan) -> list[str]:
    """The plan as the command prints it."""
    lines = [f"next stations ({plan.criterion} criterion on the stds against their goals; "
             f"{plan.n_feasible} of {plan.n_candidates} grid stations feasible):"]
    for k, s in enumerate(plan.suggestions, start=1):
        lines.append(f"  {k}. {s.text()}")
    lines += [f"  note: {n}" for n in plan.notes]
    return lines


def write_plan(plan: Plan, path: str | Path) -> Path:
    """plan.json, atomically."""
    from oaworkstation.fileio import write_json_atomic

    return write_json_atomic(path, plan.to_json())
