"""The telemetry HUD repaints at most every HUD_REPAINT_PERIOD_S however often telemetry comes,
and the newest state is still painted after the last message."""

from __future__ import annotations

import time


def test_a_telemetry_burst_repaints_at_ten_hertz_and_ends_on_the_newest_state(qapp):
    from oaworkstation.gui.hud import HUD_REPAINT_PERIOD_S, TelemetryHud
    from oaworkstation.live.models import HealthModel, TelemetryModel

    telemetry, health = TelemetryModel(), HealthModel()
    hud = TelemetryHud(telemetry, health)
    hud.resize(420, 260)
    hud.show()
    qapp.processEvents()
    start_paints = hud.paints
    t0 = time.monotonic()
    sent = 0
    while time.monotonic() - t0 < 1.0:  # 200 messages a second, as MAVLink streams can come
        telemetry.update({"depth_m": 1.0 + sent * 0.001, "heading_deg": float(sent % 360)})
        sent += 1
        qapp.processEvents()
        time.sleep(0.005)
    elapsed = time.monotonic() - t0
    during = hud.paints - start_paints
    deadline = time.monotonic() + 3 * HUD_REPAINT_PERIOD_S
    while hud._dirty and time.monotonic() < deadline:  # the last message's state is still drawn
        qapp.processEvents()
        time.sleep(0.005)
    assert sent > 100
    assert 3 <= during <= elapsed / HUD_REPAINT_PERIOD_S + 2, (sent, during)
    assert not hud._dirty, "the newest telemetry was never painted"
    hud.close()
