"""`oaw model`: the 3D model of a session's surveyed area, with its targets.

Poses, first found wins (model.json says which):
1. ``poses`` = an `oaw slam` output folder (keyframes.csv, and every tracked frame from
   trajectory.tum; the SLAM frame: the plate's where SLAM saw it), or a ``slam/`` folder
   inside the session;
2. a simulated session's ground truth (ground_truth/trajectory.csv, the pool world);
3. the ZED SDK pose in each frame's EXIF metadata (``sdk_pose.camera_to_world``).

Per keyframe: rectify, dense depth (model/depth.py; its disparity window from the scene),
the cylinder tops found and their plain faces filled as planes (fill_cylinder_tops: SGBM
has no disparity inside them), TSDF integration (model/fusion.py, in a worker thread)
``face_delay_keyframes`` keyframes late, without the pixels on the tops the fills found
(model/plain_faces.py) that the keyframe did not fill itself; on every ``detect_every``-th
keyframe the coded targets (vision/coded_plate.py) and cylinder tops (vision/cylinders.py)
are detected and placed in the model by ray intersection (model/targets.py). The voxel is the median depth
sigma of the first keyframes' pixels (model/fusion.voxel_for_depth_sigmas). Outputs: mesh.ply,
cloud.ply, targets.csv, model.json, overview.png, staged beside ``out`` and
renamed at the end (nothing half-written).
"""

from __future__ import annotations

import csv
import io
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from oaworkstation.errors import UsageError
from oaworkstation.fileio import write_json_atomic, write_text_atomic
from oaworkstation.model.depth import DenseStereo, DepthMap, DepthParams, fill_parallel_plane, fit_disparity_plane
from oaworkstation.model.fusion import (
    FusionParams,
    TsdfModel,
    blocks_for_keyframes,
    sigma_limit_for_depth_sigmas,
    voxel_for_depth_sigmas,
)
from oaworkstation.model.plain_faces import PlainFace, PlainFaces, clear_unfilled_faces
from oaworkstation.model.targets import PlacedTarget, cluster_points, place_targets
from oaworkstation.progress import Progress
from oaworkstation.workflows.staging import staged_output

if TYPE_CHECKING:
    from oaworkstation.vision.cylinders import Ellipse

OUTPUT_FILES = ("mesh.ply", "cloud.ply", "targets.csv", "model.json", "overview.png")
CYLINDER_TOP_DIAMETER_RANGE_M = (0.06, 0.125)  # the pool's tops are 90 mm across


@dataclass
class ModelOptions:
    voxel_m: float | None = None  # None: from the scene's range
    poses: Path | None = None
    detect_every: int = 4  # target detection on every n-th keyframe (about a second an image)
    # cylinder tops found on every keyframe (0: never) and filled as planes on every n-th; on the
    # others their faces are only cleared (the fill's right-image ellipse fit is its cost)
    top_fill_every: int = 1
    max_detection_frames: int = 60
    min_motion_m: float = 0.01  # a frame becomes a keyframe after this much motion ...
    min_rotation_deg: float = 1.0  # ... or this much rotation
    depth: DepthParams = field(default_factory=DepthParams)
    render: bool = True
    quiet: bool = False
    # pixels are fused only up to this many times the first keyframes' median depth sigma (and
    # depth.max_sigma_depth_m): model/fusion.sigma_limit_for_depth_sigmas (0 = no such limit)
    max_sigma_x_median: float = 2.0
    # keyframes are fused this many keyframes late, so that a top found later is kept out of the
    # keyframes that saw it first, cut by the image's edge (model/plain_faces.py) ...
    face_delay_keyframes: int = 24
    # ... once filled this often (0: known faces are not cleared from keyframes that did not fill them)
    face_min_fills: int = 3
    # the TSDF integration runs in its own thread; False: it overlaps the frame loading and the
    # top fills but never the next keyframe's SGBM, which (multithreaded like the integration)
    # otherwise waits for the cores it shares with it
    integrate_while_matching: bool = False


@dataclass
class PoseSet:
    source: str
    frame: str
    by_frame: dict[int, np.ndarray]  # stereo frame index -> left camera_to_world (4x4)


# ------------------------------------------------------------------------- poses
def _slam_poses(folder: Path, frame_times: dict[int, float] | None = None) -> PoseSet:
    """The keyframes' poses, and where ``frame_times`` (frame index -> the time SLAM was given) and
    trajectory.tum are there, every frame SLAM tracked: the fusion averages the depth noise over
    all of them (a SLAM run keeps about one frame in three as a keyframe)."""
    from scipy.spatial.transform import Rotation

    path = folder / "keyframes.csv"
    if not path.is_file():
        raise UsageError(f"--poses {folder}: no keyframes.csv (give an `oaw slam` output folder)")
    by_frame: dict[int, np.ndarray] = {}
    try:
        with path.open(newline="") as f:
            for n, row in enumerate(csv.DictReader(f), 2):
                try:
                    q = [float(row[k]) for k in ("qx", "qy", "qz", "qw")]
                    xyz = [float(row[k]) for k in ("tx", "ty", "tz")]
                    frame = int(row["frame"])
                except (KeyError, TypeError, ValueError):
                    raise UsageError(f"{path}: row {n}: needs numeric frame, tx..tz, qx..qw") from None
                if not np.all(np.isfinite(q + xyz)) or np.linalg.norm(q) < 1e-6:
                    raise UsageError(f"{path}: row {n}: non-finite pose or zero quaternion")
                pose = np.eye(4)
                pose[:3, :3] = Rotation.from_quat(q).as_matrix()
                pose[:3, 3] = xyz
                by_frame[frame] = pose
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"{path}: cannot read ({exc})") from None
    if not by_frame:
        raise UsageError(f"{path}: no keyframes")
    tum = folder / "trajectory.tum"
    if frame_times and tum.is_file():
        from oaworkstation.slam.trajectory_io import TrajectoryFormatError, read_tum

        try:
            times, camera_to_world = read_tum(tum)
        except TrajectoryFormatError as exc:
            raise UsageError(str(exc)) from None
        order = np.argsort(times)
        times, camera_to_world = times[order], camera_to_world[order]
        for frame, t in frame_times.items():
            k = int(np.clip(np.searchsorted(times, t), 1, max(len(times) - 1, 1)))
            near = min((j for j in (k - 1, k) if 0 <= j < len(times)), key=lambda j: abs(times[j] - t))
            if abs(times[near] - t) <= 1e-3 and frame not in by_frame:  # TUM keeps microseconds
                by_frame[frame] = camera_to_world[near]
    datum = "SLAM world"
    try:
        import json

        datum = str(json.loads((folder / "slam.json").read_text()).get("datum", datum))
    except (OSError, ValueError):
        pass
    return PoseSet(f"slam ({folder})", datum, by_frame)


def _frame_metadata(reader, pos: int) -> dict:
    """A frame's EXIF metadata from the file head, else from the whole file (a head cut mid-EXIF)."""
    from oaworkstation.sensors.zed.exif import MetadataError

    try:
        return reader.metadata(pos)
    except MetadataError:
        try:
            return reader.load(pos).metadata
        except MetadataError as exc:
            raise UsageError(str(exc)) from None


def choose_poses(session, reader, poses_dir: Path | None) -> PoseSet:
    """The pose source by the module's order of preference."""
    if poses_dir is None and (session.root / "slam" / "keyframes.csv").is_file():
        poses_dir = session.root / "slam"
    if poses_dir is not None:
        stamps = reader.times_s()
        # the time each frame was given to SLAM (workflows/slam_session.iter_session: the simulated
        # capture time where the frame has one, else its stamp)
        frame_times = {int(reader.entry(pos).frame_index):
                       float((_frame_metadata(reader, pos).get("sim") or {}).get("t_s", stamps[pos]))
                       for pos in range(len(reader))}
        return _slam_poses(Path(poses_dir), frame_times)
    gt = session.ground_truth_trajectory()
    if gt is not None:
        times, poses = np.asarray(gt[0], float), np.asarray(gt[1], float)
        by_frame = {}
        for pos in range(len(reader)):
            md = _frame_metadata(reader, pos)
            t = (md.get("sim") or {}).get("t_s")
            if t is None:
                continue
            k = int(np.argmin(np.abs(times - float(t))))
            if abs(times[k] - float(t)) <= 0.006:
                by_frame[int(reader.entry(pos).frame_index)] = poses[k]
        if by_frame:
            return PoseSet("ground truth (simulated)", "pool world W (plate corner, z up)", by_frame)
    by_frame = {}
    frame_name = "ZED SDK world"
    for pos in range(len(reader)):
        sdk = (_frame_metadata(reader, pos).get("sdk_pose") or {})
        pose = sdk.get("camera_to_world")
        if pose is not None:
            arr = np.asarray(pose, float)
            if arr.shape == (4, 4) and np.all(np.isfinite(arr)):
                by_frame[int(reader.entry(pos).frame_index)] = arr
                frame_name = str(sdk.get("frame", frame_name))
    if by_frame:
        return PoseSet("ZED SDK pose (EXIF)", frame_name, by_frame)
    raise UsageError(f"{session.root}: no poses: give --poses (an `oaw slam` output), or a session with "
                     f"ground truth or ZED SDK poses in its frames")


def select_keyframes(frame_indices: list[int], poses: dict[int, np.ndarray], min_motion_m: float,
                     min_rotation_deg: float) -> list[int]:
    """Frames in order that moved at least ``min_motion_m`` or turned ``min_rotation_deg`` since the last one."""
    out: list[int] = []
    last = None
    for i in frame_indices:
        pose = poses.get(i)
        if pose is None:
            continue
        if last is not None:
            moved = np.linalg.norm(pose[:3, 3] - last[:3, 3])
            cos = (np.trace(last[:3, :3].T @ pose[:3, :3]) - 1) / 2
            turned = np.degrees(np.arccos(np.clip(cos, -1, 1)))
            if moved < min_motion_m and turned < min_rotation_deg:
                continue
        out.append(i)
        last = pose
    return out


# ------------------------------------------------------------------------- model
@dataclass
class ModelResult:
    mesh: object
    cloud: object
    targets: list[PlacedTarget]
    summary: dict
    rectified_K: np.ndarray
    keyframe_poses: np.ndarray  # rectified left camera_to_world of every fused keyframe
    image_size: tuple[int, int]
    max_depth_m: float
    border_px: int  # the keyframes' median left border without disparity (their windows' widest end)


def open_stereo(session_root: str | Path):
    from oaworkstation.geometry.stereo import CalibrationError
    from oaworkstation.recording.session import Session, SessionError
    from oaworkstation.sensors.zed.exif import MetadataError

    try:
        session = Session(session_root)
        if not session.has("stereo"):
            raise SessionError("no stereo sensor in session.json")
        reader = session.stereo()
    except (SessionError, MetadataError, OSError, ValueError) as exc:
        raise UsageError(f"{session_root}: not a session with a stereo stream ({exc})") from None
    if len(reader) == 0:
        raise UsageError(f"{session_root}: the session has no stereo frames")
    try:
        calibration = reader.calibration()
    except (CalibrationError, OSError, ValueError) as exc:
        raise UsageError(f"{session_root}: stereo calibration: {exc}") from None
    return session, reader, calibration


def build_model(session_root: str | Path, options: ModelOptions | None = None) -> ModelResult:
    """Run the whole model (no files written): see the module docstring."""
    from oaworkstation.sensors.zed.exif import MetadataError
    from oaworkstation.vision.coded_plate import detect_coded_targets
    from oaworkstation.vision.cylinders import detect_cylinder_tops
    from oaworkstation.workflows.slam_session import session_plate_layout

    opt = options or ModelOptions()
    t_start = time.monotonic()
    session, reader, calibration = open_stereo(session_root)
    poses = choose_poses(session, reader, opt.poses)
    positions = {int(reader.entry(p).frame_index): p for p in range(len(reader))}
    keyframes = select_keyframes(sorted(positions), poses.by_frame, opt.min_motion_m, opt.min_rotation_deg)
    if not keyframes:
        raise UsageError(f"{session_root}: no stereo frame has a pose from {poses.source}")
    maps = calibration.rectification_maps()
    P1 = maps.projection_left
    K = P1[:3, :3].copy()
    fx, baseline = float(P1[0, 0]), maps.baseline_m
    left_to_rect = np.eye(4)
    left_to_rect[:3, :3] = maps.rectify_left
    rect_to_left = np.linalg.inv(left_to_rect)
    stereo = DenseStereo(fx, baseline, opt.depth)
    max_depth = opt.depth.max_depth_m(fx, baseline)
    w, h = maps.image_size
    plate = session_plate_layout(session_root)
    n_detect = max(1, min(opt.max_detection_frames, -(-len(keyframes) // max(opt.detect_every, 1))))
    detect_at = set(np.linspace(0, len(keyframes) - 1, n_detect).round().astype(int).tolist())

    model: TsdfModel | None = None
    median_range = median_sigma = float("nan")
    sigma_cap = float(opt.depth.max_sigma_depth_m)  # the fused pixels' largest depth sigma
    voxel = opt.voxel_m
    pending: list[tuple[np.ndarray, DepthMap, np.ndarray, list]] = []  # frames held until the voxel is known
    faces = PlainFaces(min_fills=max(opt.face_min_fills, 1))
    # keyframes waiting to be fused: (colour, depth, rectified camera_to_world, their own fills)
    held: deque[tuple[np.ndarray, np.ndarray, np.ndarray, list]] = deque()
    face_pixels_cleared = [0]
    coded_obs: list[tuple[int, float, float, float, float, int]] = []  # (id, u, v, depth, sigma, slot)
    cyl_obs: list[tuple[float, float, float, float, float, np.ndarray, int]] = []  # (u, v, sigma_px, depth, sigma, world point, slot)
    kf_poses: list[np.ndarray] = []
    depth_ms, fuse_ms, detect_ms, fill_ms, coded_ms, valid_fraction = [], [], [], [], [], []
    window_low, window_high, window_width, borders = [], [], [], []  # per keyframe: the disparities searched

    # Three stages share the machine's cores (OpenCV and open3d release the GIL): frames
    # are read and rectified one ahead; a keyframe's TSDF integration runs beside the next
    # keyframe's loading and top fills, and beside its matching only with
    # ``integrate_while_matching``; integrations stay in order, one at a time.
    loader = ThreadPoolExecutor(1, thread_name_prefix="model-frames")
    integrator = ThreadPoolExecutor(1, thread_name_prefix="model-tsdf")
    last_fuse: list[Future] = []

    def integrate(color, depth, pose) -> None:
        assert model is not None
        t0 = time.perf_counter()
        model.integrate(color, depth, pose)
        fuse_ms.append((time.perf_counter() - t0) * 1e3)

    def fuse(color, depth, pose) -> None:
        nonlocal model
        if model is None:
            assert voxel is not None
            model = TsdfModel(w, h, fx, float(P1[1, 1]), float(P1[0, 2]), float(P1[1, 2]),
                              FusionParams(voxel_m=float(voxel), max_depth_m=max_depth,
                                           block_count=blocks_for_keyframes(len(keyframes), float(voxel))))
        if last_fuse:
            last_fuse.pop().result()  # at most one frame waiting: bounded memory, errors surface here
        last_fuse.append(integrator.submit(integrate, color, depth, pose))

    def hold(color, depth, pose, own_fills) -> None:
        """Fuse a keyframe ``face_delay_keyframes`` keyframes later, without the known faces' pixels it did not fill."""
        held.append((color, depth, pose, own_fills))
        while len(held) > max(opt.face_delay_keyframes, 0):
            release()

    def release() -> None:
        color, depth, pose, own_fills = held.popleft()
        if opt.face_min_fills > 0:
            face_pixels_cleared[0] += clear_unfilled_faces(depth, pose, K, faces.known(), own_fills)
        fuse(color, depth, pose)

    def load_rectified(frame_index: int, slot: int) -> tuple[np.ndarray, np.ndarray, list | None, list | None]:
        """The rectified pair, where tops are to be filled the left image's cylinder-top candidates,
        and on detection keyframes its coded targets: neither needs depth, so they are found here,
        beside the previous keyframe's matching, not after it (the coded detector takes about as
        long as the matching on the frames it runs on)."""
        try:
            frame = reader.load(positions[frame_index])
        except MetadataError as exc:
            raise UsageError(str(exc)) from None
        if frame.left.shape[1::-1] != (w, h):
            raise UsageError(f"{reader.entry(positions[frame_index]).left}: image {frame.left.shape[1]} x "
                             f"{frame.left.shape[0]} does not match the calibration's {w} x {h}")
        left, right = maps.rectify(frame.left, frame.right)
        fill_here = opt.top_fill_every > 0
        coded = None
        if slot in detect_at:
            t0 = time.perf_counter()
            coded = detect_coded_targets(left, plate=plate)
            coded_ms.append((time.perf_counter() - t0) * 1e3)
        return left, right, (detect_cylinder_tops(left) if fill_here else None), coded

    with Progress(len(keyframes), "keyframes", command="model", quiet=opt.quiet, unit="kf") as progress, \
            loader, integrator:
        next_frame = loader.submit(load_rectified, keyframes[0], 0)
        for slot, frame_index in enumerate(keyframes):
            left, right, candidates, coded = next_frame.result()
            if slot + 1 < len(keyframes):
                next_frame = loader.submit(load_rectified, keyframes[slot + 1], slot + 1)
            if last_fuse and not opt.integrate_while_matching:
                last_fuse.pop().result()  # the matching has both cores to itself
            t0 = time.perf_counter()
            dm = stereo.compute(left, right)
            depth_ms.append((time.perf_counter() - t0) * 1e3)
            valid_fraction.append(float(dm.valid.mean()))
            matched = [b for b in dm.windows if b.num_disparities > 0]
            window_low.append(min((b.min_disparity for b in matched), default=0))
            window_high.append(max((b.max_disparity for b in matched), default=0))
            window_width.append(dm.searched_disparities_per_row)
            borders.append(dm.border_px)
            rect_to_world = poses.by_frame[frame_index] @ rect_to_left
            kf_poses.append(rect_to_world)
            tops: list[FilledTop] = []
            own_fills: list[tuple[PlainFace, tuple[slice, slice], np.ndarray]] = []
            if candidates is not None:
                t0 = time.perf_counter()
                fill = slot % opt.top_fill_every == 0 or slot in detect_at
                tops = fill_cylinder_tops(dm, left, right, K, baseline, candidates=candidates, fill=fill)
                for top in tops:
                    face = faces.add(rect_to_world[:3, :3] @ top.centre_camera + rect_to_world[:3, 3],
                                     rect_to_world[:3, :3] @ top.normal_camera, top.radius_m)
                    own_fills.append((face, top.window, top.mask))
                fill_ms.append((time.perf_counter() - t0) * 1e3)
            if voxel is None:
                pending.append((left, dm, rect_to_world, own_fills))
                if len(pending) >= 5 or slot == len(keyframes) - 1:
                    depths = np.concatenate([p[1].depth_m[p[1].valid] for p in pending])
                    sigmas = np.concatenate([p[1].sigma_m[p[1].valid] for p in pending])
                    median_range = float(np.median(depths)) if depths.size else float("nan")
                    median_sigma = float(np.median(sigmas)) if sigmas.size else float("nan")
                    voxel = voxel_for_depth_sigmas(sigmas) if sigmas.size else FusionParams().voxel_m
                    sigma_cap = sigma_limit_for_depth_sigmas(sigmas, sigma_cap, opt.max_sigma_x_median)
                    for color, waiting, pose, fills in pending:
                        hold(color, np.where(waiting.sigma_m <= sigma_cap, waiting.depth_m, 0.0), pose, fills)
                    pending.clear()
            else:
                hold(left, np.where(dm.sigma_m <= sigma_cap, dm.depth_m, 0.0), rect_to_world, own_fills)
            if slot in detect_at:
                t0 = time.perf_counter()
                for det in coded or ():
                    z, sz = _depth_at(dm, *det.center)
                    if z > 0:
                        coded_obs.append((int(det.id), float(det.center[0]), float(det.center[1]), z, sz, slot))
                for ell in ([t.ellipse for t in tops] if opt.top_fill_every > 0 else detect_cylinder_tops(left)):
                    u, v = ell.center
                    z, sz = _depth_at(dm, u, v)
                    if not z > 0:
                        continue
                    diameter = ell.major_px * z / fx
                    if not CYLINDER_TOP_DIAMETER_RANGE_M[0] <= diameter <= CYLINDER_TOP_DIAMETER_RANGE_M[1]:
                        continue
                    p_cam = np.array([(u - P1[0, 2]) / fx * z, (v - P1[1, 2]) / P1[1, 1] * z, z])
                    p_world = rect_to_world[:3, :3] @ p_cam + rect_to_world[:3, 3]
                    cyl_obs.append((u, v, max(float(ell.sigma_px), 0.3), z, sz, p_world, slot))
                detect_ms.append((time.perf_counter() - t0) * 1e3)
            progress.update()
        while held:
            release()
        if last_fuse:
            last_fuse.pop().result()
    assert model is not None and voxel is not None
    t0 = time.perf_counter()
    mesh = model.mesh()
    cloud = model.cloud(mesh)
    extract_ms = (time.perf_counter() - t0) * 1e3
    poses_arr = np.array(kf_poses)
    targets: list[PlacedTarget] = []
    if coded_obs:
        ids = np.array([o[0] for o in coded_obs])
        px = np.array([o[1:3] for o in coded_obs])
        depth_sigma = np.array([o[3:5] for o in coded_obs])
        slots = np.array([o[5] for o in coded_obs])
        targets += place_targets(np.array([f"T{i}" for i in ids]), px, poses_arr[slots], K, 0.3,
                                 depth_sigma[:, 0], depth_sigma[:, 1],
                                 kind="coded", min_views=1)
    if cyl_obs:
        groups = cluster_points(np.array([o[5] for o in cyl_obs]), 0.04)
        px = np.array([o[:2] for o in cyl_obs])
        sig = np.array([o[2] for o in cyl_obs])
        depth_sigma = np.array([o[3:5] for o in cyl_obs])
        slots = np.array([o[6] for o in cyl_obs])
        placed = place_targets(groups, px, poses_arr[slots], K, sig, depth_sigma[:, 0], depth_sigma[:, 1],
                               kind="cylinder", min_views=3)
        placed.sort(key=lambda t: (round(float(t.xyz[0]), 2), float(t.xyz[1])))
        for n, t in enumerate(placed, 1):
            t.label = f"C{n}"
        targets += placed
    elapsed = time.monotonic() - t_start
    duration = float(session.manifest.get("duration_s") or 0.0) or _session_duration(reader)
    summary = {
        "session": str(session_root),
        "pose_source": poses.source,
        "frame": poses.frame,
        "voxel_m": float(voxel),
        "voxel_rule_median_range_m": median_range,
        "voxel_rule_median_depth_sigma_m": median_sigma,
        "fused_max_depth_sigma_m": sigma_cap,
        "max_depth_m": max_depth,
        "frames": len(reader),
        "keyframes": len(keyframes),
        "detection_keyframes": len(detect_at),
        "voxel_blocks": model.blocks,
        "mesh_vertices": len(mesh.vertices),
        "mesh_triangles": len(mesh.triangles),
        "cloud_points": len(cloud.points),
        "coded_observations": len(coded_obs),
        "cylinder_observations": len(cyl_obs),
        "targets": len(targets),
        "coded_targets": sum(t.kind == "coded" for t in targets),
        "cylinder_tops": sum(t.kind == "cylinder" for t in targets),
        "valid_depth_fraction_median": float(np.median(valid_fraction)),
        # the disparity windows searched (model/depth.py: from the scene unless depth.scene_window is off)
        "disparity_window": {
            "from_scene": bool(opt.depth.scene_window),
            "row_bands": int(opt.depth.window_bands if opt.depth.scene_window else 1),
            "min_disparity_px_p5_median": [float(np.percentile(window_low, 5)), float(np.median(window_low))],
            "max_disparity_px_median_p95": [float(np.median(window_high)), float(np.percentile(window_high, 95))],
            "searched_per_row_px_median": float(np.median(window_width)),
            "border_px_median": float(np.median(borders)),
        },
        "dense_depth_ms_median": float(np.median(depth_ms)),
        "integration_ms_median": float(np.median(fuse_ms)),
        "detection_ms_median": float(np.median(detect_ms)) if detect_ms else 0.0,
        "coded_detection_ms_median": float(np.median(coded_ms)) if coded_ms else 0.0,
        "top_fill_ms_median": float(np.median(fill_ms)) if fill_ms else 0.0,
        # the plain faces the fills found, and the pixels on them not fused from keyframes that did not fill them
        "plain_faces": len(faces.known()),
        "plain_face_pixels_not_fused": face_pixels_cleared[0],
        "extraction_ms": extract_ms,
        "elapsed_s": elapsed,
        "session_duration_s": duration,
    }
    return ModelResult(mesh, cloud, targets, summary, K, poses_arr, (w, h), max_depth, int(np.median(borders)))


@dataclass
class FilledTop:
    """A cylinder top filled in one keyframe: its left-image ellipse, the disk in the rectified camera
    (model/plain_faces.disk_in_camera) and the pixels filled (``window`` of the image, ``mask`` in it)."""

    ellipse: Ellipse
    centre_camera: np.ndarray
    normal_camera: np.ndarray
    radius_m: float
    window: tuple[slice, slice]
    mask: np.ndarray


def fill_cylinder_tops(dm: DepthMap, left: np.ndarray, right: np.ndarray, K: np.ndarray, baseline_m: float,
                       sigma_disparity_px: float = 0.15, candidates: list | None = None,
                       fill: bool = True) -> list[FilledTop]:
    """Cylinder tops in the rectified left image (camera matrix ``K``), each filled in ``dm`` as a plane
    parallel to the plate around it (model/depth.py fill_parallel_plane); returns the tops filled.

    The top's own disparity is that of its rim: the same sub-pixel ellipse fit
    (vision/cylinders.py refine_ellipse) in the right image, started where the
    surrounding plane's disparity puts it (the 2 cm step is under a pixel at the
    pool's range). Correlating the face with its rim is biased toward the plate
    here: the face is uniform, so the textured plate inside the window decides the match.
    Tops whose size at that range is not a cylinder's are left alone. ``candidates``:
    the left image's detect_cylinder_tops, when already found (by the frame loader). ``fill``
    False: the faces are only cleared (no right-image fit; nothing returned).
    """
    import cv2

    from oaworkstation.model.plain_faces import disk_in_camera
    from oaworkstation.vision.cylinders import detect_cylinder_tops, refine_ellipse

    focal_px = float(K[0, 0])
    filled: list[FilledTop] = []
    h, w = dm.depth_m.shape
    for ell in (detect_cylinder_tops(left) if candidates is None else candidates):
        (u, v), axes, ang = ell.center, (ell.major_px, ell.minor_px), ell.angle_deg
        # everything in a window around the top (whole-image masks cost more than the detection)
        half = int(np.ceil(1.3 * ell.major_px)) + 2
        x0, y0 = max(int(u) - half, 0), max(int(v) - half, 0)
        x1, y1 = min(int(u) + half + 1, w), min(int(v) + half + 1, h)
        win = (slice(y0, y1), slice(x0, x1))
        local = DepthMap(dm.depth_m[win], dm.sigma_m[win], dm.confidence[win], dm.disparity_px[win])
        lu, lv = u - x0, v - y0
        ring = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.ellipse(ring, ((lu, lv), (2.6 * axes[0], 2.6 * axes[1]), ang), 1, -1)
        cv2.ellipse(ring, ((lu, lv), (1.6 * axes[0], 1.6 * axes[1]), ang), 0, -1)
        plane = fit_disparity_plane(local.disparity_px, ring.astype(bool))
        if plane is None:
            continue
        d_plate = float(plane[0] * lu + plane[1] * lv + plane[2])
        if not d_plate > 0:
            continue
        diameter = ell.major_px * baseline_m / d_plate  # major_px * z / f, z = f B / d
        if not CYLINDER_TOP_DIAMETER_RANGE_M[0] <= diameter <= CYLINDER_TOP_DIAMETER_RANGE_M[1]:
            continue
        patch = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.ellipse(patch, ((lu, lv), (0.9 * axes[0], 0.9 * axes[1]), ang), 1, -1)
        inside = patch.astype(bool)
        # whatever SGBM put inside a plain face is its rim smeared inwards: cleared, filled or not
        local.depth_m[inside] = 0.0
        local.sigma_m[inside] = np.inf
        if not fill:
            continue
        right_ell = refine_ellipse(right, (u - d_plate, v), ell.major_px, initial=(ell.major_px, ell.minor_px, ang))
        # the same face in the pair: same row, same shape (a fit that took in a neighbour or lost
        # part of the rim moves its centre by a fraction of what its axes changed)
        if (right_ell is None or abs(right_ell.center[1] - v) > 0.5
                or abs(right_ell.major_px - ell.major_px) > max(0.04 * ell.major_px, 0.5)
                or abs(right_ell.minor_px - ell.minor_px) > max(0.06 * ell.minor_px, 0.5)):
            continue
        d_top = u - right_ell.center[0]
        # a top stands on the plate: nearer than it, by less than a tenth of the range
        if not d_plate <= d_top <= 1.1 * d_plate:
            continue
        if fill_parallel_plane(local, inside, plane, (lu, lv), d_top, focal_px, baseline_m, sigma_disparity_px):
            # the surroundings' plane in the whole image's pixels: d = a u + b v + (c - a x0 - b y0)
            whole = np.array([plane[0], plane[1], plane[2] - plane[0] * x0 - plane[1] * y0])
            centre, normal, radius = disk_in_camera((u, v), d_top, whole, ell.major_px, K, baseline_m)
            filled.append(FilledTop(ell, centre, normal, radius, win, inside))
    return filled


def _depth_at(dm, u: float, v: float, half: int = 2) -> tuple[float, float]:
    """Median depth and its sigma (the patch's median pixel sigma: neighbouring disparities share
    the matching window, so the patch is not n independent measurements) in a small patch; 0 where none."""
    iu, iv = int(round(u)), int(round(v))
    sl = (slice(max(iv - half, 0), iv + half + 1), slice(max(iu - half, 0), iu + half + 1))
    depth, sigma = dm.depth_m[sl], dm.sigma_m[sl]
    ok = depth > 0
    n = int(ok.sum())
    if n < 5:
        return 0.0, float("inf")
    return float(np.median(depth[ok])), float(np.median(sigma[ok]))


def _session_duration(reader) -> float:
    t = reader.times_s()
    return float(t[-1] - t[0]) if len(t) > 1 else 0.0


def targets_csv(targets: list[PlacedTarget]) -> str:
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(["label", "kind", "x_m", "y_m", "z_m", "sigma_x_m", "sigma_y_m", "sigma_z_m",
                 "cov_xy_m2", "cov_xz_m2", "cov_yz_m2", "views", "rms_m"])
    for t in targets:
        s, c = t.sigma, t.covariance
        wr.writerow([t.label, t.kind, *(f"{v:.6f}" for v in t.xyz), *(f"{v:.6f}" for v in s),
                     *(f"{v:.3e}" for v in (c[0, 1], c[0, 2], c[1, 2])), t.views, f"{t.rms_m:.6f}"])
    return buf.getvalue()


def read_targets_csv(path: str | Path) -> list[dict]:
    """targets.csv rows with numbers as floats (tests, reports)."""
    with Path(path).open(newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k in list(r):
            if k not in ("label", "kind"):
                r[k] = float(r[k])
    return rows


def write_model(result: ModelResult, out_dir: Path, *, render: bool = True) -> dict:
    """Every output file into ``out_dir`` (a staging folder)."""
    import open3d as o3d

    if not o3d.io.write_triangle_mesh(str(out_dir / "mesh.ply"), result.mesh, write_ascii=False):  # type: ignore[arg-type]  # open3d's stubs miss the str / numpy overloads its bindings take
        raise OSError(f"{out_dir / 'mesh.ply'}: open3d could not write the mesh")
    if not o3d.io.write_point_cloud(str(out_dir / "cloud.ply"), result.cloud, write_ascii=False):  # type: ignore[arg-type]  # open3d's stubs miss the str / numpy overloads its bindings take
        raise OSError(f"{out_dir / 'cloud.ply'}: open3d could not write the cloud")
    write_text_atomic(out_dir / "targets.csv", targets_csv(result.targets))
    summary = dict(result.summary)
    if render:
        from oaworkstation.model.render import render_overview

        t0 = time.perf_counter()
        xyz = np.array([t.xyz for t in result.targets]).reshape(-1, 3)
        render_overview(out_dir / "mesh.ply", xyz, [t.kind for t in result.targets], out_dir / "overview.png")
        summary["render_s"] = time.perf_counter() - t0
    summary["files"] = [f for f in OUTPUT_FILES if (out_dir / f).is_file()]
    write_json_atomic(out_dir / "model.json", summary, trailing_newline=True)
    return summary


def model_session(session_root: str | Path, out: str | Path, options: ModelOptions | None = None, *,
                  force: bool = False) -> dict:
    """build_model + write_model, staged beside ``out`` (renamed at the end)."""
    opt = options or ModelOptions()
    open_stereo(session_root)  # a session without stereo fails before anything is staged
    with staged_output(out, replace=force, flag="--out") as stage:
        result = build_model(session_root, opt)
        try:
            summary = write_model(result, stage, render=opt.render)
        except RuntimeError as exc:
            raise UsageError(f"--out {out}: {exc}") from None
    return summary
