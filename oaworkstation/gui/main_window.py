"""The workstation's main window: dockable panes over Qt-free models, one QThread
worker per device and for rendering, layout and settings persisted with QSettings.

Data flow: device thread -> worker sink (recorder: every frame) and latest slot
-> ``FrameThrottle`` on the UI thread (newest frame only, at most the screen
rate) -> pane. Closing the window stops every worker in its own thread, ends
the threads and the simulated twins, then saves the layout.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
from PyQt5.QtCore import QObject, QSettings, Qt, QTimer, pyqtSignal
from PyQt5.QtWidgets import QAction, QDockWidget, QLabel, QMainWindow, QWidget

from oaworkstation.geometry.outlines import fan_footprint_sonar
from oaworkstation.gui.hud import TelemetryHud
from oaworkstation.gui.log_panel import LogPanel
from oaworkstation.gui.param_table import ParameterTable
from oaworkstation.gui.playback import PlaybackWorker
from oaworkstation.gui.session_bar import SessionBar
from oaworkstation.gui.sonar_pane import SonarPane
from oaworkstation.gui.stereo_pane import StereoPane
from oaworkstation.gui.viewer3d import RenderWorker, Viewer3DWidget, pool_plate_outline
from oaworkstation.gui.workers import DeviceWorker, FrameThrottle, WorkerHost
from oaworkstation.live.coarse_model import CoarseModelWorker, pose_of
from oaworkstation.live.devices import SimulatedPool
from oaworkstation.live.marks import LiveMarks
from oaworkstation.live.models import HealthModel, LogModel, ParameterModel, RecordingModel, SceneModel, TelemetryModel
from oaworkstation.live.recorder import Recorder
from oaworkstation.live.slam_worker import LiveSlamWorker
from oaworkstation.live.station_hold import StationHold
from oaworkstation.live.thread_priority import lower_other_threads

LAYOUT_VERSION = 2  # bump when the dock set changes (old saved states are then ignored)
DEVICE_OF_SECTION = {"sonar": "sonar", "camera": "stereo", "ardusub": "vehicle"}


class _Dispatch(QObject):
    """Carries calls from the UI thread to a worker's slots (queued across threads)."""

    apply = pyqtSignal(str, object)
    readBack = pyqtSignal()
    playbackOpen = pyqtSignal(str)
    playbackPlay = pyqtSignal(bool)
    playbackSpeed = pyqtSignal(float)
    playbackSeek = pyqtSignal(float)
    playbackSeekFrame = pyqtSignal(int)
    render = pyqtSignal()


class MainWindow(QMainWindow):
    def __init__(self, settings, *, pool: SimulatedPool | None = None, devices: dict | None = None,
                 qsettings: QSettings | None = None, start_devices: bool = True, render3d: bool = True,
                 started_at: float | None = None) -> None:
        super().__init__()
        self.setWindowTitle("oaworkstation - opto-acoustic workstation")
        self.setObjectName("oaworkstation-main")
        from oaworkstation.gui.resources import app_icon

        self.setWindowIcon(app_icon())
        self.settings = settings
        self.pool = pool
        self.device_factories = devices or {}
        self.qsettings = qsettings or QSettings("oaworkstation", "workstation")
        self._closed = False
        self.started_at = time.monotonic() if started_at is None else started_at  # for first-data times
        self.first_data: dict[str, float] = {}  # pane -> seconds after start of its first draw
        self.mode = "live"

        # models
        self.health = HealthModel()
        self.log = LogModel()
        self.params = ParameterModel(settings)
        self.telemetry = TelemetryModel()
        self.marks = LiveMarks()
        self.scene = SceneModel()
        self.recording = RecordingModel()
        self.recorder = Recorder(settings)
        self.sonar_to_camera: Any = None  # the sonar mount: the opto-acoustic calibration, else the rig's
        self._rig_sonar_to_camera: Any = None
        self._restore_display_settings()
        self._unsub_settings = settings.subscribe(self._setting_changed)

        # panes
        self.sonar_pane = SonarPane(settings, self.marks)
        self.stereo_pane = StereoPane(settings, self.marks)
        self.param_table = ParameterTable(self.params, router=self._route_param)
        self.hud = TelemetryHud(self.telemetry, self.health)
        self.sonar_pane.assistUpdated.connect(self.hud.set_guidance)  # pilot assist: guidance in the HUD
        self.sonar_pane.assistUpdated.connect(self.stereo_pane.set_assist)  # and the target's arc in the image
        self.sonar_pane.targetSelected.connect(self.hud.set_selection)  # the HUD says chosen or nearest
        self.telemetry.subscribe(self.sonar_pane.update_vehicle)  # pilot assist's pose
        # the automatic candidates only at stations (the calibration marks there; live/station_hold.py)
        self.station_hold = StationHold(enabled=bool(settings["display.candidates_at_stations_only"]))
        self.telemetry.subscribe(self.station_hold.update)
        self.sonar_pane.preparer.gate = self.station_hold.holding
        self.session_bar = SessionBar(self.recording)
        self.log_panel = LogPanel(self.log, self.health)
        self.host = WorkerHost(self)
        self.dispatch: dict[str, _Dispatch] = {}
        self.render_worker: RenderWorker | None = None
        if render3d:
            self.render_worker = RenderWorker()
            d = self.dispatch["render"] = _Dispatch()
            d.render.connect(self.render_worker.render_pending)
            self.render_worker.logMessage.connect(self.log.log)
        self.viewer = Viewer3DWidget(self.scene, self.render_worker,
                                     scene_max_hz=float(settings["display.render_3d_max_hz"]))
        if not render3d:
            self.viewer.set_unavailable("3D view not available: disabled (--no-3d)")
        else:
            self.viewer.renderRequested.connect(self.dispatch["render"].render)

        self.setDockNestingEnabled(True)
        self.setCorner(Qt.BottomRightCorner, Qt.BottomDockWidgetArea)
        self.setCorner(Qt.TopLeftCorner, Qt.LeftDockWidgetArea)
        self.setCorner(Qt.BottomLeftCorner, Qt.LeftDockWidgetArea)
        self.docks: dict[str, QDockWidget] = {}
        # the stereo pair is the central pane (it takes the space the docks leave; a window of
        # docks only lets Qt's layout drift on every re-layout); every other pane is a dock
        self.setCentralWidget(self.stereo_pane)
        self._add_dock("sonar", "Sonar fan", self.sonar_pane, Qt.RightDockWidgetArea)
        self._add_dock("viewer", "3D pose viewer", self.viewer, Qt.BottomDockWidgetArea)
        self._add_dock("hud", "Telemetry", self.hud, Qt.BottomDockWidgetArea)
        self._add_dock("params", "Parameters", self.param_table, Qt.LeftDockWidgetArea)

        self._add_dock("session", "Session and recording", self.session_bar, Qt.BottomDockWidgetArea)
        self._add_dock("log", "Log and device health", self.log_panel, Qt.BottomDockWidgetArea)
        self._default_layout()
        self._menus()
        self.status_label = QLabel("")
        self.status_label.setMinimumWidth(520)
        self.statusBar().addPermanentWidget(self.status_label)

        # session bar wiring
        self.session_bar.recordToggled.connect(self.set_recording)
        self.session_bar.openSession.connect(self.open_playback)
        self.session_bar.liveRequested.connect(self.back_to_live)

        self.throttles: dict[str, FrameThrottle] = {}
        self.workers: dict[str, DeviceWorker] = {}
        self.playback: PlaybackWorker | None = None
        self.candidate_worker = None
        self.coarse_model: CoarseModelWorker | None = None  # the live coarse model (model.live)
        self._coarse_version = 0
        self.live_slam: LiveSlamWorker | None = None  # live SLAM (slam.live)
        self._slam_version = 0
        self._slam_keyframes_version = -1
        self._ui_tid = threading.get_native_id()  # the one thread not lowered (live/thread_priority.py)
        self._timer = QTimer(self)
        self._timer.setInterval(500)
        self._timer.timeout.connect(self._slow_tick)
        self._timer.start()
        self._setup_scene()
        self._restore_layout()
        self._load_active_calibration()
        if self.render_worker is not None:
            self.host.add("render", self.render_worker)
        if start_devices:
            self.start_devices()
        self.log.info("workstation started" + (" on the simulated pool" if pool is not None else ""))

    # layout ------------------------------------------------------------------
    def _add_dock(self, name: str, title: str, widget: QWidget, area) -> QDockWidget:
        dock = QDockWidget(title, self)
        dock.setObjectName(f"dock-{name}")
        dock.setWidget(widget)
        dock.setFeatures(QDockWidget.DockWidgetMovable | QDockWidget.DockWidgetFloatable |
                         QDockWidget.DockWidgetClosable)
        self.addDockWidget(area, dock)
        self.docks[name] = dock
        return dock

    def _default_layout(self) -> None:
        d = self.docks
        for dock in d.values():
            dock.setFloating(False)
            dock.show()
        self.addDockWidget(Qt.LeftDockWidgetArea, d["params"])
        self.addDockWidget(Qt.RightDockWidgetArea, d["sonar"])
        self.addDockWidget(Qt.BottomDockWidgetArea, d["viewer"])
        self.splitDockWidget(d["viewer"], d["hud"], Qt.Horizontal)
        self.splitDockWidget(d["hud"], d["log"], Qt.Horizontal)
        self.addDockWidget(Qt.BottomDockWidgetArea, d["session"])
        self.splitDockWidget(d["viewer"], d["session"], Qt.Vertical)
        self._default_sizes()
        QTimer.singleShot(0, self._default_sizes)  # again once the window has its real size

    def _default_sizes(self) -> None:
        d = self.docks
        w = max(self.width(), 1200)
        self.resizeDocks([d["params"]], [int(w * 0.22)], Qt.Horizontal)
        self.resizeDocks([d["sonar"]], [int(w * 0.36)], Qt.Horizontal)
        self.resizeDocks([d["viewer"], d["session"]], [330, 70], Qt.Vertical)
        self.resizeDocks([d["viewer"], d["hud"], d["log"]], [int(w * 0.25), int(w * 0.27), int(w * 0.26)],
                         Qt.Horizontal)

    def _menus(self) -> None:
        m = self.menuBar().addMenu("&File")
        act = QAction("Open session for playback...", self)
        act.triggered.connect(self.session_bar._choose_session)
        m.addAction(act)
        act = QAction("Calibration wizard...", self)
        act.triggered.connect(self.open_wizard)
        m.addAction(act)
        act = QAction("Save settings", self)
        act.triggered.connect(self.save_settings)
        m.addAction(act)
        m.addSeparator()
        act = QAction("Quit", self)
        act.setShortcut("Ctrl+Q")
        act.triggered.connect(self.close)
        m.addAction(act)
        v = self.menuBar().addMenu("&View")
        for dock in self.docks.values():
            v.addAction(dock.toggleViewAction())
        v.addSeparator()
        act = QAction("Reset layout", self)
        act.triggered.connect(self._default_layout)
        v.addAction(act)
        t = self.menuBar().addMenu("&SLAM")
        act = QAction("Reset map", self)
        act.triggered.connect(self.reset_slam_map)
        t.addAction(act)

    def _restore_layout(self) -> None:
        if int(self.qsettings.value("layout_version", 0) or 0) != LAYOUT_VERSION:
            self.resize(1600, 1000)
            QTimer.singleShot(0, self._default_sizes)
            return
        geom = self.qsettings.value("geometry")
        state = self.qsettings.value("state")
        if geom is not None:
            self.restoreGeometry(geom)
        else:
            self.resize(1600, 1000)
        if state is not None:
            self.restoreState(state, LAYOUT_VERSION)

    def _restore_display_settings(self) -> None:
        """Display settings saved with the layout come back, unless the config or --set chose one."""
        from oaworkstation.settings.schema import SettingsError, lookup

        saved = self.qsettings.value("display")
        if not isinstance(saved, dict):
            return
        for name, value in saved.items():
            key = f"display.{name}"
            try:
                if self.settings[key] == lookup(key).default:
                    self.settings.set(key, value, where="saved layout")
            except SettingsError:
                continue  # a setting of an older version: ignored

    def save_layout(self) -> None:
        self.qsettings.setValue("layout_version", LAYOUT_VERSION)
        self.qsettings.setValue("geometry", self.saveGeometry())
        self.qsettings.setValue("state", self.saveState(LAYOUT_VERSION))
        self.qsettings.setValue("display", {k: v for k, v in self.settings.section("display").items()})
        self.qsettings.sync()

    def save_settings(self) -> None:
        from oaworkstation.settings import default_settings_path

        path = default_settings_path()
        self.settings.save(path)
        self.log.info(f"settings saved to {path}")

    # devices -----------------------------------------------------------------
    def start_devices(self) -> None:
        # the camera takes longest to open (renderer caches): start it first
        order = sorted(self.device_factories, key=lambda n: (n != "stereo", n))
        for name in order:
            self.add_device(name, self.device_factories[name])

    def add_device(self, name: str, factory) -> DeviceWorker:
        w = DeviceWorker(name, factory)
        self.workers[name] = w
        self.health.update(name, state="starting")
        w.stateChanged.connect(lambda st, msg, n=name: self._device_state(n, st, msg))
        w.healthChanged.connect(lambda h, n=name: self._device_health(n, h))
        w.readBack.connect(self.params.read_back)
        w.applied.connect(self._applied)
        w.logMessage.connect(self.log.log)
        d = self.dispatch[name] = _Dispatch()
        d.apply.connect(w.apply)
        d.readBack.connect(w.read_back)
        max_fps = float(self.settings["display.max_fps"])
        if name == "sonar":
            w.sinks.append(self.recorder.sink_sonar)
            w.prepare = self.sonar_pane.preparer.prepare  # remap off the UI thread
            draw = self._draw_ping
        elif name == "stereo":
            w.sinks.append(self.recorder.sink_stereo)
            draw = self._draw_frame
            if self.settings["display.candidates"]:
                from oaworkstation.gui.processing import CandidateWorker

                self.candidate_worker = CandidateWorker()
                self.candidate_worker.candidates.connect(self._stereo_candidates)
                self.candidate_worker.logMessage.connect(self.log.log)
                w.sinks.append(self.candidate_worker.sink)
                self.host.add("candidates", self.candidate_worker)
        else:
            draw = self._draw_state
        t = FrameThrottle(w.latest, draw, max_fps, self)
        w.frameReady.connect(t.wake)
        self.throttles[name] = t
        self.host.add(name, w)
        return w

    def _first(self, name: str) -> None:
        if name not in self.first_data:
            self.first_data[name] = time.monotonic() - self.started_at
            self.log.info(f"{name}: first data on screen {self.first_data[name]:.1f} s after start")

    def _draw_ping(self, received: Any) -> None:
        if self.mode == "live":
            self.sonar_pane.show_ping(received, self.workers["sonar"].latest.received - 1)
            self._first("sonar")

    def _draw_frame(self, frame: Any) -> None:
        if self.mode == "live":
            self.stereo_pane.show_frame(frame)
            self._first("stereo")
            if self.coarse_model is not None:  # at most once a period, and only when the child is idle
                self.coarse_model.offer(frame.left, frame.right, pose_of(frame))
            if self.live_slam is not None:  # whenever SLAM is idle: it keeps the rate it can
                self.live_slam.offer(frame.left, frame.right, frame.stamp.wall_ns * 1e-9, frame.index)

    def _start_live_slam(self, calibration: Any) -> None:
        """Live SLAM's process, started off the UI thread; on the simulated pool the coded plate's
        layout gives the map its datum (the plate's frame, as the offline workflow)."""
        if self.live_slam is not None or not self.settings["slam.live"]:
            return
        plate = None
        if self.pool is not None:
            ids, xyz = self.pool.make_scenario().world.coded_target_array()
            plate = {int(i): p for i, p in zip(ids, xyz)}
        worker = LiveSlamWorker(calibration, plate)
        self.live_slam = worker

        def start() -> None:
            try:
                worker.start()
            except Exception as exc:
                if not self._closed:
                    self.log.warning(f"live SLAM not started: {exc}")

        threading.Thread(target=start, name="live-slam-start", daemon=True).start()

    def reset_slam_map(self) -> None:
        """The "Reset map" action: live SLAM starts a new map."""
        if self.live_slam is not None:
            self.live_slam.reset()
            self._slam_keyframes_version = -1
            self.scene.set_slam(np.zeros((0, 3)), np.zeros((0, 3)))
            self.log.info("SLAM: map reset")

    def _update_live_slam(self) -> None:
        """Live SLAM's newest state into the HUD and its trajectory and cloud into the 3D scene."""
        worker = self.live_slam
        if worker is None or worker.version == self._slam_version:
            return
        self._slam_version = worker.version
        latest, with_kf = worker.latest()
        if latest is None:
            return
        self.hud.set_slam(latest.state, f"SLAM {latest.state}  {latest.tracked} features  {latest.keyframes} kf  "
                                        f"{latest.ms:.0f} ms  datum: {latest.datum.split(' (')[0]}")
        if with_kf is None:
            return
        path = with_kf.keyframe_poses[:, :3, 3]
        if latest.camera_to_world is not None:
            path = np.vstack([path, latest.camera_to_world[:3, 3]])
        new_cloud = with_kf.frame_index != self._slam_keyframes_version
        self._slam_keyframes_version = with_kf.frame_index
        self.scene.set_slam(path, with_kf.points_world if new_cloud else None)

    def _start_coarse_model(self, calibration: Any) -> None:
        """The live coarse model's process, started off the UI thread (it imports open3d: seconds)."""
        if self.coarse_model is not None or not self.settings["model.live"]:
            return
        worker = CoarseModelWorker(calibration, period_s=self.settings["model.live_period_s"],
                                   voxel_m=self.settings["model.live_voxel_m"],
                                   publish_s=self.settings["model.live_publish_s"])
        self.coarse_model = worker

        def start() -> None:
            try:
                worker.start()
            except Exception as exc:  # also a window closed while it started (its pipe closed under it)
                if not self._closed:
                    self.log.warning(f"live coarse model not started: {exc}")

        threading.Thread(target=start, name="coarse-model-start", daemon=True).start()

    def _update_coarse_model(self) -> None:
        """The newest coarse cloud into the 3D scene (a re-render), when there is a new one."""
        worker = self.coarse_model
        if worker is None or worker.version == self._coarse_version:
            return
        cloud = worker.latest()
        if cloud is not None:
            self._coarse_version = worker.version
            self.scene.set_model_cloud(cloud.points_world, cloud.colors)

    def _draw_state(self, state: Any) -> None:
        if self.mode == "live":
            self.telemetry.update(state)
            self._first("vehicle")

    def _setting_changed(self, key: str, value: Any) -> None:
        self.params.settings_changed(key, value)
        if key == "display.max_fps":
            for t in self.throttles.values():
                t.max_fps = float(value)
        elif key == "display.candidates":
            self.sonar_pane.preparer.detect = bool(value)
        elif key == "display.render_3d_max_hz":
            self.viewer.scene_max_hz = float(value)
        elif key == "display.candidates_at_stations_only":
            self.station_hold.enabled = bool(value)

    def _stereo_candidates(self, found: list) -> None:
        if self.mode != "live":
            return
        self.stereo_pane.candidate_points = {ml.key: xyz for ml, _, xyz in found}
        self.marks.set_candidates("right", [mr for _, mr, _ in found])
        self.marks.set_candidates("left", [ml for ml, _, _ in found])

    def _load_active_calibration(self) -> None:
        """The display setting's calibration, else the one installed by `oaw calibrate --install`."""
        from oaworkstation.calibration.calibration_file import active_calibration_path

        path = self.settings["display.opto_acoustic_calibration"]
        if path:
            self.load_opto_acoustic(path)
        elif active_calibration_path().is_file():
            self.load_opto_acoustic(str(active_calibration_path()))

    def load_opto_acoustic(self, path: str) -> bool:
        """Use a calibration.json: sonar marks then show as elevation arcs in the left image."""
        from oaworkstation.calibration.calibration_file import read_sonar_to_camera

        try:
            sonar_to_camera = read_sonar_to_camera(path)
        except ValueError as exc:
            self.log.error(str(exc))
            return False
        self._calibration_done(sonar_to_camera)
        return True

    def _device_state(self, name: str, state: str, message: str) -> None:
        # a started worker is "waiting" until its device's health says data flows
        self.health.update(name, state="waiting" if state == "live" else state, message=message)
        if state in ("not available", "error"):
            pane = {"sonar": self.sonar_pane, "stereo": self.stereo_pane}.get(name)
            if pane is not None:
                pane.set_unavailable(message)
        if state == "live" and name == "stereo":
            QTimer.singleShot(0, self._load_stereo_calibration)

    LINK_STATES = {"connected": "live", "live": "live", "streaming": "live", "discovering": "waiting",
                   "connecting": "waiting", "reconnecting": "waiting", "waiting": "waiting", "lost": "lost",
                   "finished": "stopped", "stopped": "stopped"}

    def _device_health(self, name: str, h: dict) -> None:
        rate = float(h.get("ping_rate_hz", h.get("fps", h.get("message_rate_hz", h.get("rate_hz", 0.0)))) or 0.0)
        frames = int(h.get("pings", h.get("frames", h.get("states", h.get("received", 0)))) or 0)
        drops = int(h.get("drops", 0) or 0) + int(h.get("malformed", 0) or 0) + int(h.get("dropped", 0) or 0)
        fields: dict[str, Any] = {"rate_hz": rate, "frames": frames, "drops": drops}
        current = self.health.devices.get(name)
        if current is not None and current.state in ("error", "not available", "stopped"):
            self.health.update(name, **fields)
            return
        link = h.get("state")
        if isinstance(link, str):
            fields["state"] = self.LINK_STATES.get(link, link)
            if h.get("sonar_lost"):
                fields["state"] = "lost"
        else:  # the camera reports counters only: live while frames arrive
            fields["state"] = "live" if rate > 0 or h.get("received", 0) else "waiting"
        if fields["state"] != "live":
            fields["message"] = str(h.get("last_error") or link or "waiting for data")
        else:
            fields["message"] = ""
        self.health.update(name, **fields)

    def _load_stereo_calibration(self) -> None:
        """The stereo calibration for marks and rectification: the configured file, else a played-back
        session's own, else the simulated rig's true underwater calibration."""
        cal = None
        try:
            path = self.settings["camera.calibration_file"]
            if path:
                from oaworkstation.sensors.zed.calibration import load_calibration

                cal = load_calibration(path, self.settings["camera.resolution"])
            elif self.settings["camera.backend"] == "playback" and self.settings["camera.playback_session"]:
                # a played-back session carries the calibration it was recorded with
                from oaworkstation.recording.playback_camera import PlaybackStereoCamera

                cal = PlaybackStereoCamera(self.settings["camera.playback_session"]).calibration()
            elif self.pool is not None:
                from oaworkstation.sensors.zed.calibration import calibration_from_rig

                cal = calibration_from_rig(self.pool.make_scenario().rig, self.settings["camera.resolution"])
        except Exception as exc:
            self.log.warning(f"stereo calibration not loaded: {exc}")
        if cal is not None:
            self.stereo_pane.set_calibration(cal)
            self.recorder.calibration = cal
            self._start_coarse_model(cal)
            self._start_live_slam(cal)
            if self.candidate_worker is not None:
                self.candidate_worker.calibration = cal

    # parameters ----------------------------------------------------------------
    def _route_param(self, key: str, value: Any) -> bool:
        row = self.params.rows[key]
        device = DEVICE_OF_SECTION.get(row.section)
        if device is None or not (row.param.device or row.section == "ardusub"):
            return False
        if device not in self.workers:
            if row.section == "ardusub":
                self.params.result(key, False, f"{key}: no vehicle link")
                return True
            return False  # no device: only the stored setting changes
        if row.section != "ardusub":
            try:
                self.settings.set(key, value, where="parameter table")
            except Exception as exc:
                self.params.result(key, False, str(exc))
                return True
        self.dispatch[device].apply.emit(key, value)
        return True

    def _applied(self, key: str, ok: bool, message: str, confirmed: Any) -> None:
        self.params.result(key, ok, message, confirmed)

    # recording -----------------------------------------------------------------
    def set_recording(self, on: bool) -> None:
        if on and not self.recorder.active:
            try:
                if "stereo" in self.workers and self.workers["stereo"].adapter is not None:
                    try:
                        self.recorder.camera_info = self.workers["stereo"].adapter.info()
                    except Exception:
                        self.recorder.camera_info = {}
                root = self.recorder.start(stereo="stereo" in self.workers, sonar="sonar" in self.workers,
                                           telemetry="vehicle" in self.workers)
                self._attach_mavlink_recorder(True)
                self.log.info(f"recording into {root}")
            except Exception as exc:
                self.log.error(f"cannot start recording: {exc}")
                self.session_bar.record_button.setChecked(False)
        elif not on and self.recorder.active:
            self._attach_mavlink_recorder(False)
            root = self.recorder.stop(self.marks.markset)
            self.log.info(f"recording finished: {root}")
        self.recording.update(self.recorder.status())

    def _attach_mavlink_recorder(self, on: bool) -> None:
        """The tlog gets the vehicle link's raw packets while recording."""
        w = self.workers.get("vehicle")
        adapter = getattr(w, "adapter", None)
        if adapter is None or not hasattr(adapter, "set_tlog"):
            return
        ok = adapter.set_tlog(self.recorder.tlog if on else None)
        if on and not ok:
            self.log.warning("telemetry: the vehicle link cannot record raw packets; tlog left empty")

    # playback ------------------------------------------------------------------
    def open_playback(self, root: str) -> None:
        if self.playback is None:
            self.playback = PlaybackWorker()
            d = self.dispatch["playback"] = _Dispatch()
            d.playbackOpen.connect(self.playback.open)
            d.playbackPlay.connect(self.playback.set_playing)
            d.playbackSpeed.connect(self.playback.set_speed)
            d.playbackSeek.connect(self.playback.seek)
            d.playbackSeekFrame.connect(self.playback.seek_frame)
            self.session_bar.playToggled.connect(d.playbackPlay)
            self.session_bar.speedChanged.connect(d.playbackSpeed)
            self.session_bar.seekRequested.connect(d.playbackSeek)
            self.playback.opened.connect(self.session_bar.playback_opened)
            self.playback.position.connect(self.session_bar.playback_position)
            self.playback.finished.connect(self.session_bar.playback_finished)
            self.playback.failed.connect(self.log.error)
            self.playback.stereoFrame.connect(self._playback_frame)
            self.playback.sonarPing.connect(self._playback_ping)
            self.playback.vehicleState.connect(self._playback_state)
            self.host.add("playback", self.playback, start_slot="")
        self.mode = "playback"
        self._playback_root = root
        self.log.info(f"playback of {root}")
        self.dispatch["playback"].playbackOpen.emit(root)

    def show_session_frame(self, root: str, stereo_frame: int) -> None:
        """Play back a session positioned at one stereo frame (and the ping and state of then)."""
        if self.mode != "playback" or getattr(self, "_playback_root", None) != root:
            self.open_playback(root)
        self.dispatch["playback"].playbackSeekFrame.emit(int(stereo_frame))

    def _playback_frame(self, frame: Any) -> None:
        if self.mode == "playback":
            self.stereo_pane.show_frame(frame)

    def _playback_ping(self, received: Any, index: int) -> None:
        if self.mode == "playback":
            self.sonar_pane.show_ping(received, index)

    def _playback_state(self, state: Any) -> None:
        if self.mode == "playback":
            self.telemetry.update(state)

    def back_to_live(self) -> None:
        if self.playback is not None:
            self.dispatch["playback"].playbackPlay.emit(False)
        self.mode = "live"
        self._playback_root = None
        self.session_bar.playback_closed()

    # calibration wizard ----------------------------------------------------------
    def open_wizard(self, session_root: str | None = None):
        from oaworkstation.gui.wizard import CalibrationWizard

        wiz = CalibrationWizard(self.settings, self.log, parent=self, session_root=session_root)
        wiz.calibrated.connect(self._calibration_done)
        wiz.show()
        self.wizard = wiz
        return wiz

    def _calibration_done(self, sonar_to_camera: Any) -> None:
        self.sonar_to_camera = sonar_to_camera
        self.stereo_pane.set_opto_acoustic(sonar_to_camera, self.settings["calibration.vertical_aperture_deg"])
        self.log.info("opto-acoustic calibration applied: sonar marks are drawn as elevation arcs")

    # 3D scene ------------------------------------------------------------------
    def _setup_scene(self) -> None:
        if self.pool is None:
            from oaworkstation.sim.world import PLATE_SIZE_M

            w, h = PLATE_SIZE_M
            self.scene.set_static(plate=np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0], [0, 0, 0]], float))
            return
        sc = self.pool.make_scenario()
        _, coded = sc.world.coded_target_array()
        _, cyl = sc.world.cylinder_array()
        self.scene.set_static(targets=cyl, plate=pool_plate_outline(sc.world), points=coded,
                              point_colors=np.tile([0.75, 0.75, 0.8], (len(coded), 1)))
        for _, a, b in sc.trajectory.station_intervals():
            self.scene.camera_poses.append(sc.camera_to_world(0.5 * (a + b)).matrix)

    def _update_pose(self) -> None:
        """Simulated pool: the camera pose and sonar footprint from the shared ground truth."""
        if self.pool is None or self.pool.scenario is None or self.mode != "live":
            return
        sc = self.pool.scenario
        t = sc.live_time()
        from oaworkstation.specs import M750D_MODES

        mode = M750D_MODES[1 if self.settings["sonar.mode"] == "LF" else 2]
        footprint_sonar = fan_footprint_sonar(self.settings["sonar.range_m"], mode.horizontal_aperture_deg)
        fan_world = sc.sonar_to_world(t).apply(footprint_sonar)
        self.scene.set_pose(sc.camera_to_world(t).matrix, fan_world)

    def sonar_mount(self) -> Any:
        """sonar_to_camera for placing sonar tracks: the calibration once applied, else the
        simulated pool's rig, else the default rig (the paper's mount)."""
        if self.sonar_to_camera is not None:
            return self.sonar_to_camera
        if self._rig_sonar_to_camera is None:
            from oaworkstation.sim.rig import Rig

            rig = self.pool.make_scenario().rig if self.pool is not None else Rig()
            self._rig_sonar_to_camera = rig.sonar_to_camera
        return self._rig_sonar_to_camera

    def _update_scene_tracks(self) -> None:
        """The confirmed sonar tracks on screen into the 3D scene (at the slow tick: each change
        costs a 3D render, 100+ ms of CPU in the renderer process)."""
        a = self.sonar_pane.assist
        if a is None or self.mode != "live":
            return
        shown = [t for t in a.tracks if t.status != "tentative"]
        self.scene.set_sonar_tracks(np.array([(t.x_m, t.y_m) for t in shown]).reshape(-1, 2),
                                    [t.track_id for t in shown], self.sonar_pane.target_track_id(),
                                    self.sonar_mount().matrix)

    def _slow_tick(self) -> None:
        lower_other_threads(self._ui_tid)
        with self.scene.batch():  # the tick's scene changes make one re-render, not one each
            self._update_pose()
            self._update_scene_tracks()
            self._update_coarse_model()
            self._update_live_slam()
        self.recording.update(self.recorder.status())
        parts = []
        for name, h in sorted(self.health.devices.items()):
            parts.append(f"{name}: {h.state} {h.rate_hz:.1f} Hz")
        self.status_label.setText("   ".join(parts))

    # shutdown --------------------------------------------------------------------
    def shutdown(self) -> list[str]:
        """Stop recording, every worker and the simulated twins; returns workers that hung."""
        if self._closed:
            return []
        self._closed = True
        self._timer.stop()
        for t in self.throttles.values():
            t._timer.stop()
        if self.recorder.active:
            try:
                self._attach_mavlink_recorder(False)
                self.recorder.stop(self.marks.markset)
            except Exception as exc:
                self.log.error(f"recording not closed cleanly: {exc}")
        self.viewer.close_view()
        # a renderer still starting is killed (it holds nothing): the render worker's thread waits
        # for its child's start and could not take the blocking stop
        if self.render_worker is not None:
            self.render_worker.abort_start()
        hung = self.host.stop_all()
        # the simulated twins next: while they fill both cores the children below them could
        # hardly run their exit (a coarse model or SLAM still starting is killed by its stop)
        if self.pool is not None:
            self.pool.stop()
        if self.coarse_model is not None:
            self.coarse_model.stop()
        if self.live_slam is not None:
            self.live_slam.stop()
        self._unsub_settings()
        for name in hung:
            self.log.error(f"worker {name} did not stop in time")
        return hung

    def closeEvent(self, event) -> None:
        self.save_layout()
        self.shutdown()
        super().closeEvent(event)
