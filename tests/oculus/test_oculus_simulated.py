"""`oaw simulate` sonar part: sonar/sonar.oculus from the scenario, stamped by the sensor clock."""

from __future__ import annotations

import numpy as np
import pytest

from oaworkstation.recording.session import Session, SessionWriter
from oaworkstation.sim.clock import SensorClock
from oaworkstation.sim.scenario import PoolScenario
from oaworkstation.timebase import SessionEpoch
from oaworkstation.workflows.simulate_sonar import record_simulated


def test_record_simulated_session(tmp_path):
    scenario = PoolScenario.from_preset("pool-calibration", seed=0, duration_s=2.0)
    epoch = SessionEpoch(10_000_000_000, 1_700_000_000_000_000_000)
    session = SessionWriter(tmp_path / "s", source="simulated", epoch=epoch)
    clock = SensorClock(epoch, latency_s=0.012, jitter_s=0.0, device_clock_offset_s=100.0)
    n = record_simulated(scenario, session, rate_hz=15.0, clock=clock, seed=0, resolution="VGA")
    session.finish()
    assert n == 30
    s = Session(tmp_path / "s")
    info = s.sensors["sonar"]
    assert info["kind"] == "sonar" and info["files"] == {"log": "sonar/sonar.oculus"} and info["rate_hz"] == 15.0
    assert not (tmp_path / "s" / "sonar" / "sonar.oculus.part").exists()
    pings = list(s.sonar_pings())
    assert len(pings) == 30
    for k, rp in enumerate(pings):
        p = rp.ping
        assert p.ping_id == k + 1
        assert (p.master_mode, p.n_beams, p.data_bits, p.range_m) == (1, 512, 8, scenario.sonar_range_m)
        assert p.bearings_deg[0] == pytest.approx(-65, abs=0.01) and p.bearings_deg[-1] == pytest.approx(65, abs=0.01)
        assert s.time_s(rp.stamp.monotonic_ns) == pytest.approx(k / 15.0 + 0.012, abs=1e-6)
        assert p.ping_start_time == pytest.approx(k / 15.0 + 100.0)
    assert np.mean([rp.ping.image.mean() for rp in pings]) > 1.0
