"""Pilot-assist pipelines: detection and tracking on a session, a sonar log, an image sequence or a simulation.

Outputs (``write_outputs``, all into a temporary folder beside ``out`` that is
renamed at the end, so nothing half-written is left):

- tracks.csv: time_s, track_id, status, range_m, bearing_deg, x_m, y_m, z_m,
  vx_m_s, vy_m_s, sigma_xy_m (every live track on every ping);
- detections.csv: time_s, ping, range_m, bearing_deg, x_m, y_m, peak, snr_db,
  extent_m, shadow, track_id (the track the detection updated, or empty);
- track_summary.json: pings, detections, confirmed_tracks and, with a ground
  truth, targets, detected_targets, pd, false_tracks_per_min, id_switches,
  position_rmse_m (plus the figures behind them).

Poses: a simulated run uses the true sonar pose with a little noise (what a
tracking SLAM gives); a session uses its telemetry's heading, attitude and depth
with dead reckoning of the reported velocity (none reported: the vehicle is
taken as holding its position); an image sequence or a bare sonar log is a
stationary sonar.
"""

from __future__ import annotations

import csv
import glob as globmod
import io
import json
import math
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from oaworkstation.errors import UsageError
from oaworkstation.fileio import write_json_atomic, write_text_atomic
from oaworkstation.geometry.transforms import Transform
from oaworkstation.progress import Progress
from oaworkstation.tracking.detection import DetectorConfig, detect, validate_polar
from oaworkstation.tracking.pipeline import PilotAssist, PingResult
from oaworkstation.tracking.profile import ProfileConfig, obstacle_profile

TRACK_COLUMNS = ("time_s", "track_id", "status", "range_m", "bearing_deg", "x_m", "y_m", "z_m", "vx_m_s",
                 "vy_m_s", "sigma_xy_m")
DETECTION_COLUMNS = ("time_s", "ping", "range_m", "bearing_deg", "x_m", "y_m", "peak", "snr_db", "extent_m",
                     "shadow", "track_id")


# --- what a run accumulates -------------------------------------------------------------
@dataclass
class TrackRun:
    track_rows: list[dict] = field(default_factory=list)
    detection_rows: list[dict] = field(default_factory=list)
    pings: int = 0
    confirmed_ids: set = field(default_factory=set)
    warnings: list[dict] = field(default_factory=list)   # one per ping with the warning on
    summary_extra: dict = field(default_factory=dict)

    def add(self, k: int, res: PingResult) -> None:
        self.pings += 1
        by_det = {t.last_detection: t.id for t in res.tracks if t.updated}
        det = res.detections
        for j in range(len(det)):
            self.detection_rows.append({
                "time_s": res.time_s, "ping": k, "range_m": float(det.range_m[j]),
                "bearing_deg": float(det.bearing_deg[j]), "x_m": float(res.measurements.xy[j, 0]),
                "y_m": float(res.measurements.xy[j, 1]), "peak": float(det.peak[j]), "snr_db": float(det.snr_db[j]),
                "extent_m": float(det.extent_m[j]), "shadow": float(det.shadow[j]), "track_id": by_det.get(j, "")})
        self.track_rows.extend(res.track_rows)
        self.confirmed_ids.update(t.id for t in res.tracks if t.confirmed)
        if res.collision.warning:
            self.warnings.append({"time_s": res.time_s, "reason": res.collision.reason,
                                  "nearest_m": res.collision.nearest_m})

    def summary(self) -> dict:
        return {"pings": self.pings, "detections": len(self.detection_rows),
                "confirmed_tracks": len(self.confirmed_ids), "warning_pings": len(self.warnings),
                **self.summary_extra}


def _csv_text(rows: list[dict], columns: tuple[str, ...]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_fmt(r.get(c, "")) for c in columns])
    return buf.getvalue()


def _fmt(v) -> str:
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.4f}"
    return str(v)


def write_outputs(run: TrackRun, out_dir: str | Path) -> Path:
    """tracks.csv, detections.csv, track_summary.json into ``out_dir`` (built beside it, then renamed)."""
    out = Path(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        write_text_atomic(tmp / "tracks.csv", _csv_text(run.track_rows, TRACK_COLUMNS), fsync=False)
        write_text_atomic(tmp / "detections.csv", _csv_text(run.detection_rows, DETECTION_COLUMNS), fsync=False)
        write_json_atomic(tmp / "track_summary.json", run.summary(), trailing_newline=True)
        if out.exists():
            old = out.with_name(f".{out.name}.old")
            if old.exists():
                shutil.rmtree(old)
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


# --- simulated open-water approach ----------------------------------------------------
@dataclass
class ApproachResult:
    run: TrackRun
    summary: dict
    scenario: object


def run_simulated_approach(seed: int = 0, wall: bool = False, n_targets: int | None = None,
                           duration_s: float | None = None, fish: bool = True, assist: PilotAssist | None = None,
                           pose_noise_m: float = 0.02, pose_noise_deg: float = 0.2,
                           ping_rate_hz: float | None = None, start_distance_m: float = 30.0) -> ApproachResult:
    """Render and process the `open-water-approach` scenario ping by ping (no files); score it.

    The pose given to the tracker is the true sonar pose with white noise of
    ``pose_noise_m`` / ``pose_noise_deg`` (what a tracking SLAM would give).
    """
    from oaworkstation.sim.open_water import OpenWaterScenario, OpenWaterSonarRenderer

    sc = OpenWaterScenario.from_preset(seed=seed, wall=wall, n_targets=n_targets, fish=fish, duration_s=duration_s,
                                       start_distance_m=start_distance_m)
    if ping_rate_hz:
        sc.ping_rate_hz = float(ping_rate_hz)
    renderer = OpenWaterSonarRenderer(sc.world, seed=seed)
    pa = assist or PilotAssist()
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x9053]))
    run = TrackRun()
    scorer = _Scorer(sc)
    for k, t in enumerate(sc.ping_times()):
        s2w = sc.sonar_to_world(t)
        noisy = Transform(s2w.rotation @ _small_rotation(rng, pose_noise_deg),
                          s2w.translation + rng.normal(0.0, pose_noise_m, 3))
        img = renderer.render(s2w, sc.range_at(t), t)
        samples = img.samples(8)
        vel = sc.velocity_world(t)
        heading = math.degrees(sc.trajectory.body_state([t])[1][0][2])
        res = pa.process(float(t), samples, img.bearings_deg, img.range_resolution_m, noisy, heading, vel)
        run.add(k, res)
        scorer.add(float(t), res, s2w.translation[:2])
    summary = scorer.summary(run)
    run.summary_extra.update(summary)
    return ApproachResult(run, run.summary(), sc)


def _small_rotation(rng: np.random.Generator, sigma_deg: float) -> np.ndarray:
    from oaworkstation.geometry.rotations import opk_to_matrix

    w, p, k = rng.normal(0.0, math.radians(sigma_deg), 3)
    return opk_to_matrix(w, p, k)


class _Scorer:
    """Ground-truth scoring of a simulated run (Pd, false tracks, id switches, RMSE, warnings).

    ``tracker_to_world_xy``: where the tracker's frame origin lies in the ground truth's
    (zero in memory; a session's dead-reckoned frame starts at the vehicle's first position).
    """

    def __init__(self, scenario, tracker_to_world_xy: np.ndarray | None = None):
        self.sc = scenario
        self.offset_xy = np.zeros(2) if tracker_to_world_xy is None else np.asarray(tracker_to_world_xy, float)
        self.targets = list(scenario.world.targets)
        self.rocks = np.array([r.position_world[:2] for r in scenario.world.rocks]).reshape(-1, 2)
        self.pd_pairs = {t.id: [0, 0] for t in self.targets}
        self.assoc: dict[int, list[int]] = {t.id: [] for t in self.targets}  # track ids over pings
        self.track_truth: dict[int, list[str]] = {}   # track id -> per-ping label while confirmed
        self.errors: list[tuple[float, float]] = []   # (error, range)
        self.warn_first: dict | None = None
        self.duration = 0.0

    def add(self, t: float, res: PingResult, sonar_xy: np.ndarray) -> None:
        """One ping at ground-truth time ``t``; ``sonar_xy``: the true sonar position (world)."""
        self.duration = t
        det_xy = res.measurements.xy + self.offset_xy
        for tgt in self.targets:
            inside, rng, _, _ = self.sc.in_fan(t, tgt.position_world)
            if not inside:
                continue
            self.pd_pairs[tgt.id][1] += 1
            lim = 0.5 + 0.03 * rng
            if det_xy.shape[0] and np.min(np.hypot(*(det_xy - tgt.position_world[:2]).T)) <= lim:
                self.pd_pairs[tgt.id][0] += 1
        conf = [_Placed(tr, self.offset_xy) for tr in res.tracks if tr.confirmed]
        school = self.sc.world.school.positions(t)[:, :2] if self.sc.world.school is not None else np.zeros((0, 2))
        for tr in conf:
            label = "false"
            best = None
            for tgt in self.targets:
                d = float(np.hypot(*(tr.x[:2] - tgt.position_world[:2])))
                rng = float(np.hypot(*(tgt.position_world[:2] - sonar_xy)))
                if d <= 1.0 + 0.05 * rng and (best is None or d < best[0]):
                    best = (d, tgt, rng)
            if best is not None:
                label = f"target{best[1].id}"
            elif self.rocks.size and np.min(np.hypot(*(self.rocks - tr.x[:2]).T)) <= 1.0:
                label = "rock"
            elif school.size and np.min(np.hypot(*(school - tr.x[:2]).T)) <= 2.0:
                label = "fish"
            self.track_truth.setdefault(tr.id, []).append(label)
        # per target: the nearest confirmed track within the association distance
        for tgt in self.targets:
            cands = [(float(np.hypot(*(tr.x[:2] - tgt.position_world[:2]))), tr) for tr in conf]
            if not cands:
                continue
            d, tr = min(cands, key=lambda c: c[0])
            rng = float(np.hypot(*(tgt.position_world[:2] - sonar_xy)))
            if d <= 1.0 + 0.05 * rng:
                self.assoc[tgt.id].append(tr.id)
                if tr.updated:
                    self.errors.append((d, rng))
        if res.collision.warning and self.warn_first is None:
            self.warn_first = {"time_s": t, "reason": res.collision.reason, "nearest_m": res.collision.nearest_m}
            if self.sc.world.wall is not None:
                self.warn_first["wall_distance_m"] = float(self.sc.world.wall.distance(
                    self.sc.sonar_to_world(t).translation))

    def summary(self, run: TrackRun) -> dict:
        det_pairs = sum(v[0] for v in self.pd_pairs.values())
        all_pairs = sum(v[1] for v in self.pd_pairs.values())
        labels = {tid: max(set(ls), key=ls.count) for tid, ls in self.track_truth.items()}
        false_ids = [tid for tid, lab in labels.items() if lab in ("false", "fish")]
        fish_ids = [tid for tid, lab in labels.items() if lab == "fish"]
        rock_ids = [tid for tid, lab in labels.items() if lab == "rock"]
        minutes = max(self.duration, 1e-9) / 60.0
        switches = {tid: sum(1 for a, b in zip(ids, ids[1:]) if a != b) for tid, ids in self.assoc.items()}
        err = np.array([e for e, _ in self.errors]) if self.errors else np.zeros(0)
        rng = np.array([r for _, r in self.errors]) if self.errors else np.zeros(0)
        norm = err / (0.02 * rng + 0.05) if err.size else err
        detected = [tid for tid, ids in self.assoc.items() if ids]
        out = {
            "targets": len(self.targets), "detected_targets": len(detected),
            "pd": det_pairs / all_pairs if all_pairs else None,
            "pd_per_target": {str(k): (v[0] / v[1] if v[1] else None) for k, v in self.pd_pairs.items()},
            "in_fan_pings_per_target": {str(k): v[1] for k, v in self.pd_pairs.items()},
            "false_tracks": len(false_ids), "fish_tracks": len(fish_ids), "rock_tracks": len(rock_ids),
            "false_tracks_per_min": len(false_ids) / minutes,
            "false_tracks_per_min_incl_rocks": (len(false_ids) + len(rock_ids)) / minutes,
            "id_switches": int(sum(switches.values())),
            "position_rmse_m": float(np.sqrt(np.mean(err ** 2))) if err.size else None,
            "position_rmse_over_bound": float(np.sqrt(np.mean(norm ** 2))) if err.size else None,
            "position_error_max_over_bound": float(np.max(norm)) if err.size else None,
            "duration_s": self.duration, "first_warning": self.warn_first,
            "wall": self.sc.world.wall is not None, "seed": self.sc.seed,
            "range_steps_s": [float(v) for v in self.sc.range_times_s],
            "target_track_ids": {str(k): sorted(set(v)) for k, v in self.assoc.items()},
        }
        return out


class _Placed:
    """A track seen in the ground truth's frame (its position shifted; id and status as they are)."""

    def __init__(self, track, offset_xy: np.ndarray):
        self.id, self.updated = track.id, track.updated
        self.x = np.asarray(track.x, dtype=float).copy()
        self.x[:2] += offset_xy


# --- inputs: image sequences, sonar logs, sessions ------------------------------------------
@dataclass
class PolarFrame:
    """One polar image with its axes (what every input is turned into)."""

    name: str
    time_s: float
    image: np.ndarray
    bearings_deg: np.ndarray
    range_resolution_m: float
    first_range_m: float | None = None   # row 0's centre (None: half a bin, the Oculus convention)
    sonar_to_world: Transform | None = None
    heading_deg: float | None = None
    velocity_world: np.ndarray | None = None
    truth_time_s: float | None = None    # simulated sessions: the simulation's time of the ping


def read_bearing_table(path: str | Path, n_beams: int | None = None) -> np.ndarray:
    """Bearings in degrees, one per column: numbers separated by commas, spaces or newlines."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"{path}: cannot read the bearing table ({exc})") from None
    vals = []
    for i, tok in enumerate(text.replace(",", " ").split()):
        try:
            v = float(tok)
        except ValueError:
            raise UsageError(f"{path}: entry {i + 1} ({tok!r}) is not a number") from None
        if not math.isfinite(v):
            raise UsageError(f"{path}: entry {i + 1} is not finite")
        vals.append(v)
    b = np.asarray(vals)
    if b.size < 2:
        raise UsageError(f"{path}: a bearing table needs at least 2 entries, found {b.size}")
    if not np.all(np.diff(b) > 0):
        i = int(np.flatnonzero(np.diff(b) <= 0)[0])
        raise UsageError(f"{path}: bearings must increase strictly; entry {i + 2} ({b[i + 1]}) is not above "
                         f"entry {i + 1} ({b[i]})")
    if n_beams is not None and b.size != n_beams:
        raise UsageError(f"{path}: {b.size} bearings for images of {n_beams} columns")
    return b


def check_image_geometry(fov_deg: float | None, min_range_m: float, max_range_m: float) -> None:
    """The command line's polar-image axes, checked before any image is read."""
    if fov_deg is not None and not (math.isfinite(fov_deg) and fov_deg > 0):
        raise UsageError(f"--fov-deg must be positive, got {fov_deg:g}")
    if fov_deg is not None and fov_deg >= 360:
        raise UsageError(f"--fov-deg must be below 360, got {fov_deg:g}")
    if not (math.isfinite(min_range_m) and min_range_m >= 0):
        raise UsageError(f"--min-range must be >= 0, got {min_range_m:g}")
    if not (math.isfinite(max_range_m) and min_range_m < max_range_m):
        raise UsageError(f"--min-range ({min_range_m:g}) must be below --max-range ({max_range_m:g})")


def image_frames(pattern: str, fov_deg: float | None, min_range_m: float, max_range_m: float,
                 bearings_file: str | Path | None = None, fps: float = 1.0) -> Iterator[PolarFrame]:
    """Polar images matching ``pattern`` (sorted): rows = range bins from R0 to R1, columns = beams.

    Every image must have the first one's size; a file that is no image stops the run
    with its name. Bearings: linear over the fov, or the table in ``bearings_file``.
    """
    import cv2

    check_image_geometry(fov_deg if bearings_file is None else (fov_deg or 1.0), min_range_m, max_range_m)
    if fov_deg is None and bearings_file is None:
        raise UsageError("polar images need a field of view (--fov-deg) or a bearing table (--bearings)")
    if not (math.isfinite(fps) and fps > 0):
        raise UsageError(f"--fps must be positive, got {fps:g}")
    paths = sorted(globmod.glob(str(pattern)))
    if not paths:
        raise UsageError(f"no file matches {pattern!r}")
    bearings = None
    shape = None
    for k, p in enumerate(paths):
        img = cv2.imread(p, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise UsageError(f"{p}: not an image (cannot be decoded)")
        if img.ndim == 3:
            img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2GRAY)
        if img.ndim != 2 or img.shape[0] < 2 or img.shape[1] < 2:
            raise UsageError(f"{p}: a polar image needs at least 2 rows and 2 columns, got {img.shape}")
        if shape is None:
            shape = img.shape
            if bearings_file is not None:
                bearings = read_bearing_table(bearings_file, img.shape[1])
            else:
                assert fov_deg is not None  # checked above: no bearing table, so a field of view
                bearings = np.linspace(-fov_deg / 2.0, fov_deg / 2.0, img.shape[1])
        elif img.shape != shape:
            raise UsageError(f"{p}: {img.shape[1]}x{img.shape[0]} pixels, but the sequence started with "
                             f"{shape[1]}x{shape[0]} ({paths[0]})")
        res = (max_range_m - min_range_m) / (img.shape[0] - 1)
        assert bearings is not None  # set with the first image's shape
        yield PolarFrame(Path(p).name, k / fps, img, bearings, res, first_range_m=min_range_m)


def oculus_frames(path: str | Path) -> Iterator[PolarFrame]:
    """The pings of an .oculus log or a raw Oculus byte stream (a stationary sonar)."""
    import sys

    from oaworkstation.sensors.oculus.log import LogError, ReadReport, read_pings

    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{path}: is a folder, not a sonar file")
    if not path.is_file():
        raise UsageError(f"{path}: no such file")
    report = ReadReport(str(path), quiet=True)  # the damage is said here, in one line
    k = -1
    try:
        t0 = None
        for k, rp in enumerate(read_pings(path, report)):
            p = rp.ping
            wall = rp.stamp.wall_ns * 1e-9
            if t0 is None:
                t0 = wall
            t = (wall - t0) if wall > 0 else k * 0.1
            yield PolarFrame(f"{path.name}#{k}", t, np.asarray(p.image), np.asarray(p.bearings_deg, dtype=float),
                             float(p.range_resolution_m))
    except LogError as exc:
        raise UsageError(str(exc)) from None
    damage = report.damage()
    if damage and damage.startswith(f"{path}: "):
        damage = damage[len(f"{path}: "):]
    if k < 0:
        raise UsageError(f"{path}: no ping in the file" + (f" ({damage})" if damage else ""))
    if damage:
        print(f"warning: {path}: {k + 1} pings read; {damage}", file=sys.stderr)


def detect_frames(frames: Iterable[PolarFrame], detector: DetectorConfig | None = None,
                  profile: ProfileConfig | None = None) -> Iterator[dict]:
    """One JSON-ready record per frame: {"image", "detections": [...], "profile": [...]}."""
    cfg = detector or DetectorConfig()
    for f in frames:
        try:
            validate_polar(f.image, f.bearings_deg, f.range_resolution_m)
        except ValueError as exc:
            raise UsageError(f"{f.name}: {exc}") from None
        det = detect(f.image, f.bearings_deg, f.range_resolution_m, cfg, keep_normalised=True,
                     first_range_m=f.first_range_m)
        prof = obstacle_profile(det, f.range_resolution_m, cfg.min_range_m, profile)
        yield {"image": f.name,
               "detections": [{k: d[k] for k in ("range_m", "bearing_deg", "peak", "snr_db", "extent_m")}
                              for d in det.records()],
               "profile": [None if not math.isfinite(v) else round(float(v), 4) for v in prof]}


def track_frames(frames: Iterable[PolarFrame], assist: PilotAssist | None = None,
                 progress: Progress | None = None,
                 on_ping: Callable[[PolarFrame, PingResult], None] | None = None) -> TrackRun:
    """Detection and tracking over frames; frames without a pose are a stationary sonar at the origin.

    ``on_ping(frame, result)`` sees every ping's result (the ground-truth scoring of a session).
    """
    pa = assist or PilotAssist()
    run = TrackRun()
    still = Transform.identity()
    last_t = None
    for k, f in enumerate(frames):
        if last_t is not None and f.time_s < last_t:
            raise UsageError(f"{f.name}: time {f.time_s:.3f} s goes back from {last_t:.3f} s")
        last_t = f.time_s
        try:
            validate_polar(f.image, f.bearings_deg, f.range_resolution_m)
        except ValueError as exc:
            raise UsageError(f"{f.name}: {exc}") from None
        res = pa.process_frame(f.time_s, f.image, f.bearings_deg, f.range_resolution_m,
                               f.sonar_to_world or still, f.heading_deg, f.velocity_world, f.first_range_m)
        run.add(k, res)
        if on_ping is not None:
            on_ping(f, res)
        if progress is not None:
            progress.update()
    return run


def session_frames(root: str | Path) -> Iterator[PolarFrame]:
    """A recorded session's pings, posed from its telemetry (heading, attitude, depth; dead reckoning)."""
    from oaworkstation.recording.session import Session, SessionError

    try:
        s = Session(root)
    except SessionError as exc:
        raise UsageError(str(exc)) from None
    if not s.has("sonar"):
        raise UsageError(f"{root}: the session has no sonar")
    try:
        states = list(s.telemetry()) if s.has("telemetry") else []
    except Exception as exc:  # an unreadable tlog: track without poses, but say so
        raise UsageError(f"{root}: telemetry unreadable ({exc})") from None
    pose = TelemetryPose(states, _sonar_to_body(s))
    latency = float(s.sensors["sonar"].get("latency_s") or 0.0)
    for k, rp in enumerate(s.sonar_pings()):
        p = rp.ping
        t = s.time_s(rp.stamp.monotonic_ns) if rp.stamp.monotonic_ns else k * 0.1
        wall = rp.stamp.wall_ns * 1e-9
        s2w, heading, vel = pose.at(wall)
        yield PolarFrame(f"ping{k}", t, np.asarray(p.image), np.asarray(p.bearings_deg, dtype=float),
                         float(p.range_resolution_m), sonar_to_world=s2w, heading_deg=heading, velocity_world=vel,
                         truth_time_s=t - latency)


def _sonar_to_body(session) -> Transform:
    """The rig's sonar_to_body from the session's ground truth when it has one, else the default rig."""
    gt = session.ground_truth() or {}
    try:
        c2b = Transform.from_matrix(np.asarray(gt["camera_to_body"], dtype=float))
        s2c = Transform.from_matrix(np.asarray(gt["sonar_to_camera"]["matrix"], dtype=float))
        return c2b @ s2c
    except (KeyError, TypeError, ValueError):
        from oaworkstation.sim.rig import Rig

        return Rig().sonar_to_body


class TelemetryPose:
    """Sonar pose from telemetry: attitude and heading, depth, dead-reckoned horizontal position.

    The horizontal position integrates the reported NED velocity when there is one
    (none: the vehicle is taken as holding its position, x = y = 0). GLOBAL_POSITION_INT
    gives it in whole cm/s, a bias that adds up (0.3 cm/s over a 60 s approach is 20 cm);
    VFR_HUD's groundspeed is a float of the same estimate, so where the two agree within
    that rounding the velocity keeps its direction and takes VFR_HUD's magnitude.
    """

    def __init__(self, states: list, sonar_to_body: Transform):
        from oaworkstation.sim.trajectory import body_rotation_world

        self._rot = body_rotation_world
        self.sonar_to_body = sonar_to_body
        rows = [st for st in states if st.roll_deg is not None and st.pitch_deg is not None
                and (st.yaw_deg is not None or st.heading_deg is not None)]
        self.t = np.array([st.time_unix for st in rows], dtype=float)
        # ATTITUDE's yaw (a float) before VFR_HUD's heading (whole degrees: 0.5 deg is 26 cm at 30 m)
        self.rpy = np.array([[math.radians(st.roll_deg), math.radians(st.pitch_deg),
                              math.radians(st.yaw_deg if st.yaw_deg is not None else st.heading_deg)]
                             for st in rows]).reshape(-1, 3)
        self.depth = np.array([st.depth_m if st.depth_m is not None else 0.0 for st in rows], dtype=float)
        v = np.array([st.velocity_ned_m_s if st.velocity_ned_m_s is not None else (0.0, 0.0, 0.0) for st in rows],
                     dtype=float).reshape(-1, 3)
        v[:, :2] *= _speed_scale(v, [st.groundspeed_m_s for st in rows])[:, None]
        self.v_world = np.c_[v[:, 1], v[:, 0]] if v.size else np.zeros((0, 2))  # ENU from NED
        xy = np.zeros((len(rows), 2))
        if len(rows) > 1:
            dt = np.diff(self.t)[:, None]
            xy[1:] = np.cumsum(0.5 * (self.v_world[1:] + self.v_world[:-1]) * dt, axis=0)
        self.xy = xy
        self._rpy_unwrapped = np.unwrap(self.rpy, axis=0) if len(rows) else self.rpy

    def at(self, time_unix: float) -> tuple[Transform | None, float | None, np.ndarray | None]:
        """Sonar pose, heading (deg) and velocity at ``time_unix``, interpolated between states.

        Linear in time (angles unwrapped first): telemetry comes at 4-10 Hz while a vehicle
        can yaw at tens of degrees a second, so the nearest state alone would misplace
        detections by degrees of bearing. Outside the states' span the end state is held.
        """
        if self.t.size == 0:
            return None, None, None
        if self.t.size == 1:
            roll, pitch, yaw = self.rpy[0]
            xy, depth, v = self.xy[0], float(self.depth[0]), self.v_world[0]
        else:
            roll, pitch, yaw = (float(np.interp(time_unix, self.t, self._rpy_unwrapped[:, k])) for k in range(3))
            xy = np.array([np.interp(time_unix, self.t, self.xy[:, k]) for k in range(2)])
            depth = float(np.interp(time_unix, self.t, self.depth))
            v = np.array([np.interp(time_unix, self.t, self.v_world[:, k]) for k in range(2)])
        b2w = Transform(self._rot(roll, pitch, yaw)[0], np.r_[xy, -depth])
        vel = np.r_[v, 0.0]
        return b2w @ self.sonar_to_body, math.degrees(yaw) % 360.0, vel


def _speed_scale(v_ned: np.ndarray, groundspeed: list) -> np.ndarray:
    """Per state: VFR_HUD groundspeed / |GLOBAL_POSITION_INT velocity| where both are there and agree
    within the velocity's cm/s rounding (the same estimate, one rounded), else 1."""
    h = np.hypot(v_ned[:, 0], v_ned[:, 1])
    gs = np.array([np.nan if g is None else float(g) for g in groundspeed], dtype=float)
    # half a cm/s on each axis, float32 slack; only above 10 cm/s, where that is a few per cent at most
    # (a real tlog's VFR_HUD comes at its own rate: slower states agree by chance, and scale by far more)
    ok = np.isfinite(gs) & (h >= 0.1) & (np.abs(gs - h) <= 0.0075)
    return np.where(ok, gs / np.where(h > 0, h, 1.0), 1.0)


def track_session(root: str | Path, out_dir: str | Path, assist: PilotAssist | None = None, *,
                  quiet: bool = False, progress_interval_s: float = 5.0) -> dict:
    """`oaw track SESSION --out DIR`: detection and tracking over a recorded session's pings.

    A simulated open-water session (its ground_truth/world.json names the preset) is also
    scored against its ground truth, as the in-memory simulation is; the tracker's frame is the
    telemetry's dead-reckoned one, so the truth is compared after shifting it by where that
    frame starts (the vehicle's true position at the first telemetry state).
    """
    scoring = _session_scoring(root)
    with Progress(_session_ping_count(root), "pings", command="track", quiet=quiet,
                  interval_s=progress_interval_s, unit="ping") as progress:
        run = track_frames(session_frames(root), assist, progress, scoring.add if scoring else None)
    if scoring is not None:
        run.summary_extra.update(scoring.summary(run))
    write_outputs(run, out_dir)
    return run.summary()


class _SessionScoring:
    """The ground truth of a simulated open-water session, fed ping by ping."""

    def __init__(self, scenario, tracker_to_world_xy: np.ndarray, origin_world: np.ndarray):
        self.scenario = scenario
        self.scorer = _Scorer(scenario, tracker_to_world_xy)
        self.origin_world = origin_world
        self.pose_errors: list[float] = []   # horizontal, the telemetry pose against the truth, per ping

    def add(self, frame: PolarFrame, res: PingResult) -> None:
        t = frame.truth_time_s if frame.truth_time_s is not None else frame.time_s
        sonar_xy = self.scenario.sonar_to_world(float(t)).translation[:2]
        self.scorer.add(float(t), res, sonar_xy)
        if frame.sonar_to_world is not None:
            placed = frame.sonar_to_world.translation[:2] + self.origin_world[:2]
            self.pose_errors.append(float(np.hypot(*(placed - sonar_xy))))

    def summary(self, run: TrackRun) -> dict:
        out = self.scorer.summary(run)
        out["pose_source"] = "telemetry: attitude, depth, dead-reckoned velocity"
        out["tracker_frame_origin_world"] = [float(v) for v in self.origin_world]
        if self.pose_errors:
            # what dead reckoning adds to every track's error (MAVLink velocities are whole cm/s)
            e = np.asarray(self.pose_errors)
            out["pose_error_m"] = {"median": float(np.median(e)), "max": float(e.max()), "last": float(e[-1])}
        return out


def _session_ping_count(root: str | Path) -> int | None:
    """The manifest's sonar ping count (a recorder that wrote it), for the progress total."""
    from oaworkstation.recording.session import Session, SessionError

    try:
        n = Session(root).sensors.get("sonar", {}).get("pings")
    except (SessionError, ValueError, OSError, AttributeError):
        return None
    return int(n) if isinstance(n, int) and n > 0 else None


def _session_scoring(root: str | Path) -> _SessionScoring | None:
    """Scoring for a session whose ground truth is an open-water approach; None for any other."""
    from oaworkstation.recording.session import Session, SessionError
    from oaworkstation.sim.open_water import PRESET, OpenWaterScenario

    try:
        s = Session(root)
        gt = s.ground_truth()
    except (SessionError, ValueError, OSError):
        return None  # session_frames says what is wrong with the session
    if not gt or gt.get("preset") != PRESET:
        return None
    try:
        sc = OpenWaterScenario.from_ground_truth(Path(root) / "ground_truth")
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    # the dead-reckoned frame: x = y = 0 at the first telemetry state with an attitude, z = -depth
    t0 = 0.0
    if s.has("telemetry"):
        latency = float(s.sensors["telemetry"].get("latency_s") or 0.0)
        for st in s.telemetry():
            if st.roll_deg is not None and st.pitch_deg is not None:
                t0 = (st.time_unix - s.epoch.wall_ns * 1e-9) - latency
                break
    body0 = sc.body_to_world(max(t0, 0.0)).translation
    origin = np.array([body0[0], body0[1], sc.world.water_surface_z_m])
    return _SessionScoring(sc, origin[:2], origin)


def track_images(pattern: str, fov_deg: float | None, min_range_m: float, max_range_m: float, fps: float,
                 out_dir: str | Path, bearings_file: str | Path | None = None,
                 assist: PilotAssist | None = None, *, quiet: bool = False,
                 progress_interval_s: float = 5.0) -> dict:
    """`oaw track --images GLOB ...`: the same over an image sequence (a stationary sonar)."""
    frames = list(image_frames(pattern, fov_deg, min_range_m, max_range_m, bearings_file, fps))  # all checked first
    with Progress(len(frames), "images", command="track", quiet=quiet, interval_s=progress_interval_s,
                  unit="image") as progress:
        run = track_frames(frames, assist, progress)
    write_outputs(run, out_dir)
    return run.summary()


def write_simulated_outputs(result: ApproachResult, out_dir: str | Path) -> Path:
    """A simulated run's tracks.csv, detections.csv and track_summary.json (with the ground-truth scores)."""
    return write_outputs(result.run, out_dir)


def summary_json(summary: dict) -> str:
    return json.dumps(summary, indent=1)
