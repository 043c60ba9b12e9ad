"""The coarse 3-D model that grows in the 3D view during the dive (Qt-free).

The full-resolution model is made offline (`oaw model`); live, the pilot needs a
sketch of what the camera has covered, updated at most once a second and never
on the UI thread. ``CoarseModel`` is that sketch: each offered frame is
rectified, halved (a quarter of the pixels, half the disparities to search),
turned into depth with the offline model's matcher and fused into a TSDF with
coarse voxels (default 2 cm: the depth's own sigma at 1.5 m and half VGA is
about 1 cm); its zero crossings, thinned to a bounded number of points, are
what the viewer draws.

``CoarseModelWorker`` runs a ``CoarseModel`` in a child process (matching and
integrating hold the interpreter lock for part of their time, and take tens of
milliseconds): ``offer`` hands it a frame when the period has passed and the
child is idle (otherwise the frame is simply not used), ``latest`` returns the
newest cloud, which the child extracts at most every ``publish_s`` (frames fused meanwhile
count in ``fused``). Poses are camera_to_world of the left camera: the frame's own
(``pose_of``: the ZED SDK's, or the simulator's stand-in for it) or a SLAM pose.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from oaworkstation.live.child_process import IdleChildWorker

COARSE_VOXEL_M = 0.02
COARSE_SCALE = 0.5
COARSE_PERIOD_S = 1.0
COARSE_MAX_POINTS = 40000
# the fused surface is extracted and published at most this often: extracting walks the whole
# grid, so its cost grows with the model (about 140 ms a cloud 30 s into a pool survey, two
# thirds of the child's CPU when it ran after every fused frame), while fusing one frame does not
COARSE_PUBLISH_S = 2.0


@dataclass(frozen=True)
class CoarseCloud:
    """One published state of the coarse model."""

    points_world: np.ndarray   # (N, 3) float32
    colors: np.ndarray         # (N, 3) float32 in [0, 1]
    frames: int                # frames fused so far
    integrate_ms: float        # the last frame's depth + fusion time in the child


def pose_of(frame: Any) -> np.ndarray | None:
    """The frame's own camera_to_world (its ``sdk_pose`` metadata), or None."""
    try:
        m = np.asarray(frame.metadata["sdk_pose"]["camera_to_world"], dtype=float)
    except (AttributeError, KeyError, TypeError, ValueError):
        return None
    return m if m.shape == (4, 4) and np.all(np.isfinite(m)) else None


class CoarseModel:
    """Rectify, halve, match and fuse one frame at a time; the fused surface as a thinned cloud."""

    def __init__(self, calibration: Any, voxel_m: float = COARSE_VOXEL_M, scale: float = COARSE_SCALE,
                 max_depth_m: float = 2.5) -> None:
        from oaworkstation.model.depth import DenseStereo, DepthParams
        from oaworkstation.model.fusion import FusionParams, TsdfModel

        if not voxel_m > 0 or not 0 < scale <= 1:
            raise ValueError(f"voxel {voxel_m!r} m and scale {scale!r} must be positive (scale <= 1)")
        self.maps = calibration.rectification_maps()
        w, h = self.maps.image_size
        self.scale = float(scale)
        self.size = (max(int(round(w * scale)), 16), max(int(round(h * scale)), 16))
        p1 = self.maps.projection_left
        # pixel centres: u' + 0.5 = s (u + 0.5) for an area-resized image
        fx, fy = float(p1[0, 0]) * scale, float(p1[1, 1]) * scale
        cx, cy = (float(p1[0, 2]) + 0.5) * scale - 0.5, (float(p1[1, 2]) + 0.5) * scale - 0.5
        base = DepthParams()
        # the same matcher, its disparity range and depth sigma limit scaled to the smaller image
        params = DepthParams(num_disparities=max(16, int(round(base.num_disparities * scale / 16)) * 16),
                             min_disparity=max(1, int(round(base.min_disparity * scale))),
                             max_sigma_depth_m=max(base.max_sigma_depth_m / scale, voxel_m))
        self.stereo = DenseStereo(fx, self.maps.baseline_m, params)
        # a voxel seen once already counts: the sketch shows what the camera has covered (open3d's
        # weight threshold is strict, so 0.5 keeps the voxels of a single frame)
        self.tsdf = TsdfModel(self.size[0], self.size[1], fx, fy, cx, cy,
                              FusionParams(voxel_m=voxel_m, max_depth_m=max_depth_m, min_weight=0.5,
                                           block_count=20000))

    def integrate(self, left: np.ndarray, right: np.ndarray, camera_to_world: np.ndarray) -> None:
        """One raw (unrectified) BGR pair at its left camera's pose."""
        import cv2

        rl, rr = self.maps.rectify(left, right)
        sl = cv2.resize(rl, self.size, interpolation=cv2.INTER_AREA)
        sr = cv2.resize(rr, self.size, interpolation=cv2.INTER_AREA)
        depth = self.stereo.compute(sl, sr).depth_m
        self.tsdf.integrate(sl, depth, np.asarray(camera_to_world, float))

    def cloud(self, max_points: int = COARSE_MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
        """The fused surface's points (world) and colours, evenly thinned to at most ``max_points``."""
        pc = self.tsdf.grid.extract_point_cloud(weight_threshold=self.tsdf.params.min_weight)
        if pc.is_empty():
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
        pts = pc.point.positions.numpy().astype(np.float32)
        cols = (pc.point.colors.numpy().astype(np.float32) if "colors" in pc.point
                else np.full_like(pts, 0.7))
        if cols.size and float(cols.max()) > 1.0:  # colours fused as 0-255 values
            cols = cols / 255.0
        if len(pts) > max_points:
            keep = np.linspace(0, len(pts) - 1, max_points).astype(np.intp)
            pts, cols = pts[keep], cols[keep]
        return pts, np.clip(cols, 0.0, 1.0)


def child_main() -> None:
    """Child entry: the first message is (calibration dict, voxel, scale, max points, publish period),
    then (left, right, pose) frames, each answered ("cloud", CoarseCloud) when a period has passed
    since the last cloud (the first frame's always), else ("fused", frames fused so far)."""
    from oaworkstation.geometry.stereo import StereoCalibration
    from oaworkstation.live.child_process import PipeConnection, run_below_the_ui

    proto_out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # open3d and OpenCV must not write into the protocol stream
    run_below_the_ui()  # it runs back to back: it takes what the UI and the sensors leave
    conn = PipeConnection(sys.stdin.buffer, proto_out)
    cal_dict, voxel_m, scale, max_points, publish_s = conn.recv()
    try:
        model = CoarseModel(StereoCalibration.from_dict(cal_dict, "coarse model"), voxel_m, scale)
    except Exception as exc:  # a bad calibration: say so, then exit
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", None))
    last_cloud = -float("inf")
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        left, right, pose = msg
        t0 = time.perf_counter()
        try:
            model.integrate(left, right, pose)
            if t0 - last_cloud < publish_s:
                conn.send(("fused", model.tsdf.frames))
                continue
            last_cloud = t0
            pts, cols = model.cloud(max_points)
        except Exception as exc:
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
            continue
        conn.send(("cloud", CoarseCloud(pts, cols, model.tsdf.frames, 1e3 * (time.perf_counter() - t0))))


class CoarseModelWorker(IdleChildWorker):
    """The coarse model in its own process; ``offer`` from any thread, ``latest`` for the viewer."""

    name = "coarse-model"

    def __init__(self, calibration: Any, period_s: float = COARSE_PERIOD_S, voxel_m: float = COARSE_VOXEL_M,
                 scale: float = COARSE_SCALE, max_points: int = COARSE_MAX_POINTS,
                 publish_s: float = COARSE_PUBLISH_S) -> None:
        super().__init__()
        self.calibration, self.period_s, self.publish_s = calibration, float(period_s), float(publish_s)
        self.voxel_m, self.scale, self.max_points = float(voxel_m), float(scale), int(max_points)
        self._last_offer = -1e9
        self._latest: CoarseCloud | None = None
        self.fused = 0  # frames the child has fused (published or not)

    def start(self) -> None:
        self._start_child("oaworkstation.live.coarse_model",
                          (self.calibration.to_dict(), self.voxel_m, self.scale, self.max_points, self.publish_s))

    def _on_reply(self, kind: str, payload: Any) -> None:
        if kind == "cloud":
            self._latest = payload
            self.fused = payload.frames
            self.version += 1
        elif kind == "fused":
            self.fused = int(payload)

    def offer(self, left: np.ndarray, right: np.ndarray, camera_to_world: np.ndarray | None,
              now: float | None = None) -> bool:
        """Send this pair if a period has passed and the child is idle; True when it was sent."""
        if camera_to_world is None:
            return False
        now = time.monotonic() if now is None else now
        with self._lock:
            if now - self._last_offer < self.period_s or not self._claim():
                return False
            self._last_offer = now
        return self._send_claimed((left, right, np.asarray(camera_to_world, float)))

    def latest(self) -> CoarseCloud | None:
        with self._lock:
            return self._latest
