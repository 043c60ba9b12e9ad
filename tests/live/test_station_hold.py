"""The automatic candidates wait for a station: the gate read from the vehicle's telemetry."""

from __future__ import annotations

import numpy as np

from oaworkstation.live.sonar_frames import SonarFramePreparer
from oaworkstation.live.station_hold import StationHold, state_is_moving
from oaworkstation.sensors.mavlink.state import VehicleState
from oaworkstation.sim.scenario import PoolScenario


def _state(speed: float = 0.0, yaw_rate: float = 0.0) -> dict:
    return {"velocity_ned_m_s": [speed, 0.0, 0.0], "rollspeed_deg_s": 0.0, "pitchspeed_deg_s": 0.0,
            "yawspeed_deg_s": yaw_rate}


def test_one_state_tells_motion_by_speed_or_rate_and_nothing_without_either():
    assert state_is_moving(_state()) is False
    assert state_is_moving(_state(speed=0.2)) is True
    assert state_is_moving(_state(yaw_rate=-8.0)) is True
    assert state_is_moving({"depth_m": 1.2, "heading_deg": 30.0}) is None
    assert state_is_moving(VehicleState()) is None  # the dataclass the MAVLink link delivers
    assert state_is_moving(VehicleState(groundspeed_m_s=0.3)) is True


def test_holding_after_half_a_second_still_open_without_telemetry():
    hold = StationHold()
    assert hold.holding(now=10.0)  # no telemetry: motion unknown, the finders run
    hold.update(_state(speed=0.15), now=10.0)
    assert not hold.holding(now=10.1)
    hold.update(_state(), now=10.2)
    assert not hold.holding(now=10.4)  # still, but not yet for hold_s
    hold.update(_state(), now=10.6)
    assert hold.holding(now=10.6)
    hold.update(_state(yaw_rate=10.0), now=11.0)
    assert not hold.holding(now=11.1)
    assert hold.holding(now=11.0 + hold.stale_s + 0.1)  # the telemetry stopped: unknown again
    hold.enabled = False
    hold.update(_state(speed=0.3), now=20.0)
    assert hold.holding(now=20.0)


def test_the_pool_calibration_stations_open_the_gate_and_its_transits_close_it():
    """The simulated vehicle's own kinematics, sampled as its 10 Hz telemetry."""
    sc = PoolScenario.from_preset("pool-calibration", seed=0)
    ts = np.arange(0.0, 30.0, 0.1)
    rates = np.degrees(sc.trajectory.angular_velocity_body(ts))
    pos = np.array([sc.camera_to_world(t).translation for t in ts])
    vel = np.gradient(pos, 0.1, axis=0)
    hold = StationHold()
    opened = []
    for t, w, v in zip(ts, rates, vel):
        hold.update({"velocity_ned_m_s": [v[1], v[0], -v[2]], "rollspeed_deg_s": w[0], "pitchspeed_deg_s": w[1],
                     "yawspeed_deg_s": w[2]}, now=t)
        opened.append(hold.holding(now=t))
    opened_a = np.array(opened)
    still = np.array([sc.is_still(t) and sc.is_still(max(t - 0.6, 0.0)) for t in ts])
    # moving faster than a station's drift, or turning (a transit's first and last tenths of a
    # second are slower than that: the vehicle speeds up from and slows down to its stations)
    fast = (np.linalg.norm(vel, axis=1) > 0.05) | (np.abs(rates).max(axis=1) > 3.0)
    assert fast.sum() > 50 and still.sum() > 50
    assert opened_a[still].mean() > 0.95  # open at the stations once settled
    assert not opened_a[fast].any()  # and never in a transit


class _Ping:
    def __init__(self) -> None:
        rng = np.random.default_rng(0)
        self.image = rng.integers(0, 40, (400, 256)).astype(np.uint8)
        self.image[200:206, 120:126] = 250
        self.bearings_deg = np.linspace(-65, 65, 256)
        self.range_resolution_m = 0.01


class _Received:
    def __init__(self) -> None:
        self.ping = _Ping()


def test_the_sonar_preparer_asks_the_gate_before_looking_for_echoes():
    prep = SonarFramePreparer((300, 200), detect=True, detect_interval_s=0.0)
    prep.gate = lambda: False
    assert prep.prepare(_Received()).candidates is None
    prep.gate = lambda: True
    assert prep.prepare(_Received()).candidates is not None

