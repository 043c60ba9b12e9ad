"""The open-water approach written as a session: the sonar log follows the range schedule, and the
ground truth read back from the files is the scenario that was rendered."""

from __future__ import annotations

import numpy as np
import pytest

from oaworkstation.recording.session import Session, SessionWriter
from oaworkstation.sim.clock import SensorClock
from oaworkstation.sim.open_water import OpenWaterScenario
from oaworkstation.timebase import SessionEpoch
from oaworkstation.workflows import simulate_sonar


def test_the_log_steps_its_range_40_10_3_as_the_vehicle_closes(tmp_path):
    """A 12 m approach at 2 Hz: every ping's range (the fire message's, in the log) is the
    schedule's at its time, and all three steps appear in the log and the manifest."""
    sc = OpenWaterScenario.from_preset(seed=0, start_distance_m=12.0, n_targets=1, fish=False)
    assert list(sc.range_values_m) == [40.0, 10.0, 3.0]
    epoch = SessionEpoch(10_000_000_000, 1_700_000_000_000_000_000)
    session = SessionWriter(tmp_path / "s", source="simulated", epoch=epoch)
    clock = SensorClock(epoch, latency_s=0.012, jitter_s=0.0)
    n = simulate_sonar.record_simulated(sc, session, rate_hz=2.0, clock=clock, seed=0)
    session.finish()
    s = Session(tmp_path / "s")
    info = s.sensors["sonar"]
    assert info["pings"] == n and info["ranges_m"] == [40.0, 10.0, 3.0]
    assert [st["range_m"] for st in info["range_steps"]] == [40.0, 10.0, 3.0]
    seen = []
    for k, rp in enumerate(s.sonar_pings()):
        p = rp.ping
        assert p.ping_id == k + 1
        assert p.range_m == pytest.approx(sc.range_at(k / 2.0))
        # the bins cover the range: the last bin's centre is within one bin of it
        assert p.ranges_m[-1] == pytest.approx(p.range_m, abs=p.range_resolution_m)
        if not seen or seen[-1] != p.range_m:
            seen.append(p.range_m)
    assert k + 1 == n
    assert seen == [40.0, 10.0, 3.0]


def test_ground_truth_files_give_back_the_scenario(tmp_path):
    sc = OpenWaterScenario.from_preset(seed=1, duration_s=25.0)
    files = sc.write_ground_truth(tmp_path)
    assert set(files) == {"world", "trajectory", "vehicle", "fish_school"}
    for rel in files.values():
        assert (tmp_path / rel).is_file()
    back = OpenWaterScenario.from_ground_truth(tmp_path / "ground_truth")
    assert [t.id for t in back.world.targets] == [t.id for t in sc.world.targets]
    for a, b in zip(back.world.objects(), sc.world.objects()):
        assert (a.kind, a.ts_db, a.axis_deg) == (b.kind, b.ts_db, b.axis_deg)
        np.testing.assert_allclose(a.position_world, b.position_world)
    assert sc.world.school is not None and back.world.school is not None
    for t in (0.0, 7.3, 20.0):
        np.testing.assert_allclose(back.world.school.positions(t), sc.world.school.positions(t), atol=1e-9)
        np.testing.assert_allclose(back.sonar_to_world(t).matrix, sc.sonar_to_world(t).matrix, atol=1e-5)
        assert back.range_at(t) == sc.range_at(t)
        assert back.depth_m(t) == pytest.approx(sc.depth_m(t), abs=1e-5)
    assert back.duration == pytest.approx(sc.duration, abs=1e-3)
    inside = [back.in_fan(12.0, t.position_world)[0] for t in back.world.targets]
    assert inside == [sc.in_fan(12.0, t.position_world)[0] for t in sc.world.targets]


def test_a_pool_ground_truth_is_refused_naming_the_file(tmp_path):
    from oaworkstation.sim.scenario import PoolScenario

    PoolScenario.from_preset("pool-survey", seed=0, duration_s=2.0).write_ground_truth(tmp_path)
    with pytest.raises(ValueError, match="world.json"):
        OpenWaterScenario.from_ground_truth(tmp_path / "ground_truth")
