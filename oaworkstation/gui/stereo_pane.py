"""Stereo panes: left and right, raw or rectified; click-to-mark in the left image
(refined, matched in the right, triangulated, 3D read-out); candidates; and, once
an opto-acoustic calibration exists, every sonar mark drawn in the left image as
its elevation arc, and the pilot-assist guidance target's arc in its own colour
(the hand-off: where the camera should find the target the sonar tracks).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyqtgraph as pg
from PyQt5.QtCore import Qt, pyqtSignal
from PyQt5.QtWidgets import QCheckBox, QHBoxLayout, QLabel, QPushButton, QSizePolicy, QVBoxLayout, QWidget

from oaworkstation.geometry.sonar_in_camera import elevation_arc_pixels
from oaworkstation.live.marks import LiveMarks, stereo_depth_sigma_m, stereo_mark
from oaworkstation.live.models import RateMeter

MARK_ARC_RGB = (255, 210, 40)
TARGET_ARC_RGB = (255, 80, 255)  # the guidance target, as on the fan and in the 3D view


class StereoPane(QWidget):
    markAdded = pyqtSignal(object, object)  # left Mark, point in the left camera frame (3,)

    def __init__(self, settings, marks: LiveMarks, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.settings = settings
        self.marks = marks
        self.calibration = None  # sensors.zed.calibration.StereoCalibration
        self.sonar_to_camera = None  # geometry Transform once an opto-acoustic calibration exists
        self.vertical_aperture_deg = 20.0
        self.frame = None
        self.meter = RateMeter()
        self.draws = 0
        self._rect_size: tuple | None = None

        pg.setConfigOptions(imageAxisOrder="row-major")
        self.glw = pg.GraphicsLayoutWidget()
        self.glw.setBackground((12, 14, 20))
        self.view_l = self.glw.addViewBox(lockAspect=True, enableMenu=False, invertY=True)
        self.view_r = self.glw.addViewBox(lockAspect=True, enableMenu=False, invertY=True)
        self.view_r.setXLink(self.view_l)
        self.view_r.setYLink(self.view_l)
        self.img_l, self.img_r = pg.ImageItem(), pg.ImageItem()
        self.view_l.addItem(self.img_l)
        self.view_r.addItem(self.img_r)
        pen = pg.mkPen((255, 60, 60), width=2)
        self.marks_l = pg.ScatterPlotItem(size=14, pen=pen, brush=None, symbol="+")
        self.marks_r = pg.ScatterPlotItem(size=14, pen=pen, brush=None, symbol="+")
        self.cands_l = pg.ScatterPlotItem(size=16, pen=pg.mkPen((80, 220, 255), width=2), brush=None)
        self.view_l.addItem(self.marks_l)
        self.view_r.addItem(self.marks_r)
        self.view_l.addItem(self.cands_l)
        self.arc_items: list[Any] = []
        # the guidance target: (track id, slant range m, azimuth deg) in the sonar frame, and its arc
        self.target: tuple[int, float, float] | None = None
        self.target_arc = pg.PlotCurveItem(connect="finite", pen=pg.mkPen(TARGET_ARC_RGB, width=3))
        self.target_label = pg.TextItem("", color=TARGET_ARC_RGB, anchor=(0, 1))
        for item in (self.target_arc, self.target_label):
            item.setZValue(10)
            item.hide()
            self.view_l.addItem(item)

        self.candidate_points: dict = {}  # candidate key -> 3D point (left camera)
        self.confirm_button = QPushButton("Confirm candidates")
        self.confirm_button.clicked.connect(self.confirm_candidates)
        self.rectified = QCheckBox("rectified")
        self.rectified.setChecked(bool(settings["display.rectified"]))
        self.rectified.toggled.connect(self._toggle_rectified)
        self.readout = QLabel("click the left image to mark a target")
        self.status_label = QLabel("stereo: waiting for frames")
        self.status_label.setWordWrap(False)  # updated per frame: no re-layout (wrapping re-lays out the window)
        for lab in (self.readout, self.status_label):  # long read-outs must not widen the dock
            lab.setSizePolicy(QSizePolicy.Ignored, QSizePolicy.Preferred)
        bar = QHBoxLayout()
        bar.addWidget(self.rectified)
        bar.addWidget(self.readout, 1)
        bar.addWidget(self.confirm_button)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addLayout(bar)
        lay.addWidget(self.glw, 1)
        lay.addWidget(self.status_label)
        self.glw.scene().sigMouseClicked.connect(self._on_click)
        self.marks.subscribe(self._on_marks_changed)

    # configuration ------------------------------------------------------------
    def set_calibration(self, calibration: Any) -> None:
        self.calibration = calibration
        self._on_marks_changed()

    def set_opto_acoustic(self, sonar_to_camera: Any, vertical_aperture_deg: float = 20.0) -> None:
        """Once a calibration exists, sonar marks are drawn as elevation arcs in the left image."""
        self.sonar_to_camera = sonar_to_camera
        self.vertical_aperture_deg = vertical_aperture_deg
        self._draw_arcs()

    def set_unavailable(self, message: str) -> None:
        self.status_label.setText(message if message.startswith("stereo") else f"stereo not available: {message}")
        self.status_label.setStyleSheet("color: #e0b050")

    def _toggle_rectified(self, on: bool) -> None:
        self.settings.set("display.rectified", bool(on))
        if self.frame is not None:
            self.show_frame(self.frame)

    # drawing ----------------------------------------------------------------
    def _images(self, frame: Any) -> tuple[np.ndarray, np.ndarray]:
        left, right = frame.left, frame.right
        if self.rectified.isChecked() and self.calibration is not None:
            maps = self.calibration.rectification_maps()
            if tuple(maps.image_size) == (left.shape[1], left.shape[0]):
                left, right = maps.rectify(left, right)
        import cv2

        return cv2.cvtColor(left, cv2.COLOR_BGR2RGB), cv2.cvtColor(right, cv2.COLOR_BGR2RGB)

    def show_frame(self, frame: Any) -> None:
        self.frame = frame
        left, right = self._images(frame)
        # uint8 as it is (levels None): with levels (0, 255) pyqtgraph rescales every pixel to the
        # same values, ~2.8 ms a VGA image on the UI thread
        self.img_l.setImage(left, autoLevels=False, levels=None)
        self.img_r.setImage(right, autoLevels=False, levels=None)
        size = left.shape[:2]
        if size != self._rect_size:
            self._rect_size = size
            self.view_l.setRange(xRange=(0, size[1]), yRange=(0, size[0]), padding=0)
            self._on_marks_changed()
        self.draws += 1
        self.meter.tick()
        self.status_label.setStyleSheet("")
        self.status_label.setText(f"frame {getattr(frame, 'index', -1)}  {left.shape[1]}x{left.shape[0]}  "
                                  f"{self.meter.rate():.1f} fps"
                                  + ("" if self.calibration is not None else "  (no stereo calibration)"))

    def _on_click(self, event) -> None:
        if event.button() != Qt.LeftButton or self.frame is None:
            return
        if not self.view_l.sceneBoundingRect().contains(event.scenePos()):
            return
        p = self.view_l.mapSceneToView(event.scenePos())
        self.mark_at(p.x(), p.y())

    def mark_at(self, u: float, v: float):
        """Mark the left-image point (u, v) in raw pixels; returns (left mark, 3D point) or None."""
        if self.calibration is None:
            self.readout.setText("no stereo calibration: cannot triangulate")
            return None
        if self.rectified.isChecked():
            self.readout.setText("marks are made in the raw images: untick 'rectified' to mark")
            return None
        try:
            ml, mr, point, score = stereo_mark(self.frame, (u, v), self.calibration,
                                               self.marks.next_target("left"))
        except ValueError as exc:
            self.readout.setText(f"mark failed: {exc}")
            return None
        self.marks.add(mr)
        self.marks.add(ml, point_camera=point)
        sigma_z = stereo_depth_sigma_m(point[2], self.calibration)
        self.readout.setText(f"target {ml.target}: X {point[0]:+.3f}  Y {point[1]:+.3f}  Z {point[2]:+.3f} "
                             f"\u00b1{sigma_z:.3f} m (left camera)  match {score:.2f}")
        self.markAdded.emit(ml, point)
        return ml, point

    def confirm_candidates(self) -> int:
        """Accept every detected stereo candidate as a mark (with its triangulated point)."""
        n = 0
        rights = {m.target: m for m in self.marks.candidates("right")}
        for ml in self.marks.candidates("left"):
            target = self.marks.next_target("left")
            from dataclasses import replace

            point = self.candidate_points.get(ml.key)
            mr = rights.get(ml.target)
            if mr is not None:
                self.marks.add(replace(mr, target=target, confirmed=True))
            self.marks.add(replace(ml, target=target, confirmed=True), point_camera=point)
            n += 1
        self.marks.set_candidates("left", [])
        self.marks.set_candidates("right", [])
        self.readout.setText(f"{n} candidate(s) confirmed")
        return n

    def _on_marks_changed(self, *_: Any) -> None:
        lm = [m.best for m in self.marks.marks("left")]
        rm = [m.best for m in self.marks.marks("right")]
        self.marks_l.setData(pos=lm) if lm else self.marks_l.clear()
        self.marks_r.setData(pos=rm) if rm else self.marks_r.clear()
        cl = [m.best for m in self.marks.candidates("left")]
        self.cands_l.setData(pos=cl) if cl else self.cands_l.clear()
        self._draw_arcs()

    def arcs(self) -> list[np.ndarray]:
        """Left-image polylines of every sonar mark and candidate (empty without calibration)."""
        if self.sonar_to_camera is None or self.calibration is None:
            return []
        out = []
        for m in self.marks.marks("sonar") + self.marks.candidates("sonar"):
            px = elevation_arc_pixels(m.best[0], m.best[1], self.sonar_to_camera, self.calibration.left,
                                      self.vertical_aperture_deg)
            if np.isfinite(px).all(axis=1).sum() >= 2:
                out.append(px)
        return out

    def _draw_arcs(self) -> None:
        for item in self.arc_items:
            self.view_l.removeItem(item)
        self.arc_items = []
        for px in self.arcs():
            item = pg.PlotCurveItem(px[:, 0], px[:, 1], connect="finite", pen=pg.mkPen(MARK_ARC_RGB, width=2))
            self.view_l.addItem(item)
            self.arc_items.append(item)
        self._draw_target_arc()

    # the guidance target's arc ------------------------------------------------
    def set_assist(self, assist: Any) -> None:
        """A pilot-assist frame (live.pilot_assist.AssistFrame): its guidance target's arc is drawn."""
        g = getattr(assist, "guidance", None) if assist is not None else None
        target = None
        if g is not None and g.get("sonar_range_m") is not None and g.get("sonar_azimuth_deg") is not None:
            target = (int(g["track_id"]), round(float(g["sonar_range_m"]), 3), round(float(g["sonar_azimuth_deg"]), 2))
        if target != self.target:
            self.target = target
            self._draw_target_arc()

    def target_arc_pixels(self) -> np.ndarray | None:
        """The target's arc in the left image, NaN outside it; None without a target, without the
        stereo or opto-acoustic calibration, or when no part of the arc falls in the image."""
        if self.target is None or self.sonar_to_camera is None or self.calibration is None:
            return None
        intr = self.calibration.left
        px = elevation_arc_pixels(self.target[1], self.target[2], self.sonar_to_camera, intr,
                                  self.vertical_aperture_deg)
        with np.errstate(invalid="ignore"):
            inside = (np.isfinite(px).all(axis=1) & (px[:, 0] >= 0) & (px[:, 0] <= intr.width)
                      & (px[:, 1] >= 0) & (px[:, 1] <= intr.height))
        if inside.sum() < 2:
            return None
        out = px.copy()
        out[~inside] = np.nan
        return out

    def _draw_target_arc(self) -> None:
        target, px = self.target, self.target_arc_pixels()
        if target is None or px is None:
            self.target_arc.hide()
            self.target_label.hide()
            return
        self.target_arc.setData(px[:, 0], px[:, 1])
        ok = np.flatnonzero(np.isfinite(px).all(axis=1))
        top = px[ok[0]] if px[ok[0], 1] <= px[ok[-1], 1] else px[ok[-1]]  # the label at the arc's upper end
        self.target_label.setText(f"target #{target[0]}")
        self.target_label.setPos(float(top[0]), float(top[1]))
        self.target_arc.show()
        self.target_label.show()
