"""`oaw` without a sub-command: start the workstation.

With no hardware configured it starts on the simulated pool: the simulated
sonar server on loopback, the simulated stereo camera and the simulated
ArduSub, so every pane is live at once. ``--config FILE`` names real hardware
(``sim.enabled = false`` plus the sonar address, camera backend and MAVLink
connection string). ``--screenshot FILE --quit-after SECONDS`` saves the main
window after that time and exits 0.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from oaworkstation.live.devices import build_devices


def _qt_app():
    from PyQt5.QtCore import Qt
    from PyQt5.QtWidgets import QApplication

    app = QApplication.instance()
    if app is None:
        QApplication.setAttribute(Qt.AA_EnableHighDpiScaling, True)
        app = QApplication(sys.argv[:1])
        app.setApplicationName("oaworkstation")
        app.setOrganizationName("oaworkstation")
    return app


def apply_dark_palette(app) -> None:
    from PyQt5.QtGui import QColor, QPalette

    app.setStyle("Fusion")
    p = QPalette()
    base, window, text = QColor(30, 34, 42), QColor(40, 44, 52), QColor(220, 222, 228)
    p.setColor(QPalette.Window, window)
    p.setColor(QPalette.WindowText, text)
    p.setColor(QPalette.Base, base)
    p.setColor(QPalette.AlternateBase, QColor(36, 40, 48))
    p.setColor(QPalette.Text, text)
    p.setColor(QPalette.Button, window)
    p.setColor(QPalette.ButtonText, text)
    p.setColor(QPalette.Highlight, QColor(60, 110, 180))
    p.setColor(QPalette.HighlightedText, QColor(255, 255, 255))
    p.setColor(QPalette.ToolTipBase, base)
    p.setColor(QPalette.ToolTipText, text)
    app.setPalette(p)


def save_screenshot(widget, path: str | Path) -> Path:
    """QWidget.grab() of the window, written atomically (.part then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    pix = widget.grab()
    fmt = (path.suffix.lstrip(".") or "png").upper()
    if not pix.save(str(tmp), fmt):
        tmp.unlink(missing_ok=True)
        raise OSError(f"{path}: cannot write the screenshot")
    tmp.replace(path)
    return path


def run(args: argparse.Namespace) -> int:
    """Start the GUI; returns the exit status."""
    import time

    started_at = time.monotonic()
    from oaworkstation.settings import Settings, SettingsError

    config = getattr(args, "config", None)
    overrides = list(getattr(args, "set", None) or [])
    if config and not Path(config).is_file():
        print(f"oaw: error: --config {config}: no such file", file=sys.stderr)
        return 2
    from oaworkstation.settings import default_settings_path

    if not config and default_settings_path().is_file():
        config = str(default_settings_path())  # what File > Save settings wrote last time
    try:
        settings = Settings.load(config, overrides)
    except SettingsError as exc:
        print(f"oaw: error: {exc}", file=sys.stderr)
        return 2
    quit_after = getattr(args, "quit_after", None)
    screenshot = getattr(args, "screenshot", None)
    if quit_after is not None and quit_after < 0:
        print("oaw: error: --quit-after must be >= 0", file=sys.stderr)
        return 2

    from PyQt5.QtCore import QTimer

    # Device and simulator threads share the interpreter lock with the UI thread: a short
    # switch interval lets the UI thread in sooner (fewer event-loop stalls).
    sys.setswitchinterval(0.001)
    app = _qt_app()
    apply_dark_palette(app)
    from oaworkstation.gui.main_window import MainWindow

    pool, factories = build_devices(settings)
    win = MainWindow(settings, pool=pool, devices=factories, render3d=settings["display.render_3d"],
                     started_at=started_at)
    win.show()
    status = {"code": 0}

    def finish() -> None:
        if screenshot:
            try:
                p = save_screenshot(win, screenshot)
                print(f"screenshot saved to {p}")
            except OSError as exc:
                print(f"oaw: error: {exc}", file=sys.stderr)
                status["code"] = 1
        win.close()
        app.quit()

    if quit_after is not None:
        QTimer.singleShot(int(quit_after * 1000), finish)
    elif screenshot:
        QTimer.singleShot(5000, finish)
    # Ctrl+C in the terminal closes the window cleanly (the timer lets Python see the signal)
    signal.signal(signal.SIGINT, lambda *_: win.close())
    tick = QTimer()
    tick.timeout.connect(lambda: None)
    tick.start(250)
    app.exec_()
    win.shutdown()
    return status["code"]
