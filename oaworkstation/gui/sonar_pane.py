"""Sonar pane: the fan image with colour maps, gain/contrast, labelled range rings,
bearing lines, a cursor read-out and click-to-mark snapping to the refined echo.

The fan is drawn in a pyqtgraph view whose coordinates are metres in the sonar
frame's plane (x = rho sin(alpha) to the right, y = rho cos(alpha) forward), so
the cursor read-out is exact: range = hypot(x, y), azimuth = atan2(x, y).
The polar -> fan raster is oaworkstation.sonar.fan's FanMapper (one cv2.remap
with cached fixed-point maps, done in the sonar's thread) and a 256-entry colour
table with gain and contrast folded in; clicks are refined by oaworkstation.sonar.refine
and candidates come from oaworkstation.sonar.detect.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import pyqtgraph as pg
from PyQt5.QtCore import QPointF, Qt, QTimer, pyqtSignal
from PyQt5.QtWidgets import (
    QComboBox,
    QDoubleSpinBox,
    QHBoxLayout,
    QLabel,
    QListWidget,
    QListWidgetItem,
    QPushButton,
    QSizePolicy,
    QTableWidget,
    QTableWidgetItem,
    QVBoxLayout,
    QWidget,
)

from oaworkstation.live.marks import LiveMarks
from oaworkstation.live.models import RateMeter
from oaworkstation.live.pilot_assist import LivePilotAssist
from oaworkstation.live.sonar_frames import PreparedPing, SonarFramePreparer
from oaworkstation.sonar.colormaps import sonar_lut

TRACK_TABLE_COLUMNS = ("id", "status", "range m", "bearing deg", "sigma m")
# Pilot-assist overlays and the track table are redrawn at most this often (5 Hz): redrawing
# every item and text on each ping made the UI stall and the fan rate drop (bench_gui); a change
# of the warning or of the set of confirmed tracks is drawn at once, the fan image on every ping.
ASSIST_DRAW_PERIOD_S = 0.2
SELECT_RADIUS_SIGMAS = 3.0  # a fan click this many sigmas from a confirmed track selects it ...
SELECT_RADIUS_MIN_M = 0.3  # ... or this close, whichever is larger


def fan_view_rect(mapper: Any) -> tuple[float, float, float, float]:
    """(x, y, w, h) in metres of a FanMapper image drawn flipped (row 0 at the bottom).

    The mapper's pixel (u, v) centre is at x = (u - u0) s, y = (v0 - v) s metres
    (s = metres per pixel), so the image's pixel edges sit half a pixel beyond.
    """
    w, h = mapper.size
    s = mapper.metres_per_px
    return (-mapper.u0 - 0.5) * s, (mapper.v0 - h + 0.5) * s, w * s, h * s


def pixel_to_metres(mapper: Any, u, v) -> tuple[np.ndarray, np.ndarray]:
    s = mapper.metres_per_px
    return (np.asarray(u, float) - mapper.u0) * s, (mapper.v0 - np.asarray(v, float)) * s


def metres_to_pixel(mapper: Any, x, y) -> tuple[np.ndarray, np.ndarray]:
    s = mapper.metres_per_px
    return mapper.u0 + np.asarray(x, float) / s, mapper.v0 - np.asarray(y, float) / s


def polar_of(x_m: float, y_m: float) -> tuple[float, float]:
    """(range m, azimuth deg) of a point in the fan plane."""
    return math.hypot(x_m, y_m), math.degrees(math.atan2(x_m, y_m))


class SonarPane(QWidget):
    """The live (or replayed) sonar fan."""

    markAdded = pyqtSignal(object)  # a measures.marks.Mark
    assistUpdated = pyqtSignal(object)  # a live.pilot_assist.AssistFrame (detections, tracks, guidance)
    targetSelected = pyqtSignal(object)  # the pilot's chosen track id, or None (the nearest confirmed track)

    def __init__(self, settings, marks: LiveMarks, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.settings = settings
        self.marks = marks
        self.mapper = None  # sonar.fan.FanMapper of the ping on screen
        self.ping = None  # the ReceivedPing on screen
        self.ping_index = -1
        self.meter = RateMeter()
        self.draws = 0
        self.target_for_next_mark = 1
        self._lut_key: tuple | None = None
        self._rect_set = False
        # fan raster (width, height) px, the view scales it; remap and candidates in the device thread
        self.preparer = SonarFramePreparer((900, 560), detect=bool(settings["display.candidates"]))
        # pilot assist (detection, obstacle profile, tracking) on every ping, in the device thread
        self.preparer.pilot_assist = LivePilotAssist(settings) if settings["tracking.live"] else None
        self.assist = None  # the AssistFrame on screen (overlays, table, assistUpdated)
        self.latest_assist = None  # the newest AssistFrame (drawn when the period is over)
        self.assist_period_s = ASSIST_DRAW_PERIOD_S
        self.assist_draws = 0
        self.table_fills = 0
        self.selected_track_id: int | None = None  # the pilot's choice (None: the nearest confirmed track)
        self._assist_key: tuple | None = None
        self._assist_drawn_at = -math.inf
        self._table_rows: list[tuple[str, ...]] = []
        self._assist_timer = QTimer(self)  # draws a deferred frame when its period ends (pings may stop)
        self._assist_timer.setSingleShot(True)
        self._assist_timer.timeout.connect(self._draw_latest_assist)

        pg.setConfigOptions(imageAxisOrder="row-major", antialias=False)
        self.glw = pg.GraphicsLayoutWidget()
        self.glw.setBackground((0, 0, 0))
        self.view = self.glw.addViewBox(lockAspect=True, enableMenu=False)
        self.view.invertY(False)
        self.image = pg.ImageItem()
        self.view.addItem(self.image)
        self.grid_items: list[Any] = []
        self.cand_scatter = pg.ScatterPlotItem(size=16, pen=pg.mkPen((80, 220, 255), width=2), brush=None,
                                               symbol="o")
        self.mark_scatter = pg.ScatterPlotItem(size=14, pen=pg.mkPen((255, 60, 60), width=2), brush=None,
                                               symbol="+")
        self.view.addItem(self.cand_scatter)
        self.view.addItem(self.mark_scatter)
        # pilot assist overlays: detections, obstacle profile, track tails, tracks and their ids
        self.det_scatter = pg.ScatterPlotItem(size=5, pen=None, brush=pg.mkBrush(255, 230, 60, 200))
        self.profile_curve = pg.PlotCurveItem(pen=pg.mkPen((255, 80, 60, 200), width=2), connect="finite")
        self.tail_curve = pg.PlotCurveItem(pen=pg.mkPen((120, 255, 160, 150), width=1), connect="finite")
        self.track_scatter = pg.ScatterPlotItem(pxMode=False, brush=None)
        self.track_labels: list[Any] = []
        for item in (self.profile_curve, self.det_scatter, self.tail_curve, self.track_scatter):
            self.view.addItem(item)
        self.cursor_label = QLabel("range -- m   azimuth -- deg")
        self.status_label = QLabel("sonar: waiting for pings")
        self.status_label.setWordWrap(False)  # updated per frame: no re-layout (wrapping re-lays out the window)
        for lab in (self.cursor_label, self.status_label):  # long read-outs must not widen the dock
            lab.setSizePolicy(QSizePolicy.Ignored, QSizePolicy.Preferred)

        self.cmap = QComboBox()
        from oaworkstation.settings.schema import lookup

        self.cmap.addItems([str(c) for c in lookup("display.sonar_colormap").choices])
        self.cmap.setCurrentText(settings["display.sonar_colormap"])
        self.gain = QDoubleSpinBox(decimals=2, minimum=0.1, maximum=10.0, singleStep=0.1)
        self.gain.setValue(settings["display.sonar_gain"])
        self.contrast = QDoubleSpinBox(decimals=2, minimum=0.1, maximum=5.0, singleStep=0.1)
        self.contrast.setValue(settings["display.sonar_contrast"])
        self.cmap.currentTextChanged.connect(lambda v: self._display_setting("display.sonar_colormap", v))
        self.gain.valueChanged.connect(lambda v: self._display_setting("display.sonar_gain", v))
        self.contrast.valueChanged.connect(lambda v: self._display_setting("display.sonar_contrast", v))

        self.candidates = QListWidget()
        self.candidates.setMaximumHeight(80)
        self.candidates.itemDoubleClicked.connect(self._confirm_candidate)
        confirm = QPushButton("Confirm candidate")
        confirm.clicked.connect(lambda: self._confirm_candidate(self.candidates.currentItem()))

        bar = QHBoxLayout()
        for w in (QLabel("colour"), self.cmap, QLabel("gain"), self.gain, QLabel("contrast"), self.contrast):
            bar.addWidget(w)
        bar.addStretch(1)
        bar.addWidget(self.cursor_label)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addLayout(bar)
        lay.addWidget(self.glw, 1)
        low = QHBoxLayout()
        low.addWidget(self.status_label, 1)
        low.addWidget(self.candidates, 1)
        low.addWidget(confirm)
        lay.addLayout(low)
        # confirmed tracks; a click selects the guidance target (none selected: the nearest)
        self.track_table = QTableWidget(0, len(TRACK_TABLE_COLUMNS))
        self.track_table.setHorizontalHeaderLabels(list(TRACK_TABLE_COLUMNS))
        self.track_table.setMaximumHeight(110)
        self.track_table.setEditTriggers(QTableWidget.NoEditTriggers)
        self.track_table.setSelectionBehavior(QTableWidget.SelectRows)
        self.track_table.cellClicked.connect(self._select_track_row)
        lay.addWidget(self.track_table)

        self.glw.scene().sigMouseMoved.connect(self._on_mouse_moved)
        self.glw.scene().sigMouseClicked.connect(self._on_mouse_clicked)
        self.marks.subscribe(self._on_marks_changed)

    # settings ---------------------------------------------------------------
    def _display_setting(self, key: str, value: Any) -> None:
        self.settings.set(key, value)
        self._lut_key = None
        if self.ping is not None:
            self.show_ping(self.ping, self.ping_index)

    def _lut_rgb(self) -> np.ndarray:
        """The colour table in cv2.applyColorMap's shape (256, 1, 3); channels stay RGB."""
        key = (self.settings["display.sonar_colormap"], self.settings["display.sonar_gain"],
               self.settings["display.sonar_contrast"])
        if key != self._lut_key:
            self._lut_key = key
            self._lut_arr = np.ascontiguousarray(sonar_lut(*key)[:, None, :])
        return self._lut_arr

    def set_unavailable(self, message: str) -> None:
        self.status_label.setText(f"sonar not available: {message}" if not message.startswith("sonar") else message)
        self.status_label.setStyleSheet("color: #e0b050")

    # drawing ----------------------------------------------------------------
    def show_ping(self, received: Any, index: int = -1) -> None:
        """Draw one ReceivedPing (live or replayed), or a prepared tuple from raster_for."""
        prepared = received if isinstance(received, PreparedPing) else self.preparer.prepare(received, max(index, 0))
        received, mapper, fan, cands = prepared.received, prepared.mapper, prepared.fan, prepared.candidates
        import cv2

        ping = received.ping
        self.ping, self.ping_index = received, index
        if mapper is not self.mapper:
            self.mapper = mapper
            self._draw_grid()
            self._rect_set = False
        rgb = cv2.applyColorMap(np.ascontiguousarray(fan), self._lut_rgb())  # the table is RGB, so is the result
        self.image.setImage(rgb, autoLevels=False)
        if not self._rect_set:  # the rect needs the image's size: set it after the first image
            self.image.setRect(pg.QtCore.QRectF(*fan_view_rect(mapper)))
            self._rect_set = True
        if cands is not None:
            self._set_candidates(cands, received, index)
        assist = getattr(prepared, "assist", None)
        if assist is not None:
            self._offer_assist(assist)
        self.draws += 1
        self.meter.tick()
        text = (f"ping {ping.ping_id}  range {ping.range_m:.2f} m  {ping.n_beams} beams x "
                f"{ping.n_ranges} ranges  {self.meter.rate():.1f} Hz")
        if assist is not None:
            n_conf = sum(1 for t in assist.tracks if t.status != "tentative")
            text += f"  tracks {n_conf}  {assist.process_ms:.0f} ms"
        warning = assist.warning_text if assist is not None and assist.warning else ""
        self.status_label.setStyleSheet("color: #ff5040; font-weight: bold" if warning else "")
        self.status_label.setText(f"{warning}  |  {text}" if warning else text)

    @staticmethod
    def _assist_state(a: Any) -> tuple:
        """What must reach the screen at once: the warning, the set of confirmed track ids, the target."""
        target = a.guidance["track_id"] if a.guidance is not None else None
        return bool(a.warning), frozenset(t.track_id for t in a.tracks if t.status != "tentative"), target

    def _offer_assist(self, a: Any) -> None:
        """Draw a ping's AssistFrame now if its period is over or its state changed, else later."""
        self.latest_assist = a
        now = time.monotonic()
        wait_s = self._assist_drawn_at + self.assist_period_s - now
        if wait_s <= 0 or self._assist_state(a) != self._assist_key:
            self._assist_timer.stop()
            self._draw_assist(a, now)
        elif not self._assist_timer.isActive():
            self._assist_timer.start(max(1, int(math.ceil(wait_s * 1000))))

    def _draw_latest_assist(self) -> None:
        a = self.latest_assist
        if a is not None and a is not self.assist:
            self._draw_assist(a, time.monotonic())

    def _draw_assist(self, a: Any, now: float | None = None) -> None:
        """Detections, the obstacle profile, tracks (1-sigma circles, ids, tails) of one AssistFrame."""
        self.assist = a
        self._assist_key = self._assist_state(a)
        self._assist_drawn_at = time.monotonic() if now is None else now
        self.assist_draws += 1
        self.det_scatter.setData(pos=a.detections_xy) if len(a.detections_xy) else self.det_scatter.clear()
        self.profile_curve.setData(a.profile_xy[:, 0], a.profile_xy[:, 1])
        shown = [t for t in a.tracks if t.status != "tentative"]
        target = self.target_track_id()
        if shown:
            xs = np.concatenate([np.r_[t.tail_xy[:, 0], np.nan] for t in shown])
            ys = np.concatenate([np.r_[t.tail_xy[:, 1], np.nan] for t in shown])
            self.tail_curve.setData(xs, ys)
            self.track_scatter.setData(
                pos=[(t.x_m, t.y_m) for t in shown], size=[max(2.0 * t.sigma_m, 0.05) for t in shown],
                pen=[pg.mkPen(self._track_colour(t, target), width=3 if t.track_id == target else 2)
                     for t in shown])
        else:
            self.tail_curve.setData([], [])
            self.track_scatter.clear()
        while len(self.track_labels) < len(shown):  # reused text items (at most one per shown track)
            label = pg.TextItem("", color=(120, 255, 160), anchor=(0, 1))
            self.view.addItem(label)
            self.track_labels.append(label)
        for k, label in enumerate(self.track_labels):
            if k < len(shown):
                text = f"#{shown[k].track_id}"
                if label.toPlainText() != text:
                    label.setText(text)
                label.setPos(shown[k].x_m, shown[k].y_m)
                label.show()
            else:
                label.hide()
        self._fill_track_table(shown)
        self.assistUpdated.emit(a)

    @staticmethod
    def _track_colour(t: Any, target: int | None) -> tuple[int, int, int]:
        if t.track_id == target:
            return (255, 80, 255)  # the guidance target
        return (80, 255, 120) if t.status == "confirmed" else (255, 170, 60)

    def target_track_id(self) -> int | None:
        """The guidance target on screen: the newest guidance's track, else the pilot's choice."""
        g = getattr(self.assist, "guidance", None) if self.assist is not None else None
        if g is not None:
            return int(g["track_id"])
        return self.selected_track_id

    def update_vehicle(self, state: Any) -> None:
        """The latest telemetry, for pilot assist's pose (any thread; cheap)."""
        if self.preparer.pilot_assist is not None:
            self.preparer.pilot_assist.update_vehicle(state)

    def _fill_track_table(self, shown: list) -> None:
        """Rewrite only the cells whose text changed (a table refill costs milliseconds)."""
        rows = []
        for t in shown:
            rng, az = polar_of(t.x_m, t.y_m)
            rows.append((str(t.track_id), t.status, f"{rng:.2f}", f"{az:+.1f}", f"{t.sigma_m:.2f}"))
        if rows == self._table_rows:
            return
        self.table_fills += 1
        table = self.track_table
        table.setUpdatesEnabled(False)
        try:
            if table.rowCount() != len(rows):
                table.setRowCount(len(rows))
            for r, texts in enumerate(rows):
                old = self._table_rows[r] if r < len(self._table_rows) else None
                for c, text in enumerate(texts):
                    if old is not None and old[c] == text and table.item(r, c) is not None:
                        continue
                    item = table.item(r, c)
                    if item is None:
                        table.setItem(r, c, QTableWidgetItem(text))
                    else:
                        item.setText(text)
        finally:
            table.setUpdatesEnabled(True)
        self._table_rows = rows

    def _select_track_row(self, row: int, _col: int = 0) -> None:
        """The clicked track becomes the guidance target."""
        item = self.track_table.item(row, 0)
        if item is not None:
            self.select_track(int(item.text()))

    def select_track(self, track_id: int | None) -> None:
        """Make ``track_id`` the guidance target (None: back to the nearest confirmed track)."""
        self.selected_track_id = track_id
        if self.preparer.pilot_assist is not None:
            self.preparer.pilot_assist.select(track_id)
        self.status_label.setText("guidance target: nearest confirmed track" if track_id is None
                                  else f"guidance target: track #{track_id}")
        self.targetSelected.emit(track_id)

    def track_near(self, x_m: float, y_m: float) -> int | None:
        """The confirmed track on screen nearest to a fan point, if within max(3 sigma, 0.3 m) of it."""
        a = self.assist if self.assist is not None else self.latest_assist
        if a is None:
            return None
        best, best_d = None, math.inf
        for t in a.tracks:
            if t.status == "tentative":
                continue
            d = math.hypot(t.x_m - x_m, t.y_m - y_m)
            if d <= max(SELECT_RADIUS_SIGMAS * t.sigma_m, SELECT_RADIUS_MIN_M) and d < best_d:
                best, best_d = t.track_id, d
        return best

    def _set_candidates(self, cands: list, received: Any, index: int) -> None:
        from dataclasses import replace

        self.marks.set_candidates("sonar", [replace(m, frame=max(index, 0)) for m in cands])

    def _draw_grid(self) -> None:
        """Labelled range rings and bearing lines of the fan mapper, in the view's metres."""
        m = self.mapper
        for item in self.grid_items:
            self.view.removeItem(item)
        self.grid_items = []
        pen = pg.mkPen((200, 200, 200, 110), width=1)
        lines = list(m.range_rings()) + list(m.bearing_lines(30.0 if m.azimuth_limits_deg[1] > 50 else 15.0))
        for poly in lines:
            x, y = pixel_to_metres(m, poly.points[:, 0], poly.points[:, 1])
            self.grid_items.append(pg.PlotCurveItem(x, y, pen=pen))
            lx, ly = pixel_to_metres(m, *poly.label_uv)
            anchor = (0, 1) if poly.kind == "ring" else (0.5, 1.0)
            label = pg.TextItem(poly.label, color=(225, 225, 225), anchor=anchor)
            label.setPos(float(lx), float(ly))
            self.grid_items.append(label)
        for item in self.grid_items:
            self.view.addItem(item)
        x, y, w, h = fan_view_rect(m)
        self.view.setRange(xRange=(x, x + w), yRange=(min(y, 0), y + h * 1.06), padding=0.02)

    # mouse ------------------------------------------------------------------
    def scene_to_fan(self, scene_pos: QPointF) -> tuple[float, float]:
        p = self.view.mapSceneToView(scene_pos)
        return p.x(), p.y()

    def fan_to_scene(self, x_m: float, y_m: float) -> QPointF:
        return self.view.mapViewToScene(QPointF(x_m, y_m))

    def _on_mouse_moved(self, scene_pos: QPointF) -> None:
        x, y = self.scene_to_fan(scene_pos)
        rng, az = polar_of(x, y)
        m = self.mapper
        inside = m is not None and bool(m.contains(*metres_to_pixel(m, x, y)))
        self.cursor_label.setText(f"range {rng:.3f} m   azimuth {az:+.2f}\N{DEGREE SIGN}" if inside
                                  else "outside the fan")

    def _on_mouse_clicked(self, event) -> None:
        """Shift-click: guidance back to the nearest track; a click on a confirmed track selects it;
        anywhere else it marks the echo under the click."""
        if event.button() != Qt.LeftButton or self.ping is None:
            return
        if event.modifiers() & Qt.ShiftModifier:
            self.select_track(None)
            return
        x, y = self.scene_to_fan(event.scenePos())
        track_id = self.track_near(x, y)
        if track_id is not None:
            self.select_track(track_id)
            return
        self.mark_at(x, y)

    def mark_at(self, x_m: float, y_m: float):
        """Mark the echo under a click at fan position (x, y) metres; returns the Mark (or None).

        The click becomes (range, azimuth) exactly through the fan mapping and is
        refined onto the echo (sonar.refine); a click off any echo keeps the
        clicked position unrefined.
        """
        from oaworkstation.measures.marks import MarksError
        from oaworkstation.sonar.refine import sonar_mark_from_fan_pixel

        m = self.mapper
        u, v = metres_to_pixel(m, x_m, y_m)
        stamp = getattr(getattr(self.ping, "stamp", None), "monotonic_ns", None)
        try:
            mark = sonar_mark_from_fan_pixel(m, float(u), float(v), self.ping.ping.image,
                                             target=self.marks.next_target("sonar"),
                                             frame=max(self.ping_index, 0), stamp_ns=stamp)
        except MarksError as exc:
            self.status_label.setText(f"no mark: {exc}")
            return None
        self.marks.add(mark)
        self.markAdded.emit(mark)
        return mark

    def _on_marks_changed(self, *_: Any) -> None:
        pts = [self._xy(m.best) for m in self.marks.marks("sonar")]
        self.mark_scatter.setData(pos=pts) if pts else self.mark_scatter.clear()
        cands = self.marks.candidates("sonar")
        cpts = [self._xy(m.best) for m in cands]
        self.cand_scatter.setData(pos=cpts) if cpts else self.cand_scatter.clear()
        self.candidates.clear()
        for i, m in enumerate(cands):
            item = QListWidgetItem(f"candidate {i + 1}: {m.best[0]:.3f} m {m.best[1]:+.2f} deg "
                                   f"(score {m.score or 0:.2f})")
            item.setData(Qt.UserRole, i)
            self.candidates.addItem(item)

    @staticmethod
    def _xy(range_az: tuple[float, float]) -> tuple[float, float]:
        r, a = range_az[0], math.radians(range_az[1])
        return (r * math.sin(a), r * math.cos(a))

    def _confirm_candidate(self, item: QListWidgetItem | None) -> None:
        if item is not None:
            self.marks.confirm_candidate("sonar", int(item.data(Qt.UserRole)))
