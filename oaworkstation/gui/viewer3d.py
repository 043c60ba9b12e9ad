"""3D pose viewer: open3d's OffscreenRenderer rendered off the UI thread, on demand.

The renderer takes 100+ ms a frame on the CPU (Mesa llvmpipe) and holds the
interpreter lock meanwhile, so it runs in a process of its own
(render3d_proc), driven by a ``RenderWorker`` in a QThread; images come back to
the UI by signal. The UI asks for a frame only when the scene or the view
changed; requests arriving while a frame renders are coalesced into one. The
renderer process clears its scene before the renderer goes away (destroying it
with geometry inside aborts). If open3d or its Vulkan driver is missing, the
pane says so instead of crashing.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
from PyQt5.QtCore import QElapsedTimer, QObject, QPoint, QSize, Qt, QTimer, pyqtSignal, pyqtSlot
from PyQt5.QtGui import QColor, QFont, QImage, QPainter
from PyQt5.QtWidgets import QWidget

from oaworkstation.live.child_process import end_child_process
from oaworkstation.live.models import OrbitCamera, SceneModel


class RenderWorker(QObject):
    """Talks to the renderer process from its own QThread: the UI never waits for a frame.

    The worker thread blocks only on the pipe (which releases the interpreter
    lock); the open3d renderer itself runs in the process of render3d_proc.serve.
    """

    imageReady = pyqtSignal(object, int)  # HxWx3 uint8 numpy image, request id
    unavailable = pyqtSignal(str)
    logMessage = pyqtSignal(str, str)

    def __init__(self, width: int = 640, height: int = 480, python: str | None = None) -> None:
        super().__init__()
        self.size = (width, height)
        self.python = python  # interpreter of the renderer process (default: this one)
        self.renderer = None  # truthy while the renderer process is up (tests check it is released)
        self.error = ""
        self._lock = threading.Lock()
        self._request: tuple | None = None
        self._proc = None
        self._conn = None
        self._starting = None  # the renderer process until it says it is ready
        self._aborted = False
        self.frames = 0
        self.last_ms = 0.0

    def submit(self, snapshot: dict, camera: dict, size: tuple[int, int], request_id: int) -> None:
        """Called from the UI thread: keep only the newest request."""
        with self._lock:
            self._request = (snapshot, camera, size, request_id)

    @pyqtSlot()
    def start(self) -> None:
        import subprocess
        import sys

        from oaworkstation.live.child_process import PipeConnection

        proc = None
        try:
            with self._lock:
                if self._aborted:
                    return
                proc = self._starting = subprocess.Popen(
                    [self.python or sys.executable, "-c", "from oaworkstation.gui.render3d_proc import main; main()",
                     str(self.size[0]), str(self.size[1])],
                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
            conn = PipeConnection(proc.stdout, proc.stdin)
            kind, msg = conn.recv()
            if kind != "ready":
                raise RuntimeError(msg)
        except Exception as exc:
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait(5)
            if self._aborted:
                return
            if isinstance(exc, EOFError) and proc is not None:
                exc = RuntimeError(f"the renderer process exited (status {proc.wait(5)})")
            self.error = f"3D view not available: {exc}"
            self.unavailable.emit(self.error)
            return
        finally:
            with self._lock:
                self._starting = None
        self._proc, self._conn, self.renderer = proc, conn, proc
        self.render_pending()  # a request that arrived while the renderer was starting

    @pyqtSlot()
    def render_pending(self) -> None:
        import time

        with self._lock:
            if self._conn is None:
                return  # kept: rendered as soon as the renderer is up
            req, self._request = self._request, None
        if req is None:
            return
        snap, cam, _size, request_id = req
        t0 = time.perf_counter()
        try:
            self._conn.send((snap, cam))
            kind, payload = self._conn.recv()
        except (EOFError, OSError, ValueError) as exc:
            self.error = f"3D view not available: the renderer process ended ({exc})"
            self.unavailable.emit(self.error)
            self._conn = None
            return
        if kind != "image":
            self.logMessage.emit("ERROR", f"3D render failed: {payload}")
            return
        self.last_ms = (time.perf_counter() - t0) * 1000
        self.frames += 1
        self.imageReady.emit(payload, request_id)

    def abort_start(self) -> None:
        """From any thread: end a renderer process that has not said it is ready yet.

        Its start-up (importing open3d) runs below the UI and may wait long for a core while
        the simulated sensors fill both; meanwhile this worker's thread waits for it and could
        not take the stop. It holds nothing yet, so it is killed.
        """
        with self._lock:
            self._aborted = True
            proc = self._starting
        if proc is not None and proc.poll() is None:
            proc.kill()

    @pyqtSlot()
    def stop(self) -> None:
        conn, proc = self._conn, self._proc
        self._conn = self._proc = self.renderer = None
        end_child_process(conn, proc)  # the process clears its scene, then exits


class Viewer3DWidget(QWidget):
    """Shows the rendered image; mouse: left drag orbit, right/middle drag pan, wheel zoom."""

    renderRequested = pyqtSignal()

    def __init__(self, scene: SceneModel, worker: RenderWorker | None, parent: QWidget | None = None,
                 scene_max_hz: float = 0.0) -> None:
        super().__init__(parent)
        self.scene = scene
        # scene changes (poses at the telemetry's rate, tracks at the sonar's) are rendered at most
        # scene_max_hz (0: as fast as the renderer goes); dragging, zooming and resizing are not held
        self.scene_max_hz = float(scene_max_hz)
        self._since_submit = QElapsedTimer()
        self._held = QTimer(self)
        self._held.setSingleShot(True)
        self._held.timeout.connect(self.request_render)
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
        self._unsub = scene.subscribe(lambda *_: self._scene_changed())
        if worker is not None:
            worker.imageReady.connect(self._on_image)
            worker.unavailable.connect(self.set_unavailable)

    def sizeHint(self) -> QSize:
        return QSize(480, 360)

    def set_unavailable(self, message: str) -> None:
        self.message = message
        self.worker = None
        self.update()

    def _scene_changed(self) -> None:
        """A scene change: rendered now, or once the scene period has passed since the last one."""
        if self.scene_max_hz <= 0 or not self._since_submit.isValid():
            self.request_render()
            return
        wait_ms = 1000.0 / self.scene_max_hz - self._since_submit.elapsed()
        if wait_ms <= 0:
            self.request_render()
        elif not self._held.isActive():
            self._held.start(int(wait_ms) + 1)

    def request_render(self) -> None:
        """Ask the render thread for a new frame (scene or view changed)."""
        if self.worker is None or not self.isVisible():
            return
        key = (self.scene.version, self.camera.key())
        if key == self._rendered_key:
            return
        self._held.stop()
        self._since_submit.start()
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
