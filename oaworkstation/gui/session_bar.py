"""Session bar: record/stop with elapsed time, frames, drops, disk rate and a low-disk
warning; playback of a recorded session with a timeline slider, play/pause, speed."""

from __future__ import annotations

from PyQt5.QtCore import pyqtSignal
from PyQt5.QtWidgets import QFileDialog, QWidget

from oaworkstation.gui.resources import load_form
from oaworkstation.live.models import RecordingModel, RecordingStatus


class SessionBar(QWidget):
    recordToggled = pyqtSignal(bool)
    openSession = pyqtSignal(str)
    playToggled = pyqtSignal(bool)
    speedChanged = pyqtSignal(float)
    seekRequested = pyqtSignal(float)
    liveRequested = pyqtSignal()

    def __init__(self, recording: RecordingModel, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.recording = recording
        load_form(self, "session_bar.ui")  # record_button, status, disk, open/live/play, speed, slider, time_label
        self.record_button.toggled.connect(self._record_toggled)
        self.open_button.clicked.connect(self._choose_session)
        self.live_button.clicked.connect(self.liveRequested.emit)
        self.play_button.toggled.connect(self._play_toggled)
        self.speed.currentTextChanged.connect(lambda t: self.speedChanged.emit(float(t.rstrip("x"))))
        self.slider.sliderMoved.connect(self._seek)
        self.duration_s = 0.0
        recording.subscribe(self.show_status)

    def _record_toggled(self, on: bool) -> None:
        self.record_button.setText("\u25a0 Stop" if on else "\u25cf Record")
        self.recordToggled.emit(on)

    def show_status(self, st: RecordingStatus) -> None:
        if st.recording:
            frames = "  ".join(f"{k} {v}" for k, v in st.frames.items())
            drops = sum(st.drops.values())
            m, s = divmod(int(st.elapsed_s), 60)
            self.status.setText(f"REC {m:02d}:{s:02d}  {frames}  drops {drops}  {st.disk_rate_mb_s:.1f} MB/s  "
                                f"-> {st.root}")
            self.status.setStyleSheet("color: #ff6050" if drops else "color: #ffb0a0")
        else:
            self.status.setText(st.message or (f"last session: {st.root}" if st.root else "not recording"))
            self.status.setStyleSheet("")
        if st.free_mb == st.free_mb:
            self.disk.setText(("LOW DISK: " if st.low_disk else "free ") + f"{st.free_mb / 1000:.1f} GB")
            self.disk.setStyleSheet("color: #ff4040; font-weight: bold" if st.low_disk else "")

    def _choose_session(self) -> None:
        root = QFileDialog.getExistingDirectory(self, "Open a recorded session")
        if root:
            self.openSession.emit(root)

    def playback_opened(self, root: str, duration_s: float) -> None:
        self.duration_s = duration_s
        self.play_button.setEnabled(True)
        self.slider.setEnabled(True)
        self.time_label.setText(f"0.0 / {duration_s:.1f} s")

    def playback_closed(self) -> None:
        self.play_button.setChecked(False)
        self.play_button.setEnabled(False)
        self.slider.setEnabled(False)
        self.time_label.setText("live")

    def _play_toggled(self, on: bool) -> None:
        self.play_button.setText("\u23f8 Pause" if on else "\u25b6 Play")
        self.playToggled.emit(on)

    def playback_position(self, t: float, duration: float) -> None:
        if not self.slider.isSliderDown() and duration > 0:
            self.slider.setValue(int(round(1000 * t / duration)))
        self.time_label.setText(f"{t:.1f} / {duration:.1f} s")

    def playback_finished(self) -> None:
        self.play_button.setChecked(False)

    def _seek(self, value: int) -> None:
        self.seekRequested.emit(value / 1000.0 * self.duration_s)
