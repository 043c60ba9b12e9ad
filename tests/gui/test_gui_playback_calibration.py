"""The camera's playback backend: the GUI uses the played-back session's own stereo calibration."""

from __future__ import annotations

import threading

from tests.gui.conftest import close_window, make_window


def test_a_played_back_session_brings_its_calibration(qtbot, qapp, tmp_path):
    from oaworkstation import cli
    from oaworkstation.recording.stereo_session import StereoSessionReader

    session = tmp_path / "session"
    assert cli.main(["simulate", str(session), "--duration", "3", "--sensors", "stereo", "--stereo-rate", "2",
                     "--quiet"]) == 0
    before = {t.ident for t in threading.enumerate()}
    win = make_window(tmp_path, devices=("stereo",), settings_overrides=(
        "sim.enabled=false", "camera.backend=playback", f"camera.playback_session={session}",
        "camera.playback_loop=true", "model.live=false"))
    try:
        qtbot.waitUntil(lambda: win.stereo_pane.calibration is not None, timeout=20000)
        want = StereoSessionReader(session).calibration("VGA")
        got = win.stereo_pane.calibration
        assert got.left == want.left and got.right == want.right
        assert got.translation_m.tolist() == want.translation_m.tolist()
    finally:
        close_window(win, qapp, before)
