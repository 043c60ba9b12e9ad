"""Live SLAM: the open stereo SLAM on the live (or played-back) frames, in a child process (Qt-free).

The front end and the window bundle adjustment take tens to hundreds of
milliseconds per frame and hold the interpreter lock for part of it, so, like
the 3D renderer, SLAM runs in its own process. ``LiveSlamWorker.offer`` sends
a frame only when the child is idle: SLAM then runs at the rate it can keep
(the frames in between are skipped, as a real-time tracker on a slow machine
does), never queueing behind the camera.

Each processed frame comes back as a ``SlamUpdate``: the tracking state
(TRACKING / LOST / RELOCALISED), the left camera's camera_to_world, tracked
features, keyframes and the frame's time in ms; after every keyframe also the
keyframes' poses and a thinned sparse cloud, for the 3D view. The map's datum
is the coded plate's frame once a keyframe has seen the plate (the offline
workflow's PlateDatumFinder), else the first keyframe's left camera. "reset"
starts a new map.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from oaworkstation.live.child_process import IdleChildWorker

MAX_CLOUD_POINTS = 20000


@dataclass(frozen=True)
class SlamUpdate:
    """One processed frame, as the HUD and the 3D view use it."""

    frame_index: int
    time_s: float
    state: str
    camera_to_world: np.ndarray | None        # left camera, 4x4 (None while LOST)
    tracked: int
    keyframes: int
    ms: float
    frames: int                               # frames processed since the map (re)started
    lost_events: int
    relocalisations: int
    datum: str
    keyframe_times: np.ndarray | None = None  # (k,) with the keyframe poses, after a keyframe
    keyframe_poses: np.ndarray | None = None  # (k, 4, 4) left camera_to_world
    points_world: np.ndarray | None = None    # (m, 3) thinned sparse cloud
    extra: dict = field(default_factory=dict)


class _SlamSession:
    """The child's state: one map, rebuilt on reset."""

    def __init__(self, calibration: Any, plate: dict[int, np.ndarray] | None, max_points: int) -> None:
        from oaworkstation.slam.calibration import rectifier_from_calibration

        self.rectifier = rectifier_from_calibration(calibration, "live stereo calibration")
        self.plate, self.max_points = plate, max_points
        self.reset()

    def reset(self) -> None:
        from oaworkstation.slam.system import StereoSLAM
        from oaworkstation.workflows.slam_session import PlateDatumFinder

        self.slam = StereoSLAM(self.rectifier.intrinsics)
        self.slam.set_initial_world_to_camera(self.rectifier.left_to_rectified())
        self.finder = PlateDatumFinder(self.plate) if self.plate else None
        if self.finder is not None:
            self.finder.attach(self.slam)  # once the plate is the datum, a loss can end where it is seen
        self.frames = 0

    def process(self, left: np.ndarray, right: np.ndarray, time_s: float, index: int) -> SlamUpdate:
        h, w = left.shape[:2]
        self.rectifier.check_size(w, h, f"frame {index}")
        rl, rr = self.rectifier.rectify(left, right)
        t0 = time.perf_counter()
        r = self.slam.process(rl, rr, time_s, index)
        left_to_rect = self.rectifier.left_to_rectified()
        revisit = None
        if self.finder is not None and r.is_keyframe:
            # the datum, then its revisits by the coded targets' ids, as `oaw slam` does: the live pose
            # stays in the plate's frame where the map alone drifts
            revisit = self.finder.after_keyframe(self.slam, rl, left_to_rect)
        ms = 1e3 * (time.perf_counter() - t0)
        self.frames += 1
        pose = None if r.camera_to_world is None else np.asarray(r.camera_to_world) @ left_to_rect
        if revisit is not None and revisit["corrected"] and pose is not None:
            pose = np.linalg.inv(self.slam.keyframes[-1].world_to_camera) @ left_to_rect  # the corrected map's
        s = self.slam
        datum = self.finder.description if self.finder is not None else "first keyframe's left camera"
        kf_times = kf_poses = pts = None
        if r.is_keyframe or self.frames == 1:
            kf_times = np.array([kf.time_s for kf in s.keyframes])
            kf_poses = np.array([np.linalg.inv(kf.world_to_camera) @ left_to_rect for kf in s.keyframes])
            _, xyz, _ = s.map_points()
            if len(xyz) > self.max_points:
                xyz = xyz[np.linspace(0, len(xyz) - 1, self.max_points).astype(np.intp)]
            pts = xyz.astype(np.float32)
        extra = {"datum_revisits": len(s.control_events),  # keyframes whose decoded targets were compared with the map
                 "datum_corrections": sum(e["corrected"] for e in s.control_events)}  # ... and re-adjusted it
        return SlamUpdate(index, time_s, r.state, pose, r.tracked, len(s.keyframes), ms, self.frames,
                          s.lost_events, s.relocalisations, datum, kf_times, kf_poses, pts, extra)


def child_main() -> None:
    """Child entry: (calibration dict, plate layout, max points), then (left, right, time, index) or "reset"."""
    from oaworkstation.geometry.stereo import StereoCalibration
    from oaworkstation.live.child_process import PipeConnection, run_below_the_ui

    proto_out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # nothing else may write into the protocol stream
    run_below_the_ui()  # it runs back to back: it takes what the UI and the sensors leave
    conn = PipeConnection(sys.stdin.buffer, proto_out)
    cal_dict, plate, max_points = conn.recv()
    try:
        session = _SlamSession(StereoCalibration.from_dict(cal_dict, "live SLAM"), plate, max_points)
    except Exception as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", None))
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        if msg == "reset":
            session.reset()
            conn.send(("reset", None))
            continue
        left, right, time_s, index = msg
        try:
            conn.send(("update", session.process(left, right, time_s, index)))
        except Exception as exc:
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


class LiveSlamWorker(IdleChildWorker):
    """SLAM in its own process; ``offer`` from any thread, ``latest`` for the HUD and the 3D view."""

    name = "live-slam"

    def __init__(self, calibration: Any, plate: dict[int, np.ndarray] | None = None,
                 max_points: int = MAX_CLOUD_POINTS) -> None:
        super().__init__()
        self.calibration, self.plate, self.max_points = calibration, plate, int(max_points)
        self._latest: SlamUpdate | None = None
        self._keyframes: SlamUpdate | None = None  # the newest update that carried keyframes and cloud

    def start(self) -> None:
        plate = None if self.plate is None else {int(k): np.asarray(v, float) for k, v in self.plate.items()}
        self._start_child("oaworkstation.live.slam_worker", (self.calibration.to_dict(), plate, self.max_points))

    def _on_reply(self, kind: str, payload: Any) -> None:
        if kind == "update":
            self._latest = payload
            if payload.keyframe_poses is not None:
                self._keyframes = payload
            self.version += 1
        elif kind == "reset":
            self._latest = self._keyframes = None
            self.version += 1

    def offer(self, left: np.ndarray, right: np.ndarray, time_s: float, index: int) -> bool:
        """Send this pair when the child is idle; True when it was sent."""
        return self.send_if_idle((left, right, float(time_s), int(index)))

    def reset(self) -> None:
        """Start a new map (the "Reset map" action); sent after the frame in flight."""
        if not self._ready:
            return
        with self._lock:
            self._busy = True
        self._send_claimed("reset")  # after the frame in flight, through the same sender thread

    def latest(self) -> tuple[SlamUpdate | None, SlamUpdate | None]:
        """(the newest update, the newest one carrying keyframes and the sparse cloud)."""
        with self._lock:
            return self._latest, self._keyframes
