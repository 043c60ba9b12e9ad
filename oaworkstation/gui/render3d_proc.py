"""The open3d renderer process of the 3D pose viewer (Qt-free).

open3d's ``render_to_image`` holds the Python interpreter lock for its whole
100-150 ms on the CPU (measured: a thread rendering stalls every other thread of
the process for ~90 ms), so a render thread alone would freeze the UI at every
frame. The OffscreenRenderer therefore lives in its own process, which owns it
for its lifetime: requests (scene snapshot + camera) come in over a pipe,
images go back. On ``None`` it clears the scene (destroying a renderer with
geometry still in it aborts) and exits.

The calibration planner's next stations are ghost vehicles: wireframes (a camera frustum
and a vehicle-sized box), the next one brightest, each with its sonar fan and a label.

Sonar tracks are points of a fixed pixel size (visible at 1 m as at 30 m); the
offscreen renderer has no 3D text, so their ids are written into the rendered
image at the points' projections through the renderer's own camera matrices.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from oaworkstation.geometry.outlines import frustum_lines
from oaworkstation.live.child_process import PipeConnection, run_below_the_ui

TRACK_RGB = (0.3, 1.0, 0.45)  # confirmed sonar tracks
TARGET_RGB = (1.0, 0.3, 1.0)  # the guidance target (as on the fan)
TRACK_POINT_PX = 12.0
TARGET_POINT_PX = 18.0
GHOST_RGB = ((0.85, 0.95, 1.0), (0.6, 0.75, 0.85), (0.45, 0.55, 0.65))  # next station brightest
# a BlueROV2-sized box (m) around the camera, level, in a frame x right, y forward, z up at the camera
GHOST_BOX_M = ((-0.17, 0.17), (-0.42, 0.03), (-0.22, 0.03))


def ghost_vehicle_lines(camera_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A wireframe vehicle at a planned station: the camera frustum and a level, vehicle-sized box
    behind the camera along its heading (world frame points and index pairs)."""
    m = np.asarray(camera_to_world, float)
    f_pts, f_lines = frustum_lines(m, 0.25)
    axis = m[:3, 2]
    heading = np.array([axis[0], axis[1], 0.0])
    heading = heading / n if (n := float(np.linalg.norm(heading))) > 1e-9 else np.array([0.0, 1.0, 0.0])
    right = np.array([heading[1], -heading[0], 0.0])
    (x0, x1), (y0, y1), (z0, z1) = GHOST_BOX_M
    corners = np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)])
    box = m[:3, 3] + corners[:, 0:1] * right + corners[:, 1:2] * heading + corners[:, 2:3] * np.array([0, 0, 1.0])
    edges = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]])
    return np.vstack([f_pts, box]), np.vstack([f_lines, edges + len(f_pts)])


class SceneRenderer:
    """Builds the viewer's scene from a snapshot and renders it (in whichever process owns it)."""

    def __init__(self, width: int, height: int) -> None:
        import open3d as o3d
        from open3d.visualization import rendering

        self.o3d, self.rendering = o3d, rendering
        self.renderer = rendering.OffscreenRenderer(int(width), int(height))
        self.renderer.scene.set_background([0.08, 0.10, 0.14, 1.0])
        self._plain_view(rendering)
        self.version = -1
        self.labels: list[tuple[str, np.ndarray, tuple[float, float, float]]] = []

    def _plain_view(self, rendering: Any) -> None:
        """Filament's lit-scene passes off: every material here is unlit, and on the CPU
        (llvmpipe) shadows, ambient occlusion, FXAA and the post-processing chain cost
        most of a frame (measured 640 x 480, 20k points: 514 ms CPU with them, 101 ms without)."""
        view = self.renderer.scene.view
        view.set_post_processing(False)
        view.set_shadowing(False, rendering.View.ShadowType.PCF)
        view.set_antialiasing(False)
        view.set_ambient_occlusion(False)

    def _material(self, shader: str = "unlitLine", color=(1, 1, 1), width: float = 2.0, size: float = 4.0):
        m = self.rendering.MaterialRecord()
        m.shader = shader
        m.base_color = [*color, 1.0]
        m.line_width = width
        m.point_size = size
        return m

    def _lineset(self, points: np.ndarray, lines: np.ndarray):
        o3d = self.o3d
        return o3d.geometry.LineSet(o3d.utility.Vector3dVector(np.asarray(points, float)),
                                    o3d.utility.Vector2iVector(np.asarray(lines, np.int32)))

    def _polyline(self, points: np.ndarray):
        n = len(points)
        return self._lineset(points, np.stack([np.arange(n - 1), np.arange(1, n)], axis=1))

    def build(self, snap: dict) -> None:
        scene = self.renderer.scene
        scene.clear_geometry()
        o3d = self.o3d
        plate = snap["plate"]
        if len(plate) >= 2:
            scene.add_geometry("plate", self._polyline(plate), self._material(color=(0.6, 0.6, 0.6)))
            lo, hi = plate.min(axis=0), plate.max(axis=0)  # a 0.25 m grid helps to judge distances
            pts, lines = [], []
            for x in np.arange(lo[0], hi[0] + 1e-9, 0.25):
                pts += [[x, lo[1], 0], [x, hi[1], 0]]
                lines.append([len(pts) - 2, len(pts) - 1])
            for y in np.arange(lo[1], hi[1] + 1e-9, 0.25):
                pts += [[lo[0], y, 0], [hi[0], y, 0]]
                lines.append([len(pts) - 2, len(pts) - 1])
            scene.add_geometry("grid", self._lineset(np.array(pts), np.array(lines)),
                               self._material(color=(0.25, 0.3, 0.35), width=1.0))
        if len(snap["points"]):
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(snap["points"]))
            if snap["point_colors"] is not None:
                pc.colors = o3d.utility.Vector3dVector(np.asarray(snap["point_colors"], float))
            scene.add_geometry("points", pc, self._material("defaultUnlit", (0.7, 0.8, 0.9), size=2.0))
        model = np.asarray(snap.get("model_points", np.zeros((0, 3))), float).reshape(-1, 3)
        if len(model):  # the live coarse model, in its fused colours
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model))
            pc.colors = o3d.utility.Vector3dVector(np.asarray(snap["model_colors"], float).reshape(-1, 3))
            scene.add_geometry("model", pc, self._material("defaultUnlit", (1.0, 1.0, 1.0), size=3.0))
        slam_points = np.asarray(snap.get("slam_points", np.zeros((0, 3))), float).reshape(-1, 3)
        if len(slam_points):  # live SLAM's sparse map
            scene.add_geometry("slam_points", o3d.geometry.PointCloud(o3d.utility.Vector3dVector(slam_points)),
                               self._material("defaultUnlit", (0.95, 0.95, 0.75), size=2.0))
        slam_path = np.asarray(snap.get("slam_trajectory", np.zeros((0, 3))), float).reshape(-1, 3)
        if len(slam_path) >= 2:  # the estimated trajectory, beside the true one (green) in simulation
            scene.add_geometry("slam_trajectory", self._polyline(slam_path),
                               self._material(color=(1.0, 0.5, 0.1), width=2.0))
        if len(snap["targets"]):
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(snap["targets"]))
            scene.add_geometry("targets", pc, self._material("defaultUnlit", (1.0, 0.55, 0.1), size=9.0))
        if len(snap["trajectory"]) >= 2:
            scene.add_geometry("trajectory", self._polyline(snap["trajectory"]),
                               self._material(color=(0.2, 0.9, 0.4), width=2.0))
        for i, pose in enumerate(snap["camera_poses"][-200:]):
            pts, lines = frustum_lines(pose, 0.08)
            scene.add_geometry(f"kf{i}", self._lineset(pts, lines), self._material(color=(0.5, 0.6, 1.0), width=1.0))
        if snap["current_pose"] is not None:
            pts, lines = frustum_lines(snap["current_pose"], 0.15)
            scene.add_geometry("camera", self._lineset(pts, lines), self._material(color=(1.0, 1.0, 0.2), width=3.0))
        if len(snap["fan_footprint"]) >= 2:
            scene.add_geometry("fan", self._polyline(snap["fan_footprint"]),
                               self._material(color=(0.2, 0.8, 1.0), width=2.0))
        tracks = np.asarray(snap.get("tracks", np.zeros((0, 3))), float).reshape(-1, 3)
        ids = list(snap.get("track_ids", []))
        selected = snap.get("selected_track")
        is_target = np.array([i == selected for i in ids], bool)
        for name, pts, rgb, size in (("tracks", tracks[~is_target], TRACK_RGB, TRACK_POINT_PX),
                                     ("target", tracks[is_target], TARGET_RGB, TARGET_POINT_PX)):
            if len(pts):
                scene.add_geometry(name, o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)),
                                   self._material("defaultUnlit", rgb, size=size))
        self.labels = [(f"#{i}", p, TARGET_RGB if i == selected else TRACK_RGB) for i, p in zip(ids, tracks)]
        ghost_fans = snap.get("ghost_fans", [])
        for k, pose in enumerate(snap.get("ghost_stations", [])):  # the planner's next stations
            rgb = GHOST_RGB[min(k, len(GHOST_RGB) - 1)]
            pts, lines = ghost_vehicle_lines(pose)
            scene.add_geometry(f"ghost{k}", self._lineset(pts, lines), self._material(color=rgb, width=2.0))
            if k < len(ghost_fans) and len(ghost_fans[k]) >= 2:
                scene.add_geometry(f"ghost_fan{k}", self._polyline(ghost_fans[k]),
                                   self._material(color=rgb, width=1.0))
            self.labels.append((f"next {k + 1}", np.asarray(pose, float)[:3, 3], rgb))

    def project(self, points_world: np.ndarray, width: int, height: int) -> np.ndarray:
        """(n, 2) pixels of world points through the current camera (NaN behind it)."""
        cam = self.renderer.scene.camera
        m = np.asarray(cam.get_projection_matrix(), float) @ np.asarray(cam.get_view_matrix(), float)
        p = np.c_[np.asarray(points_world, float).reshape(-1, 3), np.ones(len(points_world))] @ m.T
        with np.errstate(divide="ignore", invalid="ignore"):
            ndc = p[:, :2] / p[:, 3:4]
        px = np.c_[(ndc[:, 0] + 1) * 0.5 * width, (1 - ndc[:, 1]) * 0.5 * height]
        px[p[:, 3] <= 0] = np.nan
        return px

    def _draw_labels(self, img: np.ndarray) -> np.ndarray:
        """The track ids beside their points, written into the rendered RGB image."""
        if not self.labels:
            return img
        import cv2

        h, w = img.shape[:2]
        px = self.project(np.array([p for _, p, _ in self.labels]), w, h)
        for (text, _, rgb), (u, v) in zip(self.labels, px):
            if np.isfinite(u) and np.isfinite(v) and -50 < u < w and 0 < v < h + 20:
                cv2.putText(img, text, (int(u) + 8, int(v) - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                            tuple(int(255 * c) for c in rgb), 1, cv2.LINE_AA)
        return img

    def render(self, snap: dict, cam: dict) -> np.ndarray:
        if snap["version"] != self.version:
            self.build(snap)
            self.version = snap["version"]
        self.renderer.setup_camera(float(cam["fov"]), np.asarray(cam["center"], np.float32),
                                   np.asarray(cam["eye"], np.float32), np.asarray(cam["up"], np.float32))
        img = np.array(np.asarray(self.renderer.render_to_image())[..., :3], order="C")  # a copy: cv2 writes
        return self._draw_labels(img)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.scene.clear_geometry()  # must precede the renderer's destruction
            self.renderer = None


def serve(conn: Any, width: int, height: int) -> None:
    """("ready", None) or ("error", msg) first, then one ("image", array) per request; None ends."""
    try:
        r = SceneRenderer(width, height)
    except Exception as exc:  # no open3d, "Failed to load vulkan library!", ...
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        conn.close()
        return
    conn.send(("ready", None))
    try:
        while True:
            try:
                msg = conn.recv()
            except EOFError:
                break
            if msg is None:
                break
            snap, cam = msg
            try:
                conn.send(("image", r.render(snap, cam)))
            except Exception as exc:
                conn.send(("failed", f"{type(exc).__name__}: {exc}"))
    finally:
        r.close()
        conn.close()


def main() -> None:
    """Child process entry (`python -c ...main()`): the protocol runs on the original stdout;
    fd 1 is pointed at stderr so open3d's own prints cannot corrupt it."""
    import os
    import sys

    width, height = (int(v) for v in sys.argv[1:3]) if len(sys.argv) >= 3 else (640, 480)
    proto_out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    run_below_the_ui()  # a CPU render takes ~100 ms: it must not take the core the UI thread waits for
    serve(PipeConnection(sys.stdin.buffer, proto_out), width, height)
