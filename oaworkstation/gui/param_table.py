"""The parameter table: generated from the settings schema, device read-back,
validation on edit, send with the device's confirmation or error per row.

The Qt view observes the Qt-free ``ParameterModel``; "Send" routes each pending
value to the owner of its section (a device worker, which answers with
``applied``) or, for settings no device confirms, to the settings store.
"""

from __future__ import annotations

from typing import Any, Callable

from PyQt5.QtCore import Qt, pyqtSignal
from PyQt5.QtGui import QBrush, QColor
from PyQt5.QtWidgets import (
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QPushButton,
    QSizePolicy,
    QTreeWidget,
    QTreeWidgetItem,
    QVBoxLayout,
    QWidget,
)

from oaworkstation.live.models import ParameterModel
from oaworkstation.settings.schema import SettingsError

COLUMNS = ("Parameter", "Value", "Device", "Unit", "Range", "Status")
STATUS_COLORS = {"error": QColor(230, 90, 70), "pending": QColor(230, 190, 70), "sending": QColor(140, 170, 255),
                 "confirmed": QColor(100, 200, 120)}


def _range_text(p) -> str:
    if p.choices:
        text = " | ".join(map(str, p.choices))
        return text if len(text) <= 28 else text[:26] + " ..."
    if p.minimum is not None or p.maximum is not None:
        lo = "" if p.minimum is None else f"{p.minimum:g}"
        hi = "" if p.maximum is None else f"{p.maximum:g}"
        return f"{lo} .. {hi}"
    return p.type.__name__


class ParameterTable(QWidget):
    """Tree of sections and parameters; edit the Value column, then Send."""

    sendRequested = pyqtSignal(dict)  # key -> value

    def __init__(self, model: ParameterModel, router: Callable[[str, Any], bool] | None = None,
                 parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.model = model
        self.router = router  # router(key, value) -> True if a device will answer
        self.items: dict[str, QTreeWidgetItem] = {}
        self.tree = QTreeWidget()
        self.tree.setColumnCount(len(COLUMNS))
        self.tree.setHeaderLabels(COLUMNS)
        self.tree.setAlternatingRowColors(True)
        self.tree.itemChanged.connect(self._item_changed)
        self.filter = QLineEdit()
        self.filter.setPlaceholderText("filter parameters")
        self.filter.textChanged.connect(self._apply_filter)
        self.send_button = QPushButton("Send")
        self.send_button.clicked.connect(self.send)
        self.discard_button = QPushButton("Discard edits")
        self.discard_button.clicked.connect(self.model.discard)
        self.message = QLabel("")
        self.message.setWordWrap(False)
        self.message.setSizePolicy(QSizePolicy.Ignored, QSizePolicy.Preferred)
        top = QHBoxLayout()
        top.addWidget(self.filter, 1)
        top.addWidget(self.discard_button)
        top.addWidget(self.send_button)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addLayout(top)
        lay.addWidget(self.tree, 1)
        lay.addWidget(self.message)
        self._updating = False
        self.rebuild()
        model.subscribe(self._on_model)

    def sizeHint(self):
        from PyQt5.QtCore import QSize

        return QSize(400, 700)  # the columns scroll; the dock need not fit them all

    def rebuild(self) -> None:
        self._updating = True
        self.tree.clear()
        self.items.clear()
        for section, rows in self.model.by_section().items():
            top = QTreeWidgetItem([self.model.section_titles.get(section, section)])
            top.setFirstColumnSpanned(True)
            self.tree.addTopLevelItem(top)
            for row in rows:
                item = QTreeWidgetItem(top)
                item.setData(0, Qt.UserRole, row.key)
                item.setFlags(item.flags() | Qt.ItemIsEditable)
                self.items[row.key] = item
                self._fill(row.key)
            top.setExpanded(section in ("sonar", "camera", "display"))
        for c in range(len(COLUMNS) - 1):
            self.tree.resizeColumnToContents(c)
        self.tree.setColumnWidth(0, min(self.tree.columnWidth(0), 190))
        self._updating = False

    def _fill(self, key: str) -> None:
        row = self.model.rows[key]
        item = self.items[key]
        was = self._updating
        self._updating = True
        p = row.param
        item.setText(0, p.name)
        item.setToolTip(0, f"{key}: {p.description}")
        item.setText(1, str(row.display_value))
        item.setText(2, "" if row.device_value is None else str(row.device_value))
        item.setText(3, p.unit)
        item.setText(4, _range_text(p))
        item.setText(5, row.message)
        color = STATUS_COLORS.get(row.status)
        item.setForeground(5, QBrush(color) if color else QBrush())
        item.setForeground(1, QBrush(color) if row.status in ("pending", "error") else QBrush())
        self._updating = was

    def _on_model(self, *args: Any) -> None:
        if not args:
            self.rebuild()
        elif args[0] in self.items:
            self._fill(args[0])

    def _item_changed(self, item: QTreeWidgetItem, column: int) -> None:
        if self._updating or column != 1:
            return
        key = item.data(0, Qt.UserRole)
        if not key:
            return
        self.edit(key, item.text(1))

    def edit(self, key: str, text: Any) -> bool:
        """Validate an edit of one row (as typing in the Value cell does)."""
        try:
            self.model.edit(key, text)
        except SettingsError as exc:
            self.message.setText(str(exc))
            self.message.setStyleSheet("color: #e06050")
            return False
        self.message.setText(f"{key}: edited; press Send to apply")
        self.message.setStyleSheet("")
        return True

    def send(self) -> dict:
        """Apply every pending edit: devices confirm asynchronously, local settings at once."""
        pending = self.model.pending()
        if not pending:
            self.message.setText("nothing to send")
            return {}
        self.model.mark_sending(pending)
        for key, value in pending.items():
            routed = self.router(key, value) if self.router is not None else False
            if not routed:
                try:
                    self.model.settings.set(key, value, where="parameter table")
                    self.model.result(key, True, "applied")
                except SettingsError as exc:
                    self.model.result(key, False, str(exc))
        self.message.setText(f"sent {len(pending)} value(s)")
        self.message.setStyleSheet("")
        self.sendRequested.emit(pending)
        return pending

    def _apply_filter(self, text: str) -> None:
        text = text.lower().strip()
        for key, item in self.items.items():
            item.setHidden(bool(text) and text not in key.lower())
