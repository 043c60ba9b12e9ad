"""QThread workers: worker QObjects moved to their threads, data across by signals.

A ``DeviceWorker`` owns one Qt-free device adapter inside its own QThread: the
adapter is created, started, polled for health, re-configured and stopped
there, so a slow connect or a blocking parameter write never stalls the UI.
The device's own capture thread calls back for every frame; the worker hands
each frame to the recorder sink (every frame) and puts it into a
``LatestSlot`` for display, emitting ``frameReady`` only when the slot was
empty, so the UI thread draws the newest frame and never drowns in a queue.
``WorkerHost`` starts a set of workers and stops them all cleanly on close.
"""

from __future__ import annotations

import time
import traceback
from typing import Any, Callable

from PyQt5.QtCore import QMetaObject, QObject, Qt, QThread, QTimer, pyqtSignal, pyqtSlot

from oaworkstation.live.devices import DeviceAdapter, DeviceUnavailable
from oaworkstation.live.models import LatestSlot, RateMeter


class DeviceWorker(QObject):
    """Owns a device adapter in a QThread. All slots run in that thread."""

    frameReady = pyqtSignal()  # the latest slot has a new frame (coalesced)
    stateChanged = pyqtSignal(str, str)  # state, message
    healthChanged = pyqtSignal(dict)
    readBack = pyqtSignal(dict)  # 'section.name' -> value
    applied = pyqtSignal(str, bool, str, object)  # key, ok, message, confirmed value
    logMessage = pyqtSignal(str, str)  # level, text

    def __init__(self, name: str, factory: Callable[[], DeviceAdapter], *, health_interval_ms: int = 500,
                 read_back_on_start: bool = True) -> None:
        super().__init__()
        self.name = name
        self.factory = factory
        self.adapter: DeviceAdapter | None = None
        self.latest = LatestSlot()
        self.meter = RateMeter()
        self.sinks: list[Callable[[Any], None]] = []  # every frame (recorder); called in the device thread
        self.prepare: Callable[[Any], Any] | None = None  # display preparation, in the device thread
        self.health_interval_ms = health_interval_ms
        self.read_back_on_start = read_back_on_start
        self._timer: QTimer | None = None
        self.state = "stopped"

    # called from the device's capture thread --------------------------------
    def _on_data(self, item: Any) -> None:
        self.meter.tick()
        for sink in list(self.sinks):
            try:
                sink(item)
            except Exception as exc:  # a sink failing must not kill the capture thread
                self.logMessage.emit("ERROR", f"{self.name}: recorder sink failed: {exc}")
        if self.prepare is not None:
            try:
                item = self.prepare(item)
            except Exception as exc:
                self.logMessage.emit("ERROR", f"{self.name}: display preparation failed: {exc}")
                return
        if self.latest.put(item):
            self.frameReady.emit()

    def _set_state(self, state: str, message: str = "") -> None:
        self.state = state
        self.stateChanged.emit(state, message)

    # slots (worker thread) ----------------------------------------------------
    @pyqtSlot()
    def start(self) -> None:
        self._set_state("starting", "")
        try:
            self.adapter = self.factory()
            self.adapter.start(self._on_data)
        except DeviceUnavailable as exc:
            self.adapter = None
            self._set_state("not available", str(exc))
            self.logMessage.emit("WARNING", f"{self.name} not available: {exc}")
            return
        except Exception as exc:
            self._stop_adapter()
            self._set_state("error", f"{type(exc).__name__}: {exc}")
            self.logMessage.emit("ERROR", f"{self.name} failed to start: {exc}\n{traceback.format_exc(limit=3)}")
            return
        self._set_state("live", "")
        self.logMessage.emit("INFO", f"{self.name} started")
        self._timer = QTimer()
        self._timer.setInterval(self.health_interval_ms)
        self._timer.timeout.connect(self.poll_health)
        self._timer.start()
        if self.read_back_on_start:
            QTimer.singleShot(0, self.read_back)

    @pyqtSlot()
    def poll_health(self) -> None:
        if self.adapter is None:
            return
        try:
            h = self.adapter.health()
        except Exception as exc:
            h = {"state": "error", "message": str(exc)}
        h = dict(h)
        h.setdefault("rate_hz", self.meter.rate())
        h["received"] = self.latest.received
        h["display_skipped"] = self.latest.skipped
        self.healthChanged.emit(h)

    @pyqtSlot()
    def read_back(self) -> None:
        if self.adapter is None:
            return
        try:
            values = self.adapter.read_back()
        except Exception as exc:
            self.logMessage.emit("WARNING", f"{self.name}: read-back failed: {exc}")
            return
        if values:
            self.readBack.emit(values)

    @pyqtSlot(str, object)
    def apply(self, key: str, value: Any) -> None:
        if self.adapter is None:
            self.applied.emit(key, False, f"{key}: {self.name} is {self.state}", None)
            return
        try:
            ok, message, confirmed = self.adapter.apply(key, value)
        except Exception as exc:
            ok, message, confirmed = False, f"{key}: {exc}", None
        self.applied.emit(key, ok, message, confirmed)
        self.logMessage.emit("INFO" if ok else "ERROR", message)

    def _stop_adapter(self) -> None:
        if self.adapter is not None:
            try:
                self.adapter.stop()
            except Exception as exc:
                self.logMessage.emit("ERROR", f"{self.name}: stop failed: {exc}")
            self.adapter = None

    @pyqtSlot()
    def stop(self) -> None:
        if self._timer is not None:
            self._timer.stop()
            self._timer = None
        self._stop_adapter()
        if self.state not in ("not available", "error"):
            self._set_state("stopped", "")


class WorkerHost(QObject):
    """Runs workers in their own QThreads and stops every one cleanly."""

    def __init__(self, parent: QObject | None = None) -> None:
        super().__init__(parent)
        self.workers: dict[str, QObject] = {}
        self.threads: dict[str, QThread] = {}

    def add(self, name: str, worker: QObject, start_slot: str = "start") -> QObject:
        thread = QThread()
        thread.setObjectName(f"oaw-{name}")
        worker.moveToThread(thread)
        if start_slot:
            thread.started.connect(getattr(worker, start_slot))
        self.workers[name] = worker
        self.threads[name] = thread
        thread.start()
        return worker

    def invoke(self, name: str, slot: str, blocking: bool = False) -> None:
        worker, thread = self.workers[name], self.threads[name]
        if not thread.isRunning():
            return
        kind = Qt.BlockingQueuedConnection if blocking else Qt.QueuedConnection
        QMetaObject.invokeMethod(worker, slot, kind)

    def stop_all(self, timeout_ms: int = 5000) -> list[str]:
        """Stop each worker in its thread, then end the thread; returns names that hung."""
        hung = []
        for name in list(self.workers):
            worker, thread = self.workers[name], self.threads[name]
            if thread.isRunning() and hasattr(worker, "stop"):
                QMetaObject.invokeMethod(worker, "stop", Qt.BlockingQueuedConnection)
            thread.quit()
            if not thread.wait(timeout_ms):
                hung.append(name)
                thread.terminate()
                thread.wait(1000)
        self.workers.clear()
        self.threads.clear()
        return hung


class FrameThrottle(QObject):
    """Calls ``draw(item)`` with the latest item, at most ``max_fps`` times a second.

    Woken by a worker's ``frameReady``; if the last draw was too recent it
    waits for the rest of the interval (one single-shot timer), then takes the
    newest item. The display therefore never lags behind the sensor.
    """

    def __init__(self, slot: LatestSlot, draw: Callable[[Any], None], max_fps: float = 30.0,
                 parent: QObject | None = None) -> None:
        super().__init__(parent)
        self.slot = slot
        self.draw = draw
        self.max_fps = max_fps
        self._last = 0.0
        self._timer = QTimer(self)
        self._timer.setSingleShot(True)
        self._timer.timeout.connect(self._fire)
        self.draws = 0
        self.meter = RateMeter()
        self.draw_s_total = 0.0  # UI-thread time spent drawing (benchmark figure)
        self.draw_s_max = 0.0

    @pyqtSlot()
    def wake(self) -> None:
        if self._timer.isActive():
            return
        wait = self._last + 1.0 / max(self.max_fps, 0.1) - time.monotonic()
        if wait <= 0:
            self._fire()
        else:
            self._timer.start(int(wait * 1000) + 1)

    def _fire(self) -> None:
        item = self.slot.take()
        if item is None:
            return
        self._last = time.monotonic()
        self.draws += 1
        self.meter.tick(self._last)
        t0 = time.perf_counter()
        self.draw(item)
        dt = time.perf_counter() - t0
        self.draw_s_total += dt
        self.draw_s_max = max(self.draw_s_max, dt)
