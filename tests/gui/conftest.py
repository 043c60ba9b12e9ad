"""GUI fixtures: the workstation on the simulated pool with free loopback ports.

The live window is shared by the tests of one module (starting the simulated
sonar, camera and vehicle costs seconds on this 2-core machine); its teardown
checks that closing stopped every worker thread and released every socket.
"""

from __future__ import annotations

import gc
import os
import threading
import time

import pytest

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")


def _leftover_threads(before: set[int], timeout_s: float = 5.0) -> list[str]:
    end = time.monotonic() + timeout_s
    while True:
        # Python lists each QThread that ran Python code as a never-ending "Dummy-N": the
        # QThreads themselves are checked by WorkerHost.stop_all (it reports any that hung)
        extra = [t for t in threading.enumerate() if t.ident not in before and t.is_alive()
                 and not isinstance(t, threading._DummyThread)
                 and not t.name.startswith("stereo-eye")]  # the stereo renderer's process-wide pool
        if not extra or time.monotonic() > end:
            return [t.name for t in extra]
        time.sleep(0.05)


def make_settings(tmp_dir, *extra: str):
    from oaworkstation.settings import Settings

    # live SLAM takes a core of its own: off unless a test asks for it (tests/gui/test_gui_slam.py)
    return Settings.load(None, [f"recording.directory={tmp_dir}/sessions", "recording.low_disk_mb=0", "slam.live=false",
                                *extra])


def make_window(tmp_dir, *, render3d: bool = False, devices: tuple = ("sonar", "stereo", "vehicle"),
                settings_overrides: tuple = ()):
    from PyQt5.QtCore import QSettings

    from oaworkstation.gui.main_window import MainWindow
    from oaworkstation.live.devices import build_devices

    started_at = time.monotonic()
    settings = make_settings(tmp_dir, *settings_overrides)
    pool, factories = build_devices(settings, free_ports=True, sonar="sonar" in devices,
                                    stereo="stereo" in devices, vehicle="vehicle" in devices)
    qs = QSettings(str(tmp_dir / "layout.ini"), QSettings.IniFormat)
    win = MainWindow(settings, pool=pool, devices=factories, qsettings=qs, render3d=render3d, started_at=started_at)
    win.resize(1400, 900)
    win.show()
    return win


@pytest.fixture(scope="session", autouse=True)
def stored_textures(tmp_path_factory) -> None:
    """The simulated pool's textures on disk (sim/texture_store.py), as every start of the workstation
    but the very first finds them: the start-up bounds measure the workstation, not a first-ever run
    (cold, the camera's process alone needs ~3.4 s to its first frame here instead of ~1.5 s). One
    run of the camera's process to "ready" stores them, whichever tests ran before."""
    from oaworkstation.live.child_process import PipeConnection
    from oaworkstation.live.devices import _discard_process, camera_process_command, launch_camera_process

    settings = make_settings(tmp_path_factory.mktemp("textures"))
    proc = launch_camera_process(camera_process_command(settings, settings["camera.resolution"],
                                                        settings["camera.fps"]))
    try:
        assert proc.stdout is not None and proc.stdin is not None
        first = PipeConnection(proc.stdout, proc.stdin).recv()
        assert first[0] == "ready", f"the simulated camera's process did not start: {first}"
    finally:
        _discard_process(proc)  # as the pool ends a camera process no adapter took


@pytest.fixture(scope="module")
def live(qapp, tmp_path_factory):
    """The main window live on the simulated pool (sonar, stereo, vehicle), shared by a module."""
    before = {t.ident for t in threading.enumerate()}
    tmp = tmp_path_factory.mktemp("live")
    win = make_window(tmp)
    yield win
    close_window(win, qapp, before)


def close_window(win, qapp, before: set[int]) -> None:
    """Shut a test window down and check that every worker stopped and no thread was left running."""
    hung = win.shutdown()
    win.close()
    win.deleteLater()
    qapp.processEvents()
    gc.collect()
    assert not hung, f"workers did not stop: {hung}"
    left = _leftover_threads(before)
    assert not left, f"threads left running after close: {left}"


# ---------------------------------------------------------------- the 3D renderer process
@pytest.fixture(scope="module")
def renderer():
    """The viewer's renderer process itself (480 x 360), driven over its pipe as RenderWorker does."""
    import subprocess
    import sys

    from oaworkstation.live.child_process import PipeConnection, end_child_process

    proc = subprocess.Popen([sys.executable, "-c", "from oaworkstation.gui.render3d_proc import main; main()",
                             "480", "360"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL)
    conn = PipeConnection(proc.stdout, proc.stdin)
    kind, msg = conn.recv()
    if kind != "ready":
        end_child_process(conn, proc)
        pytest.fail(f"renderer not available: {msg}")
    yield conn
    end_child_process(conn, proc)


def render_scene(conn, snap: dict, cam: dict):
    """One image of a scene snapshot seen by an orbit camera, from the renderer process."""
    conn.send((snap, cam))
    kind, img = conn.recv()
    assert kind == "image", img
    return img


def look_at_pixels(points, cam: dict, width: int, height: int):
    """Pinhole projection with a vertical field of view (independent of open3d's matrices)."""
    import numpy as np

    eye, center, up = (np.asarray(cam[k], float) for k in ("eye", "center", "up"))
    f = center - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    d = points - eye
    x, y, z = d @ r, d @ u, d @ f
    k = (height / 2) / np.tan(np.radians(cam["fov"]) / 2)
    return np.c_[width / 2 + k * x / z, height / 2 - k * y / z]
