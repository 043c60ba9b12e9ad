"""3D pose viewer: open3d's OffscreenRenderer in a worker thread that owns it.

The renderer takes 100+ ms a frame on the CPU (Mesa llvmpipe), far too slow
for the UI thread, so a ``RenderWorker`` in its own QThread creates, uses and
tears down the renderer (clearing the scene first: destroying a renderer with
geometry still in it aborts the process). The UI asks for a frame only when
the scene or the view changed; requests arriving while a frame renders are
coalesced into one. If open3d or its Vulkan driver is missing, the pane says
so instead of crashing.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
from PyQt5.QtCore import QObject, QPoint, QSize, Qt, pyqtSignal, pyqtSlot
from PyQt5.QtGui import QImage, QPainter, QColor, QFont
from PyQt5.QtWidgets import QWidget

from oaworkstation.gui.models import OrbitCamera, SceneModel, frustum_lines


_RENDERER_LOCK = threading.Lock()
_RENDERERS_CREATED = 0  # open3d allows one OffscreenRenderer per process (a second one crashes)


class RenderWorker(QObject):
    """Owns the OffscreenRenderer; all rendering happens in this worker's thread."""

    imageReady = pyqtSignal(object, int)  # HxWx3 uint8 numpy image, request id
    unavailable = pyqtSignal(str)
    logMessage = pyqtSignal(str, str)

    def __init__(self, width: int = 640, height: int = 480) -> None:
        super().__init__()
        self.size = (width, height)
        self.renderer = None
        self.error = ""
        self._lock = threading.Lock()
        self._request: tuple | None = None
        self._scene_version = -1
        self.frames = 0
        self.last_ms = 0.0

    def submit(self, snapshot: dict, camera: dict, size: tuple[int, int], request_id: int) -> None:
        """Called from the UI thread: keep only the newest request."""
        with self._lock:
            self._request = (snapshot, camera, size, request_id)

    @pyqtSlot()
    def start(self) -> None:
        try:
            import open3d as o3d  # noqa: F401
            from open3d.visualization import rendering

            self._o3d = o3d
            self._rendering = rendering
            self._create(*self.size)
        except Exception as exc:  # ImportError, "Failed to load vulkan library!", ...
            self.renderer = None
            self.error = f"3D view not available: {exc}"
            self.unavailable.emit(self.error)
            return
        self.render_pending()  # a request that arrived while the renderer was being created

    def _create(self, w: int, h: int) -> None:
        global _RENDERERS_CREATED
        with _RENDERER_LOCK:
            if _RENDERERS_CREATED:
                raise RuntimeError("open3d supports one offscreen renderer per process and it is in use")
            _RENDERERS_CREATED += 1
        self.renderer = self._rendering.OffscreenRenderer(int(w), int(h))
        self.renderer.scene.set_background([0.08, 0.10, 0.14, 1.0])
        self.size = (w, h)
        self._scene_version = -1

    def _material(self, shader: str = "unlitLine", color=(1, 1, 1), width: float = 2.0, size: float = 4.0):
        m = self._rendering.MaterialRecord()
        m.shader = shader
        m.base_color = [*color, 1.0]
        m.line_width = width
        m.point_size = size
        return m

    def _lineset(self, points: np.ndarray, lines: np.ndarray):
        o3d = self._o3d
        ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(np.asarray(points, float)),
                                  o3d.utility.Vector2iVector(np.asarray(lines, np.int32)))
        return ls

    def _polyline(self, points: np.ndarray):
        n = len(points)
        return self._lineset(points, np.stack([np.arange(n - 1), np.arange(1, n)], axis=1))

    def _build(self, snap: dict) -> None:
        scene = self.renderer.scene
        scene.clear_geometry()
        o3d = self._o3d
        if len(snap["plate"]) >= 2:
            scene.add_geometry("plate", self._polyline(snap["plate"]), self._material(color=(0.6, 0.6, 0.6)))
        # a 0.25 m grid on the plate plane helps to judge distances
        if len(snap["plate"]) >= 2:
            lo, hi = snap["plate"].min(axis=0), snap["plate"].max(axis=0)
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

    @pyqtSlot()
    def render_pending(self) -> None:
        with self._lock:
            if self.renderer is None:
                return  # kept: rendered as soon as the renderer exists
            req, self._request = self._request, None
        if req is None:
            return
        import time

        snap, cam, size, request_id = req
        t0 = time.perf_counter()
        try:
            # open3d cannot re-create an OffscreenRenderer in one process (the second one
            # crashes): the image keeps its size and the widget scales it
            if snap["version"] != self._scene_version:
                self._build(snap)
                self._scene_version = snap["version"]
            self.renderer.setup_camera(float(cam["fov"]), np.asarray(cam["center"], np.float32),
                                       np.asarray(cam["eye"], np.float32), np.asarray(cam["up"], np.float32))
            img = np.asarray(self.renderer.render_to_image()).copy()
        except Exception as exc:
            self.logMessage.emit("ERROR", f"3D render failed: {exc}")
            return
        self.last_ms = (time.perf_counter() - t0) * 1000
        self.frames += 1
        self.imageReady.emit(img, request_id)

    @pyqtSlot()
    def stop(self) -> None:
        if self.renderer is not None:
            self.renderer.scene.clear_geometry()  # must precede the renderer's destruction
            self.renderer = None


class Viewer3DWidget(QWidget):
    """Shows the rendered image; mouse: left drag orbit, right/middle drag pan, wheel zoom."""

    renderRequested = pyqtSignal()

    def __init__(self, scene: SceneModel, worker: RenderWorker | None, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.scene = scene
        self.worker = worker
        self.camera = OrbitCamera()
        self.image: QImage | None = None
        self.message = "3D view: starting renderer..."
        self._drag: QPoint | None = None
        self._button = Qt.NoButton
        self._request_id = 0
        self._shown_id = 0
        self._rendered_key: tuple | None = None
        self.setMinimumSize(240, 180)
        self.setMouseTracking(False)
        self.setFocusPolicy(Qt.StrongFocus)
        self._unsub = scene.subscribe(lambda *_: self.request_render())
        if worker is not None:
            worker.imageReady.connect(self._on_image)
            worker.unavailable.connect(self.set_unavailable)

    def sizeHint(self) -> QSize:
        return QSize(480, 360)

    def set_unavailable(self, message: str) -> None:
        self.message = message
        self.worker = None
        self.update()

    def request_render(self) -> None:
        """Ask the render thread for a new frame (scene or view changed)."""
        if self.worker is None or not self.isVisible():
            return
        key = (self.scene.version, self.camera.key())
        if key == self._rendered_key:
            return
        self._rendered_key = key
        self._request_id += 1
        cam = {"fov": self.camera.fov_deg, "center": self.camera.center, "eye": self.camera.eye(),
               "up": self.camera.up()}
        w = max(64, self.width() // 2 * 2)
        h = max(64, self.height() // 2 * 2)
        self.worker.submit(self.scene.snapshot(), cam, (w, h), self._request_id)
        self.renderRequested.emit()

    @pyqtSlot(object, int)
    def _on_image(self, img: np.ndarray, request_id: int) -> None:
        h, w = img.shape[:2]
        self._buf = np.ascontiguousarray(img[..., :3])
        self.image = QImage(self._buf.data, w, h, 3 * w, QImage.Format_RGB888)
        self._shown_id = request_id
        self.message = ""
        self.update()

    def showEvent(self, event) -> None:
        super().showEvent(event)
        self.request_render()

    def resizeEvent(self, event) -> None:
        super().resizeEvent(event)
        self.request_render()

    def paintEvent(self, event) -> None:
        p = QPainter(self)
        p.fillRect(self.rect(), QColor(20, 26, 36))
        if self.image is not None:
            iw, ih = self.image.width(), self.image.height()
            scale = min(self.width() / iw, self.height() / ih)
            w, h = int(iw * scale), int(ih * scale)
            from PyQt5.QtCore import QRect

            p.drawImage(QRect((self.width() - w) // 2, (self.height() - h) // 2, w, h), self.image)
        if self.message:
            p.setPen(QColor(230, 200, 120))
            p.setFont(QFont("Sans", 10))
            p.drawText(self.rect().adjusted(10, 10, -10, -10), Qt.AlignCenter | Qt.TextWordWrap, self.message)
        p.setPen(QColor(200, 200, 200))
        p.drawText(6, self.height() - 6, "drag: orbit  right-drag: pan  wheel: zoom")
        p.end()

    def mousePressEvent(self, event) -> None:
        self._drag = event.pos()
        self._button = event.button()

    def mouseMoveEvent(self, event) -> None:
        if self._drag is None:
            return
        d = event.pos() - self._drag
        self._drag = event.pos()
        if self._button == Qt.LeftButton:
            self.camera.orbit(d.x(), d.y())
        else:
            self.camera.pan(d.x(), d.y(), self.height())
        self.request_render()

    def mouseReleaseEvent(self, event) -> None:
        self._drag = None

    def wheelEvent(self, event) -> None:
        self.camera.zoom(event.angleDelta().y() / 120.0)
        self.request_render()

    def close_view(self) -> None:
        self._unsub()


def pool_plate_outline(world: Any) -> np.ndarray:
    """The bottom plate's outline (world frame, z = 0), closed."""
    try:
        w, h = world.plate_size_m
    except AttributeError:
        from oaworkstation.sim.world import PLATE_SIZE_M

        w, h = PLATE_SIZE_M
    return np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0], [0, 0, 0]], float)
