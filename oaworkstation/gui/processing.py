"""Processing worker: automatic stereo target candidates, off the UI and capture threads.

Detecting cylinder tops in both images and matching them takes 150-300 ms on this
CPU, too slow for every frame: the worker takes the newest frame at most every
``interval_s`` (the capture thread only drops it into a LatestSlot) and hands the
candidates to the UI by signal, for the operator to confirm.
"""

from __future__ import annotations

import traceback
from typing import Any

from PyQt5.QtCore import QObject, QTimer, pyqtSignal, pyqtSlot

from oaworkstation.gui.models import LatestSlot


def stereo_candidates(frame: Any, calibration: Any) -> list[tuple[Any, Any, Any]]:
    """(left Mark, right Mark, point in the left camera frame) of each matched cylinder top."""
    from oaworkstation.vision.cylinders import detect_cylinder_tops, match_stereo
    from oaworkstation.vision.marks import Mark

    left = detect_cylinder_tops(frame.left)
    right = detect_cylinder_tops(frame.right)
    out = []
    stamp = getattr(getattr(frame, "stamp", None), "monotonic_ns", None)
    idx = max(int(getattr(frame, "index", 0)), 0)
    for i, c in enumerate(match_stereo(left, right, calibration)):
        score = float(min(1.0, max(0.0, c.left.contrast / 100.0)))
        ml = Mark(target=1000 + i, frame=idx, sensor="left", position=c.left.center, source="detected",
                  refined=c.left.center, score=score, stamp_ns=stamp)
        mr = Mark(target=1000 + i, frame=idx, sensor="right", position=c.right.center, source="detected",
                  refined=c.right.center, score=score, stamp_ns=stamp)
        out.append((ml, mr, c.xyz_camera))
    return out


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

    def sink(self, frame: Any) -> None:
        """Called for every frame in the capture thread: only keeps the newest."""
        self.latest.put(frame)

    @pyqtSlot()
    def start(self) -> None:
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
            found = stereo_candidates(frame, self.calibration)
        except Exception as exc:
            self.logMessage.emit("WARNING", f"stereo candidates failed: {exc}\n{traceback.format_exc(limit=2)}")
            return
        self.runs += 1
        self.candidates.emit(found)

    @pyqtSlot()
    def stop(self) -> None:
        if self._timer is not None:
            self._timer.stop()
            self._timer = None
