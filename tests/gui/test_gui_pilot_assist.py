"""Pilot assist live: every ping of the simulated pool goes through detection and tracking in the
sonar's device thread, and the tracks appear on the fan at the cylinders; the HUD shows the
guidance to the nearest confirmed track; a click on the fan near a track selects it as the target.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
from PyQt5.QtCore import Qt

from oaworkstation.geometry.sonar import sonar_to_polar


@pytest.fixture(scope="module")
def window(qapp, tmp_path_factory):
    from tests.gui.conftest import make_window

    win = make_window(tmp_path_factory.mktemp("assist"), devices=("sonar", "vehicle"))
    yield win
    hung = win.shutdown()
    win.close()
    win.deleteLater()
    qapp.processEvents()
    assert not hung, f"workers did not stop: {hung}"


def cylinders_in_fan(scenario, t: float, range_m: float) -> np.ndarray:
    """(n, 2) fan-plane metres of the cylinders inside the fan and the vertical beam at time t."""
    _, tops = scenario.world.cylinder_array()
    rng, az, el = sonar_to_polar(scenario.sonar_to_world(t).inverse().apply(tops))
    ok = (rng > 0.3) & (rng < range_m - 0.1) & (np.abs(np.degrees(az)) < 60) & (np.abs(np.degrees(el)) < 8)
    return np.c_[rng * np.sin(az), rng * np.cos(az)][ok]


def test_tracks_appear_on_the_fan_at_the_cylinders(window, qtbot):
    pane = window.sonar_pane
    sc = window.pool.scenario
    found = {}

    def on_a_cylinder() -> bool:
        a, ping = pane.assist, pane.ping
        if a is None or ping is None:
            return False
        t = (ping.stamp.wall_ns * 1e-9) % sc.duration
        if not (sc.is_still(t) and sc.is_still(max(t - 1.0, 0.0))):
            return False
        cyl = cylinders_in_fan(sc, t, ping.ping.range_m)
        conf = [tr for tr in a.tracks if tr.status != "tentative"]
        for tr in conf:
            if cyl.size and np.min(np.hypot(*(cyl - [tr.x_m, tr.y_m]).T)) < 0.08:
                found.update(track=tr, assist=a)
                return True
        return False

    try:
        qtbot.waitUntil(on_a_cylinder, timeout=60000)
    except AssertionError:
        a = pane.assist
        raise AssertionError(f"no confirmed track on a cylinder within 60 s: pings drawn {pane.draws}, last frame "
                             f"{[(t.track_id, t.status, round(t.x_m, 2), round(t.y_m, 2)) for t in a.tracks] if a else None}"
                             ) from None
    tr, a = found["track"], found["assist"]
    # processed in the sonar's device thread, not the UI thread
    assert a.extra["thread"] != threading.get_ident()
    # drawn: the track's circle and id on the fan, the detections and the profile
    assert len(pane.track_scatter.data) >= 1
    assert any(lab.isVisible() and lab.toPlainText() == f"#{tr.track_id}" for lab in pane.track_labels)
    assert len(pane.det_scatter.data) >= 1
    assert np.isfinite(pane.profile_curve.getData()[1]).any()
    assert "tracks" in pane.status_label.text()
    # the HUD has the guidance to the nearest confirmed track
    qtbot.waitUntil(lambda: window.hud.guidance is not None, timeout=5000)
    g = window.hud.guidance
    assert g["track_id"] in {t.track_id for t in pane.assist.tracks if t.status != "tentative"}
    assert g["range_m"] > 0
    # the track table lists the confirmed tracks; a click on a row makes it the guidance target
    qtbot.waitUntil(lambda: pane.track_table.rowCount() >= 1, timeout=3000)
    ids = [int(pane.track_table.item(r, 0).text()) for r in range(pane.track_table.rowCount())]
    assert len(set(ids)) == len(ids) >= 1
    # a row other than the current target when there is one (the default is the nearest track)
    others = [r for r, i in enumerate(ids) if i != window.hud.guidance["track_id"]]
    row = others[0] if others else 0
    chosen = ids[row]
    pane._select_track_row(row)
    qtbot.waitUntil(lambda: window.hud.guidance is not None and window.hud.guidance["track_id"] == chosen,
                    timeout=5000)


def _click_fan(qtbot, pane, x_m: float, y_m: float, modifier=None) -> None:
    """A real mouse click on the fan view at fan metres (x, y)."""
    pos = pane.glw.mapFromScene(pane.fan_to_scene(x_m, y_m))
    qtbot.mouseClick(pane.glw.viewport(), Qt.LeftButton, modifier or Qt.NoModifier, pos)


def test_overlays_redraw_at_most_at_their_rate_while_the_fan_follows_every_ping(window, qtbot):
    from oaworkstation.gui.sonar_pane import ASSIST_DRAW_PERIOD_S

    pane = window.sonar_pane
    qtbot.waitUntil(lambda: pane.assist is not None, timeout=30000)
    draws0, assist0 = pane.draws, pane.assist_draws
    keys = []

    def on_drawn(a) -> None:
        keys.append(pane._assist_state(a))

    pane.assistUpdated.connect(on_drawn)
    qtbot.wait(4000)
    pane.assistUpdated.disconnect(on_drawn)
    pings, overlays = pane.draws - draws0, pane.assist_draws - assist0
    changes = sum(1 for a, b in zip(keys, keys[1:]) if a != b)
    assert pings >= 8, f"only {pings} pings drawn in 4 s"
    # overlays at most once a period, plus one per change of state (drawn at once)
    bound = 4.0 / ASSIST_DRAW_PERIOD_S + 2 + changes
    assert overlays <= bound, (pings, overlays, changes)
    assert overlays <= pings
    if pings > bound:  # the sonar outran the overlay rate: some pings' overlays were skipped
        assert overlays < pings


def test_a_click_on_the_fan_selects_a_track_and_shift_click_goes_back_to_the_nearest(window, qtbot):
    pane = window.sonar_pane
    assist = pane.preparer.pilot_assist

    def confirmed():
        return [t for t in (pane.assist.tracks if pane.assist else []) if t.status != "tentative"]

    qtbot.waitUntil(lambda: len(confirmed()) >= 1, timeout=60000)
    target = window.hud.guidance["track_id"] if window.hud.guidance else None
    tracks = confirmed()
    pick = next((t for t in tracks if t.track_id != target), tracks[0])
    n_marks = len(window.marks.marks("sonar"))
    _click_fan(qtbot, pane, pick.x_m + 0.05, pick.y_m)  # near, not on, the track
    assert assist.assist.selected_id == pick.track_id
    assert len(window.marks.marks("sonar")) == n_marks  # a selection, not a mark
    qtbot.waitUntil(lambda: window.hud.guidance is not None and window.hud.guidance["track_id"] == pick.track_id,
                    timeout=5000)
    qtbot.waitUntil(lambda: pane.target_track_id() == pick.track_id, timeout=3000)
    # the HUD says the target is the pilot's choice
    assert window.hud.chosen_track == pick.track_id
    assert window.hud.guidance_text().startswith(f"target #{pick.track_id} (chosen)")
    # the stereo pane follows the target (its arc is drawn once the calibrations are known)
    qtbot.waitUntil(lambda: window.stereo_pane.target is not None and window.stereo_pane.target[0] == pick.track_id,
                    timeout=3000)
    # shift-click: back to the nearest confirmed track
    _click_fan(qtbot, pane, pick.x_m, pick.y_m, Qt.ShiftModifier)
    assert assist.assist.selected_id is None and pane.selected_track_id is None
    assert window.hud.chosen_track is None
    assert len(window.marks.marks("sonar")) == n_marks
    # a click away from every track keeps marking the echo under it
    far = None
    for r in np.linspace(0.4, pane.ping.ping.range_m - 0.1, 25):
        for az in np.radians(np.linspace(-50, 50, 21)):
            x, y = r * np.sin(az), r * np.cos(az)
            if pane.track_near(x, y) is None and all(np.hypot(t.x_m - x, t.y_m - y) > 0.5 for t in pane.assist.tracks):
                far = (x, y)
                break
        if far:
            break
    assert far is not None
    _click_fan(qtbot, pane, *far)
    assert len(window.marks.marks("sonar")) == n_marks + 1
    assert assist.assist.selected_id is None


def test_confirmed_tracks_are_placed_in_the_3d_scene(window, qtbot):
    """The scene's snapshot (what the 3D view renders) has the confirmed tracks in world, where the
    sonar-plane position maps through the pose and the mount: at the cylinders in the fan."""
    sc = window.pool.scenario
    found = {}

    def placed() -> bool:
        snap = window.scene.snapshot()
        if not len(snap["tracks"]):
            return False
        t = sc.live_time()
        if not (sc.is_still(t) and sc.is_still(max(t - 2.0, 0.0))):
            return False
        s2w = sc.sonar_to_world(t)
        _, tops = sc.world.cylinder_array()
        rng, az, el = sonar_to_polar(s2w.inverse().apply(tops))
        ok = (rng > 0.3) & (np.abs(np.degrees(az)) < 60) & (np.abs(np.degrees(el)) < 8)
        if not ok.any():
            return False
        # zero elevation, as the tracker places them
        expected = s2w.apply(np.c_[rng * np.sin(az), rng * np.cos(az), np.zeros(len(rng))][ok])
        d = np.linalg.norm(snap["tracks"][:, None, :] - expected[None], axis=2).min(axis=1)
        if d.min() < 0.12:
            found.update(snap=snap, d=d)
            return True
        return False

    qtbot.waitUntil(placed, timeout=60000)
    snap = found["snap"]
    assert len(snap["track_ids"]) == len(snap["tracks"]) == len(set(snap["track_ids"]))
    assert snap["selected_track"] is None or snap["selected_track"] in snap["track_ids"]
