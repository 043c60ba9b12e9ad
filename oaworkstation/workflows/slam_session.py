"""Run SLAM on a recorded / simulated session or on plain image folders, and write its outputs.

Outputs (issue: open visual SLAM, part 6), written into a temporary folder beside
``out`` and renamed onto it at the end, so a failure leaves nothing half-written:
trajectory.tum (camera_to_world of the left camera), keyframes.csv, sparse.ply,
colmap/ (cameras.txt, images.txt, points3D.txt), slam.json.

The calibration (issue part 8) calls :func:`slam_camera_poses` for camera_to_world per
stereo frame.
"""

from __future__ import annotations

import glob
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterable, Iterator

import cv2
import numpy as np

from oaworkstation.errors import UsageError
from oaworkstation.fileio import write_json_atomic
from oaworkstation.progress import Progress
from oaworkstation.slam.calibration import CalibrationInputError, StereoRectifier, load_stereo_calibration
from oaworkstation.slam.metrics import trajectory_errors
from oaworkstation.slam.system import LOST, SlamParams, StereoSLAM
from oaworkstation.slam.trajectory_io import (
    TrajectoryFormatError,
    read_ground_truth,
    write_colmap_text,
    write_keyframes_csv,
    write_ply,
    write_tum,
)
from oaworkstation.slam.window_ba import ControlObservations

if TYPE_CHECKING:
    from oaworkstation.slam.datum import PlateDatum

OUTPUT_FILES = ("trajectory.tum", "keyframes.csv", "sparse.ply", "colmap", "slam.json")

# the coded targets' centre error on the simulated plate survey (rectified VGA, 198 decoded targets
# on 20 frames against the true poses): 0.20 px rms across, 0.13 px along the rows
CODED_TARGET_SIGMA_PX = 0.2


@dataclass
class StereoInput:
    """One rectifiable stereo pair with its time (seconds) and a name for messages."""

    index: int
    time_s: float
    left: np.ndarray
    right: np.ndarray
    name: str
    metadata: dict = field(default_factory=dict)


@dataclass
class SlamRun:
    slam: StereoSLAM
    rectifier: StereoRectifier
    frame_names: dict[int, str]
    frame_times: np.ndarray  # every input frame's time
    frame_indices: np.ndarray
    datum: str = "first keyframe's left camera"

    def camera_to_world(self) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """(times, left-camera camera_to_world (n, 4, 4), states): rectified poses turned back to the left camera."""
        times, rect_to_world, states = self.slam.trajectory()
        left_to_rect = self.rectifier.left_to_rectified()
        return times, rect_to_world @ left_to_rect, states


# ------------------------------------------------------------------------- running
class PlateDatumFinder:
    """Looks for the coded plate in keyframes (vision's detector): the map's datum, pose fixes when the
    map is lost, and the targets as tie points of the offline global adjustment.

    The decoding is slow (about half a second per image, more on a busy machine), so the datum
    is tried on every ``every``-th keyframe, up to ``max_tries``, and the tie points are decoded
    on every ``control_every``-th keyframe (:meth:`collect`, only for the offline pass).
    """

    def __init__(self, layout: dict[int, np.ndarray], every: int = 5, max_tries: int = 6, fix_every: int = 3,
                 control_every: int = 3) -> None:
        self.layout_ids = np.array(sorted(layout), dtype=np.int64)
        self.layout_xyz = np.array([layout[i] for i in self.layout_ids], float)
        self.layout = layout
        self.every, self.max_tries, self.fix_every = every, max_tries, fix_every
        self.control_every = control_every
        self.tries = 0
        self.datum: PlateDatum | None = None  # found on the first keyframe that sees the plate
        self.description = "first keyframe's left camera"
        self._camera_matrix: np.ndarray | None = None
        self._fix_calls = 0
        self.decoded: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # keyframe id -> (target ids, px)
        self._last_fix: tuple[int, np.ndarray, np.ndarray] | None = None  # (frame index, ids, px)
        self.decode_s = 0.0

    def _decode(self, left_rectified: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import time

        from oaworkstation.vision.coded_plate import detect_coded_targets

        start = time.perf_counter()
        found = detect_coded_targets(left_rectified, plate=self.layout)
        self.decode_s += time.perf_counter() - start
        return (np.array([d.id for d in found], dtype=np.int64),
                np.array([d.center for d in found], float).reshape(-1, 2))

    def attach(self, slam: StereoSLAM) -> None:
        """Offer the plate as the map's pose fix when the map alone cannot place a frame."""
        slam.pose_fix = self.pose_fix

    def pose_fix(self, left_rectified: np.ndarray, index: int) -> np.ndarray | None:
        """world_to_camera from the coded targets, once the plate is the datum (the map's world is then
        the plate's frame). A decode takes about half a second, so a long loss tries every
        ``fix_every``-th frame."""
        from oaworkstation.slam.datum import plate_pose_from_targets

        if self.datum is None or self._camera_matrix is None:
            return None
        self._fix_calls += 1
        if (self._fix_calls - 1) % self.fix_every:
            return None
        ids, px = self._decode(left_rectified)
        if not ids.size:
            return None
        self._last_fix = (index, ids, px)  # the restart keyframe's tie points, if tracking restarts here
        fix = plate_pose_from_targets(ids, px, self.layout_ids, self.layout_xyz, self._camera_matrix)
        return None if fix is None else fix.plate_to_camera

    def offer(self, slam: StereoSLAM, left_rectified: np.ndarray, left_to_rect: np.ndarray) -> None:
        from oaworkstation.slam.datum import plate_from_slam_world, plate_pose_from_targets

        if self.datum is not None or self.tries >= self.max_tries or not slam.keyframes:
            return
        kf = slam.keyframes[-1]
        if kf.id % self.every or slam.frames[-1][0] != kf.frame_index:
            return
        self.tries += 1
        ids, px = self.decoded[kf.id] = self._decode(left_rectified)
        if not ids.size:
            return
        datum = plate_pose_from_targets(ids, px, self.layout_ids, self.layout_xyz, slam.K)
        if datum is None:
            return
        slam.transform_world(plate_from_slam_world(datum, kf.world_to_camera))
        self.datum = datum
        self._camera_matrix = np.asarray(slam.K, float).copy()
        self.description = (f"coded plate (keyframe {kf.id}: {datum.targets} targets, PnP rms "
                            f"{datum.rms_px:.2f} px)")

    def after_keyframe(self, slam: StereoSLAM, left_rectified: np.ndarray, left_to_rect: np.ndarray) -> dict | None:
        """What a new keyframe brings: the datum while the plate has not been seen, and then its decoded
        targets (every ``control_every``-th keyframe) as a revisit of the datum that corrects the map's
        drift at once (StereoSLAM.control_revisit), live and offline alike. Returns the revisit's event."""
        self.offer(slam, left_rectified, left_to_rect)
        self.collect(slam, left_rectified)
        control = self.keyframe_control(slam, slam.keyframes[-1].id) if slam.keyframes else None
        return slam.control_revisit(control) if control is not None else None

    def collect(self, slam: StereoSLAM, left_rectified: np.ndarray) -> None:
        """Decode the newest keyframe's targets (every ``control_every``-th, and every restart at a pose
        fix, whose decode is already there) for the global adjustment's tie points."""
        if not slam.keyframes or slam.frames[-1][0] != slam.keyframes[-1].frame_index:
            return
        kf = slam.keyframes[-1]
        if kf.id in self.decoded:
            return
        if self._last_fix is not None and self._last_fix[0] == kf.frame_index:
            self.decoded[kf.id] = self._last_fix[1:]
        elif kf.id % self.control_every == 0:
            self.decoded[kf.id] = self._decode(left_rectified)

    def control(self, slam: StereoSLAM, sigma_px: float = CODED_TARGET_SIGMA_PX,
                min_targets: int = 6) -> ControlObservations | None:
        """The decoded targets as control points in the plate frame, or None while the plate is not the
        map's datum (the layout's coordinates would not be the map's world).

        A keyframe's targets count only if a PnP against the layout explains at least ``min_targets``
        of them (within 3 px, rms <= 1.5 px), and only those: the detector's homography check keeps
        four misread targets as readily as four good ones (seen: 4 targets 400-14000 px off)."""
        return self._control_of(slam, sorted(self.decoded), sigma_px, min_targets)

    def keyframe_control(self, slam: StereoSLAM, kf_id: int, sigma_px: float = CODED_TARGET_SIGMA_PX,
                         min_targets: int = 6) -> ControlObservations | None:
        """:meth:`control` of one keyframe (None when it was not decoded or too few targets fit)."""
        return self._control_of(slam, [kf_id] if kf_id in self.decoded else [], sigma_px, min_targets)

    def _control_of(self, slam: StereoSLAM, kf_ids: list[int], sigma_px: float,
                    min_targets: int) -> ControlObservations | None:
        from oaworkstation.slam.datum import plate_pose_from_targets

        if self.datum is None:
            return None
        lookup = {int(i): k for k, i in enumerate(self.layout_ids)}
        kf_col, xyz, px = [], [], []
        for kf_id in kf_ids:
            ids, pixels = self.decoded[kf_id]
            fit = plate_pose_from_targets(ids, pixels, self.layout_ids, self.layout_xyz, slam.K,
                                          min_targets=min_targets)
            if fit is None or fit.inliers is None:
                continue
            kf_col.append(np.full(fit.inliers.size, kf_id))
            xyz.append(self.layout_xyz[[lookup[int(i)] for i in ids[fit.inliers]]])
            px.append(pixels[fit.inliers])
        if not kf_col:
            return None
        return ControlObservations(np.concatenate(kf_col), np.vstack(xyz), np.vstack(px), sigma_px=sigma_px)


def run_slam(frames: Iterable[StereoInput], rectifier: StereoRectifier, params: SlamParams | None = None,
             progress: Callable[[int], None] | None = None, plate: dict[int, np.ndarray] | None = None,
             frame_filter: Callable[[StereoInput], StereoInput] | None = None) -> SlamRun:
    """Rectify and feed every pair; the world is the plate's once it is seen (``plate``: id -> xyz),
    else the first keyframe's left camera frame. With ``params.global_adjustment`` the plate's decoded
    targets are also tie points of the final global adjustment. ``frame_filter`` may alter frames
    (tests: a blackout)."""
    slam = StereoSLAM(rectifier.intrinsics, params)
    finder = PlateDatumFinder(plate) if plate else None
    if finder is not None:
        finder.attach(slam)
    slam.set_initial_world_to_camera(rectifier.left_to_rectified())
    names, times, indices = {}, [], []
    checked = False
    # the decoded targets: revisits of the datum that correct the map's drift as they come (both passes), and
    # the offline pass's tie points (PlateDatumFinder.after_keyframe)
    for frame in frames:
        if frame.left.shape[:2] != frame.right.shape[:2]:
            raise UsageError(f"{frame.name}: left image {frame.left.shape[1]} x {frame.left.shape[0]} and right "
                             f"{frame.right.shape[1]} x {frame.right.shape[0]} differ in size")
        if not checked:
            h, w = frame.left.shape[:2]
            try:
                rectifier.check_size(w, h, frame.name)
            except CalibrationInputError as exc:
                raise UsageError(str(exc)) from None
            if rectifier.intrinsics.width == 0:
                rectifier.intrinsics.width, rectifier.intrinsics.height = w, h
            checked = True
        if frame_filter is not None:
            frame = frame_filter(frame)
        left, right = rectifier.rectify(frame.left, frame.right)
        result = slam.process(left, right, frame.time_s, frame.index)
        if finder is not None and result.is_keyframe:
            finder.after_keyframe(slam, left, rectifier.left_to_rectified())
        names[frame.index] = frame.name
        times.append(frame.time_s)
        indices.append(frame.index)
        if progress is not None:
            progress(len(times))
    if not times:
        raise UsageError("no stereo frames to run on")
    slam.finish(finder.control(slam) if finder is not None else None)
    return SlamRun(slam, rectifier, names, np.array(times), np.array(indices),
                   finder.description if finder is not None else "first keyframe's left camera")


def _read_image(path: str) -> np.ndarray:
    image: np.ndarray | None = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise UsageError(f"{path}: cannot read as an image")
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image


def folder_frames(left_glob: str, right_glob: str, times: np.ndarray | None = None,
                  fps: float | None = None) -> tuple[list[str], list[str], np.ndarray]:
    """Sorted file lists of both eyes and the frame times; any mismatch is a UsageError."""
    lefts, rights = sorted(glob.glob(left_glob)), sorted(glob.glob(right_glob))
    if not lefts:
        raise UsageError(f"--left {left_glob}: matches no file")
    if not rights:
        raise UsageError(f"--right {right_glob}: matches no file")
    if len(lefts) != len(rights):
        raise UsageError(f"--left {left_glob} matches {len(lefts)} files but --right {right_glob} matches "
                         f"{len(rights)}: the counts must agree")
    if times is not None:
        if len(times) != len(lefts):
            raise UsageError(f"--times: {len(times)} times for {len(lefts)} image pairs")
    else:
        times = np.arange(len(lefts)) / float(fps or 10.0)
    return lefts, rights, np.asarray(times, float)


def read_times(path: str | Path) -> np.ndarray:
    """A times file: one number per line (seconds), the first column of a line if there are more."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"{path}: cannot read ({exc})") from None
    out = []
    for n, line in enumerate(lines, 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        try:
            out.append(float(s.replace(",", " ").split()[0]))
        except ValueError:
            raise UsageError(f"{path}: line {n}: {s[:30]!r} is not a time in seconds") from None
    if len(out) > 1 and np.any(np.diff(out) <= 0):
        raise UsageError(f"{path}: times must increase")
    return np.array(out)


def iter_folder(lefts: list[str], rights: list[str], times: np.ndarray) -> Iterator[StereoInput]:
    for k, (lp, rp, t) in enumerate(zip(lefts, rights, times)):
        yield StereoInput(k, float(t), _read_image(lp), _read_image(rp), lp)


def iter_session(session_root: str | Path) -> tuple[Iterator[StereoInput], Path, np.ndarray]:
    """Frames of a session (simulated frames carry their true capture time), its calibration file, times."""
    from oaworkstation.recording.session import Session, SessionError
    from oaworkstation.sensors.zed.exif import MetadataError

    try:
        session = Session(session_root)
        reader = session.stereo()
    except (SessionError, MetadataError, OSError, ValueError) as exc:
        raise UsageError(f"{session_root}: not a session with a stereo stream ({exc})") from None
    if len(reader) == 0:
        raise UsageError(f"{session_root}: the session has no stereo frames")
    stamps = reader.times_s()

    def frames() -> Iterator[StereoInput]:
        for pos in range(len(reader)):
            try:
                frame = reader.load(pos)
            except MetadataError as exc:
                raise UsageError(str(exc)) from None
            t = float((frame.metadata.get("sim") or {}).get("t_s", stamps[pos]))
            yield StereoInput(int(frame.index), t, frame.left, frame.right, str(reader.entry(pos).left),
                              frame.metadata)
    return frames(), reader.calibration_path, stamps


# ------------------------------------------------------------------------- outputs
def slam_summary(run: SlamRun, truth: tuple[np.ndarray, np.ndarray] | None) -> dict:
    slam = run.slam
    n = len(run.frame_times)
    lost_frames = sum(1 for f in slam.frames if f[4] == LOST)
    ms = np.array(slam.frame_ms) if slam.frame_ms else np.zeros(1)
    summary = {
        "frames": n,
        "keyframes": len(slam.keyframes),
        "tracked_fraction": (n - lost_frames) / n if n else 0.0,
        "lost_events": slam.lost_events,
        "relocalisations": slam.relocalisations,
        "relocalisations_on_plate": slam.pose_fixes,  # of those, placed by the coded targets
        "loop_closures": slam.loop_closures,
        "ms_per_frame_median": float(np.median(ms)),
        "ms_per_frame_p95": float(np.percentile(ms, 95)),
        "frontend_ms_median": float(np.median(slam.frontend_ms)) if slam.frontend_ms else 0.0,
        "frontend_ms_p95": float(np.percentile(slam.frontend_ms, 95)) if slam.frontend_ms else 0.0,
        "window_ba_ms_median": float(np.median(slam.ba_ms)) if slam.ba_ms else 0.0,
        "loop_events": slam.loop_events,
        "map_points": len(slam.points),
        "datum": run.datum,
        "baseline_m": run.rectifier.intrinsics.baseline_m,
        "calibration": run.rectifier.source,
    }
    if truth is not None:
        times, poses, _ = run.camera_to_world()
        try:
            errors = trajectory_errors(truth[0], truth[1], times, poses)
        except ValueError as exc:  # too few tracked poses to compare (a very short or lost run): say so
            summary["ground_truth_note"] = f"no trajectory errors: {exc}"
        else:
            summary.update(errors.as_dict())
    return summary


def write_outputs(run: SlamRun, out: str | Path, truth: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
    """Every output into a temporary folder beside ``out``, then one rename onto it."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    summary = slam_summary(run, truth)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".part", dir=out.parent))
    os.chmod(tmp, 0o755)  # mkdtemp makes it private; the output is an ordinary folder
    try:
        slam = run.slam
        times, poses, _ = run.camera_to_world()
        write_tum(tmp / "trajectory.tum", times, poses)
        left_to_rect = run.rectifier.left_to_rectified()
        rows = []
        for kf in slam.keyframes:
            rows.append({"keyframe": kf.id, "frame": kf.frame_index, "time_s": kf.time_s,
                         "camera_to_world": np.linalg.inv(kf.world_to_camera) @ left_to_rect,
                         "points": int(kf.point_ids.size)})
        write_keyframes_csv(tmp / "keyframes.csv", rows)
        ids, xyz, rgb = slam.map_points()
        write_ply(tmp / "sparse.ply", xyz, rgb)
        _write_colmap(run, tmp / "colmap", ids, xyz, rgb)
        write_json_atomic(tmp / "slam.json", summary, trailing_newline=True)
        if out.exists():
            old = out.with_name(f".{out.name}.old")
            if old.exists():
                shutil.rmtree(old)
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return summary


def _write_colmap(run: SlamRun, folder: Path, ids: np.ndarray, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """Keyframes' left (rectified) images with their 2D-3D sightings, COLMAP's 1-based point ids."""
    slam = run.slam
    colmap_id = {int(pid): k + 1 for k, pid in enumerate(ids)}
    tracks: dict[int, list] = {k + 1: [] for k in range(len(ids))}
    keyframes = []
    for kf in slam.keyframes:
        image_id = kf.id + 1
        observations: list[tuple[float, float, int]] = []  # (x, y, COLMAP point id)
        for (x, y), pid in zip(kf.left_px, kf.point_ids):
            cid = colmap_id.get(int(pid))
            if cid is None:
                continue
            tracks[cid].append((image_id, len(observations)))
            observations.append((float(x), float(y), cid))
        keyframes.append({"image_id": image_id, "name": Path(run.frame_names.get(kf.frame_index, f"{kf.frame_index}")).name,
                          "world_to_camera": kf.world_to_camera, "observations": observations})
    points = {k + 1: (xyz[k], rgb[k], tracks[k + 1]) for k in range(len(ids))}
    write_colmap_text(folder, slam.intr, keyframes, points)


# ------------------------------------------------------------------------- entry points
def _ground_truth(path: str | Path | None, frame_times: np.ndarray):
    if path is None:
        return None
    try:
        return read_ground_truth(path, frame_times)
    except TrajectoryFormatError as exc:
        raise UsageError(str(exc)) from None


def _run_with_progress(frames: Iterable[StereoInput], total: int, rectifier: StereoRectifier,
                       params: SlamParams | None, plate: dict[int, np.ndarray] | None, quiet: bool,
                       command: str) -> SlamRun:
    """run_slam with a progress bar / plain lines on stderr (``quiet``: none): a 2-minute session is
    a few minutes of SLAM on two cores, and its last step (finish: the global BA) is not counted."""
    with Progress(total, "SLAM frames", command=command, quiet=quiet, unit="frame") as bar:
        def step(done: int) -> None:
            bar.update(done - bar.count)

        return run_slam(frames, rectifier, params, progress=step, plate=plate)


def slam_on_folders(left_glob: str, right_glob: str, calibration: str | Path, out: str | Path, *,
                    fps: float | None = None, times_file: str | Path | None = None,
                    ground_truth: str | Path | None = None, params: SlamParams | None = None,
                    quiet: bool = True) -> dict:
    times = read_times(times_file) if times_file is not None else None
    lefts, rights, times = folder_frames(left_glob, right_glob, times, fps)
    first = _read_image(lefts[0])
    try:
        rectifier = load_stereo_calibration(calibration, (first.shape[1], first.shape[0]))
    except CalibrationInputError as exc:
        raise UsageError(str(exc)) from None
    truth = _ground_truth(ground_truth, times)  # read before the run: a bad file fails fast
    run = _run_with_progress(iter_folder(lefts, rights, times), len(lefts), rectifier, params, None, quiet, "slam")
    return write_outputs(run, out, truth)


def slam_on_session(session_root: str | Path, out: str | Path, *, ground_truth: str | Path | None = None,
                    params: SlamParams | None = None, quiet: bool = True) -> dict:
    from oaworkstation.recording.session import Session

    frames, calibration_path, stamps = iter_session(session_root)
    try:
        rectifier = load_stereo_calibration(calibration_path)
    except CalibrationInputError as exc:
        raise UsageError(str(exc)) from None
    truth = None
    if ground_truth is not None:
        truth = _ground_truth(ground_truth, stamps)
    else:
        gt = Session(session_root).ground_truth_trajectory()
        if gt is not None:
            truth = (np.asarray(gt[0], float), np.asarray(gt[1], float))
    run = _run_with_progress(frames, len(stamps), rectifier, params, session_plate_layout(session_root), quiet,
                             "slam")
    return write_outputs(run, out, truth)


def session_plate_layout(session_root: str | Path) -> dict[int, np.ndarray] | None:
    """The coded plate's layout of a session (ground_truth/world.json, or plate.json / plate.csv beside it)."""
    from oaworkstation.vision.coded_plate import read_plate

    root = Path(session_root)
    for candidate in (root / "plate.json", root / "plate.csv", root / "ground_truth" / "world.json"):
        if candidate.is_file():
            try:
                return read_plate(candidate)
            except ValueError:
                continue
    return None


def slam_camera_poses(session_root: str | Path, params: SlamParams | None = None, *, quiet: bool = True,
                      command: str = "slam") -> dict[int, np.ndarray]:
    """camera_to_world (4x4, left camera) per stereo frame index: what the calibration needs on SLAM poses.

    Frames SLAM could not place (LOST) are absent. The world is the plate's where a datum
    was set, otherwise the first keyframe's left camera.
    """
    frames, calibration_path, stamps = iter_session(session_root)
    try:
        rectifier = load_stereo_calibration(calibration_path)
    except CalibrationInputError as exc:
        raise UsageError(str(exc)) from None
    run = _run_with_progress(frames, len(stamps), rectifier, params, session_plate_layout(session_root), quiet,
                             command)
    times, poses, _ = run.camera_to_world()
    by_time = {round(float(t), 9): p for t, p in zip(times, poses)}
    return {int(i): by_time[round(float(t), 9)] for i, t in zip(run.frame_indices, run.frame_times)
            if round(float(t), 9) in by_time}
