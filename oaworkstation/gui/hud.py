"""Telemetry HUD: depth, heading compass, roll/pitch horizon, battery, mode and armed
state, and each device's link state, rate and drop count. Painted with QPainter
from the Qt-free TelemetryModel and HealthModel."""

from __future__ import annotations

import math
import time
from typing import Any

from PyQt5.QtCore import QPointF, QRectF, QSize, Qt, QTimer
from PyQt5.QtGui import QColor, QFont, QPainter, QPainterPath, QPen
from PyQt5.QtWidgets import QWidget

from oaworkstation.live.models import HealthModel, TelemetryModel

# telemetry and health notify on every MAVLink message and device count (tens a second); the
# pilot reads the HUD at 10 Hz at most, and each paint (antialiased compass and horizon) costs
# the UI thread a few ms: repaints from those notifications come at most this often
HUD_REPAINT_PERIOD_S = 0.1

STATE_COLORS = {"live": QColor(80, 220, 120), "starting": QColor(230, 200, 80), "waiting": QColor(230, 200, 80), "lost": QColor(240, 80, 60),
                "error": QColor(240, 80, 60), "not available": QColor(150, 150, 150),
                "stopped": QColor(150, 150, 150), "playback": QColor(120, 170, 255)}


class TelemetryHud(QWidget):
    def __init__(self, telemetry: TelemetryModel, health: HealthModel, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.telemetry = telemetry
        self.health = health
        self._dirty = True
        self._painted_at = -math.inf  # time.monotonic() of the last paint
        self._repaint = QTimer(self)
        self._repaint.setSingleShot(True)
        self._repaint.timeout.connect(self.update)
        self.paints = 0
        self.guidance: dict | None = None  # tracking.guidance.Guidance.to_dict() of the selected target
        self.chosen_track: int | None = None  # the pilot's choice (None: guidance goes to the nearest track)
        self.slam_text: str = ""  # live SLAM: state, tracked features, keyframes, ms per frame
        self.slam_state: str = ""
        telemetry.subscribe(self._changed)
        health.subscribe(self._changed)
        self.setMinimumSize(300, 200)

    def sizeHint(self) -> QSize:
        return QSize(420, 260)

    def set_guidance(self, assist: Any) -> None:
        """The pilot-assist frame of the newest ping (its guidance is drawn); repaints only on a change."""
        g = getattr(assist, "guidance", None)
        if g != self.guidance:
            self.guidance = g
            self.update()

    def set_slam(self, state: str, text: str) -> None:
        """Live SLAM's state line; repaints only on a change."""
        if (state, text) != (self.slam_state, self.slam_text):
            self.slam_state, self.slam_text = state, text
            self.update()

    def set_selection(self, track_id: int | None) -> None:
        """The pilot's chosen target (None: the nearest), so the HUD says which guidance it shows."""
        if track_id != self.chosen_track:
            self.chosen_track = track_id
            self.update()

    def guidance_text(self) -> str:
        """The guidance line: target, range, relative bearing, closing, arrival, how it was chosen."""
        g = self.guidance
        if g is None:
            return ""
        tta = g.get("time_to_arrival_s")
        how = "chosen" if self.chosen_track is not None and g["track_id"] == self.chosen_track else "nearest"
        return (f"target #{g['track_id']} ({how})  {g['range_m']:.1f} m  {g['bearing_deg']:+.0f}\N{DEGREE SIGN}  "
                f"closing {g['closing_m_s']:+.2f} m/s" + (f"  arrival {tta:.0f} s" if tta is not None else "")
                + ("  IN OPTICAL RANGE" if g.get("in_optical_range") else ""))

    def _changed(self, *_: Any) -> None:
        self._dirty = True
        if self._repaint.isActive():
            return  # a repaint is already due
        wait_s = self._painted_at + HUD_REPAINT_PERIOD_S - time.monotonic()
        if wait_s <= 0:
            self.update()  # coalesced by Qt into one repaint
        else:
            self._repaint.start(max(1, int(wait_s * 1000)))

    def paintEvent(self, event) -> None:
        self._painted_at = time.monotonic()
        self._dirty = False
        self.paints += 1
        s = self.telemetry.state
        p = QPainter(self)
        p.setRenderHint(QPainter.Antialiasing)
        p.fillRect(self.rect(), QColor(16, 20, 28))
        w, h = self.width(), self.height()
        dev_h = 18 * max(len(self.health.devices), 1) + 8
        top_h = max(h - dev_h, 120)
        size = min(top_h - 30, w / 3 - 10)
        self._horizon(p, QRectF(8, 8, size, size), s.get("roll_deg"), s.get("pitch_deg"))
        self._compass(p, QRectF(16 + size, 8, size, size), s.get("heading_deg", s.get("yaw_deg")))
        x = 28 + 2 * size
        p.setFont(QFont("Sans", 10))
        p.setPen(QColor(230, 230, 230))
        lines = [
            f"depth    {_fmt(s.get('depth_m'), '{:.2f} m')}",
            f"heading  {_fmt(s.get('heading_deg', s.get('yaw_deg')), '{:.0f} deg')}",
            f"roll     {_fmt(s.get('roll_deg'), '{:+.1f} deg')}",
            f"pitch    {_fmt(s.get('pitch_deg'), '{:+.1f} deg')}",
            f"battery  {_fmt(s.get('battery_v'), '{:.2f} V')}",
            f"mode     {s.get('mode', '--')}",
        ]
        for i, text in enumerate(lines):
            p.drawText(QPointF(x, 22 + 18 * i), text)
        armed = s.get("armed")
        p.setPen(QColor(240, 80, 60) if armed else QColor(120, 200, 120))
        p.setFont(QFont("Sans", 11, QFont.Bold))
        p.drawText(QPointF(x, 22 + 18 * len(lines) + 4), "ARMED" if armed else ("DISARMED" if armed is not None
                                                                                 else "no vehicle"))
        if self.slam_text:  # live SLAM's tracking state
            p.setFont(QFont("Sans", 10, QFont.Bold))
            p.setPen({"TRACKING": QColor(120, 220, 120), "RELOCALISED": QColor(240, 200, 80)}.get(
                self.slam_state, QColor(240, 80, 60)))
            p.drawText(QPointF(8, top_h - 22), self.slam_text)
        g = self.guidance
        if g is not None:  # guidance to the selected sonar target
            p.setFont(QFont("Sans", 10, QFont.Bold))
            p.setPen(QColor(120, 255, 160) if g.get("in_optical_range") else QColor(230, 230, 230))
            p.drawText(QPointF(8, top_h - 4), self.guidance_text())
        # device health rows
        p.setFont(QFont("Monospace", 9))
        y = top_h + 4
        for name, d in sorted(self.health.devices.items()):
            color = STATE_COLORS.get(d.state, QColor(200, 200, 200))
            p.setBrush(color)
            p.setPen(Qt.NoPen)
            p.drawEllipse(QPointF(14, y + 7), 5, 5)
            p.setPen(QColor(225, 225, 225))
            text = f"{name:<8} {d.state:<13} {d.rate_hz:6.1f} Hz  frames {d.frames:<7d} drops {d.drops}"
            if d.message and d.state != "live":
                text += f"  {d.message[:80]}"
            p.drawText(QPointF(26, y + 11), text)
            y += 18
        p.end()

    def _horizon(self, p: QPainter, r: QRectF, roll: Any, pitch: Any) -> None:
        """Artificial horizon: sky/ground split rotated by roll, shifted by pitch."""
        p.save()
        path = QPainterPath()
        path.addEllipse(r)
        p.setClipPath(path)
        c = r.center()
        p.translate(c)
        roll_v = float(roll) if roll is not None else 0.0
        pitch_v = float(pitch) if pitch is not None else 0.0
        p.rotate(-roll_v)
        shift = pitch_v / 45.0 * r.height() / 2
        big = r.width() * 2
        p.fillRect(QRectF(-big, -big + shift, 2 * big, big), QColor(60, 120, 200))
        p.fillRect(QRectF(-big, shift, 2 * big, big), QColor(120, 80, 40))
        p.setPen(QPen(QColor(255, 255, 255), 1))
        for deg in (-20, -10, 10, 20):
            yy = shift - deg / 45.0 * r.height() / 2
            p.drawLine(QPointF(-r.width() / 8, yy), QPointF(r.width() / 8, yy))
        p.restore()
        p.setPen(QPen(QColor(255, 220, 0), 3))
        p.drawLine(QPointF(c.x() - r.width() / 4, c.y()), QPointF(c.x() + r.width() / 4, c.y()))
        p.setPen(QPen(QColor(200, 200, 200), 2))
        p.setBrush(Qt.NoBrush)
        p.drawEllipse(r)
        if roll is None:
            p.drawText(r, Qt.AlignCenter, "no attitude")

    def _compass(self, p: QPainter, r: QRectF, heading: Any) -> None:
        c = r.center()
        rad = r.width() / 2
        p.setPen(QPen(QColor(200, 200, 200), 2))
        p.setBrush(QColor(24, 30, 42))
        p.drawEllipse(r)
        p.setFont(QFont("Sans", 8))
        hdg = float(heading) if heading is not None else 0.0
        for deg, label in ((0, "N"), (90, "E"), (180, "S"), (270, "W")):
            a = math.radians(deg - hdg)
            pt = QPointF(c.x() + 0.78 * rad * math.sin(a) - 4, c.y() - 0.78 * rad * math.cos(a) + 4)
            p.setPen(QColor(255, 90, 90) if label == "N" else QColor(220, 220, 220))
            p.drawText(pt, label)
        for deg in range(0, 360, 30):
            a = math.radians(deg - hdg)
            p.setPen(QPen(QColor(160, 160, 160), 1))
            p.drawLine(QPointF(c.x() + 0.92 * rad * math.sin(a), c.y() - 0.92 * rad * math.cos(a)),
                       QPointF(c.x() + rad * math.sin(a), c.y() - rad * math.cos(a)))
        p.setPen(QPen(QColor(255, 220, 0), 3))
        p.drawLine(c, QPointF(c.x(), c.y() - 0.6 * rad))
        p.setPen(QColor(240, 240, 240))
        p.drawText(QRectF(r.x(), r.bottom() + 2, r.width(), 16), Qt.AlignCenter,
                   f"{hdg:03.0f}\N{DEGREE SIGN}" if heading is not None else "---")


def _fmt(v: Any, fmt: str) -> str:
    if v is None:
        return "--"
    try:
        if isinstance(v, float) and math.isnan(v):
            return "--"
        return fmt.format(v)
    except (TypeError, ValueError):
        return str(v)
