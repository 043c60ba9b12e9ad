"""The state decoder: the vehicle's own messages only, units and conventions."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from oaworkstation.sensors.mavlink.state import StateDecoder, mode_name, vehicle_type_name

M = mavlink2


def _mav(sysid: int, compid: int):
    return mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)


def _decoded(mav, msg):
    """Pack and decode, as a message heard on a link."""
    return mavlink2.MAVLink(None).decode(bytearray(msg.pack(mav)))


def test_names():
    assert vehicle_type_name(12) == "submarine"
    assert vehicle_type_name(6) == "gcs"
    assert vehicle_type_name(250) == "type_250"
    assert mode_name(M.MAV_AUTOPILOT_ARDUPILOTMEGA, M.MAV_TYPE_SUBMARINE, 81, 19) == "MANUAL"
    assert mode_name(M.MAV_AUTOPILOT_ARDUPILOTMEGA, M.MAV_TYPE_SUBMARINE, 81, 2) == "ALT_HOLD"
    assert mode_name(M.MAV_AUTOPILOT_ARDUPILOTMEGA, M.MAV_TYPE_SUBMARINE, 81, 21) == "SURFTRAK"


def test_only_the_vehicle_counts():
    veh, gcs, other_gcs, camera = _mav(1, 1), _mav(255, 190), _mav(254, 1), _mav(1, 100)
    dec = StateDecoder()
    # a ground station's heartbeat first: it must not become the vehicle
    assert dec.feed(_decoded(gcs, gcs.heartbeat_encode(6, 8, 192, 0, 4)), 1.0) is None
    assert not dec.locked
    dec.feed(_decoded(camera, camera.heartbeat_encode(30, 8, 0, 0, 3)), 1.1)
    assert not dec.locked
    dec.feed(_decoded(veh, veh.heartbeat_encode(12, 3, 81 | 128, 19, 4)), 1.2)
    assert dec.locked and dec.vehicle_system == 1
    dec.feed(_decoded(veh, veh.vfr_hud_encode(0, 0.2, 123, 0, -2.5, 0.1)), 1.3)
    dec.feed(_decoded(veh, veh.sys_status_encode(0, 0, 0, 100, 15800, 300, 77, 0, 0, 0, 0, 0, 0)), 1.3)
    s = dec.feed(_decoded(veh, veh.attitude_encode(10, 0.1, -0.2, -1.0, 0, 0, 0)), 1.4)
    assert s is not None
    assert s.mode == "MANUAL" and s.armed is True and s.vehicle_type == "submarine"
    assert s.depth_m == pytest.approx(2.5) and s.heading_deg == 123 and s.battery_v == pytest.approx(15.8)
    assert s.battery_remaining_pct == 77 and s.battery_current_a == pytest.approx(3.0)
    assert s.roll_deg == pytest.approx(math.degrees(0.1), abs=1e-5)
    # another ground station, or the vehicle's camera component, speaking the same messages: ignored
    for src in (other_gcs, gcs, camera):
        assert dec.feed(_decoded(src, src.attitude_encode(99, 1.0, 1.0, 1.0, 0, 0, 0)), 2.0) is None
        dec.feed(_decoded(src, src.vfr_hud_encode(0, 0, 10, 0, -9.0, 0)), 2.0)
        dec.feed(_decoded(src, src.heartbeat_encode(12, 3, 81, 0, 4)), 2.0)
    assert dec.state.depth_m == pytest.approx(2.5) and dec.state.mode == "MANUAL"
    assert dec.state.roll_deg == pytest.approx(math.degrees(0.1), abs=1e-5)
    assert dec.ignored == 2 + 9


def test_fixed_vehicle_system_and_sources():
    veh2 = _mav(2, 1)
    dec = StateDecoder(vehicle_system=2)
    dec.feed(_decoded(veh2, veh2.global_position_int_encode(5, 433000000, 53700000, 9000, -1000, 10, -20, 5, 9000)),
             1.0)
    assert dec.state.depth_m == pytest.approx(1.0)  # no VFR_HUD yet: from relative_alt
    assert dec.state.lat_deg == pytest.approx(43.3) and dec.state.velocity_ned_m_s == (0.1, -0.2, 0.05)
    s = dec.feed(_decoded(veh2, veh2.attitude_encode(6, 0, 0, -math.pi / 2, 0, 0, 0)), 1.1)
    assert s.heading_deg == pytest.approx(270.0)  # from yaw until a VFR_HUD
    dec.feed(_decoded(veh2, veh2.scaled_pressure2_encode(7, 1100.0, 0, 1525)), 1.2)
    dec.feed(_decoded(veh2, veh2.named_value_float_encode(7, b"Lights1", 0.75)), 1.2)
    dec.feed(_decoded(veh2, veh2.battery_status_encode(0, 0, 0, 32767, [14000] + [65535] * 9, 250, 1200, -1, 60)),
             1.2)
    st = dec.state
    assert st.pressure2_hpa == pytest.approx(1100.0) and st.temperature2_c == pytest.approx(15.25)
    assert st.named_values == {"Lights1": 0.75}
    assert st.battery_v == pytest.approx(14.0) and st.battery_consumed_mah == 1200
    v1 = _mav(1, 1)
    assert dec.feed(_decoded(v1, v1.attitude_encode(6, 1, 1, 1, 0, 0, 0)), 1.3) is None
