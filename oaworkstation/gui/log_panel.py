"""Log and device-health panel: a table of devices (state, rate, frames, drops,
message) above the application log."""

from __future__ import annotations

import time

from PyQt5.QtCore import Qt
from PyQt5.QtGui import QBrush, QColor
from PyQt5.QtWidgets import QPlainTextEdit, QSplitter, QTableWidget, QTableWidgetItem, QVBoxLayout, QWidget

from oaworkstation.live.models import DeviceHealth, HealthModel, LogModel

LEVEL_COLORS = {"ERROR": "#ff6a5a", "WARNING": "#e8c060", "INFO": "#c8c8c8"}
HEADERS = ("device", "state", "rate Hz", "frames", "drops", "message")


class LogPanel(QWidget):
    def __init__(self, log: LogModel, health: HealthModel, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.log = log
        self.health = health
        self.table = QTableWidget(0, len(HEADERS))
        self.table.setHorizontalHeaderLabels(HEADERS)
        self.table.verticalHeader().setVisible(False)
        self.table.horizontalHeader().setStretchLastSection(True)
        self.text = QPlainTextEdit()
        self.text.setReadOnly(True)
        self.text.setMaximumBlockCount(2000)
        split = QSplitter(Qt.Vertical)
        split.addWidget(self.table)
        split.addWidget(self.text)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addWidget(split)
        self._rows: dict[str, int] = {}
        for item in log.lines:
            self._append(item)
        log.subscribe(self._append)
        health.subscribe(self._device)

    def sizeHint(self):
        from PyQt5.QtCore import QSize

        return QSize(420, 300)

    def _append(self, item: tuple[float, str, str]) -> None:
        t, level, text = item
        stamp = time.strftime("%H:%M:%S", time.localtime(t))
        color = LEVEL_COLORS.get(level, "#c8c8c8")
        safe = text.replace("&", "&amp;").replace("<", "&lt;").replace("\n", "<br>")
        self.text.appendHtml(f'<span style="color:{color}">{stamp} {level:<7} {safe}</span>')

    def _device(self, name: str, h: DeviceHealth) -> None:
        row = self._rows.get(name)
        if row is None:
            row = self._rows[name] = self.table.rowCount()
            self.table.insertRow(row)
        values = (name, h.state, f"{h.rate_hz:.1f}", str(h.frames), str(h.drops), h.message)
        color = QColor(100, 210, 120) if h.state == "live" else (
            QColor(230, 90, 70) if h.state in ("error", "lost") else QColor(170, 170, 170))
        for c, v in enumerate(values):
            item = self.table.item(row, c)
            if item is None:
                item = QTableWidgetItem()
                self.table.setItem(row, c, item)
            if item.text() != v:
                item.setText(v)
            if c == 1:
                item.setForeground(QBrush(color))
