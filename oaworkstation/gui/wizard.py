"""Calibration wizard: open a session, pick the synchronised station frames (suggested
from telemetry stillness), confirm or mark the targets, solve the Helmert adjustment
in a worker thread, show the report and save it as HTML and PDF.

Every step is the Qt-free session workflow (workflows/calibrate_session.py), the
one `oaw calibrate --session` runs, with the options read from the same settings:
``suggest_station_pairs`` for the stations, ``measures.marks`` for marks.json and
``calibrate_session`` for the solve, calibration.json and the report. After each solve
the planner (``workflows/plan_session.plan_session``, as `oaw calibrate --plan`) names
the next stations; the report page lists them and the main window's 3D view shows them
as ghost vehicles.
"""

from __future__ import annotations

import shutil
import tempfile
import traceback
from pathlib import Path
from typing import Any

from PyQt5.QtCore import QObject, Qt, QThread, pyqtSignal, pyqtSlot
from PyQt5.QtWidgets import (
    QDialog,
    QFileDialog,
    QHBoxLayout,
    QLabel,
    QListWidget,
    QListWidgetItem,
    QPushButton,
    QStackedWidget,
    QTextBrowser,
    QVBoxLayout,
    QWidget,
)


def run_calibration(session_root: str | Path, settings, out_dir: str | Path) -> tuple[Any, Path, Path]:
    """The same calibrate_session as `oaw calibrate --session`, with the same settings."""
    from oaworkstation.workflows.calibrate_session import SessionCalibrationOptions, calibrate_session

    out = Path(out_dir)
    result = calibrate_session(session_root, SessionCalibrationOptions.from_settings(settings), out)
    return result, out / "report.html", out / "report.pdf"


class SolveWorker(QObject):
    """Runs the calibration off the UI thread."""

    done = pyqtSignal(object, str, str)
    planned = pyqtSignal(object, str)  # the plan (or None) and why there is none
    failed = pyqtSignal(str)

    def __init__(self, session_root: str, settings, out_dir: str) -> None:
        super().__init__()
        self.session_root, self.settings, self.out_dir = session_root, settings, out_dir

    @pyqtSlot()
    def start(self) -> None:
        try:
            result, html, pdf = run_calibration(self.session_root, self.settings, self.out_dir)
        except Exception as exc:
            self.failed.emit(f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=2)}")
            return
        try:  # the next stations; a calibration without a plan is still a calibration
            from oaworkstation.workflows.plan_session import plan_session

            self.planned.emit(plan_session(self.session_root, result), "")
        except Exception as exc:
            self.planned.emit(None, f"{type(exc).__name__}: {exc}")
        self.done.emit(result, str(html), str(pdf))


# ---------------------------------------------------------------------------
class CalibrationWizard(QDialog):
    """Five pages: session, stations, marks, solve, report. One button once marks exist."""

    calibrated = pyqtSignal(object)  # sonar_to_camera Transform (OpenCV camera frame)
    PAGES = ("1 Session", "2 Stations", "3 Targets", "4 Solve", "5 Report")

    def __init__(self, settings, log, parent: QWidget | None = None, session_root: str | None = None) -> None:
        super().__init__(parent)
        self.setWindowTitle("Opto-acoustic calibration")
        self.resize(900, 700)
        self.settings, self.log = settings, log
        self.session_root: str | None = None
        self.pairs: list = []
        self.result = None
        self.plan = None  # the planner's next stations after the last solve
        self.html_path: Path | None = None
        self.pdf_path: Path | None = None
        self._thread: QThread | None = None
        self._worker: SolveWorker | None = None
        self._tmp = tempfile.mkdtemp(prefix="oaw-wizard-")

        self.steps = QLabel()
        self.stack = QStackedWidget()
        # 1 session
        p1 = QWidget()
        self.session_label = QLabel("No session opened.")
        self.session_label.setWordWrap(True)
        b = QPushButton("Open session...")
        b.clicked.connect(self._choose)
        l1 = QVBoxLayout(p1)
        l1.addWidget(QLabel("Open a recorded (or simulated) calibration session."))
        l1.addWidget(b)
        l1.addWidget(self.session_label)
        l1.addStretch(1)
        # 2 stations
        p2 = QWidget()
        self.station_info = QLabel("")
        self.station_list = QListWidget()
        self.station_list.itemDoubleClicked.connect(self._show_pair)
        l2 = QVBoxLayout(p2)
        l2.addWidget(QLabel("Synchronised station frames (suggested: one per still station). "
                            "Double-click to show a pair in the stereo and sonar panes."))
        l2.addWidget(self.station_info)
        l2.addWidget(self.station_list, 1)
        # 3 targets
        p3 = QWidget()
        self.marks_info = QLabel("")
        self.marks_info.setWordWrap(True)
        l3 = QVBoxLayout(p3)
        l3.addWidget(QLabel("Confirm the detected targets or mark them by clicking in the sonar and "
                            "left image panes (the marks are saved in the session's marks.json)."))
        l3.addWidget(self.marks_info)
        save_marks = QPushButton("Save the panes' marks into the session")
        save_marks.clicked.connect(self._save_marks)
        l3.addWidget(save_marks)
        l3.addStretch(1)
        # 4 solve
        p4 = QWidget()
        self.solve_button = QPushButton("Solve calibration")
        self.solve_button.clicked.connect(self.solve)
        self.solve_status = QLabel("")
        self.solve_status.setWordWrap(True)
        self.solve_status.setTextInteractionFlags(Qt.TextSelectableByMouse)
        l4 = QVBoxLayout(p4)
        l4.addWidget(self.solve_button)
        l4.addWidget(self.solve_status, 1)
        # 5 report
        p5 = QWidget()
        self.report_view = QTextBrowser()
        self.plan_label = QLabel("")
        self.plan_label.setWordWrap(True)
        self.plan_label.setTextInteractionFlags(Qt.TextSelectableByMouse)
        save_html = QPushButton("Save HTML...")
        save_html.clicked.connect(lambda: self._save_as("html"))
        save_pdf = QPushButton("Save PDF...")
        save_pdf.clicked.connect(lambda: self._save_as("pdf"))
        self.install_button = QPushButton("Make it the active calibration")
        self.install_button.setToolTip("copy calibration.json into the user's configuration folder; the "
                                       "workstation applies it at every start")
        self.install_button.clicked.connect(self.install)
        l5 = QVBoxLayout(p5)
        l5.addWidget(self.plan_label)
        l5.addWidget(self.report_view, 1)
        row = QHBoxLayout()
        row.addWidget(self.install_button)
        row.addStretch(1)
        row.addWidget(save_html)
        row.addWidget(save_pdf)
        l5.addLayout(row)
        for p in (p1, p2, p3, p4, p5):
            self.stack.addWidget(p)

        self.back = QPushButton("< Back")
        self.next = QPushButton("Next >")
        self.one_button = QPushButton("Calibrate (one button)")
        self.back.clicked.connect(lambda: self.go(self.stack.currentIndex() - 1))
        self.next.clicked.connect(lambda: self.go(self.stack.currentIndex() + 1))
        self.one_button.clicked.connect(self.solve)
        nav = QHBoxLayout()
        nav.addWidget(self.one_button)
        nav.addStretch(1)
        nav.addWidget(self.back)
        nav.addWidget(self.next)
        lay = QVBoxLayout(self)
        lay.addWidget(self.steps)
        lay.addWidget(self.stack, 1)
        lay.addLayout(nav)
        self.go(0)
        if session_root:
            self.open_session(session_root)

    # navigation ---------------------------------------------------------------
    def go(self, index: int) -> None:
        index = max(0, min(index, self.stack.count() - 1))
        self.stack.setCurrentIndex(index)
        self.steps.setText("   ".join(f"<b>{p}</b>" if i == index else p for i, p in enumerate(self.PAGES)))
        self.back.setEnabled(index > 0)
        self.next.setEnabled(index < self.stack.count() - 1 and self.session_root is not None)
        self.one_button.setEnabled(self.session_root is not None)

    def _choose(self) -> None:
        root = QFileDialog.getExistingDirectory(self, "Open a calibration session")
        if root:
            self.open_session(root)

    def open_session(self, root: str) -> bool:
        from oaworkstation.recording.session import Session, SessionError

        try:
            s = Session(root)
        except SessionError as exc:
            self.session_label.setText(f"<span style='color:#e06050'>{exc}</span>")
            return False
        self.session_root = str(root)
        sensors = ", ".join(sorted(s.sensors)) or "none"
        self.session_label.setText(f"{root}<br>sensors: {sensors}<br>source: {s.manifest.get('source')}")
        try:
            from oaworkstation.workflows.calibrate_session import SessionCalibrationOptions, suggest_station_pairs

            options = SessionCalibrationOptions.from_settings(self.settings)
            self.pairs, source = suggest_station_pairs(root, options)
            self.station_info.setText(f"{len(self.pairs)} pairs (stillness from {source})")
        except Exception as exc:
            self.pairs = []
            self.station_info.setText(f"no station pairs: {exc}")
        self.station_list.clear()
        for p in self.pairs:
            item = QListWidgetItem(f"station {p.station}: stereo frame {p.stereo_frame}  sonar ping {p.sonar_ping}"
                                   f"  dt {getattr(p, 'dt_s', 0.0) * 1000:.0f} ms")
            item.setData(Qt.UserRole, (p.stereo_frame, p.sonar_ping))
            self.station_list.addItem(item)
        self._update_marks_info()
        self.go(1)
        return True

    def _update_marks_info(self) -> None:
        from oaworkstation.measures.marks import MarkSet

        if self.session_root is None:
            return
        try:
            ms = MarkSet.load_or_empty(Path(self.session_root) / "marks.json")
            n_s, n_l = len(ms.select(sensor="sonar")), len(ms.select(sensor="left"))
            self.marks_info.setText(f"marks.json: {n_s} sonar marks, {n_l} left-image marks, targets "
                                    f"{ms.targets()}. Without marks the pipeline detects the targets.")
        except Exception as exc:
            self.marks_info.setText(f"marks.json unreadable: {exc}")

    def _show_pair(self, item: QListWidgetItem) -> None:
        win = self.parent()
        if win is None or not hasattr(win, "open_playback"):
            return
        stereo_frame, sonar_ping = item.data(Qt.UserRole)
        win.show_session_frame(self.session_root, stereo_frame)
        self.log.info(f"wizard: showing stereo frame {stereo_frame}, ping {sonar_ping}")

    def _save_marks(self) -> None:
        win = self.parent()
        if win is None or self.session_root is None:
            return
        ms = win.marks.markset
        ms.save(Path(self.session_root) / "marks.json")
        self.log.info(f"wizard: {len(ms)} marks saved to {self.session_root}/marks.json")
        self._update_marks_info()

    # solve ---------------------------------------------------------------------
    def solve(self) -> None:
        if self.session_root is None or self._thread is not None:
            return
        self.go(3)
        self.solve_button.setEnabled(False)
        self.one_button.setEnabled(False)
        self.solve_status.setText("solving ...")
        self._thread = QThread()
        self._worker = SolveWorker(self.session_root, self.settings, self._tmp)
        self._worker.moveToThread(self._thread)
        self._thread.started.connect(self._worker.start)
        self._worker.done.connect(self._solved)
        self._worker.planned.connect(self._planned)
        self._worker.failed.connect(self._failed)
        self._thread.start()

    def _end_thread(self) -> None:
        if self._thread is not None:
            self._thread.quit()
            self._thread.wait(10000)
            self._thread = None
            self._worker = None
        self.solve_button.setEnabled(True)
        self.one_button.setEnabled(True)

    def _failed(self, message: str) -> None:
        self._end_thread()
        self.solve_status.setText(f"<span style='color:#e06050'>calibration failed: {message}</span>")
        self.log.error(f"calibration failed: {message.splitlines()[0]}")

    def _solved(self, result: Any, html: str, pdf: str) -> None:
        self._end_thread()
        self.result, self.html_path, self.pdf_path = result, Path(html), Path(pdf)
        from oaworkstation.calibration.report import summary_lines

        self.solve_status.setText("<br>".join(summary_lines(result)))
        self.report_view.setSearchPaths([str(self.html_path.parent)])
        self.report_view.setHtml(self.html_path.read_text(encoding="utf-8"))
        self.go(4)
        self.log.info(f"calibration solved: sigma0 {result.sigma0:.3f}, {result.n_used} observations")
        try:
            self.calibrated.emit(result.sonar_to_camera_opencv())
        except Exception as exc:
            self.log.warning(f"calibration result not applied to the panes: {exc}")

    def _planned(self, plan: Any, why: str) -> None:
        """Show the next station on the report page and the next three as ghosts in the 3D view."""
        self.plan = plan
        scene = getattr(self.parent(), "scene", None)
        if plan is None or not plan.suggestions:
            self.plan_label.setText(f"No next station suggested: {why or 'no feasible station on the grid'}")
            if scene is not None:
                scene.set_ghost_stations([])
            return
        from oaworkstation.workflows.plan_session import plan_lines

        lines = plan_lines(plan)
        self.plan_label.setText("<b>Next station</b>: " + plan.suggestions[0].text()
                                + "<br>then: " + "<br>".join(line.strip() for line in lines[2:]))
        for line in lines:
            self.log.info(f"plan: {line.strip()}")
        if scene is not None:
            scene.set_ghost_stations([s.camera_to_world.matrix for s in plan.suggestions], plan.fan_footprints_world())

    @property
    def calibration_path(self) -> Path:
        """The solved calibration.json (the same file `oaw calibrate --session` writes)."""
        return Path(self._tmp) / "calibration.json"

    def install(self) -> Path | None:
        """Make the solved calibration the workstation's active one (`oaw calibrate --install`)."""
        from oaworkstation.calibration.calibration_file import install_calibration

        if self.result is None:
            return None
        path = install_calibration(self.calibration_path)
        self.log.info(f"calibration installed as the active one: {path}")
        return path

    def save_report(self, kind: str, path: str | Path) -> Path:
        """Copy the report (html or pdf) to path atomically."""
        src = self.html_path if kind == "html" else self.pdf_path
        if src is None:
            raise RuntimeError("no report yet: solve first")
        path = Path(path)
        tmp = path.with_name(path.name + ".part")
        shutil.copyfile(src, tmp)
        tmp.replace(path)
        return path

    def _save_as(self, kind: str) -> None:
        if self.result is None:
            return
        path, _ = QFileDialog.getSaveFileName(self, f"Save the report ({kind.upper()})",
                                              f"calibration_report.{kind}", f"*.{kind}")
        if path:
            p = self.save_report(kind, path)
            self.log.info(f"report saved to {p}")

    def done(self, r: int) -> None:  # QDialog.done: closing the wizard
        if self._thread is not None:
            self._thread.quit()
            self._thread.wait(30000)
            self._thread = None
        shutil.rmtree(self._tmp, ignore_errors=True)
        super().done(r)
