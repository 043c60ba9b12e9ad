"""The sonar pane's pilot-assist overlays without live devices: frames from the sonar thread are
drawn at most ASSIST_DRAW_PERIOD_S apart unless the warning, the confirmed tracks or the target
change; the deferred newest frame still reaches the screen; the track table is rewritten only
when its text changes; a fan point selects the nearest confirmed track within max(3 sigma, 0.3 m)."""

from __future__ import annotations

import numpy as np
import pytest

from oaworkstation.live.pilot_assist import AssistFrame, TrackView


def frame(tracks: list[tuple[int, str, float, float, float]], warning: bool = False,
          target: int | None = None, t: float = 0.0) -> AssistFrame:
    views = [TrackView(i, st, x, y, s, np.array([[x, y - 0.05], [x, y]])) for i, st, x, y, s in tracks]
    guidance = None if target is None else {"track_id": target, "range_m": 1.0, "bearing_deg": 0.0,
                                            "closing_m_s": 0.0, "time_to_arrival_s": None,
                                            "in_optical_range": False, "sonar_range_m": 1.0,
                                            "sonar_azimuth_deg": 0.0}
    return AssistFrame(t, np.zeros((0, 2)), views, np.full((4, 2), np.nan), warning,
                       "OBSTACLE" if warning else "", guidance, 1.0)


@pytest.fixture
def pane(qapp, tmp_path):
    from oaworkstation.gui.sonar_pane import SonarPane
    from oaworkstation.live.marks import LiveMarks
    from tests.gui.conftest import make_settings

    p = SonarPane(make_settings(tmp_path), LiveMarks())
    yield p
    p._assist_timer.stop()
    p.deleteLater()


def test_overlays_are_throttled_but_state_changes_are_drawn_at_once(pane, qtbot):
    pane.assist_period_s = 0.5
    emitted = []
    pane.assistUpdated.connect(emitted.append)
    one = [(3, "confirmed", 0.2, 1.5, 0.05)]
    first = frame(one)
    pane._offer_assist(first)
    assert pane.assist is first and pane.assist_draws == 1
    # the same state 20 times within the period: nothing more is drawn now
    for k in range(20):
        pane._offer_assist(frame([(3, "confirmed", 0.2 + 0.001 * k, 1.5, 0.05)]))
    assert pane.assist is first and pane.assist_draws == 1 and len(emitted) == 1
    # a new confirmed track: drawn at once
    two = frame(one + [(4, "confirmed", -0.3, 1.0, 0.05)])
    pane._offer_assist(two)
    assert pane.assist is two and pane.assist_draws == 2
    # the warning: drawn at once
    warn = frame(one + [(4, "confirmed", -0.3, 1.0, 0.05)], warning=True)
    pane._offer_assist(warn)
    assert pane.assist is warn and pane.assist_draws == 3
    # a new guidance target: drawn at once
    tgt = frame(one + [(4, "confirmed", -0.3, 1.0, 0.05)], warning=True, target=4)
    pane._offer_assist(tgt)
    assert pane.assist is tgt and pane.assist_draws == 4
    # a tentative track does not count as a change of the confirmed set
    pane._offer_assist(frame(one + [(4, "confirmed", -0.3, 1.0, 0.05), (9, "tentative", 1, 1, 0.1)],
                             warning=True, target=4))
    assert pane.assist is tgt
    # the newest deferred frame is drawn when the period ends, though no ping follows
    last = frame(one + [(4, "confirmed", -0.31, 1.0, 0.05)], warning=True, target=4)
    pane._offer_assist(last)
    assert pane.assist is tgt
    qtbot.waitUntil(lambda: pane.assist is last, timeout=2000)
    assert pane.assist_draws == 5 and emitted[-1] is last


def test_track_table_is_rewritten_only_when_its_text_changes(pane):
    pane.assist_period_s = 0.0  # every frame drawn: the table alone decides
    pane._offer_assist(frame([(3, "confirmed", 0.2, 1.5, 0.05)]))
    assert pane.table_fills == 1 and pane.track_table.rowCount() == 1
    assert pane.track_table.item(0, 0).text() == "3"
    item = pane.track_table.item(0, 2)
    # a move below the table's 1 cm / 0.1 deg resolution: no rewrite
    pane._offer_assist(frame([(3, "confirmed", 0.2001, 1.5001, 0.05)]))
    assert pane.table_fills == 1
    # a visible change rewrites only the changed cells, in place
    pane._offer_assist(frame([(3, "confirmed", 0.2, 1.6, 0.05)]))
    assert pane.table_fills == 2 and pane.track_table.item(0, 2) is item
    assert pane.track_table.item(0, 2).text() == f"{np.hypot(0.2, 1.6):.2f}"
    pane._offer_assist(frame([(3, "coasting", 0.2, 1.6, 0.05), (5, "confirmed", 1.0, 1.0, 0.1)]))
    assert pane.track_table.rowCount() == 2 and pane.track_table.item(1, 0).text() == "5"
    assert pane.track_table.item(0, 1).text() == "coasting"
    pane._offer_assist(frame([]))
    assert pane.track_table.rowCount() == 0


def test_a_fan_point_selects_the_nearest_confirmed_track_within_its_radius(pane):
    pane.assist_period_s = 0.0
    pane._offer_assist(frame([(3, "confirmed", 0.0, 2.0, 0.05), (4, "coasting", 1.0, 2.0, 0.2),
                              (8, "tentative", 0.0, 1.0, 0.05)]))
    assert pane.track_near(0.1, 2.1) == 3  # 0.14 m: inside the 0.3 m minimum
    assert pane.track_near(0.0, 2.35) is None  # 0.35 m > max(3 x 0.05, 0.3)
    assert pane.track_near(1.0, 2.55) == 4  # 0.55 m < 3 x 0.2
    assert pane.track_near(1.0, 2.65) is None
    assert pane.track_near(0.0, 1.0) is None  # tentative tracks are not selectable
    assert pane.track_near(0.35, 2.0) is None  # between the two, beyond both radii (0.35, 0.65 m)
