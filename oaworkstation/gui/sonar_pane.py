"""Sonar pane: the fan image with colour maps, gain/contrast, labelled range rings,
bearing lines, a cursor read-out and click-to-mark snapping to the refined echo.

The fan is drawn in a pyqtgraph view whose coordinates are metres in the sonar
frame's plane (x = rho sin(alpha) to the right, y = rho cos(alpha) forward), so
the cursor read-out is exact: range = hypot(x, y), azimuth = atan2(x, y).
The polar -> fan raster is one cv2.remap with cached fixed-point maps (the
fan mapper of oaworkstation.sonar.fan when present) followed by a 256-entry
colour table with gain and contrast folded in.
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable

import numpy as np
import pyqtgraph as pg
from PyQt5.QtCore import QPointF, Qt, pyqtSignal
from PyQt5.QtWidgets import (QComboBox, QDoubleSpinBox, QHBoxLayout, QLabel, QListWidget, QListWidgetItem,
                             QPushButton, QVBoxLayout, QWidget)

from oaworkstation.gui.marks_logic import LiveMarks, refine_sonar_click
from oaworkstation.gui.models import RateMeter, sonar_lut, to_uint8


class FanRaster:
    """Polar sonar image (n_ranges, n_beams) -> Cartesian fan raster, exact geometry.

    Pixel (col, row) of the raster covers x in [x0, x0 + w*px], y in [0, rmax];
    bin i's centre is at (i + 0.5) * range_resolution (internals convention).
    """

    def __init__(self, bearings_deg: np.ndarray, range_resolution_m: float, n_ranges: int,
                 height_px: int = 600) -> None:
        import cv2

        self.bearings_deg = np.asarray(bearings_deg, float)
        self.range_resolution_m = float(range_resolution_m)
        self.n_ranges = int(n_ranges)
        self.max_range_m = self.n_ranges * self.range_resolution_m
        b = np.radians(self.bearings_deg)
        half = float(max(abs(b[0]), abs(b[-1])))
        self.x_half_m = self.max_range_m * math.sin(min(half, math.pi / 2)) if half < math.pi / 2 else self.max_range_m
        self.height_px = int(height_px)
        self.m_per_px = self.max_range_m / self.height_px
        self.width_px = int(math.ceil(2 * self.x_half_m / self.m_per_px))
        # pixel centres in metres; row 0 at y = 0 (pyqtgraph draws rows upwards with our rect)
        xs = -self.x_half_m + (np.arange(self.width_px) + 0.5) * self.m_per_px
        ys = (np.arange(self.height_px) + 0.5) * self.m_per_px
        X, Y = np.meshgrid(xs, ys)
        R = np.hypot(X, Y)
        A = np.arctan2(X, Y)
        range_idx = R / self.range_resolution_m - 0.5
        beam_idx = np.interp(A, b, np.arange(len(b)), left=-10.0, right=-10.0)
        outside = (range_idx < -0.5) | (range_idx > self.n_ranges - 0.5) | (beam_idx < -0.5)
        range_idx[outside] = -10.0
        beam_idx[outside] = -10.0
        self.mask = ~outside
        self.map1, self.map2 = cv2.convertMaps(beam_idx.astype(np.float32), range_idx.astype(np.float32),
                                               cv2.CV_16SC2)

    def key(self) -> tuple:
        return (self.bearings_deg.tobytes(), self.range_resolution_m, self.n_ranges, self.height_px)

    @staticmethod
    def key_for(bearings_deg: np.ndarray, range_resolution_m: float, n_ranges: int, height_px: int) -> tuple:
        return (np.asarray(bearings_deg, float).tobytes(), float(range_resolution_m), int(n_ranges), int(height_px))

    def raster(self, polar_u8: np.ndarray) -> np.ndarray:
        import cv2

        return cv2.remap(polar_u8, self.map1, self.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0)

    @property
    def rect(self) -> tuple[float, float, float, float]:
        """(x, y, w, h) of the raster in metres."""
        return (-self.x_half_m, 0.0, self.width_px * self.m_per_px, self.height_px * self.m_per_px)


def polar_of(x_m: float, y_m: float) -> tuple[float, float]:
    """(range m, azimuth deg) of a point in the fan plane."""
    return math.hypot(x_m, y_m), math.degrees(math.atan2(x_m, y_m))


class SonarPane(QWidget):
    """The live (or replayed) sonar fan."""

    markAdded = pyqtSignal(object)  # a vision.marks.Mark

    def __init__(self, settings, marks: LiveMarks, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.settings = settings
        self.marks = marks
        self.raster: FanRaster | None = None
        self.ping = None  # the ReceivedPing on screen
        self.ping_index = -1
        self.meter = RateMeter()
        self.draws = 0
        self.target_for_next_mark = 1
        self._lut_key: tuple | None = None
        self._rect_set = False

        pg.setConfigOptions(imageAxisOrder="row-major", antialias=False)
        self.glw = pg.GraphicsLayoutWidget()
        self.glw.setBackground((12, 14, 20))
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
        self.cursor_label = QLabel("range -- m   azimuth -- deg")
        self.status_label = QLabel("sonar: waiting for pings")
        self.status_label.setWordWrap(True)

        self.cmap = QComboBox()
        self.cmap.addItems(["gray", "copper", "viridis", "inferno", "jet", "ocean"])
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

        self.glw.scene().sigMouseMoved.connect(self._on_mouse_moved)
        self.glw.scene().sigMouseClicked.connect(self._on_mouse_clicked)
        self.marks.subscribe(self._on_marks_changed)
        self._grid_key: tuple | None = None

    # settings ---------------------------------------------------------------
    def _display_setting(self, key: str, value: Any) -> None:
        self.settings.set(key, value)
        self._lut_key = None
        if self.ping is not None:
            self.show_ping(self.ping, self.ping_index)

    def _lut(self) -> np.ndarray:
        key = (self.settings["display.sonar_colormap"], self.settings["display.sonar_gain"],
               self.settings["display.sonar_contrast"])
        if key != self._lut_key:
            self._lut_key = key
            self._lut_arr = sonar_lut(*key)
        return self._lut_arr

    def set_unavailable(self, message: str) -> None:
        self.status_label.setText(f"sonar not available: {message}" if not message.startswith("sonar") else message)
        self.status_label.setStyleSheet("color: #e0b050")

    # drawing ----------------------------------------------------------------
    def show_ping(self, received: Any, index: int = -1) -> None:
        """Draw one ReceivedPing (live or replayed)."""
        ping = received.ping
        self.ping, self.ping_index = received, index
        bearings = np.asarray(ping.bearings_deg, float)
        height = int(np.clip(self.glw.height() or 600, 300, 900))
        key = FanRaster.key_for(bearings, ping.range_resolution_m, ping.image.shape[0], height)
        if self.raster is None or self.raster.key() != key:
            self.raster = FanRaster(bearings, ping.range_resolution_m, ping.image.shape[0], height)
            self._draw_grid()
            self._rect_set = False
        fan = self.raster.raster(to_uint8(np.ascontiguousarray(ping.image)))
        rgb = self._lut()[fan]
        rgb[~self.raster.mask] = (12, 14, 20)
        self.image.setImage(rgb, autoLevels=False)
        if not self._rect_set:  # the rect needs the image's size: set it after the first image
            x, y, w, h = self.raster.rect
            self.image.setRect(pg.QtCore.QRectF(x, y, w, h))
            self._rect_set = True
        self.draws += 1
        self.meter.tick()
        self.status_label.setStyleSheet("")
        self.status_label.setText(f"ping {ping.ping_id}  range {ping.range_m:.2f} m  {ping.n_beams} beams x "
                                  f"{ping.n_ranges} ranges  {self.meter.rate():.1f} Hz")

    def _draw_grid(self) -> None:
        """Labelled range rings and bearing lines for the current fan geometry."""
        r = self.raster
        key = (r.max_range_m, tuple(r.bearings_deg[[0, -1]]))
        if key == self._grid_key:
            return
        self._grid_key = key
        for item in self.grid_items:
            self.view.removeItem(item)
        self.grid_items = []
        pen = pg.mkPen((200, 200, 200, 110), width=1)
        a0, a1 = math.radians(r.bearings_deg[0]), math.radians(r.bearings_deg[-1])
        step = nice_step(r.max_range_m / 5)
        az = np.linspace(a0, a1, 90)
        rng = step
        while rng <= r.max_range_m * 1.0001:
            ring = pg.PlotCurveItem(rng * np.sin(az), rng * np.cos(az), pen=pen)
            label = pg.TextItem(f"{rng:g} m", color=(220, 220, 220), anchor=(0, 1))
            label.setPos(rng * math.sin(a1), rng * math.cos(a1))
            self.grid_items += [ring, label]
            rng += step
        for deg in bearing_ticks(r.bearings_deg[0], r.bearings_deg[-1]):
            a = math.radians(deg)
            line = pg.PlotCurveItem([0, r.max_range_m * math.sin(a)], [0, r.max_range_m * math.cos(a)], pen=pen)
            label = pg.TextItem(f"{deg:+.0f}\N{DEGREE SIGN}", color=(220, 220, 220), anchor=(0.5, 0))
            label.setPos(1.04 * r.max_range_m * math.sin(a), 1.04 * r.max_range_m * math.cos(a))
            self.grid_items += [line, label]
        for item in self.grid_items:
            self.view.addItem(item)
        self.view.setRange(xRange=(-r.x_half_m, r.x_half_m), yRange=(0, r.max_range_m * 1.08), padding=0.02)

    # mouse ------------------------------------------------------------------
    def scene_to_fan(self, scene_pos: QPointF) -> tuple[float, float]:
        p = self.view.mapSceneToView(scene_pos)
        return p.x(), p.y()

    def fan_to_scene(self, x_m: float, y_m: float) -> QPointF:
        return self.view.mapViewToScene(QPointF(x_m, y_m))

    def _on_mouse_moved(self, scene_pos: QPointF) -> None:
        x, y = self.scene_to_fan(scene_pos)
        rng, az = polar_of(x, y)
        inside = self.raster is not None and rng <= self.raster.max_range_m and \
            self.raster.bearings_deg[0] <= az <= self.raster.bearings_deg[-1]
        self.cursor_label.setText(f"range {rng:.3f} m   azimuth {az:+.2f}\N{DEGREE SIGN}" if inside
                                  else "outside the fan")

    def _on_mouse_clicked(self, event) -> None:
        if event.button() != Qt.LeftButton or self.ping is None:
            return
        x, y = self.scene_to_fan(event.scenePos())
        self.mark_at(x, y)

    def mark_at(self, x_m: float, y_m: float):
        """Mark the echo nearest to a click at fan position (x, y) metres; returns the Mark."""
        rng, az = polar_of(x_m, y_m)
        mark = refine_sonar_click(self.ping, rng, az, self.marks.next_target("sonar"),
                                  max(self.ping_index, 0), fan_pixel=(x_m, y_m))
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


def nice_step(x: float) -> float:
    """1, 2 or 5 times a power of ten, >= x."""
    if x <= 0:
        return 1.0
    e = 10 ** math.floor(math.log10(x))
    for m in (1, 2, 5, 10):
        if m * e >= x * 0.999:
            return m * e
    return 10 * e


def bearing_ticks(a0_deg: float, a1_deg: float) -> list[float]:
    span = a1_deg - a0_deg
    step = 30 if span > 100 else (15 if span > 40 else 10)
    first = math.ceil(a0_deg / step) * step
    return [float(v) for v in np.arange(first, a1_deg + 1e-9, step)]
