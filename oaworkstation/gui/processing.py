"""Processing worker: automatic stereo target candidates, off the UI and capture threads.

Detecting cylinder tops in both images and matching them takes 150-300 ms on this
CPU, too slow for every frame, and much of it holds the interpreter lock: the
detection runs in a child process (marks_logic.detection_process_main), and
this QThread worker only ships it the newest frame at most every ``interval_s``
(the capture thread drops frames into a LatestSlot) and hands the candidates
to the UI by signal, for the operator to confirm.
"""

from __future__ import annotations

from typing import Any

from PyQt5.QtCore import QObject, QTimer, pyqtSignal, pyqtSlot

from oaworkstation.live.child_process import end_child_process
from oaworkstation.live.models import LatestSlot


def stereo_candidates(frame: Any, calibration: Any) -> list[tuple[Any, Any, Any]]:
    """In this process (the click path); see marks_logic.stereo_candidates."""
    from oaworkstation.live.marks import stereo_candidates as detect

    return detect(frame, calibration)


class CandidateWorker(QObject):
    candidates = pyqtSignal(object)  # list of (left Mark, right Mark, xyz)
    logMessage = pyqtSignal(str, str)

    def __init__(self, interval_s: float = 2.0) -> None:
        super().__init__()
        self.latest = LatestSlot()
        self.calibration = None
        self.interval_s = interval_s
        self.runs = 0
        self._timer: QTimer | None = None
        self._proc = None
        self._conn = None

    def sink(self, frame: Any) -> None:
        """Called for every frame in the capture thread: only keeps the newest."""
        self.latest.put(frame)

    @pyqtSlot()
    def start(self) -> None:
        import subprocess
        import sys

        from oaworkstation.live.child_process import PipeConnection

        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", "from oaworkstation.live.marks import detection_process_main as m; m()"],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
            self._conn = PipeConnection(self._proc.stdout, self._proc.stdin)
            self._conn.recv()
        except Exception as exc:
            self.logMessage.emit("WARNING", f"stereo candidates not available: {exc}")
            self._stop_process()
            return
        self._timer = QTimer()
        self._timer.setInterval(int(self.interval_s * 1000))
        self._timer.timeout.connect(self.run_once)
        self._timer.start()

    @pyqtSlot()
    def run_once(self) -> None:
        frame = self.latest.take()
        if frame is None or self.calibration is None:
            return
        try:
            self._conn.send(("frame", frame, self.calibration))
            kind, found = self._conn.recv()
        except Exception as exc:
            self.logMessage.emit("WARNING", f"stereo candidates stopped: {exc}")
            self.stop()
            return
        if kind != "candidates":
            self.logMessage.emit("WARNING", f"stereo candidates failed: {found}")
            return
        self.runs += 1
        self.candidates.emit(found)

    def _stop_process(self) -> None:
        conn, proc = self._conn, self._proc
        self._conn = self._proc = None
        end_child_process(conn, proc)

    @pyqtSlot()
    def stop(self) -> None:
        if self._timer is not None:
            self._timer.stop()
            self._timer = None
        self._stop_process()
