"""Window-level behaviour without live devices: layout persistence, the 3D viewer's render
thread, the calibration wizard on a simulated session, the `oaw` entry point's errors."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from PyQt5.QtCore import QEvent, QPoint, QPointF, QSettings, Qt
from PyQt5.QtGui import QMouseEvent
from PyQt5.QtWidgets import QApplication


def wait_until(qtbot, predicate, timeout_s: float, what: str) -> None:
    try:
        qtbot.waitUntil(predicate, timeout=int(timeout_s * 1000))
    except AssertionError:
        raise AssertionError(f"timed out after {timeout_s:.1f} s waiting for {what}") from None


def _window(tmp_path, render3d=False):
    from oaworkstation.gui.main_window import MainWindow
    from oaworkstation.settings import Settings

    settings = Settings.load(None, [f"recording.directory={tmp_path}/sessions"])
    qs = QSettings(str(tmp_path / "layout.ini"), QSettings.IniFormat)
    return MainWindow(settings, pool=None, devices={}, qsettings=qs, render3d=render3d)


def test_layout_persists_between_runs(qtbot, tmp_path):
    win = _window(tmp_path)
    win.show()
    win.resize(1500, 950)
    win.docks["log"].hide()
    win.settings.set("display.sonar_colormap", "viridis")
    win.docks["sonar"].setFloating(True)
    assert "stereo" not in win.docks  # the stereo pair is the central pane
    qtbot.wait(50)
    size = (win.width(), win.height())
    win.close()
    again = _window(tmp_path)
    again.show()
    qtbot.wait(50)
    try:
        assert again.settings["display.sonar_colormap"] == "viridis"  # display settings persist too
        assert not again.docks["log"].isVisible()
        assert again.docks["sonar"].isFloating()
        assert again.docks["params"].isVisible()
        assert (again.width(), again.height()) == size
    finally:
        again.close()


def test_parameter_table_without_devices_applies_local_settings(qtbot, tmp_path):
    win = _window(tmp_path)
    qtbot.addWidget(win)
    t = win.param_table
    assert t.edit("display.sonar_gain", "2.5")
    t.send()
    assert win.settings["display.sonar_gain"] == 2.5
    assert win.params.rows["display.sonar_gain"].status == "confirmed"
    assert not t.edit("display.sonar_colormap", "rainbowz")
    assert "not one of" in t.message.text()
    # a device setting with no device connected is stored for the next connection
    assert t.edit("sonar.range_m", "4")
    t.send()
    assert win.settings["sonar.range_m"] == 4.0
    win.shutdown()


def test_3d_viewer_renders_in_its_thread_and_orbits(qtbot, tmp_path):
    """One open3d renderer per process: this is the only test that creates one."""
    from oaworkstation.geometry.outlines import fan_footprint_sonar
    from oaworkstation.sim.scenario import PoolScenario

    win = _window(tmp_path, render3d=True)
    qtbot.addWidget(win)
    win.show()
    sc = PoolScenario.from_preset("pool-calibration")
    _, cyl = sc.world.cylinder_array()
    win.scene.set_static(targets=cyl)
    win.scene.set_pose(sc.camera_to_world(3.0).matrix, sc.sonar_to_world(3.0).apply(fan_footprint_sonar(2.0, 130)))
    viewer = win.viewer
    if viewer.worker is None:
        pytest.fail(f"rendering unavailable: {viewer.message}")
    wait_until(qtbot, lambda: viewer.image is not None or viewer.worker is None, 30.0, "a rendered image")
    assert viewer.worker is not None, viewer.message
    first = viewer._buf.copy()
    assert first.std() > 1.0  # not a blank frame
    assert threading.current_thread() is threading.main_thread()
    shown = viewer._shown_id
    # drag to orbit: a new frame is rendered on demand, and it differs
    c = viewer.rect().center()
    qtbot.mousePress(viewer, Qt.LeftButton, pos=c)
    # QTest's mouseMove carries no pressed button: send the drag event itself
    QApplication.sendEvent(viewer, QMouseEvent(QEvent.MouseMove, QPointF(c + QPoint(60, 10)), Qt.NoButton,
                                               Qt.LeftButton, Qt.NoModifier))
    qtbot.mouseRelease(viewer, Qt.LeftButton, pos=c + QPoint(60, 10))
    wait_until(qtbot, lambda: viewer._shown_id > shown, 30.0, "the orbited frame")
    assert np.abs(viewer._buf.astype(int) - first.astype(int)).mean() > 0.5
    # nothing changed: no new render is requested
    n = viewer._request_id
    viewer.request_render()
    assert viewer._request_id == n
    hung = win.shutdown()
    assert not hung
    assert win.render_worker.renderer is None  # scene cleared and renderer released in its thread


def assert_same_json(a, b, rel: float = 1e-6, where: str = "") -> None:
    """The same keys, lists, strings and flags; numbers equal to floating-point summation order (the
    solver's sums run in a different order between runs: 1e-9 relative seen on w-tests)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), f"{where}: keys {sorted(a)} != {sorted(b)}"
        for k in a:
            assert_same_json(a[k], b[k], rel, f"{where}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), f"{where}: lengths differ"
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same_json(x, y, rel, f"{where}[{i}]")
    elif isinstance(a, float) and isinstance(b, (int, float)) and not isinstance(b, bool):
        assert b == pytest.approx(a, rel=rel, abs=1e-12), f"{where}: {a} != {b}"
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


def test_wizard_solves_a_simulated_calibration_session(qtbot, tmp_path):
    from oaworkstation.cli import main

    session = tmp_path / "calsession"
    assert main(["simulate", str(session), "--duration", "30", "--stereo-rate", "2", "--sonar-rate", "3"]) == 0
    win = _window(tmp_path)
    qtbot.addWidget(win)
    wiz = win.open_wizard(str(session))
    assert wiz.session_root == str(session)
    assert len(wiz.pairs) >= 3, wiz.station_info.text()
    # a suggested pair shows in the panes (playback positioned at that stereo frame)
    wiz._show_pair(wiz.station_list.item(1))
    want = wiz.pairs[1].stereo_frame
    wait_until(qtbot, lambda: win.stereo_pane.frame is not None and win.stereo_pane.frame.index == want, 10.0,
               "the station's stereo frame in the pane")
    assert win.sonar_pane.ping is not None
    wiz.solve()
    wait_until(qtbot, lambda: wiz.result is not None or "failed" in wiz.solve_status.text(), 90.0, "the solution")
    assert wiz.result is not None, wiz.solve_status.text()
    assert wiz.stack.currentIndex() == 4 and "sigma" in wiz.report_view.toPlainText().lower()
    html = wiz.save_report("html", tmp_path / "r.html")
    pdf = wiz.save_report("pdf", tmp_path / "r.pdf")
    assert html.read_text().lstrip().lower().startswith("<!doctype html") and pdf.read_bytes()[:4] == b"%PDF"
    assert win.stereo_pane.sonar_to_camera is not None  # elevation arcs now drawn
    # the wizard's calibration.json is the one `oaw calibrate --session` writes for the same settings
    cli_out = tmp_path / "cli"
    assert main(["calibrate", "--session", str(session), "--out", str(cli_out)]) == 0
    assert_same_json(json.loads((cli_out / "calibration.json").read_text()), json.loads(wiz.calibration_path.read_text()))
    wiz.done(0)
    win.shutdown()


def test_wizard_reports_a_bad_session(qtbot, tmp_path):
    win = _window(tmp_path)
    qtbot.addWidget(win)
    wiz = win.open_wizard()
    assert not wiz.open_session(str(tmp_path / "nothing-here"))
    assert "not a session" in wiz.session_label.text()
    wiz.done(0)
    win.shutdown()


def test_oaw_bad_config_exits_2(tmp_path):
    from oaworkstation.gui.app import run

    args = argparse.Namespace(config=str(tmp_path / "missing.toml"), set=[], screenshot=None, quit_after=None)
    assert run(args) == 2
    bad = tmp_path / "bad.toml"
    bad.write_text("[sonar]\nrange_m = 'far'\n")
    args.config = str(bad)
    assert run(args) == 2
    args.config, args.set = None, ["sonar.range_m=-1"]
    assert run(args) == 2


def test_screenshot_is_written_atomically(qtbot, tmp_path):
    from oaworkstation.gui.app import save_screenshot

    win = _window(tmp_path)
    qtbot.addWidget(win)
    win.resize(800, 600)
    win.show()
    out = save_screenshot(win, tmp_path / "shots" / "w.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list((tmp_path / "shots").glob("*.part"))
    win.shutdown()


def test_opto_acoustic_calibration_draws_sonar_marks_as_elevation_arcs(qtbot, tmp_path):
    import json

    from oaworkstation.measures.marks import Mark
    from oaworkstation.sensors.zed.calibration import calibration_from_rig
    from oaworkstation.sim.rig import Rig

    rig = Rig()
    t = rig.sonar_to_camera
    omega, phi, kappa = t.opk(degrees=True)
    cal = {"parameters": {"tx_m": {"value": t.translation[0]}, "ty_m": {"value": t.translation[1]},
                          "tz_m": {"value": t.translation[2]}, "omega_deg": {"value": omega},
                          "phi_deg": {"value": phi}, "kappa_deg": {"value": kappa}, "scale": {"value": 1.0}},
           "convention": "camera frame OpenCV (x right, y down, z forward), left ZED2 camera"}
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(cal))
    win = _window(tmp_path)
    qtbot.addWidget(win)
    win.stereo_pane.set_calibration(calibration_from_rig(rig, "VGA"))
    assert win.load_opto_acoustic(str(path))
    win.marks.add(Mark(target=1, frame=0, sensor="sonar", position=(1.5, 10.0)))
    arcs = win.stereo_pane.arcs()
    assert len(arcs) == 1 and len(win.stereo_pane.arc_items) == 1
    assert np.all((arcs[0][:, 0] > -50) & (arcs[0][:, 0] < 720))  # the arc crosses the left image
    bad = tmp_path / "bad.json"
    bad.write_text('{"parameters": {"tx_m": {}}}')
    assert not win.load_opto_acoustic(str(bad))
    assert "bad.json" in win.log.lines[-1][2]
    win.shutdown()


def test_real_hardware_config_without_hardware_shows_why(qtbot, tmp_path):
    """`oaw --config FILE` with sim off: every device says why it is not there; nothing crashes."""
    import socket

    from oaworkstation.gui.main_window import MainWindow
    from oaworkstation.live.devices import build_devices, free_port
    from oaworkstation.settings import Settings

    cfg = tmp_path / "hardware.toml"
    cfg.write_text(f"""
[sim]
enabled = false
[sonar]
host = "127.0.0.1"
port = {free_port()}
[camera]
backend = "playback"
playback_session = "{tmp_path / 'no-such-session'}"
[vehicle]
connection = "udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"
""")
    settings = Settings.load(cfg, [f"recording.directory={tmp_path}/s"])
    pool, factories = build_devices(settings)
    assert pool is None and set(factories) == {"sonar", "stereo", "vehicle"}
    win = MainWindow(settings, pool=None, devices=factories,
                     qsettings=QSettings(str(tmp_path / "l.ini"), QSettings.IniFormat), render3d=False)
    qtbot.addWidget(win)
    win.show()
    wait_until(qtbot, lambda: win.health.devices["stereo"].state in ("error", "not available"), 10.0,
               "the camera's error")
    message = win.health.devices["stereo"].message
    assert "no-such-session" in message, message  # the operator is told which session is missing
    assert "stereo" in win.stereo_pane.status_label.text()
    qtbot.wait(1500)
    # no sonar on that port and no vehicle talking: the links stay down, the panes wait
    assert win.health.devices["sonar"].state != "live" and win.sonar_pane.draws == 0
    assert win.health.devices["vehicle"].state != "live" and not win.telemetry.state
    hung = win.shutdown()
    assert not hung


def test_low_disk_warning_and_display_rate(qtbot, tmp_path):
    win = _window(tmp_path)
    qtbot.addWidget(win)
    win.settings.set("recording.low_disk_mb", 1e7)  # more than any disk here
    win._slow_tick()
    st = win.recording.status
    assert st.low_disk and "LOW DISK" in win.session_bar.disk.text()
    win.settings.set("recording.low_disk_mb", 0.0)
    win._slow_tick()
    assert not win.recording.status.low_disk and "LOW DISK" not in win.session_bar.disk.text()
    win.shutdown()


def test_oaw_screenshot_quit_after_exits_cleanly(tmp_path):
    """`oaw --screenshot FILE --quit-after S` on the simulated pool: exit 0, a PNG, every thread
    and child process stopped (no "QThread: Destroyed while thread is still running")."""
    import os
    import socket

    from oaworkstation.live.devices import free_port

    shot = tmp_path / "shot.png"
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen", XDG_CONFIG_HOME=str(tmp_path / "cfg"))
    cmd = [sys.executable, "-m", "oaworkstation", "--screenshot", str(shot), "--quit-after", "6",
           "--set", f"sonar.port={free_port()}", "--set", f"sonar.status_port={free_port(socket.SOCK_DGRAM)}",
           "--set", f"vehicle.connection=udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}",
           "--set", f"recording.directory={tmp_path / 's'}"]
    # quit 6 s in, while the children below the UI (3D renderer, coarse model) may still be
    # starting: they wait for a core the simulated twins fill, and the window must not wait for
    # them (it did: 60-110 s from the quit to the exit, killed by CI's 180 s timeout once)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline()  # printed when the quit timer fires, just before the window closes
        quit_at = time.monotonic()
        _, err = proc.communicate(timeout=60)
        exit_s = time.monotonic() - quit_at
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err[-2000:]
    assert line.startswith("screenshot saved"), line
    assert exit_s < 20.0, exit_s
    assert shot.read_bytes()[:4] == b"\x89PNG"
    assert "Destroyed while thread" not in err and "Traceback" not in err, err[-2000:]


def test_3d_view_says_why_when_rendering_is_unavailable(qtbot, tmp_path):
    from PyQt5.QtCore import QThread

    from oaworkstation.gui.viewer3d import RenderWorker, Viewer3DWidget
    from oaworkstation.live.models import SceneModel

    worker = RenderWorker(python=str(tmp_path / "no-python-here"))
    view = Viewer3DWidget(SceneModel(), worker)
    qtbot.addWidget(view)
    thread = QThread()
    worker.moveToThread(thread)
    thread.started.connect(worker.start)
    thread.start()
    try:
        wait_until(qtbot, lambda: view.worker is None, 10.0, "the unavailable message")
        assert view.message.startswith("3D view not available:") and "no-python-here" in view.message
        view.request_render()  # no crash, nothing to render with
    finally:
        thread.quit()
        thread.wait(5000)


def test_simulated_sonar_process_follows_a_custom_trajectory_length(tmp_path):
    """A non-default sim.duration_s used to fall back to an in-process sonar server (its numpy
    rendering then competes with the UI thread for the interpreter lock); the sonar process now
    gets the same looped trajectory as the camera and the vehicle."""
    import json

    from oaworkstation.live.devices import SimulatedPool
    from oaworkstation.settings import Settings

    settings = Settings.load(None, [f"recording.directory={tmp_path}/sessions", "sim.duration_s=42.0"])
    pool = SimulatedPool(settings, free_ports=True, processes=True)
    try:
        pool.prestart()
        host, port, _status = pool.start_sonar()
        assert pool.sonar_process is not None and pool.sonar_server is None and port > 0
        serving = [json.loads(x)["serving"] for x in pool.process_log if x.startswith('{"serving"')]
        assert serving and serving[0]["duration_s"] == 42.0, pool.process_log
    finally:
        pool.stop()


def test_wizard_and_cli_agree_with_non_default_settings(qtbot, tmp_path):
    """A non-default sync tolerance and stations_only off reach both the wizard and the CLI."""
    from oaworkstation.cli import main

    session = tmp_path / "short"
    assert main(["simulate", str(session), "--duration", "12", "--stereo-rate", "2", "--sonar-rate", "3"]) == 0
    import shutil

    pristine = tmp_path / "pristine"  # before anyone saves marks.json (which then fixes the pairs)
    shutil.copytree(session, pristine)
    win = _window(tmp_path)
    qtbot.addWidget(win)
    win.settings.set("calibration.sync_tolerance_s", 0.1)
    win.settings.set("calibration.stations_only", False)
    wiz = win.open_wizard(str(session))
    wiz.solve()
    wait_until(qtbot, lambda: wiz.result is not None or "failed" in wiz.solve_status.text(), 240.0, "the solution")
    assert wiz.result is not None, wiz.solve_status.text()
    wizard_json = json.loads(wiz.calibration_path.read_text())
    cli_out = tmp_path / "cli"
    assert main(["--set", "calibration.sync_tolerance_s=0.1", "--set", "calibration.stations_only=false",
                 "calibrate", "--session", str(session), "--out", str(cli_out)]) == 0
    assert_same_json(json.loads((cli_out / "calibration.json").read_text()), wizard_json)  # no time stamps in it
    default_out = tmp_path / "default"
    rc = main(["calibrate", "--session", str(pristine), "--out", str(default_out)])
    # the settings matter: with the defaults (still stations only, 50 ms) this short session has too few
    # observations, or at least other ones
    assert rc == 2 or json.loads((default_out / "calibration.json").read_text())["dof"] != wizard_json["dof"]
    wiz.done(0)
    win.shutdown()
