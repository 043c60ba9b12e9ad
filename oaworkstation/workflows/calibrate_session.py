"""Calibrate a session: session -> pairs -> marks -> target 3D -> observations -> Helmert -> report.

`oaw calibrate --session` and the GUI wizard both call :func:`calibrate_session`,
with the options read from the settings in one place (:meth:`SessionCalibrationOptions.from_settings`).

Steps (architecture.md, "Data flow (calibration)"):
1. Synchronised pairs: each stereo frame with the nearest sonar ping by host
   stamp (tolerance 50 ms), by default only where the vehicle is still (from
   telemetry and image motion), one or a few pairs per station.
2. Marks: the session's marks.json when it has marks; otherwise automatic
   candidates in both sensors (cylinder tops in the images, cylinder echoes in
   the sonar) with proposed target ids, saved to marks.json for the operator.
3. Target world coordinates from every stereo view where a target is marked,
   with the camera poses of the survey: the simulator's ground truth in
   simulated sessions, else the ZED SDK pose in the frames' EXIF metadata;
   with covariance (vision/survey.py).
4. Per synchronised frame: the target in that frame's camera frame, paired
   with the sonar mark's (range, azimuth): the rows of OBS.csv, returned as a
   ``calibration.observations.ObservationSet``.

Sonar ids: the surveyed targets are predicted into the sonar fan through a
rough ``sonar_to_camera`` (default: the sonar looking where the camera looks,
at the camera); the detected echoes are matched to them after a rigid 2D
alignment in the fan plane, which absorbs the prior's error (tens of cm).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from oaworkstation.geometry.rotations import OPENCV_FROM_PHOTOGRAMMETRIC, rot_x
from oaworkstation.geometry.sonar import sonar_to_polar
from oaworkstation.geometry.transforms import Transform
from oaworkstation.measures.marks import Mark, MarkSet, SyncPair
from oaworkstation.progress import Progress
from oaworkstation.specs import M750D_MODES
from oaworkstation.vision.survey import (
    SurveyError,
    TargetEstimate,
    TargetObservation,
    cluster_points,
    triangulate_target,
)
from oaworkstation.vision.sync import (
    StillnessThresholds,
    image_motion,
    pick_per_station,
    station_labels,
    still_at,
    still_from_image_motion,
    still_from_imu,
    still_from_telemetry,
    synchronise,
)

log = logging.getLogger(__name__)

# progress of the long steps (a bar on a terminal, plain lines otherwise) goes to stderr
# only when a caller passes quiet=False (`oaw calibrate`); the wizard and tests stay silent


def _steps(total: int | None, label: str, quiet: bool, unit: str = "frame") -> Progress:
    return Progress(total, label, command="calibrate", quiet=quiet, unit=unit)

DEFAULT_PRIOR_SONAR_TO_CAMERA = Transform(rot_x(np.pi / 2), np.zeros(3))  # sonar +Y along camera +z


class PipelineError(ValueError):
    """The session cannot give observations; the message says why and what would help."""


@dataclass
class SessionStreams:
    """What the pipeline reads from a session, once."""

    root: Path
    session: Any
    stereo: Any  # StereoSessionReader
    stereo_frames: np.ndarray  # recorded frame indices
    stereo_times_s: np.ndarray  # host stamps, seconds since the session epoch
    sonar_times_s: np.ndarray
    sonar_ping_count: int
    calibration: Any  # sensors.zed.calibration.StereoCalibration
    poses: dict[int, Transform]  # stereo frame -> camera_to_world
    pose_source: str
    still: np.ndarray | None  # per stereo frame
    still_source: str
    vertical_aperture_deg: float | None = None
    notes: list[str] = field(default_factory=list)


# ------------------------------------------------------------------ reading a session
def _open(session_root: str | Path):
    from oaworkstation.recording.session import Session, SessionError

    try:
        session = Session(session_root)
    except SessionError as exc:
        raise PipelineError(str(exc)) from None
    for sensor in ("stereo", "sonar"):
        if not session.has(sensor):
            raise PipelineError(f"{session.root}: the session has no {sensor} stream; a calibration "
                                f"session needs stereo and sonar")
    return session


def _frame_metadata(stereo, position: int) -> dict:
    from oaworkstation.sensors.zed.exif import MetadataError

    try:
        return stereo.metadata(position)
    except MetadataError:
        return {}


POSE_SOURCES = ("auto", "ground-truth", "sdk", "slam")


def _ground_truth_poses(session, frames: np.ndarray, times_s: np.ndarray, metadata: list[dict]) -> dict:
    gt = session.ground_truth_trajectory()
    if gt is None:
        return {}
    ts, mats = gt
    poses = {}
    for f, t, md in zip(frames, times_s, metadata):
        t_true = (md.get("sim") or {}).get("t_s", t)
        k = int(np.clip(np.searchsorted(ts, t_true), 1, len(ts) - 1))
        a, b = ts[k - 1], ts[k]
        s = 0.0 if b <= a else float(np.clip((t_true - a) / (b - a), 0, 1))
        m = mats[k - 1] if s < 0.5 else mats[k]  # trajectory.csv is 100 Hz; stations are still
        poses[int(f)] = Transform.from_matrix(m)
    return poses


def _sdk_poses(frames: np.ndarray, metadata: list[dict]) -> dict:
    poses = {}
    for f, md in zip(frames, metadata):
        pose = (md.get("sdk_pose") or {}).get("camera_to_world")
        if pose is not None:
            try:
                poses[int(f)] = Transform.from_matrix(np.asarray(pose, dtype=float))
            except ValueError:
                continue
    return poses


def _slam_poses(session, quiet: bool = True) -> dict:
    from oaworkstation.errors import UsageError
    from oaworkstation.workflows.slam_session import slam_camera_poses

    try:
        return {int(f): Transform.from_matrix(m)
                for f, m in slam_camera_poses(session.root, quiet=quiet, command="calibrate").items()}
    except UsageError as exc:
        raise PipelineError(f"{session.root}: SLAM poses: {exc}") from None


def _load_poses(session, stereo, frames: np.ndarray, times_s: np.ndarray,
                metadata: list[dict], source: str = "auto", quiet: bool = True) -> tuple[dict[int, Transform], str]:
    """camera_to_world per stereo frame, and where it came from.

    "auto": the simulator's ground truth, else the ZED SDK pose in the EXIF, else the
    workstation's own visual SLAM on the session's stereo frames.
    """
    if source not in POSE_SOURCES:
        raise PipelineError(f"pose source {source!r} is not one of {', '.join(POSE_SOURCES)}")
    if source in ("auto", "ground-truth"):
        poses = _ground_truth_poses(session, frames, times_s, metadata)
        if poses:
            return poses, "simulator ground truth (ground_truth/trajectory.csv)"
        if source == "ground-truth":
            raise PipelineError(f"{session.root}: no ground truth (not a simulated session)")
    if source in ("auto", "sdk"):
        poses = _sdk_poses(frames, metadata)
        if poses:
            return poses, "ZED SDK pose (EXIF metadata)"
        if source == "sdk":
            raise PipelineError(f"{session.root}: no frame carries a ZED SDK pose (sdk_pose) in its metadata")
    poses = _slam_poses(session, quiet)
    if not poses:
        raise PipelineError(f"{session.root}: no camera poses: visual SLAM placed no stereo frame of the session "
                            f"(and it has neither ground truth nor ZED SDK poses)")
    return poses, f"visual SLAM on the session's stereo frames ({len(poses)} of {len(frames)} frames placed)"


def _stillness(session, stereo, stereo_times_s: np.ndarray, thresholds: StillnessThresholds,
               use_image_motion: bool = True, metadata: list[dict] | None = None,
               quiet: bool = True) -> tuple[np.ndarray | None, str]:
    """Per stereo frame: is the vehicle still? Telemetry (else the camera's IMU) AND image motion."""
    sources, still = [], None
    if session.has("telemetry"):
        try:
            states = [s for s in session.telemetry() if s.roll_deg is not None and s.yaw_deg is not None]
        except Exception as exc:  # a broken tlog must not stop a calibration that has images
            log.warning("telemetry unreadable (%s); stillness from images only", exc)
            states = []
        if len(states) > 2:
            t = np.array([(s.time_unix * 1e9 - session.epoch.wall_ns) * 1e-9 for s in states])
            depth = np.array([s.depth_m if s.depth_m is not None else 0.0 for s in states])
            st = still_from_telemetry(t, [s.roll_deg for s in states], [s.pitch_deg or 0.0 for s in states],
                                      [s.yaw_deg for s in states], depth, thresholds)
            still = still_at(stereo_times_s, t, st)
            sources.append("telemetry (attitude and depth rates)")
    if still is None and metadata is not None:
        imu = [(md.get("imu") or {}) for md in metadata]
        if imu and all("angular_velocity_radps" in m and "linear_acceleration_mps2" in m for m in imu):
            gyro = np.array([m["angular_velocity_radps"] for m in imu], dtype=float)
            acc = np.array([m["linear_acceleration_mps2"] for m in imu], dtype=float)
            # one IMU sample per frame is noisy: judge on the median over a few frames
            import scipy.ndimage as ndi

            k = max(3, int(round(thresholds.window_s / max(np.median(np.diff(stereo_times_s)), 1e-3))) | 1)
            gyro = ndi.median_filter(gyro, size=(k, 1), mode="nearest")
            acc = ndi.median_filter(acc, size=(k, 1), mode="nearest")
            imu_thr = StillnessThresholds(rate_deg_s=max(thresholds.rate_deg_s, 1.5), window_s=thresholds.window_s,
                                          min_station_s=thresholds.min_station_s)
            still = still_from_imu(stereo_times_s, gyro, acc, imu_thr, accel_tolerance_m_s2=0.15)
            sources.append("camera IMU (angular rate, specific force)")
    if use_image_motion and len(stereo) > 2:
        import cv2

        frames = []
        with _steps(len(stereo), "image motion", quiet) as progress:
            for i in range(len(stereo)):
                path = stereo.entries[i].left
                data = path.read_bytes()
                img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_4) if data else None
                if img is None:  # image_motion counts an undecodable frame as moving: never a station
                    log.warning("%s: cannot be decoded (%d bytes); counted as a moving frame", path, len(data))
                frames.append(img)
                progress.update()
        motion = image_motion(frames)
        st_img = still_from_image_motion(stereo_times_s, motion, thresholds)
        still = st_img if still is None else (still & st_img)
        sources.append("image motion")
    return still, " and ".join(sources) if sources else "none"


def read_streams(session_root: str | Path, *, stereo_calibration: str | Path | None = None,
                 thresholds: StillnessThresholds = StillnessThresholds(),
                 use_image_motion: bool = True, pose_source: str = "auto", quiet: bool = True) -> SessionStreams:
    """Open a session and read the listings, poses and stillness the pipeline needs (``quiet``: no
    progress on stderr)."""
    from oaworkstation.geometry.stereo import CalibrationError
    from oaworkstation.sensors.zed.calibration import load_calibration
    from oaworkstation.sensors.zed.exif import MetadataError

    session = _open(session_root)
    try:
        stereo = session.stereo()
    except MetadataError as exc:
        raise PipelineError(str(exc)) from None
    if len(stereo) == 0:
        raise PipelineError(f"{stereo.index_path}: no stereo frames")
    frames = stereo.frame_indices
    times = stereo.times_s(session.epoch.monotonic_ns)
    metadata = []
    with _steps(len(stereo), "frame metadata", quiet) as progress:
        for i in range(len(stereo)):
            metadata.append(_frame_metadata(stereo, i))
            progress.update()
    try:
        cal = load_calibration(stereo_calibration) if stereo_calibration is not None else stereo.calibration()
        res = next(((m.get("camera") or {}).get("resolution") for m in metadata if m.get("camera")), None)
        if res and getattr(cal, "resolution", res) != res:
            cal = cal.for_resolution(res)
    except CalibrationError as exc:
        raise PipelineError(f"stereo calibration: {exc}") from None
    sonar_times, aperture = [], None
    try:
        for rp in session.sonar_pings():
            sonar_times.append(session.time_s(rp.stamp.monotonic_ns))
            if aperture is None:
                mode = M750D_MODES.get(int(rp.ping.master_mode))
                aperture = mode.vertical_aperture_deg if mode else None
    except (OSError, ValueError) as exc:
        raise PipelineError(f"{session.file('sonar', 'log')}: {exc}") from None
    if not sonar_times:
        raise PipelineError(f"{session.file('sonar', 'log')}: no sonar pings")
    poses, pose_text = _load_poses(session, stereo, frames, times, metadata, pose_source, quiet)
    still, still_source = _stillness(session, stereo, times, thresholds, use_image_motion, metadata, quiet)
    return SessionStreams(Path(session_root), session, stereo, frames, times, np.asarray(sonar_times),
                          len(sonar_times), cal, poses, pose_text, still, still_source, aperture)


def session_pairs(streams: SessionStreams, *, tolerance_s: float = 0.050, stations_only: bool = True,
                  thresholds: StillnessThresholds = StillnessThresholds()) -> list[SyncPair]:
    """Synchronised pairs (stereo frame numbers, ping positions in the log), labelled by station."""
    if stations_only and streams.still is None:
        raise PipelineError(f"{streams.root}: no telemetry or images to tell where the vehicle is still; "
                            f"use all frames (stations_only=False / --all-frames)")
    pairs = synchronise(streams.stereo_times_s, streams.sonar_times_s, tolerance_s=tolerance_s,
                        still=streams.still, stations_only=stations_only, min_station_s=thresholds.min_station_s)
    # positions in the stereo listing -> recorded frame numbers
    return [SyncPair(int(streams.stereo_frames[p.stereo_frame]), p.sonar_ping, p.dt_s, p.station) for p in pairs]


def _station_frames(streams: SessionStreams, per_station: int,
                    thresholds: StillnessThresholds) -> list[int]:
    """Stereo frame numbers for the survey: a few per still station (or spread over all)."""
    frames = streams.stereo_frames
    if streams.still is None:
        idx = np.unique(np.linspace(0, len(frames) - 1, min(len(frames), 8 * per_station)).round().astype(int))
        return [int(frames[i]) for i in idx]
    labels = station_labels(streams.stereo_times_s, streams.still, min_station_s=thresholds.min_station_s)
    out: list[int] = []
    for st in sorted(set(labels) - {-1}):
        members = np.flatnonzero(labels == st)
        n = min(per_station, len(members))
        pick = members[np.unique(np.round((np.arange(n) + 0.5) * len(members) / n - 0.5).astype(int))]
        out.extend(int(frames[i]) for i in pick)
    return out


# ------------------------------------------------------------------ automatic marks
def _frame_position(streams: SessionStreams) -> dict[int, int]:
    return {int(f): i for i, f in enumerate(streams.stereo_frames)}


def detect_stereo_marks(streams: SessionStreams, frames: list[int], *, min_views: int = 2,
                        min_view_fraction: float = 0.35, quiet: bool = True) -> tuple[list[Mark], dict[int, np.ndarray]]:
    """Cylinder tops in the given stereo frames with proposed target ids.

    Ids: the tops triangulated in each frame are put into the world with the
    frame's pose and clustered; each cluster seen in ``min_views`` frames and in
    ``min_view_fraction`` of the frames of the most seen cluster is a target (a
    real target is seen wherever it is in view; a false match comes and goes),
    numbered by position (north, then east) so that re-runs agree.
    Returns the left/right marks and the cluster centres (rough world xyz).
    """
    from oaworkstation.vision.cylinders import detect_cylinder_tops, match_stereo

    pos = _frame_position(streams)
    found = []  # (frame, StereoCandidate, xyz_world)
    with _steps(len(frames), "cylinder tops in the survey frames", quiet) as progress:
        for f in frames:
            progress.update()
            if f not in streams.poses:
                continue
            frame = streams.stereo.load(pos[f])
            left = detect_cylinder_tops(frame.left)
            right = detect_cylinder_tops(frame.right)
            for cand in match_stereo(left, right, streams.calibration):
                found.append((f, cand, streams.poses[f].apply(cand.xyz_camera), int(frame.stamp.monotonic_ns)))
    if not found:
        return [], {}
    xyz = np.array([w for _, _, w, _ in found])
    labels = cluster_points(xyz, radius_m=0.045)
    clusters = []
    for k in set(labels):
        members = np.flatnonzero(labels == k)
        clusters.append((np.median(xyz[members], axis=0), members, len({found[i][0] for i in members})))
    most = max(c[2] for c in clusters)
    kept = [(c, m) for c, m, n in clusters if n >= max(min_views, min_view_fraction * most)]
    kept.sort(key=lambda c: (round(float(c[0][1]), 2), float(c[0][0])))
    marks, centres = [], {}
    for tid, (centre, members) in enumerate(kept, start=1):
        centres[tid] = centre
        seen = set()
        for i in members:
            f, cand, _, stamp = found[i]
            if f in seen:  # two candidates of one frame in one cluster: keep the first (largest)
                continue
            seen.add(f)
            for eye, ell in (("left", cand.left), ("right", cand.right)):
                marks.append(Mark(target=tid, frame=int(f), sensor=eye, position=ell.center, source="detected",
                                  refined=ell.center, sigma=(ell.sigma_px, ell.sigma_px),
                                  score=float(min(1.0, ell.fill)), stamp_ns=stamp))
    return marks, centres


def _rigid2d(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation r (2x2) and translation t with dst ~ r src + t (least squares)."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    h = (src - ms).T @ (dst - md)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, d]) @ u.T
    return r, md - r @ ms


def associate_echoes(predicted_fan: dict[int, np.ndarray], detected_fan: np.ndarray,
                     gate_m: float = 0.06) -> dict[int, int]:
    """Target id -> index of the detected echo, after a rigid 2D alignment in the fan plane.

    Every (target, echo) pair seeds a translation; the seed whose refined
    alignment matches the most targets (then the smallest residual) wins.
    """
    from scipy.optimize import linear_sum_assignment

    ids = sorted(predicted_fan)
    if not ids or len(detected_fan) == 0:
        return {}
    p = np.array([predicted_fan[i] for i in ids])
    q = np.asarray(detected_fan, dtype=float).reshape(-1, 2)
    best: tuple[int, float, dict[int, int]] = (0, np.inf, {})
    for a in range(len(p)):
        for b in range(len(q)):
            r, t = np.eye(2), q[b] - p[a]
            assign: dict[int, int] = {}
            for _ in range(4):
                moved = p @ r.T + t
                cost = np.linalg.norm(moved[:, None] - q[None], axis=-1)
                rows, cols = linear_sum_assignment(np.where(cost < gate_m * 2, cost, 1e3))
                pairs = [(i, j) for i, j in zip(rows, cols) if cost[i, j] < gate_m * 2]
                if len(pairs) >= 2:
                    r, t = _rigid2d(p[[i for i, _ in pairs]], q[[j for _, j in pairs]])
                elif pairs:
                    i, j = pairs[0]
                    t = q[j] - p[i] @ r.T
                moved = p @ r.T + t
                cost = np.linalg.norm(moved[:, None] - q[None], axis=-1)
                rows, cols = linear_sum_assignment(np.where(cost < gate_m, cost, 1e3))
                assign = {ids[i]: int(j) for i, j in zip(rows, cols) if cost[i, j] < gate_m}
            resid = float(sum(np.linalg.norm((p[ids.index(k)] @ r.T + t) - q[j]) for k, j in assign.items()))
            if len(assign) > best[0] or (len(assign) == best[0] and resid < best[1]):
                best = (len(assign), resid, assign)
    return best[2]


def _ping_images(streams: SessionStreams, positions: set[int]) -> dict[int, Any]:
    """The decoded pings at the given log positions (one pass over the log)."""
    out: dict[int, Any] = {}
    if not positions:
        return out
    last = max(positions)
    for k, rp in enumerate(streams.session.sonar_pings()):
        if k in positions:
            out[k] = rp
        if k >= last:
            break
    return out


def detect_sonar_marks(streams: SessionStreams, pairs: list[SyncPair], targets: dict[int, TargetEstimate], *,
                       prior_sonar_to_camera: Transform = DEFAULT_PRIOR_SONAR_TO_CAMERA,
                       gate_m: float = 0.06) -> tuple[list[Mark], dict[int, Any]]:
    """Cylinder echoes in the paired pings, with the surveyed targets' ids."""
    from oaworkstation.sonar.detect import echo_marks

    pings = _ping_images(streams, {p.sonar_ping for p in pairs})
    camera_to_sonar = prior_sonar_to_camera.inverse()
    marks = []
    for pair in pairs:
        rp = pings.get(pair.sonar_ping)
        pose = streams.poses.get(pair.stereo_frame)
        if rp is None or pose is None:
            continue
        world_to_camera = pose.inverse()
        pred = {tid: _fan_xy(camera_to_sonar.apply(world_to_camera.apply(est.xyz_world)))
                for tid, est in targets.items()}
        cands, ids = _matched_echoes(rp.ping, pred, gate_m)
        if cands:
            marks.extend(echo_marks(cands, frame=pair.sonar_ping, stamp_ns=int(rp.stamp.monotonic_ns), targets=ids))
    return marks, pings


def _fan_xy(points_sonar: np.ndarray) -> np.ndarray:
    """Fan-plane coordinates (range sin(azimuth), range cos(azimuth)) of sonar-frame points (..., 3)."""
    rng, az, _ = sonar_to_polar(np.asarray(points_sonar, float))
    return np.stack([rng * np.sin(az), rng * np.cos(az)], axis=-1)


def _matched_echoes(ping: Any, predicted_fan: dict[int, np.ndarray], gate_m: float) -> tuple[list, list[int]]:
    """The cylinder echoes of one ping that match the predicted targets, and their target ids."""
    from oaworkstation.sonar.detect import detect_cylinder_echoes

    cands = detect_cylinder_echoes(ping.image, ping.bearings_deg, ping.range_resolution_m)
    if not cands:
        return [], []
    matched = associate_echoes(predicted_fan, np.array([c.fan_xy for c in cands]), gate_m)
    return [cands[j] for j in matched.values()], list(matched)


# ------------------------------------------------------------------ moving segments (clock offset)
# Largest sonar-camera clock offset the echo association allows for (s). The targets' fan positions
# at a moving ping are predicted at the ping's stamp, so an offset moves every prediction by
# offset x its fan velocity: the rigid alignment absorbs the common shift and turn, the gate the rest.
MAX_CLOCK_OFFSET_S = 0.25
MIN_MOVING_MATCHES = 3  # a ping with fewer matched echoes cannot check the rigid alignment


INTERPOLATIONS = ("cubic", "linear")


class CameraPoseInterpolator:
    """camera_to_world at any camera-clock time between posed stereo frames.

    A moving ping's stamp falls between frames, and the clock offset needs the target's camera
    coordinates at that stamp and their rate. ``method`` "linear": SLERP of the rotation (scipy's
    Slerp) and linear position between the two neighbouring frames; "cubic" (default): scipy's
    RotationSpline and a cubic spline of the position through the frames of each run without a
    gap (runs of fewer than 4 frames stay linear). Measured on the 60 s pool-calibration session
    at 5 fps (target camera coordinates against the truth at the pings taken while moving):
    linear interpolation errs by 0.5 mm rms and biases an offset regressed from the matched pings
    by +4.6 ms (its error grows with the acceleration, which the pings that match three echoes
    do not sample evenly); cubic errs by 0.4 mm with a bias of +0.1 ms. A time outside the frames
    or inside a gap longer than ``max_gap_s`` (frames without a pose) is not covered.
    """

    def __init__(self, times_s: npt.ArrayLike, camera_to_world: npt.ArrayLike, max_gap_s: float,
                 method: str = "cubic"):
        from scipy.interpolate import CubicSpline
        from scipy.spatial.transform import Rotation, RotationSpline, Slerp

        if method not in INTERPOLATIONS:
            raise ValueError(f"method must be one of {', '.join(INTERPOLATIONS)}, got {method!r}")
        t = np.asarray(times_s, float).reshape(-1)
        m = np.asarray(camera_to_world, float).reshape(-1, 4, 4)
        if len(t) != len(m):
            raise ValueError(f"{len(t)} times for {len(m)} poses")
        order = np.argsort(t, kind="stable")
        t, m = t[order], m[order]
        keep = np.r_[True, np.diff(t) > 0]  # one pose per stamp
        t, m = t[keep], m[keep]
        if len(t) < 2:
            raise ValueError("pose interpolation needs posed frames at two distinct times at least")
        self.times_s = t
        self.max_gap_s = float(max_gap_s)
        self.method = method
        # runs of frames without a gap: a spline must not reach across a missing pose
        cuts = np.flatnonzero(np.diff(t) > self.max_gap_s) + 1
        self._runs: list[tuple[float, float, Any, Any]] = []
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(t)]):
            if b - a < 2:
                continue
            tt, rot, pos = t[a:b], Rotation.from_matrix(m[a:b, :3, :3]), m[a:b, :3, 3]
            if method == "cubic" and b - a >= 4:
                self._runs.append((tt[0], tt[-1], RotationSpline(tt, rot), CubicSpline(tt, pos, axis=0)))
            else:
                self._runs.append((tt[0], tt[-1], Slerp(tt, rot),
                                   lambda q, tt=tt, pos=pos: np.stack([np.interp(q, tt, pos[:, i]) for i in range(3)],
                                                                      axis=-1)))

    def covers(self, ts: npt.ArrayLike) -> np.ndarray:
        """Per time: inside a run of frames, none of them more than max_gap_s apart."""
        q = np.asarray(ts, float)
        out = np.zeros(q.shape, dtype=bool)
        for start, end, _, _ in self._runs:
            out |= (q >= start) & (q <= end)
        return out

    def matrices(self, ts: npt.ArrayLike) -> np.ndarray:
        """(n, 4, 4) camera_to_world at the times; a time no run covers takes the nearest run's end."""
        q = np.asarray(ts, float).reshape(-1)
        out = np.tile(np.eye(4), (len(q), 1, 1))
        if not self._runs:
            raise ValueError("no two posed frames lie within max_gap_s of each other")
        starts = np.array([r[0] for r in self._runs])
        ends = np.array([r[1] for r in self._runs])
        # the run each time falls in (or the nearest one)
        dist = np.maximum(starts[None] - q[:, None], 0) + np.maximum(q[:, None] - ends[None], 0)
        which = np.argmin(dist, axis=1)
        for k, (start, end, rotation, position) in enumerate(self._runs):
            sel = which == k
            if not sel.any():
                continue
            qq = np.clip(q[sel], start, end)
            out[sel, :3, :3] = rotation(qq).as_matrix()
            out[sel, :3, 3] = position(qq)
        return out

    def camera_coordinates(self, points_world: npt.ArrayLike, ts: npt.ArrayLike) -> np.ndarray:
        """(n, k, 3): the k world points in the camera frame at each of the n times."""
        p = np.asarray(points_world, float).reshape(-1, 3)
        camera_to_world = self.matrices(ts)
        r, c = camera_to_world[:, :3, :3], camera_to_world[:, :3, 3]
        return np.einsum("nji,nkj->nki", r, p[None] - c[:, None])

    def target_motion(self, points_world: npt.ArrayLike, ts: npt.ArrayLike,
                      step_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Camera coordinates (n, k, 3) at the times and their rate (n, k, 3) in m/s: the central
        difference of the interpolated pose over +-step_s (for "linear", one frame interval makes
        it the frames' second-order difference blended between frames; for "cubic" a small step
        is the spline's derivative)."""
        if not step_s > 0:
            raise ValueError(f"step_s must be positive, got {step_s}")
        ts = np.asarray(ts, float).reshape(-1)
        xyz = self.camera_coordinates(points_world, ts)
        ahead = self.camera_coordinates(points_world, ts + step_s)
        behind = self.camera_coordinates(points_world, ts - step_s)
        return xyz, (ahead - behind) / (2.0 * step_s)


    def target_acceleration(self, points_world: npt.ArrayLike, ts: npt.ArrayLike, step_s: float) -> np.ndarray:
        """(n, k, 3) second derivative of the camera coordinates (m/s^2): the central second
        difference of the interpolated pose over +-step_s."""
        if not step_s > 0:
            raise ValueError(f"step_s must be positive, got {step_s}")
        ts = np.asarray(ts, float).reshape(-1)
        return (self.camera_coordinates(points_world, ts + step_s) - 2.0 * self.camera_coordinates(points_world, ts)
                + self.camera_coordinates(points_world, ts - step_s)) / step_s ** 2


    def target_jerk(self, points_world: npt.ArrayLike, ts: npt.ArrayLike, step_s: float) -> np.ndarray:
        """(n, k, 3) third derivative of the camera coordinates (m/s^3): the central third
        difference of the interpolated pose over +-2 step_s."""
        if not step_s > 0:
            raise ValueError(f"step_s must be positive, got {step_s}")
        ts = np.asarray(ts, float).reshape(-1)

        def at(k: int) -> np.ndarray:
            return self.camera_coordinates(points_world, ts + k * step_s)

        return (at(2) - 2.0 * at(1) + 2.0 * at(-1) - at(-2)) / (2.0 * step_s ** 3)


def stereo_pose_interpolator(streams: SessionStreams,
                             method: str = "cubic") -> tuple[CameraPoseInterpolator, float]:
    """The interpolator over the session's posed stereo frames (at their host stamps) and the step
    of the velocity's central difference: the frame interval (median) for "linear", 1/40 of it
    for "cubic"."""
    pos = _frame_position(streams)
    posed = sorted((float(streams.stereo_times_s[pos[f]]), f) for f in streams.poses if f in pos)
    if len(posed) < 3:
        raise PipelineError(f"{streams.root}: {len(posed)} stereo frame(s) with a camera pose; the moving "
                            f"segments need at least 3")
    times = np.array([t for t, _ in posed])
    interval = float(np.median(np.diff(times)))
    if not interval > 0:
        raise PipelineError(f"{streams.root}: the posed stereo frames share one stamp")
    # a missing pose (a lost frame) leaves a gap the interpolation must not bridge
    interp = CameraPoseInterpolator(times, np.array([streams.poses[f].matrix for _, f in posed]),
                                    max_gap_s=1.5 * interval, method=method)
    return interp, interval if method == "linear" else interval / 40.0


def moving_ping_positions(streams: SessionStreams, interp: CameraPoseInterpolator, step_s: float,
                          exclude: Iterable[int] = ()) -> np.ndarray:
    """Log positions of the pings taken while the vehicle moves whose stamp (and +-2 step_s around it,
    the jerk's stencil) the stereo poses cover: not between two still frames, not among ``exclude``
    (the station pairs)."""
    t = streams.sonar_times_s
    ok = interp.covers(t) & interp.covers(t - 2 * step_s) & interp.covers(t + 2 * step_s)
    if streams.still is not None:
        order = np.argsort(streams.stereo_times_s, kind="stable")
        ts, still = streams.stereo_times_s[order], np.asarray(streams.still, bool)[order]
        k = np.clip(np.searchsorted(ts, t, side="right"), 1, len(ts) - 1)
        ok &= ~(still[k - 1] & still[k])
    excluded = [p for p in exclude if 0 <= p < len(ok)]
    ok[excluded] = False
    return np.flatnonzero(ok)


def _motion_gate(fan_xy: np.ndarray, fan_velocity: np.ndarray, gate_m: float, max_offset_s: float) -> float:
    """The association gate at a moving ping: ``gate_m`` plus how far an offset of up to
    ``max_offset_s`` moves the predictions apart beyond the rigid motion the alignment absorbs
    (the residual of the fan velocities after their mean and a turn about the centroid)."""
    if len(fan_xy) < 2:
        return gate_m
    d = fan_xy - fan_xy.mean(axis=0)
    v = fan_velocity - fan_velocity.mean(axis=0)
    perp = np.stack([-d[:, 1], d[:, 0]], axis=1)
    turn = float(np.sum(perp * v) / max(np.sum(d * d), 1e-12))
    residual = np.linalg.norm(v - turn * perp, axis=1)
    return gate_m + max_offset_s * float(residual.max())


def moving_observations(streams: SessionStreams, targets: dict[int, TargetEstimate], *, exclude_pings: set[int],
                        prior_sonar_to_camera: Transform = DEFAULT_PRIOR_SONAR_TO_CAMERA, gate_m: float = 0.06,
                        max_offset_s: float = MAX_CLOCK_OFFSET_S, convention: str = "opencv",
                        xyz_sigma_floor_m: float = 0.001, sonar_sigmas: str = "defaults",
                        interpolation: str = "cubic", quiet: bool = True) -> tuple[list, dict, list[str]]:
    """Observation rows of the pings taken while the vehicle moves, for the clock offset.

    Per ping: the camera pose at the ping's stamp interpolated between the stereo frames
    (:class:`CameraPoseInterpolator`, ``interpolation`` "cubic" or "linear"), the surveyed
    targets' camera coordinates there and their rate (``velocity_xyz_m_s``),
    and the cylinder echoes detected in the ping and associated with the targets predicted there
    (the gate allowing for an offset of up to ``max_offset_s``). Frame ids are "ping<k>" (the
    log position). Returns (rows, frame provenance, notes).
    """
    from oaworkstation.calibration.observations import Observation
    from oaworkstation.sonar.detect import echo_marks

    if not targets:
        return [], {}, []
    interp, step = stereo_pose_interpolator(streams, interpolation)
    positions = moving_ping_positions(streams, interp, step, exclude_pings)
    if len(positions) == 0:
        return [], {}, ["moving segments: no ping while the vehicle moves between posed stereo frames"]
    ids = sorted(targets)
    world = np.array([targets[i].xyz_world for i in ids])
    times = streams.sonar_times_s[positions]
    xyz_all, vel_all = interp.target_motion(world, times, step)
    acc_all = interp.target_acceleration(world, times, step)
    jerk_all = interp.target_jerk(world, times, step)
    poses = interp.matrices(times)
    camera_to_sonar = prior_sonar_to_camera.inverse()
    flip = OPENCV_FROM_PHOTOGRAMMETRIC if convention == "photogrammetric" else np.eye(3)
    index = {int(p): i for i, p in enumerate(positions)}
    rows: list = []
    frames: dict = {}
    few, speeds = 0, []
    with _steps(len(positions), "echoes in the moving pings", quiet, unit="ping") as progress:
        for k, rp in enumerate(streams.session.sonar_pings()):
            i = index.get(k)
            if i is None:
                if k > positions[-1]:
                    break
                continue
            progress.update()
            fan = _fan_xy(camera_to_sonar.apply(xyz_all[i]))
            fan_ahead = _fan_xy(camera_to_sonar.apply(xyz_all[i] + vel_all[i] * 0.01))
            gate = _motion_gate(fan, (fan_ahead - fan) / 0.01, gate_m, max_offset_s)
            cands, matched = _matched_echoes(rp.ping, {tid: fan[j] for j, tid in enumerate(ids)}, gate)
            if len(cands) < MIN_MOVING_MATCHES:
                few += 1
                continue
            frame_id = f"ping{k}"
            pose = Transform.from_matrix(poses[i])
            derivatives = {}
            for mark in echo_marks(cands, frame=k, stamp_ns=int(rp.stamp.monotonic_ns), targets=matched):
                j = ids.index(mark.target)
                _, cov_c = targets[mark.target].in_camera(pose)
                xyz_c = flip @ xyz_all[i, j]
                cov_c = flip @ cov_c @ flip.T + np.eye(3) * xyz_sigma_floor_m ** 2
                v_c = flip @ vel_all[i, j]
                derivatives[str(mark.target)] = {"acceleration_m_s2": (flip @ acc_all[i, j]).tolist(),
                                                 "jerk_m_s3": (flip @ jerk_all[i, j]).tolist()}
                speeds.append(float(np.linalg.norm(v_c)))
                mark_sigma = mark.sigma if sonar_sigmas == "marks" else None
                rows.append(Observation(
                    frame=frame_id, target=mark.target, range_m=float(mark.range_m),
                    azimuth_deg=float(mark.azimuth_deg), xyz_m=(float(xyz_c[0]), float(xyz_c[1]), float(xyz_c[2])),
                    cov_xyz_m2=cov_c,
                    sigma_range_m=float(mark_sigma[0]) if mark_sigma is not None else None,
                    sigma_azimuth_deg=float(mark_sigma[1]) if mark_sigma is not None else None,
                    velocity_xyz_m_s=(float(v_c[0]), float(v_c[1]), float(v_c[2])), time_s=float(times[i]),
                    source=f"detected echo of target {mark.target} in moving ping {k} (t = {times[i]:.3f} s)"))
            frames[frame_id] = {"sonar_ping": k, "time_s": float(times[i]), "station": -1, "moving": True,
                                "camera_to_world": poses[i].tolist(),
                                # per target, in the rows' convention: for chord_velocities
                                DERIVATIVES_KEY: derivatives, "derivatives_convention": convention,
                                "pose": f"interpolated between the stereo frames ({interpolation})"}
    notes = [f"moving segments: {len(frames)} of {len(positions)} pings while moving give {len(rows)} rows "
             f"(the others matched fewer than {MIN_MOVING_MATCHES} targets); target apparent speed median "
             f"{np.median(speeds) if speeds else 0.0:.3f} m/s, max {max(speeds, default=0.0):.3f} m/s"]
    if few:
        log.info("%d moving pings matched fewer than %d targets", few, MIN_MOVING_MATCHES)
    return rows, frames, notes


DERIVATIVES_KEY = "target_derivatives"  # frame provenance of a moving row: acceleration and jerk per target


def chord_velocities(observations: Any, clock_offset_s: float) -> Any:
    """The set with each moving row's velocity replaced by the mean velocity over the chord from
    the ping's instant to its stamp, for an offset of ``clock_offset_s``.

    The adjustment's model xyz_obs = lambda R P_S + T + offset * velocity holds exactly when the
    velocity is the chord's, (x(stamp) - x(stamp - offset)) / offset = v - offset/2 a + offset^2/6 j
    + ... (v, a, j at the stamp: the moving rows carry a and j in their frame's provenance). With
    the velocity at the stamp it errs by -offset^2/2 a, which biases the offset where the rows do
    not sample accelerating and braking evenly. Measured on the 30 s pool-calibration session with
    an 80 ms offset, regressing the truth's chords over the rows the session matched: velocity at
    the stamp -2.6 ms, at the midpoint (no jerk) -0.9 ms, the chord to third order +0.1 ms.
    Rows without derivatives are left as they are.
    """
    frames = getattr(observations, "frames", None) or {}
    flip = np.diag([1.0, -1.0, -1.0])
    rows, changed = [], False
    for o in observations.observations:
        prov = frames.get(o.frame) or {}
        der = (prov.get(DERIVATIVES_KEY) or {}).get(str(o.target))
        if o.velocity_xyz_m_s is None or der is None:
            rows.append(o)
            continue
        a, j = np.asarray(der["acceleration_m_s2"], float), np.asarray(der["jerk_m_s3"], float)
        if prov.get("derivatives_convention", observations.convention) != observations.convention:
            a, j = flip @ a, flip @ j
        v = np.asarray(o.velocity_xyz_m_s, float) - clock_offset_s / 2.0 * a + clock_offset_s ** 2 / 6.0 * j
        rows.append(replace(o, velocity_xyz_m_s=(float(v[0]), float(v[1]), float(v[2]))))
        changed = True
    return replace(observations, observations=rows) if changed else observations


CHORD_ITERATIONS = 3  # re-solves at most; they stop once the offset moves by less than 0.1 ms


def solve_observations(observations: Any, options: "SessionCalibrationOptions") -> Any:
    """The adjustment of a session's observations; with the clock offset, re-solved with the moving
    rows' chord velocities for the previous estimate (:func:`chord_velocities`) until the offset
    settles (each round leaves about the previous round's error over the offset of the velocity's
    error)."""
    from oaworkstation.calibration.adjustment import solve as solve_marks
    from oaworkstation.workflows.plate_echo import solve_with_plate_echo

    # with plate_echo the plate's echo onsets join (re-extracted with each estimate)
    solve: Any = solve_with_plate_echo if options.plate_echo else solve_marks
    calibration_options = options.calibration_options(observations)
    result = solve(observations, calibration_options)
    if not options.clock_offset:
        return result
    for _ in range(CHORD_ITERATIONS):
        offset = getattr(result, "clock_offset_s", None)
        if offset is None:
            return result
        refined = chord_velocities(observations, float(offset))
        if refined is observations:
            return result
        result = solve(refined, calibration_options)
        if abs(float(result.clock_offset_s) - float(offset)) < 1e-4:
            break
    return result


# ------------------------------------------------------------------ survey
def survey_targets(streams: SessionStreams, marks: MarkSet, *, default_sigma_px: float = 0.3,
                   min_frames: int = 2) -> tuple[dict[int, TargetEstimate], list[str]]:
    """World coordinates of every target marked in both images of at least ``min_frames`` frames."""
    cal = streams.calibration
    right_from_left = Transform(cal.rotation, cal.translation_m)
    by_target: dict[int, list[TargetObservation]] = {}
    for m in marks:
        if m.sensor not in ("left", "right"):
            continue
        pose = streams.poses.get(m.frame)
        if pose is None:
            continue
        sig = max(m.sigma[0], default_sigma_px) if m.sigma is not None else default_sigma_px
        by_target.setdefault(m.target, []).append(TargetObservation(m.frame, m.sensor, m.best, pose, sig))
    out, notes = {}, []
    for tid, obs in sorted(by_target.items()):
        frames = {o.frame for o in obs}
        if len(frames) < min_frames:
            notes.append(f"target {tid}: marked in {len(frames)} frame(s), at least {min_frames} needed; skipped")
            continue
        try:
            out[tid] = triangulate_target(tid, obs, cal.left, cal.right, right_from_left)
        except SurveyError as exc:
            notes.append(str(exc))
    return out, notes


# ------------------------------------------------------------------ public entry points
def detect_session_marks(session_root: str | Path, *, tolerance_s: float = 0.050, stations_only: bool = True,
                         per_station: int = 1, survey_frames_per_station: int = 4,
                         prior_sonar_to_camera: Transform | None = None, save: bool = False,
                         streams: SessionStreams | None = None,
                         stereo_calibration: str | Path | None = None, quiet: bool = True) -> MarkSet:
    """Automatic marks of a calibration session (both sensors, proposed ids), optionally saved."""
    streams = streams or read_streams(session_root, stereo_calibration=stereo_calibration, quiet=quiet)
    thresholds = StillnessThresholds()
    pairs = pick_per_station(session_pairs(streams, tolerance_s=tolerance_s, stations_only=stations_only,
                                           thresholds=thresholds), per_station) if stations_only else \
        session_pairs(streams, tolerance_s=tolerance_s, stations_only=False)
    if not pairs:
        raise PipelineError(f"{streams.root}: no synchronised sonar/stereo pairs"
                            + (" at still stations" if stations_only else "")
                            + f" within {tolerance_s * 1000:.0f} ms")
    frames = sorted(set(_station_frames(streams, survey_frames_per_station, thresholds))
                    | {p.stereo_frame for p in pairs})
    stereo_marks, _ = detect_stereo_marks(streams, frames, quiet=quiet)
    ms = MarkSet(stereo_marks, pairs=pairs)
    targets, notes = survey_targets(streams, ms)
    if not targets:
        raise PipelineError(f"{streams.root}: no opto-acoustic target found in both images of enough frames")
    sonar_marks, _ = detect_sonar_marks(streams, pairs, targets,
                                        prior_sonar_to_camera=prior_sonar_to_camera or DEFAULT_PRIOR_SONAR_TO_CAMERA)
    # a stereo "target" that never has an echo is not an opto-acoustic target (e.g. a bright
    # blotch on the plate): drop it, and number the rest 1..n in the same order
    echoed = sorted({m.target for m in sonar_marks})
    dropped = sorted(set(targets) - set(echoed))
    if dropped:
        notes.append(f"stereo candidate(s) {', '.join(map(str, dropped))} dropped: no sonar echo matched them")
    renumber = {old: new for new, old in enumerate(echoed, start=1)}
    ms = MarkSet([replace(m, target=renumber[m.target]) for m in stereo_marks + sonar_marks if m.target in renumber],
                 pairs=pairs)
    targets = {renumber[k]: replace(v, target=renumber[k]) for k, v in targets.items() if k in renumber}
    ms.meta = {"detector": "oaworkstation.workflows.calibrate_session.detect_session_marks", "pose_source": streams.pose_source,
               "stillness": streams.still_source, "tolerance_s": tolerance_s, "stations_only": stations_only,
               "targets": {str(k): v.to_dict() for k, v in targets.items()}, "notes": notes}
    if save:
        ms.save(streams.session.marks_path)
    return ms


def build_observations(session_root: str | Path, *, tolerance_s: float = 0.050, stations_only: bool = True,
                       per_station: int = 1, convention: str = "opencv", detect: str = "auto",
                       save_marks: bool = True, prior_sonar_to_camera: Transform | None = None,
                       stereo_calibration: str | Path | None = None, with_sonar_views: bool = True,
                       xyz_sigma_floor_m: float = 0.001, sonar_sigmas: str = "defaults",
                       pose_source: str = "auto", moving_segments: bool = False,
                       max_clock_offset_s: float = MAX_CLOCK_OFFSET_S, quiet: bool = True):
    """The opto-acoustic observations of a session (rows of OBS.csv plus provenance).

    ``detect``: "auto" detects marks when the session has none (and saves them
    to marks.json when ``save_marks``), "always" re-detects, "never" needs marks.
    Each row carries the survey's covariance of the target in that camera frame
    plus ``xyz_sigma_floor_m`` squared per axis: what the random model of the
    survey does not see (stereo calibration, detector bias, pose errors).
    ``sonar_sigmas`` "marks" passes each sonar mark's own uncertainty as the
    row's sigmas; "defaults" leaves them to the adjustment's a-priori settings.
    ``moving_segments`` adds the pings taken while the vehicle moves (:func:`moving_observations`,
    rows with ``velocity_xyz_m_s``, for the clock offset); pairs outside stations are then left
    to those rows.
    """
    from oaworkstation.calibration.observations import Observation, ObservationSet, SonarView
    from oaworkstation.measures.marks import MarksError

    if sonar_sigmas not in ("defaults", "marks"):
        raise ValueError(f"sonar_sigmas must be defaults or marks, got {sonar_sigmas!r}")
    if detect not in ("auto", "always", "never"):
        raise ValueError(f"detect must be auto, always or never, got {detect!r}")
    if convention not in ("opencv", "photogrammetric"):
        raise PipelineError(f"camera frame convention {convention!r} is not opencv or photogrammetric")
    streams = read_streams(session_root, stereo_calibration=stereo_calibration, pose_source=pose_source,
                           quiet=quiet)
    notes = [f"poses: {streams.pose_source}", f"stillness: {streams.still_source}"]
    marks_path = streams.session.marks_path
    try:
        marks = MarkSet.load_or_empty(marks_path) if detect != "always" else MarkSet()
        if detect == "always" and marks_path.exists():
            save_marks = False  # never replace an operator's file behind their back
    except MarksError as exc:
        raise PipelineError(str(exc)) from None
    had_marks = len(marks) > 0
    if not marks.select(sensor="sonar"):
        if detect == "never":
            raise PipelineError(f"{marks_path}: the session has no sonar marks (mark the targets, or detect them)")
        marks = detect_session_marks(session_root, tolerance_s=tolerance_s, stations_only=stations_only,
                                     per_station=per_station, prior_sonar_to_camera=prior_sonar_to_camera,
                                     streams=streams, save=False, quiet=quiet)
        notes.append(f"marks detected automatically ({len(marks.select(sensor='sonar'))} sonar, "
                     f"{len(marks.select(sensor='left'))} left, {len(marks.select(sensor='right'))} right)")
        if save_marks and not had_marks:
            try:
                marks.save(marks_path)
                notes.append(f"marks saved to {marks_path} for confirmation")
            except OSError as exc:
                notes.append(f"marks not saved ({marks_path}: {exc.strerror})")
        elif had_marks:
            notes.append(f"{marks_path} has marks but no sonar marks: used detected ones, the file is left as it was")
    else:
        notes.append(f"marks from {marks_path}")
        confirmed = marks.select(sensor="sonar", confirmed=True)
        if confirmed:
            unconfirmed = len(marks.select(sensor="sonar", confirmed=False))
            if unconfirmed:
                notes.append(f"{unconfirmed} unconfirmed sonar candidate(s) ignored")
            marks = MarkSet([m for m in marks if m.sensor != "sonar" or m.confirmed], pairs=marks.pairs,
                            meta=marks.meta)
    # marks from the GUI may carry no pairs: every synchronised pair (not only one per
    # station) can hold an operator's sonar mark
    pairs = marks.pairs or session_pairs(streams, tolerance_s=tolerance_s, stations_only=stations_only)
    targets, survey_notes = survey_targets(streams, marks)
    notes += survey_notes
    if not targets:
        raise PipelineError(f"{streams.root}: no target could be positioned from the stereo marks")
    ping_to_pair = {p.sonar_ping: p for p in pairs}
    flip = OPENCV_FROM_PHOTOGRAMMETRIC if convention == "photogrammetric" else np.eye(3)
    rows, frames, used_pings = [], {}, set()
    moving_pairs_skipped = 0
    for m in sorted(marks.select(sensor="sonar"), key=lambda m: (m.frame, m.target)):
        pair = ping_to_pair.get(m.frame)
        if pair is None:
            notes.append(f"sonar mark of target {m.target} in ping {m.frame}: not in a synchronised pair; skipped")
            continue
        if moving_segments and pair.station < 0:
            moving_pairs_skipped += 1  # a nearest-frame pair while moving: the interpolated rows replace it
            continue
        est = targets.get(m.target)
        pose = streams.poses.get(pair.stereo_frame)
        if est is None:
            notes.append(f"sonar mark of target {m.target} in ping {m.frame}: the target has no world position "
                         f"(not marked in enough stereo frames); skipped")
            continue
        if pose is None:
            notes.append(f"sonar mark of target {m.target} in ping {m.frame}: stereo frame {pair.stereo_frame} "
                         f"has no camera pose; skipped")
            continue
        xyz_c, cov_c = est.in_camera(pose)
        xyz_c, cov_c = flip @ xyz_c, flip @ cov_c @ flip.T + np.eye(3) * xyz_sigma_floor_m ** 2
        mark_sigma = m.sigma if sonar_sigmas == "marks" else None  # else the sonar model's
        rows.append(Observation(
            frame=pair.stereo_frame, target=m.target, range_m=float(m.range_m), azimuth_deg=float(m.azimuth_deg),
            xyz_m=(float(xyz_c[0]), float(xyz_c[1]), float(xyz_c[2])), cov_xyz_m2=cov_c,
            sigma_range_m=float(mark_sigma[0]) if mark_sigma is not None else None,
            sigma_azimuth_deg=float(mark_sigma[1]) if mark_sigma is not None else None,
            time_s=float(streams.sonar_times_s[pair.sonar_ping]) if 0 <= pair.sonar_ping < len(streams.sonar_times_s)
            else None,
            source=f"{marks_path.name} sonar mark (ping {m.frame}, target {m.target}, stereo frame "
                   f"{pair.stereo_frame})"))
        frames[pair.stereo_frame] = {"sonar_ping": pair.sonar_ping, "dt_s": pair.dt_s, "station": pair.station,
                                     "camera_to_world": pose.matrix.tolist()}
        used_pings.add(pair.sonar_ping)
    if moving_pairs_skipped:
        notes.append(f"{moving_pairs_skipped} sonar mark(s) of pairs outside stations left to the moving-segment rows")
    if moving_segments:
        moving_rows, moving_frames, moving_notes = moving_observations(
            streams, targets, exclude_pings=set(ping_to_pair), gate_m=0.06, max_offset_s=max_clock_offset_s,
            prior_sonar_to_camera=prior_sonar_to_camera or DEFAULT_PRIOR_SONAR_TO_CAMERA, convention=convention,
            xyz_sigma_floor_m=xyz_sigma_floor_m, sonar_sigmas=sonar_sigmas, quiet=quiet)
        notes += moving_notes
    views = None
    if with_sonar_views and rows:
        views = []
        pings = _ping_images(streams, used_pings)
        for ping_pos in sorted(used_pings):
            rp = pings.get(ping_pos)
            if rp is None:
                continue
            pair = ping_to_pair[ping_pos]
            mk = {m.target: (float(m.range_m), float(m.azimuth_deg)) for m in marks.select(sensor="sonar", frame=ping_pos)}
            views.append(SonarView(frame=pair.stereo_frame, intensity=np.asarray(rp.ping.image),
                                   bearings_deg=np.asarray(rp.ping.bearings_deg, float),
                                   range_resolution_m=float(rp.ping.range_resolution_m), marks=mk,
                                   title=f"stereo frame {pair.stereo_frame}, ping {ping_pos}, station {pair.station}"))
    for tid, est in sorted(targets.items()):
        s = est.sigma_xyz_m * 1000
        notes.append(f"target {tid}: world ({est.xyz_world[0]:.4f}, {est.xyz_world[1]:.4f}, {est.xyz_world[2]:.4f}) m "
                     f"+- ({s[0]:.1f}, {s[1]:.1f}, {s[2]:.1f}) mm from {est.n_views} frames, rms {est.rms_px:.2f} px")
    if moving_segments:
        rows += moving_rows
        frames.update(moving_frames)
    return ObservationSet(rows, convention=convention, source=str(streams.root), frames=frames, sonar_views=views,
                          vertical_aperture_deg=streams.vertical_aperture_deg, notes=notes)


# --------------------------------------------------------------------------- the whole session calibration
@dataclass(frozen=True)
class SessionCalibrationOptions:
    """Everything that decides a session's calibration; read from the settings by from_settings."""

    tolerance_s: float = 0.050
    stations_only: bool = True
    per_station: int = 1
    detect: str = "auto"
    convention: str = "opencv"
    default_vertical_aperture_deg: float = 20.0  # when the session does not say (its sonar mode does)
    vertical_aperture_deg: float | None = None  # an explicit value overrides the session's
    pose_source: str = "auto"  # auto (ground truth, else ZED SDK, else SLAM), ground-truth, sdk, slam
    # estimate the sonar-camera clock offset: the pings while the vehicle moves join the calibration
    clock_offset: bool = False
    # the plate's echo onset per beam as observations of the sonar's tilt (workflows/plate_echo.py)
    plate_echo: bool = False
    adjustment: dict = field(default_factory=dict)  # CalibrationOptions fields, aperture excepted

    @classmethod
    def from_settings(cls, settings: Any, **overrides: Any) -> "SessionCalibrationOptions":
        """The options the calibration.* settings describe; overrides (None values ignored) win."""
        adjustment = {"sigma_range_m": settings["calibration.sigma_range_m"],
                      "sigma_azimuth_deg": settings["calibration.sigma_azimuth_deg"],
                      "sigma_xyz_m": settings["calibration.sigma_xyz_m"],
                      "fix_scale": bool(settings["calibration.fix_scale"]),
                      "critical_w": settings["calibration.critical_w"],
                      "bound_elevations": settings["calibration.bound_elevations"]}
        adjustment.update({k: v for k, v in overrides.pop("adjustment", {}).items() if v is not None})
        fields_ = {"tolerance_s": settings["calibration.sync_tolerance_s"],
                   "stations_only": bool(settings["calibration.stations_only"]),
                   "convention": settings["calibration.camera_frame"],
                   "default_vertical_aperture_deg": settings["calibration.vertical_aperture_deg"],
                   "clock_offset": bool(settings["calibration.estimate_clock_offset"]),
                   "plate_echo": bool(settings["calibration.plate_echo"])}
        fields_.update({k: v for k, v in overrides.items() if v is not None})
        return cls(adjustment=adjustment, **fields_)

    def calibration_options(self, observations: Any) -> Any:
        from oaworkstation.calibration.adjustment import CalibrationOptions

        aperture = (self.vertical_aperture_deg or getattr(observations, "vertical_aperture_deg", None)
                    or self.default_vertical_aperture_deg)
        extra: dict[str, Any] = {"estimate_clock_offset": True} if self.clock_offset else {}
        return CalibrationOptions(vertical_aperture_deg=aperture, **self.adjustment, **extra)


def session_observations(session_root: str | Path, options: SessionCalibrationOptions, *,
                         quiet: bool = True) -> Any:
    """The observation set of a session under these options (the opencv convention, then converted);
    ``quiet=False`` shows the progress of the long steps on stderr."""
    obs = build_observations(session_root, tolerance_s=options.tolerance_s, stations_only=options.stations_only,
                             per_station=options.per_station, detect=options.detect,
                             pose_source=options.pose_source, moving_segments=options.clock_offset, quiet=quiet)
    return obs.to_convention(options.convention) if options.convention != "opencv" else obs


def write_calibration_outputs(result: Any, out: str | Path, *, source: str | None = None) -> dict[str, Path]:
    """calibration.json, report.html and report.pdf, made in a staging folder beside out and moved in
    only when all three exist: an interrupted or failed run leaves out as it was."""
    import os
    import shutil
    import tempfile

    from oaworkstation.calibration.calibration_file import write_calibration_json
    from oaworkstation.calibration.report import write_report

    out = Path(out)
    anchor = out
    while not anchor.exists():
        anchor = anchor.parent
    if not anchor.is_dir():
        raise NotADirectoryError(f"{anchor}: not a folder")
    stage = Path(tempfile.mkdtemp(prefix=".oaw-calibrate-", dir=anchor))
    names = ("calibration.json", "report.html", "report.pdf")
    try:
        write_calibration_json(result, stage / "calibration.json", source=source)
        write_report(result, stage)
        out.mkdir(parents=True, exist_ok=True)
        for name in names:
            os.replace(stage / name, out / name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return {name: out / name for name in names}


def calibrate_session(session_root: str | Path, options: SessionCalibrationOptions, out: str | Path, *,
                      quiet: bool = True) -> Any:
    """Observations -> Helmert adjustment -> calibration.json + report in out; returns the result."""
    obs = session_observations(session_root, options, quiet=quiet)
    result = solve_observations(obs, options)
    write_calibration_outputs(result, out, source=str(Path(session_root).resolve()))
    return result


def suggest_station_pairs(session_root: str | Path, options: SessionCalibrationOptions) -> tuple[list, str]:
    """The synchronised (stereo, sonar) pairs the solve will use, one per station, and where the
    stillness came from (telemetry, IMU or image motion)."""
    streams = read_streams(session_root)
    pairs = session_pairs(streams, tolerance_s=options.tolerance_s,
                          stations_only=options.stations_only and streams.still is not None)
    return pick_per_station(pairs, options.per_station), streams.still_source
