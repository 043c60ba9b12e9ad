"""Stereo visual odometry with a keyframe map and a sliding-window bundle adjustment.

Per frame: KLT tracks from the previous left image, PnP RANSAC of the tracked map
points (metric: the points come from the calibrated baseline), LOST below a minimum of
inliers. Per keyframe (tracked ratio fallen, parallax, or a gap in frames): stereo
matches along rows for the tracked points and new corners, new map points from their
disparity, then a bundle adjustment of the last N keyframes with the keyframes just
older than the window held fixed (the gauge). Each frame's pose is stored relative to
its keyframe, so the trajectory follows the keyframes when the adjustment moves them.

Poses are ``camera_to_world`` 4x4 of the left rectified camera; the world is the first
keyframe's camera frame unless a datum is set (see :meth:`StereoSLAM.transform_world`).

When neither the tracks nor the keyframe map can place a frame, an outside pose fix in
the map's own world (``StereoSLAM.pose_fix``: the coded plate's targets, once the plate is
the datum) may: tracking restarts there on a new keyframe that the window adjustment holds
fixed, like the datum's, because it shares no points with the map it lost.

Sightings of points of known world position on a keyframe (``control_revisit``: the coded
plate's targets) are revisits of the datum: when the keyframe's pose from them disagrees with
the map's, the whole map is adjusted on every such sighting so far, so the drift of a stretch
without the datum in view (a survey's turn facing the tank's walls) is taken out as soon as it
comes back.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from oaworkstation.slam.features import FeatureParams, detect_corners, match_stereo, to_gray, track_klt
from oaworkstation.slam.heap import release_freed_memory
from oaworkstation.slam.window_ba import (
    BAObservations,
    ControlObservations,
    StereoIntrinsics,
    adjust_stereo_keyframes,
)

TRACKING = "TRACKING"
LOST = "LOST"
RELOCALISED = "RELOCALISED"


@dataclass
class SlamParams:
    window_keyframes: int = 10
    fixed_keyframes: int = 3  # older keyframes held as the gauge of the window
    min_inliers: int = 25  # fewer -> LOST
    keyframe_tracked_ratio: float = 0.7  # new keyframe when tracks fall below this share of the last one's
    keyframe_max_gap: int = 8  # frames
    keyframe_translation_frac: float = 0.08  # of the median scene depth
    keyframe_rotation_deg: float = 8.0
    max_depth_baselines: float = 120.0  # farther points are too uncertain to map
    pnp_reprojection_px: float = 2.0
    ba_loss: str = "HUBER"
    ba_loss_px: float = 1.5
    ba_iterations: int = 8
    # a window adjustment stops when a step lowers its cost by < 0.01 %: on 15 windows of the pool survey
    # the poses then lie within 0.01 mm of those at Ceres' 1e-6 (3 iterations instead of 4-6), and each
    # window is solved again at the next keyframe. Whole-map adjustments keep 1e-6
    ba_function_tolerance: float = 1e-4
    # Ceres threads of the window adjustment. 2 take a window's solve from ~118 to ~91 ms on a 2-core
    # machine, but Ceres' threaded sums are not reproducible (poses differ by ~1e-16 from run to run,
    # which SLAM's later choices can amplify): one thread keeps a session's result the same every run
    ba_threads: int = 1
    relocalise_min_inliers: int = 30
    loop_min_gap_keyframes: int = 40  # a revisit is a keyframe at least this much older
    loop_check_every: int = 3  # keyframes
    # the return-to-start survey (120 s) revisits its start at keyframes 219 and 225, six apart: a long
    # cooldown after an earlier revisit kept both out
    loop_cooldown_keyframes: int = 6
    loop_min_matches: int = 60
    # a revisit's PnP needs this many inliers: on that survey a 42-inlier match to the middle of the
    # survey (keyframe 213 <-> 92) moved the end 16 mm from the truth; the start's had 123 and 201
    loop_min_inliers: int = 80
    # a revisit that disagrees with the live pose by less than this is only recorded. It was 2 cm while a
    # closure made the end-point error worse (7.8 -> 18 mm): that was the whole-map adjustment trusting
    # long KLT tracks (see _split_tracks), not the closure; with cut tracks the start's two closures
    # (4.3 and 5.9 mm) bring the end from 8.7 to 5.0 mm of the truth. 2 mm keeps a map that is already
    # consistent (a survey going back and forth revisits every few keyframes) from a whole-map
    # adjustment at each revisit
    loop_min_correction_m: float = 0.002
    # a keyframe's control sightings (control_revisit: the coded plate's targets) whose own pose lies this far
    # from the keyframe's are a revisit of the datum: the whole map is adjusted on every control so far
    control_min_correction_m: float = 0.004
    control_min_sightings: int = 6
    global_adjustment: bool = False  # finish() adjusts all keyframes at once (the offline pass)
    global_iterations: int = 30
    global_track_keyframes: int = 12  # a whole-map adjustment uses each KLT track over this many keyframes
    features: FeatureParams = field(default_factory=FeatureParams)


@dataclass
class Keyframe:
    id: int
    frame_index: int
    time_s: float
    world_to_camera: np.ndarray  # 4x4
    point_ids: np.ndarray  # (n,)
    left_px: np.ndarray  # (n, 2)
    right_x: np.ndarray  # (n,) NaN if unmatched
    descriptors: np.ndarray | None = None  # (m, 32) ORB at the sightings that ORB could describe
    descriptor_point_ids: np.ndarray | None = None  # (m,)
    anchored: bool = False  # placed by an outside pose fix: a gauge of the window adjustment
    revisit_of: int = -1  # a loop closure's old keyframe: the sightings from revisit_from on are its points
    revisit_from: int = -1


@dataclass
class FrameResult:
    index: int
    time_s: float
    state: str
    camera_to_world: np.ndarray | None
    tracked: int
    inliers: int
    is_keyframe: bool
    ms: float


def _invert(t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    r = t[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t[:3, 3]
    return out


def _pose_from_rt(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3))[0]
    t[:3, 3] = np.asarray(tvec, np.float64).reshape(3)
    return t


class StereoSLAM:
    """Feed rectified stereo pairs in time order with :meth:`process`."""

    def __init__(self, intrinsics: StereoIntrinsics, params: SlamParams | None = None) -> None:
        self.intr = intrinsics
        self.p = params or SlamParams()
        self.K = intrinsics.matrix
        self.points: dict[int, np.ndarray] = {}  # map point id -> world xyz
        self.point_colour: dict[int, np.ndarray] = {}
        self.keyframes: list[Keyframe] = []
        self._next_point = 0
        # per-frame record: (index, time, keyframe id, keyframe_to_camera 4x4 or None, state)
        self.frames: list[tuple[int, float, int, np.ndarray | None, str]] = []
        self.state = LOST
        self.lost_events = 0
        self.relocalisations = 0
        self.loop_closures = 0
        self.ba_ms: list[float] = []
        self.frame_ms: list[float] = []
        self.frontend_ms: list[float] = []  # frame time less the back end (window BA, loop closure)
        self._backend_s = 0.0
        self._prev_gray: np.ndarray | None = None
        self._px = np.empty((0, 2), np.float32)
        self._ids = np.empty(0, np.int64)
        self._world_to_camera: np.ndarray | None = None
        self._velocity = np.eye(4)  # camera(k) from camera(k-1)
        self._kf_tracked = 0
        self._initialised = False
        self._orb = cv2.ORB.create(nfeatures=1000, edgeThreshold=19, patchSize=31, fastThreshold=10)
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self._last_loop_kf = -10**9
        self.loop_events: list[dict] = []
        self.loop_checks: list[tuple[int, int, int]] = []  # (keyframe, best old keyframe, votes): diagnostics
        # (rectified left image, frame index) -> world_to_camera in this map's world, or None: asked only
        # when the map cannot place a frame (see the module docstring)
        self.pose_fix: Callable[[np.ndarray, int], np.ndarray | None] | None = None
        self.pose_fixes = 0  # relocalisations that came from pose_fix
        self.global_control = 0  # control sightings in finish()'s global adjustment
        self._control: list[ControlObservations] = []  # every keyframe's control sightings (control_revisit)
        self.control_events: list[dict] = []

    def set_initial_world_to_camera(self, world_to_camera: np.ndarray) -> None:
        """The first keyframe's pose (e.g. R1 so that the world is the left camera, not the rectified one)."""
        if self._initialised:
            raise RuntimeError("the map is already initialised")
        self._world_to_camera = np.asarray(world_to_camera, float).copy()

    # ---------------------------------------------------------------- helpers
    def _new_point_ids(self, n: int) -> np.ndarray:
        ids = np.arange(self._next_point, self._next_point + n, dtype=np.int64)
        self._next_point += n
        return ids

    def _triangulate(self, left_px: np.ndarray, right_x: np.ndarray, camera_to_world: np.ndarray) -> np.ndarray:
        disparity = left_px[:, 0] - right_x
        z = self.intr.fx * self.intr.baseline_m / disparity
        x = (left_px[:, 0] - self.intr.cx) * z / self.intr.fx
        y = (left_px[:, 1] - self.intr.cy) * z / self.intr.fy
        cam = np.column_stack([x, y, z])
        return cam @ camera_to_world[:3, :3].T + camera_to_world[:3, 3]

    def _project(self, world: np.ndarray, world_to_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cam = world @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
        z = cam[:, 2]
        px = np.column_stack([self.intr.fx * cam[:, 0] / z + self.intr.cx, self.intr.fy * cam[:, 1] / z + self.intr.cy])
        return px, z

    def _median_depth(self, world_to_camera: np.ndarray, ids: np.ndarray) -> float:
        if ids.size == 0:
            return 1.0
        world = np.array([self.points[i] for i in ids])
        _, z = self._project(world, world_to_camera)
        z = z[z > 0]
        return float(np.median(z)) if z.size else 1.0

    # ---------------------------------------------------------------- the frame
    def process(self, left: np.ndarray, right: np.ndarray, time_s: float, index: int | None = None) -> FrameResult:
        t0 = time.perf_counter()
        self._backend_s = 0.0
        index = len(self.frames) if index is None else index
        gray_l, gray_r = to_gray(left), to_gray(right)
        if not self._initialised:
            result = self._initialise(gray_l, gray_r, time_s, index, left)
        else:
            result = self._track(gray_l, gray_r, time_s, index, left)
        ms = (time.perf_counter() - t0) * 1000.0
        result.ms = ms
        self.frame_ms.append(ms)
        self.frontend_ms.append(ms - self._backend_s * 1000.0)
        self._prev_gray = gray_l
        return result

    def _initialise(self, gray_l, gray_r, time_s, index, colour) -> FrameResult:
        world_to_camera = np.eye(4) if self._world_to_camera is None else self._world_to_camera
        kf, matched = self._start_at(world_to_camera, gray_l, gray_r, time_s, index, colour)
        if kf is None:
            self.frames.append((index, time_s, -1, None, LOST))
            self.state = LOST
            return FrameResult(index, time_s, LOST, None, matched, 0, False, 0.0)
        self._initialised = True
        self.frames.append((index, time_s, kf.id, np.eye(4), TRACKING))
        return FrameResult(index, time_s, TRACKING, _invert(world_to_camera), matched, matched, True, 0.0)

    def _start_at(self, world_to_camera, gray_l, gray_r, time_s, index, colour,
                  anchored: bool = False) -> tuple[Keyframe | None, int]:
        """Tracking (re)starts at a known pose: fresh stereo points on a new keyframe, which becomes the
        one tracked against. (None, matches) when too few corners match in the right image."""
        px = detect_corners(gray_l, np.empty((0, 2)), self.p.features)
        right_x, ok = match_stereo(gray_l, gray_r, px, self.p.features, disparity_guess=0.0)
        ok &= self._depth_ok(px, right_x)
        matched = int(np.count_nonzero(ok))
        if matched < self.p.min_inliers:
            return None, matched
        px, right_x = px[ok], right_x[ok]
        ids = self._new_point_ids(len(px))
        for i, X, c in zip(ids, self._triangulate(px, right_x, _invert(world_to_camera)), self._colours(colour, px)):
            self.points[int(i)] = X
            self.point_colour[int(i)] = c
        kf = Keyframe(len(self.keyframes), index, time_s, world_to_camera.copy(), ids, px.astype(np.float64),
                      right_x, anchored=anchored)
        self._describe_keyframe(kf, gray_l)
        self.keyframes.append(kf)
        self._px, self._ids = px, ids
        self._world_to_camera = world_to_camera.copy()
        self._kf_tracked = len(ids)
        self.state = TRACKING
        return kf, matched

    def _depth_ok(self, px: np.ndarray, right_x: np.ndarray) -> np.ndarray:
        disparity = px[:, 0] - right_x
        return disparity * self.p.max_depth_baselines > self.intr.fx

    @staticmethod
    def _colours(image: np.ndarray, px: np.ndarray) -> np.ndarray:
        h, w = image.shape[:2]
        xi = np.clip(np.round(px[:, 0]).astype(int), 0, w - 1)
        yi = np.clip(np.round(px[:, 1]).astype(int), 0, h - 1)
        values = image[yi, xi]
        if values.ndim == 1:
            values = np.repeat(values[:, None], 3, axis=1)
        return values[:, ::-1].astype(np.uint8) if image.ndim == 3 else values.astype(np.uint8)  # BGR -> RGB

    def _track(self, gray_l, gray_r, time_s, index, colour) -> FrameResult:
        # _initialise set the pose and process() the previous image before any frame is tracked
        assert self._world_to_camera is not None and self._prev_gray is not None
        if self.state == LOST:
            # the last tracks are stale: only the keyframe map can place this frame (no silent jump)
            found = self._relocalise(gray_l)
            if found is None:
                return self._fix_or_lost(gray_l, gray_r, time_s, index, colour, 0)
            pose, px, ids = found
            self.relocalisations += 1
            inliers = np.ones(len(ids), bool)
            tracked = len(ids)
        else:
            predicted = self._velocity @ self._world_to_camera
            pred_px = None
            if self._ids.size:
                world = np.array([self.points[int(i)] for i in self._ids])
                pred_px, z = self._project(world, predicted)
                pred_px = np.where((z > 0)[:, None], pred_px, self._px).astype(np.float32)
            px, ok = track_klt(self._prev_gray, gray_l, self._px, self.p.features, pred_px)
            if pred_px is not None and np.count_nonzero(ok) < self.p.min_inliers:
                px2, ok2 = track_klt(self._prev_gray, gray_l, self._px, self.p.features, None)
                if np.count_nonzero(ok2) > np.count_nonzero(ok):
                    px, ok = px2, ok2
            px, ids = px[ok], self._ids[ok]
            tracked = len(ids)
            pose, inliers = self._solve_pnp(px, ids, predicted)
            if pose is None:
                found = self._relocalise(gray_l)
                if found is None:
                    return self._fix_or_lost(gray_l, gray_r, time_s, index, colour, tracked)
                pose, px, ids = found
                inliers = np.ones(len(ids), bool)
        px, ids = px[inliers], ids[inliers]
        was_lost = self.state == LOST
        self._velocity = np.eye(4) if was_lost else pose @ _invert(self._world_to_camera)
        self._world_to_camera = pose
        self._px, self._ids = px, ids
        state = RELOCALISED if was_lost else TRACKING
        is_kf = self._need_keyframe(pose, len(ids)) or was_lost
        if is_kf:
            self._add_keyframe(gray_l, gray_r, time_s, index, colour)
        kf = self.keyframes[-1]
        self.frames.append((index, time_s, kf.id, self._world_to_camera @ _invert(kf.world_to_camera), state))
        self.state = TRACKING
        return FrameResult(index, time_s, state, _invert(self._world_to_camera), tracked, len(ids), is_kf, 0.0)

    def _solve_pnp(self, px: np.ndarray, ids: np.ndarray, predicted: np.ndarray):
        if len(ids) < self.p.min_inliers:
            return None, None
        world = np.array([self.points[i] for i in ids], np.float64)
        rvec0 = cv2.Rodrigues(predicted[:3, :3])[0]
        tvec0 = predicted[:3, 3].reshape(3, 1).copy()
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            world, px.astype(np.float64), self.K, None, rvec0.copy(), tvec0.copy(), useExtrinsicGuess=True,
            iterationsCount=100, reprojectionError=self.p.pnp_reprojection_px, confidence=0.999,
            flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok or inl is None or len(inl) < self.p.min_inliers:
            ok, rvec, tvec, inl = cv2.solvePnPRansac(
                world, px.astype(np.float64), self.K, None, iterationsCount=200,
                reprojectionError=self.p.pnp_reprojection_px, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
            if not ok or inl is None or len(inl) < self.p.min_inliers:
                return None, None
        inl = np.asarray(inl, np.intp).reshape(-1)
        rvec, tvec = cv2.solvePnPRefineLM(world[inl], px[inl].astype(np.float64), self.K, None, rvec, tvec)
        pose = _pose_from_rt(rvec, tvec)
        proj, z = self._project(world, pose)
        err = np.linalg.norm(proj - px, axis=1)
        inliers = (err < self.p.pnp_reprojection_px) & (z > 0)
        if np.count_nonzero(inliers) < self.p.min_inliers:
            return None, None
        return pose, inliers

    def _fix_or_lost(self, gray_l, gray_r, time_s, index, colour, tracked) -> FrameResult:
        """The map could not place this frame: restart at an outside pose fix if there is one, else LOST."""
        pose = self.pose_fix(colour, index) if self.pose_fix is not None else None
        if pose is None:
            return self._lost(index, time_s, tracked, gray_l)
        result = self._restart_at(np.asarray(pose, float), gray_l, gray_r, time_s, index, colour)
        return result if result is not None else self._lost(index, time_s, tracked, gray_l)

    def _restart_at(self, world_to_camera, gray_l, gray_r, time_s, index, colour) -> FrameResult | None:
        """Tracking restarts at an outside pose fix, on an anchored keyframe (a gauge of its own part)."""
        was_lost = self.state == LOST
        kf, matched = self._start_at(world_to_camera, gray_l, gray_r, time_s, index, colour, anchored=True)
        if kf is None:
            return None
        self._velocity = np.eye(4)
        if not was_lost:  # lost and found in one frame: still a loss, reported as one
            self.lost_events += 1
        self.relocalisations += 1
        self.pose_fixes += 1
        self.frames.append((index, time_s, kf.id, np.eye(4), RELOCALISED))
        return FrameResult(index, time_s, RELOCALISED, _invert(world_to_camera), matched, matched, True, 0.0)

    def _lost(self, index, time_s, tracked, gray_l) -> FrameResult:
        if self.state != LOST:
            self.lost_events += 1
        self.state = LOST
        self.frames.append((index, time_s, -1, None, LOST))
        self._velocity = np.eye(4)
        return FrameResult(index, time_s, LOST, None, tracked, 0, False, 0.0)

    # ---------------------------------------------------------------- place recognition
    def _describe_keyframe(self, kf: Keyframe, gray: np.ndarray) -> None:
        """ORB descriptors at the keyframe's sightings (for relocalisation and loop detection)."""
        kps, desc = self._describe(gray, kf.left_px)
        if desc is None or not kps:
            kf.descriptors, kf.descriptor_point_ids = np.empty((0, 32), np.uint8), np.empty(0, np.int64)
            return
        kf.descriptors = desc
        kf.descriptor_point_ids = kf.point_ids[np.array([k.class_id for k in kps], dtype=np.int64)]

    def _describe(self, gray: np.ndarray, px: np.ndarray):
        """ORB descriptors at given corners, upright (angle 0) and at full resolution on both sides of a match,
        so a keyframe's sightings and a query frame's corners are described alike; class_id = row in px."""
        kps = [cv2.KeyPoint(float(x), float(y), 31.0, 0.0, 0.0, 0, i) for i, (x, y) in enumerate(px)]
        return self._orb.compute(gray, kps)

    def _query_features(self, gray: np.ndarray):
        corners = detect_corners(gray, np.empty((0, 2)), self.p.features, max_new=1000)
        if len(corners) == 0:
            return [], None
        return self._describe(gray, corners)

    def _match_map(self, gray: np.ndarray, keyframes: list[Keyframe], min_matches: int):
        """ORB in this frame matched (ratio test) to the map points of ``keyframes``: (px, point ids)."""
        candidates = [kf for kf in keyframes if kf.descriptors is not None and len(kf.descriptors)]
        if not candidates:
            return None
        kps, desc = self._query_features(gray)
        if desc is None or len(kps) < min_matches:
            return None
        # one descriptor per map point (its newest sighting): several near-copies of one point would
        # defeat the ratio test, whose second neighbour must be another point
        candidates = sorted(candidates, key=lambda kf: -kf.id)
        map_desc = np.vstack([kf.descriptors for kf in candidates if kf.descriptors is not None])
        map_ids = np.concatenate([kf.descriptor_point_ids for kf in candidates])
        _, first = np.unique(map_ids, return_index=True)
        map_desc, map_ids = map_desc[first], map_ids[first]
        pairs = self._matcher.knnMatch(desc, map_desc, k=2)
        px, ids, seen = [], [], set()
        for m in pairs:
            if len(m) < 2 or m[0].distance > 0.8 * m[1].distance or m[0].distance > 64:
                continue
            pid = int(map_ids[m[0].trainIdx])
            if pid in seen or pid not in self.points:
                continue
            seen.add(pid)
            px.append(kps[m[0].queryIdx].pt)
            ids.append(pid)
        if len(ids) < min_matches:
            return None
        return np.array(px, np.float32), np.array(ids, np.int64)

    def _pnp_global(self, px: np.ndarray, ids: np.ndarray, min_inliers: int):
        world = np.array([self.points[i] for i in ids], np.float64)
        ok, rvec, tvec, inl = cv2.solvePnPRansac(world, px.astype(np.float64), self.K, None, iterationsCount=300,
                                                 reprojectionError=self.p.pnp_reprojection_px, confidence=0.999,
                                                 flags=cv2.SOLVEPNP_EPNP)
        if not ok or inl is None or len(inl) < min_inliers:
            return None
        inl = np.asarray(inl, np.intp).reshape(-1)
        rvec, tvec = cv2.solvePnPRefineLM(world[inl], px[inl].astype(np.float64), self.K, None, rvec, tvec)
        pose = _pose_from_rt(rvec, tvec)
        proj, z = self._project(world, pose)
        good = (np.linalg.norm(proj - px, axis=1) < self.p.pnp_reprojection_px) & (z > 0)
        if np.count_nonzero(good) < min_inliers:
            return None
        return pose, px[good], ids[good]

    def _relocalise(self, gray_l):
        """Pose against the recent keyframes' map points by ORB matching + PnP RANSAC (same world: no jump)."""
        recent = self.keyframes[-2 * self.p.window_keyframes:]
        found = self._match_map(gray_l, recent, self.p.relocalise_min_inliers)
        if found is None:
            return None
        return self._pnp_global(found[0], found[1], self.p.relocalise_min_inliers)

    def _detect_loop(self, kf: Keyframe, gray: np.ndarray) -> None:
        """Revisit of an old keyframe (descriptor voting): its points join this keyframe, then a global BA."""
        start = time.perf_counter()
        try:
            self._detect_loop_inner(kf, gray)
        finally:
            self._backend_s += time.perf_counter() - start

    def _detect_loop_inner(self, kf: Keyframe, gray: np.ndarray) -> None:
        n = len(self.keyframes)
        if (kf.id - self._last_loop_kf < self.p.loop_cooldown_keyframes or n <= self.p.loop_min_gap_keyframes
                or kf.id % self.p.loop_check_every):
            return
        old = self.keyframes[: n - self.p.loop_min_gap_keyframes]
        kps, desc = self._query_features(gray)
        if desc is None or len(kps) < self.p.loop_min_matches:
            return
        best, best_votes = None, 0
        for cand in old[:: max(1, len(old) // 40)]:
            if cand.descriptors is None or len(cand.descriptors) < self.p.loop_min_matches:
                continue
            pairs = self._matcher.knnMatch(desc, cand.descriptors, k=2)
            votes = sum(1 for m in pairs if len(m) == 2 and m[0].distance < 0.75 * m[1].distance)
            if votes > best_votes:
                best, best_votes = cand, votes
        self.loop_checks.append((kf.id, best.id if best is not None else -1, best_votes))
        if best is None or best_votes < self.p.loop_min_matches:
            return
        neighbours = [k for k in old if abs(k.id - best.id) <= 2]
        found = self._match_map(gray, neighbours, self.p.loop_min_inliers)
        if found is None:
            return
        solved = self._pnp_global(found[0], found[1], self.p.loop_min_inliers)
        if solved is None:
            return
        pose, px, ids = solved
        correction = float(np.linalg.norm((_invert(pose) - _invert(kf.world_to_camera))[:3, 3]))
        self._last_loop_kf = kf.id
        self.loop_closures += 1
        event = {"keyframe": kf.id, "matched_keyframe": best.id, "votes": best_votes, "inliers": int(len(ids)),
                 "correction_m": correction, "corrected": correction >= self.p.loop_min_correction_m}
        self.loop_events.append(event)
        if not event["corrected"]:
            return
        new = ~np.isin(ids, kf.point_ids)
        kf.revisit_of, kf.revisit_from = best.id, int(kf.point_ids.size)
        kf.point_ids = np.concatenate([kf.point_ids, ids[new]])
        kf.left_px = np.vstack([kf.left_px, px[new].astype(np.float64)])
        kf.right_x = np.concatenate([kf.right_x, np.full(np.count_nonzero(new), np.nan)])
        # with every control sighting so far, as the datum's revisits and the offline pass adjust:
        # without them the closure's whole-map adjustment let the map leave the plate's frame
        self._adjust(self.keyframes, {self.keyframes[0].id}, self.p.global_iterations, self.all_control())
        self._world_to_camera = kf.world_to_camera.copy()

    def control_revisit(self, control: ControlObservations) -> dict | None:
        """Sightings, on the newest keyframe, of points whose world position is known (the coded plate's
        targets once the plate is the datum): a revisit of the datum, found by their ids.

        The keyframe's pose from these sightings alone (PnP) is compared with the map's; when they
        disagree by ``control_min_correction_m`` or more, the drift since the datum was last seen is
        corrected at once: a whole-map adjustment with every keyframe's control so far (as the
        offline pass does at the end), so the live trajectory stays in the datum's frame through
        the stretches where the datum is out of view. Returns the event (or None: too few sightings,
        or not the newest keyframe's).
        """
        if not self.keyframes or len(control) < self.p.control_min_sightings:
            return None
        kf = self.keyframes[-1]
        mine = np.asarray(control.keyframe).reshape(-1) == kf.id
        if np.count_nonzero(mine) < self.p.control_min_sightings:
            return None
        start = time.perf_counter()
        try:
            self._control.append(control)
            xyz = np.asarray(control.world_xyz, np.float64)[mine]
            px = np.asarray(control.left_px, np.float64)[mine]
            rvec0 = cv2.Rodrigues(kf.world_to_camera[:3, :3])[0]
            ok, rvec, tvec = cv2.solvePnP(xyz, px, self.K, None, rvec0, kf.world_to_camera[:3, 3].reshape(3, 1).copy(),
                                          useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
            if not ok:
                return None
            seen = _invert(_pose_from_rt(rvec, tvec))[:3, 3]
            correction = float(np.linalg.norm(seen - _invert(kf.world_to_camera)[:3, 3]))
            event = {"keyframe": kf.id, "sightings": int(np.count_nonzero(mine)), "correction_m": correction,
                     "corrected": correction >= self.p.control_min_correction_m}
            self.control_events.append(event)
            if event["corrected"]:
                self._adjust(self.keyframes, {self.keyframes[0].id}, self.p.global_iterations, self.all_control())
                self._world_to_camera = kf.world_to_camera.copy()
            return event
        finally:
            self._backend_s += time.perf_counter() - start

    def all_control(self) -> ControlObservations | None:
        """Every control sighting given to :meth:`control_revisit` so far, as one set (None: none)."""
        if not self._control:
            return None
        c0 = self._control[0]
        return ControlObservations(np.concatenate([np.asarray(c.keyframe).reshape(-1) for c in self._control]),
                                   np.vstack([c.world_xyz for c in self._control]),
                                   np.vstack([c.left_px for c in self._control]), sigma_px=c0.sigma_px,
                                   loss_sigmas=c0.loss_sigmas)

    # ---------------------------------------------------------------- datum
    def transform_world(self, new_from_old: np.ndarray) -> None:
        """Re-express the whole map (keyframes, points, current pose) in another world frame (rigid)."""
        new_from_old = np.asarray(new_from_old, float)
        old_from_new = _invert(new_from_old)
        for kf in self.keyframes:
            kf.world_to_camera = kf.world_to_camera @ old_from_new
        r, t = new_from_old[:3, :3], new_from_old[:3, 3]
        for pid, X in self.points.items():
            self.points[pid] = r @ X + t
        if self._world_to_camera is not None:
            self._world_to_camera = self._world_to_camera @ old_from_new

    def _need_keyframe(self, pose: np.ndarray, n_tracked: int) -> bool:
        kf = self.keyframes[-1]
        if n_tracked < self.p.keyframe_tracked_ratio * self._kf_tracked:
            return True
        if len(self.frames) - self._frame_position(kf.frame_index) >= self.p.keyframe_max_gap:
            return True
        relative = pose @ _invert(kf.world_to_camera)
        angle = np.degrees(np.arccos(np.clip((np.trace(relative[:3, :3]) - 1) / 2, -1, 1)))
        if angle > self.p.keyframe_rotation_deg:
            return True
        depth = self._median_depth(pose, self._ids)
        return float(np.linalg.norm(relative[:3, 3])) > self.p.keyframe_translation_frac * depth

    def _frame_position(self, frame_index: int) -> int:
        for k in range(len(self.frames) - 1, -1, -1):
            if self.frames[k][0] == frame_index:
                return k
        return 0

    def _add_keyframe(self, gray_l, gray_r, time_s, index, colour) -> None:
        pose = self._world_to_camera
        assert pose is not None  # keyframes are added only after the map is initialised
        camera_to_world = _invert(pose)
        # stereo matches for the tracked map points: guess from their predicted depth
        world = np.array([self.points[int(i)] for i in self._ids]) if self._ids.size else np.empty((0, 3))
        if len(world):
            _, z = self._project(world, pose)
            guess = self.intr.fx * self.intr.baseline_m / np.maximum(z, 1e-3)
        else:
            guess = np.empty(0)
        right_old, ok_old = match_stereo(gray_l, gray_r, self._px, self.p.features, guess)
        right_old = np.where(ok_old, right_old, np.nan)
        new_px = detect_corners(gray_l, self._px, self.p.features)
        median_disp = float(np.median(guess)) if guess.size else 0.0
        right_new, ok_new = match_stereo(gray_l, gray_r, new_px, self.p.features, median_disp)
        ok_new &= self._depth_ok(new_px, right_new)
        new_px, right_new = new_px[ok_new], right_new[ok_new]
        new_ids = self._new_point_ids(len(new_px))
        for i, X, c in zip(new_ids, self._triangulate(new_px, right_new, camera_to_world),
                           self._colours(colour, new_px)):
            self.points[int(i)] = X
            self.point_colour[int(i)] = c
        ids = np.concatenate([self._ids, new_ids])
        px = np.vstack([self._px, new_px]).astype(np.float32)
        right = np.concatenate([right_old, right_new])
        kf = Keyframe(len(self.keyframes), index, time_s, pose.copy(), ids, px.astype(np.float64), right)
        self.keyframes.append(kf)
        self._px, self._ids = px, ids
        self._kf_tracked = len(ids)
        self._window_adjust()
        self._world_to_camera = self.keyframes[-1].world_to_camera.copy()
        self._describe_keyframe(kf, gray_l)
        self._detect_loop(kf, gray_l)

    def _window_adjust(self) -> None:
        n = self.p.window_keyframes
        window = self.keyframes[-n:]
        if len(window) < 2:
            return
        window_ids = {kf.id for kf in window}
        pts = np.unique(np.concatenate([kf.point_ids for kf in window]))
        fixed: set[int] = set()
        older = [kf for kf in self.keyframes[:-n]][-self.p.fixed_keyframes:] if len(self.keyframes) > n else []
        use = list(window)
        for kf in reversed(older):
            if np.intersect1d(kf.point_ids, pts, assume_unique=False).size:
                use.append(kf)
                fixed.add(kf.id)
        fixed |= {kf.id for kf in window if kf.anchored}  # a pose fix holds its keyframe as the datum does
        if not fixed:
            fixed.add(window[0].id)
        kf_col, pt_col, left_col, right_col = [], [], [], []
        for kf in use:
            sel = np.isin(kf.point_ids, pts)
            kf_col.append(np.full(np.count_nonzero(sel), kf.id))
            pt_col.append(kf.point_ids[sel])
            left_col.append(kf.left_px[sel])
            right_col.append(kf.right_x[sel])
        obs = BAObservations(np.concatenate(kf_col), np.concatenate(pt_col), np.vstack(left_col),
                             np.concatenate(right_col))
        poses = {kf.id: kf.world_to_camera for kf in use}
        result = adjust_stereo_keyframes(self.intr, poses, {int(i): self.points[int(i)] for i in pts}, obs, fixed,
                                         robust_loss=self.p.ba_loss, loss_scale_px=self.p.ba_loss_px,
                                         max_iterations=self.p.ba_iterations, threads=self.p.ba_threads,
                                         function_tolerance=self.p.ba_function_tolerance)
        self.ba_ms.append(result.seconds * 1000.0)
        self._backend_s += result.seconds
        for kf in use:
            if kf.id in window_ids and kf.id not in fixed:
                kf.world_to_camera = result.world_to_camera[kf.id]
        for pid, X in result.points_world.items():
            self.points[pid] = X
        self._drop_outlier_observations(window)

    def _drop_outlier_observations(self, window: list[Keyframe], max_px: float = 4.0) -> None:
        """Forget sightings the adjustment could not explain, so they stop pulling on later windows."""
        last = window[-1]
        for kf in window:
            if kf.point_ids.size == 0:
                continue
            world = np.array([self.points[i] for i in kf.point_ids])
            px, z = self._project(world, kf.world_to_camera)
            bad = (np.linalg.norm(px - kf.left_px, axis=1) > max_px) | (z <= 0)
            if kf is last:
                keep_track = ~bad
                self._px, self._ids = self._px[keep_track], self._ids[keep_track]
            if np.any(bad):
                if kf.revisit_of >= 0:
                    kf.revisit_from = int(np.count_nonzero(~bad[:kf.revisit_from]))
                kf.point_ids, kf.left_px, kf.right_x = kf.point_ids[~bad], kf.left_px[~bad], kf.right_x[~bad]

    def finish(self, control: ControlObservations | None = None) -> None:
        """End of the sequence: with ``global_adjustment``, one bundle adjustment over every keyframe.

        Seeded by the live solution. Without ``control`` the first keyframe holds the gauge (its
        pose is the datum) and each anchored keyframe that of its part. ``control``: keyframe
        sightings of points whose position in this map's world is known (the coded plate's
        targets, once the plate is the datum): they tie each part of the map they reach to the
        world, and such a part has no fixed keyframe.
        """
        if not self.p.global_adjustment or len(self.keyframes) < 3:
            return
        self.global_control = 0 if control is None else len(control)
        self._adjust(self.keyframes, {self.keyframes[0].id}, self.p.global_iterations, control)

    def _observations(self, use: list[Keyframe]) -> BAObservations:
        kf_col, pt_col, left_col, right_col = [], [], [], []
        for kf in use:
            kf_col.append(np.full(kf.point_ids.size, kf.id))
            pt_col.append(kf.point_ids)
            left_col.append(kf.left_px)
            right_col.append(kf.right_x)
        return BAObservations(np.concatenate(kf_col), np.concatenate(pt_col), np.vstack(left_col),
                              np.concatenate(right_col))

    def _split_tracks(self, use: list[Keyframe], obs: BAObservations, span: int) -> tuple[BAObservations, np.ndarray]:
        """Each map point's sightings cut into pieces of ``span`` keyframes, a separate point each.

        Why: a KLT track is consistent over the few keyframes a window adjustment sees, not over
        the dozens a slow survey keeps a point in view. On the simulated plate survey, with the
        true poses held, sightings on tracks of 1-3 keyframes fit to 0.18 px rms, on tracks of 25
        and more to 1.6 px: a whole-map adjustment that trusts the long tracks lowers its cost by
        bending the trajectory (keyframe rms error 6 -> 29 mm). The long-range ties of a global
        adjustment are the loop closures' and the control points'; a revisit's sightings count
        as sightings in the old keyframe it matched, so they join that keyframe's piece.
        Returns the observations on piece ids and, per piece id, the original point id.
        """
        where = obs.keyframe.copy()  # the keyframe whose piece a sighting belongs to
        offset = 0
        for kf in use:
            n = kf.point_ids.size
            if kf.revisit_of >= 0 and 0 <= kf.revisit_from < n:
                where[offset + kf.revisit_from: offset + n] = kf.revisit_of
            offset += n
        order = np.argsort(obs.point, kind="stable")
        sorted_pts = obs.point[order]
        starts = np.flatnonzero(np.r_[True, sorted_pts[1:] != sorted_pts[:-1]])
        first = np.minimum.reduceat(where[order], starts)
        first_of = np.empty(order.size, np.int64)
        first_of[order] = np.repeat(first, np.diff(np.r_[starts, order.size]))
        piece = (where - first_of) // max(1, span)
        keys, piece_id = np.unique(np.column_stack([obs.point, piece]), axis=0, return_inverse=True)
        return (BAObservations(obs.keyframe, piece_id.reshape(-1).astype(np.int64), obs.left_px, obs.right_x),
                keys[:, 0].astype(np.int64))

    def _gauge(self, use: list[Keyframe], obs: BAObservations, fixed: set[int],
               control: ControlObservations | None, min_control: int = 6) -> set[int]:
        """The keyframes to hold: ``fixed`` and the anchored ones, except in a part of the map (keyframes
        linked through shared points) with at least ``min_control`` control sightings: those tie it."""
        fixed = fixed | {kf.id for kf in use if kf.anchored}  # each pose fix is a gauge of its own part
        if control is None or not len(control):
            return fixed
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        kf_ids = np.array([kf.id for kf in use])
        kf_row = np.searchsorted(kf_ids, obs.keyframe)  # use is in id order
        _, pt_col = np.unique(obs.point, return_inverse=True)
        n_kf = len(kf_ids)
        graph = coo_matrix((np.ones(kf_row.size), (kf_row, n_kf + pt_col)), shape=(n_kf + pt_col.max() + 1,) * 2)
        _, label = connected_components(graph, directed=False)
        part = label[:n_kf]
        ctl_kf = np.asarray(control.keyframe).reshape(-1)
        ctl_kf = ctl_kf[np.isin(ctl_kf, kf_ids)]
        sightings = np.bincount(part[np.searchsorted(kf_ids, ctl_kf)], minlength=part.max() + 1)
        tied = {int(k) for k, p in zip(kf_ids, part) if sightings[p] >= min_control}
        held = fixed - tied
        for p in np.unique(part):  # a part with no hold and no control would float: hold its first keyframe
            members = kf_ids[part == p]
            if sightings[p] < min_control and not held.intersection(members.tolist()):
                held.add(int(members[0]))
        return held

    def _adjust(self, use: list[Keyframe], fixed: set[int], iterations: int,
                control: ControlObservations | None = None) -> None:
        """A whole-map adjustment (loop closure, the offline pass) on tracks cut to
        ``global_track_keyframes`` (see :meth:`_split_tracks`)."""
        obs = self._observations(use)
        fixed = self._gauge(use, obs, fixed, control)
        pieces, original = self._split_tracks(use, obs, self.p.global_track_keyframes)
        seeds = {k: self.points[int(pid)] for k, pid in enumerate(original)}
        result = adjust_stereo_keyframes(self.intr, {kf.id: kf.world_to_camera for kf in use}, seeds, pieces, fixed,
                                         robust_loss=self.p.ba_loss, loss_scale_px=self.p.ba_loss_px,
                                         max_iterations=iterations, threads=self.p.ba_threads, control=control)
        solved = np.array(sorted(result.points_world), dtype=np.int64)
        # a point cut into pieces keeps its newest piece's position (the one its latest sightings fit);
        # the pieces of one point are consecutive in ``original`` and in increasing age order
        if solved.size:
            newest = np.r_[original[solved][1:] != original[solved][:-1], True]
            result.points_world = {int(original[k]): result.points_world[int(k)] for k in solved[newest]}
        for kf in use:
            if kf.id not in fixed:
                kf.world_to_camera = result.world_to_camera[kf.id]
        for pid, X in result.points_world.items():
            self.points[pid] = X
        del result, obs
        release_freed_memory()  # the whole-map problem is freed, but glibc would keep its pages

    # ---------------------------------------------------------------- outputs
    def trajectory(self) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """(times (n,), camera_to_world (n, 4, 4), states) of every frame with a pose (LOST frames left out)."""
        kf_by_id = {kf.id: kf for kf in self.keyframes}
        times, poses, states = [], [], []
        for index, t, kf_id, kf_to_cam, state in self.frames:
            if kf_to_cam is None:
                continue
            world_to_camera = kf_to_cam @ kf_by_id[kf_id].world_to_camera
            times.append(t)
            poses.append(_invert(world_to_camera))
            states.append(state)
        return np.array(times), np.array(poses).reshape(-1, 4, 4), states

    def map_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ids, xyz, rgb) of the map points seen by at least one keyframe."""
        seen = np.unique(np.concatenate([kf.point_ids for kf in self.keyframes])) if self.keyframes else np.empty(0, int)
        seen = np.array([i for i in seen if int(i) in self.points], dtype=np.int64)
        xyz = np.array([self.points[int(i)] for i in seen]).reshape(-1, 3)
        rgb = np.array([self.point_colour.get(int(i), np.array([200, 200, 200], np.uint8)) for i in seen],
                       dtype=np.uint8).reshape(-1, 3)
        return seen, xyz, rgb
