"""Live SLAM in the workstation on the simulated pool: the HUD shows its state, the 3D scene its
estimated trajectory, which after 20 s lies within 2 cm of the true one; "Reset map" restarts it."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from tests.gui.conftest import close_window, make_window


def wait_until(qtbot, predicate, timeout_s: float, what: str) -> None:
    try:
        qtbot.waitUntil(predicate, timeout=int(timeout_s * 1000))
    except AssertionError:
        raise AssertionError(f"timed out after {timeout_s:.1f} s waiting for {what}") from None


@pytest.fixture(scope="module")
def slam_window(qapp, tmp_path_factory):
    before = {t.ident for t in threading.enumerate()}
    # the plate survey (the plate in view throughout). The live twins replay the scenario in a loop
    # on the wall clock (live_time = wall time mod its duration): a wrap teleports the camera back to
    # the start. Choose the duration whose loop began about 5 s ago, so the minute this test needs is
    # one continuous survey. (Minimising (now + 5) mod d, as this once did, put the wrap up to 5 s in
    # the future about half the time: SLAM mapped the loop's end, was teleported, and stayed LOST.)
    now = time.time()
    duration = min(range(600, 701), key=lambda d: abs(now % d - 5.0))  # slow: SLAM keeps up under load
    assert now % duration < 300.0, (duration, now % duration)  # the next wrap is >= 300 s away
    win = make_window(tmp_path_factory.mktemp("slam"), devices=("stereo",),
                      settings_overrides=("slam.live=true", "model.live=false", "tracking.live=false",
                                          "sim.preset=plate-survey", f"sim.duration_s={duration}"))
    yield win
    close_window(win, qapp, before)


def test_live_slam_follows_the_true_trajectory(slam_window, qtbot):
    win = slam_window
    wait_until(qtbot, lambda: win.live_slam is not None and win.live_slam.latest()[1] is not None
               and win.live_slam.latest()[1].datum.startswith("coded plate"), 90.0, "SLAM on the plate's datum")
    started = time.monotonic()
    wait_until(qtbot, lambda: time.monotonic() - started > 20.0, 25.0, "20 s of SLAM")
    latest, with_kf = win.live_slam.latest()
    assert win.live_slam.last_error is None
    assert latest.state in ("TRACKING", "RELOCALISED") and win.hud.slam_state == latest.state
    assert "SLAM" in win.hud.slam_text and "kf" in win.hud.slam_text
    sc = win.pool.scenario
    # the twins share the simulation clock through the wall clock (live_time)
    recent = with_kf.keyframe_times >= with_kf.keyframe_times[-1] - 10.0
    truth = np.array([sc.camera_to_world(sc.live_time(float(t))).matrix[:3, 3]
                      for t in with_kf.keyframe_times[recent]])
    err = np.linalg.norm(with_kf.keyframe_poses[recent, :3, 3] - truth, axis=1)
    assert len(err) >= 3 and float(np.max(err)) < 0.02, err
    snap = win.scene.snapshot()
    assert len(snap["slam_trajectory"]) >= len(with_kf.keyframe_poses) and len(snap["slam_points"]) > 100
    win.reset_slam_map()
    wait_until(qtbot, lambda: (win.live_slam.latest()[0] is not None and win.live_slam.latest()[0].frames < 5
                               and win.live_slam.latest()[0].keyframes <= 2), 30.0, "a new map after Reset map")
