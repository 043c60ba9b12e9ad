"""VehicleLink against the simulated ArduSub over loopback UDP (real sockets, free ports)."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
from pymavlink import mavutil

from oaworkstation.sensors.mavlink.link import LinkError, ParamError, VehicleLink
from oaworkstation.sensors.mavlink.sim_vehicle import SimulatedArduSub
from oaworkstation.sensors.mavlink.tlog import replay_states
from oaworkstation.sim.scenario import PoolScenario


def wait_for(pred, timeout: float, step: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())


@pytest.fixture(scope="module")
def scenario() -> PoolScenario:
    return PoolScenario.from_preset("pool-calibration")


@pytest.fixture
def pair(scenario):
    """Factory: (sim, link, states) with the link listening on a free port and the sim sending to it."""
    made = []

    def make(sim_kwargs=None, link_kwargs=None):
        link = VehicleLink("udpin:127.0.0.1:0", **(link_kwargs or {}))
        states = []
        link.add_state_callback(states.append)
        link.start()
        port = link.local_address[1]
        sim = SimulatedArduSub(scenario, out=f"udpout:127.0.0.1:{port}", **(sim_kwargs or {})).start()
        made.append((sim, link))
        assert wait_for(lambda: link.health()["state"] == "connected", 5.0), link.health()
        return sim, link, states

    yield make
    for sim, link in made:
        sim.stop()
        link.stop()


def _angle_err_deg(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def test_state_follows_the_pool_trajectory(pair, scenario):
    sim, link, states = pair()
    assert wait_for(lambda: len(states) >= 12, 5.0)
    time.sleep(0.5)
    for st in states[-5:]:
        assert st.mode == "MANUAL" and st.armed is False and st.vehicle_type == "submarine"
        assert st.system_id == 1 and st.component_id == 1
        # the sim sampled the scenario at live_time(send time); the receive time is a few ms later
        cands = [scenario.live_time(st.time_unix - d) for d in np.linspace(0.0, 0.05, 26)]
        err = min(max(_angle_err_deg(st.roll_deg, math.degrees(scenario.attitude_rpy(t)[0])),
                      _angle_err_deg(st.pitch_deg, math.degrees(scenario.attitude_rpy(t)[1])),
                      _angle_err_deg(st.yaw_deg, math.degrees(scenario.attitude_rpy(t)[2]))) for t in cands)
        assert err < 0.5, err
        depth_err = min(abs(st.depth_m - scenario.depth_m(t)) for t in np.linspace(
            scenario.live_time(st.time_unix - 0.5), scenario.live_time(st.time_unix), 50))
        assert depth_err < 0.05
        assert 0.0 <= st.heading_deg < 360.0
        # VFR_HUD's heading (4 Hz) can be older than ATTITUDE's yaw (10 Hz) in the same state: during
        # a fast turn compare it with the trajectory's yaw at some time of its own, not with st.yaw_deg
        heading_err = min(_angle_err_deg(st.heading_deg, math.degrees(scenario.attitude_rpy(t)[2]) % 360)
                          for t in np.linspace(scenario.live_time(st.time_unix - 0.6),
                                               scenario.live_time(st.time_unix), 61))
        assert heading_err < 1.0, heading_err
        assert st.battery_v == pytest.approx(16.2, abs=0.05)
        assert st.pressure2_hpa == pytest.approx(1013.25 + 98.0665 * st.depth_m, abs=5.0)
        assert {"CamTilt", "Lights1", "PilotGain"} <= set(st.named_values)
    boots = [s.time_boot_ms for s in states]
    assert boots == sorted(boots)
    h = link.health()
    assert h["bad_packets"] == 0 and h["vehicle_system"] == 1 and h["message_rate_hz"] > 20
    # the link asked for its message rates and the vehicle accepted them
    assert wait_for(lambda: len(link.health()["message_intervals"]) == 6, 3.0)
    assert all(r == 0 for r in link.health()["message_intervals"].values())
    assert sim.stream_rates()["SCALED_PRESSURE2"] == pytest.approx(5.0)


def test_gcs_heartbeat_at_1hz(pair):
    sim, link, _ = pair()
    n0, t0 = sim.counters.gcs_heartbeats, time.monotonic()
    time.sleep(2.6)
    n = sim.counters.gcs_heartbeats - n0
    assert abs(n - (time.monotonic() - t0)) <= 1.1, n


def test_message_interval_is_honoured(pair):
    sim, link, states = pair(link_kwargs={"message_rates_hz": {"ATTITUDE": 25.0}})
    assert wait_for(lambda: sim.stream_rates()["ATTITUDE"] == pytest.approx(25.0), 3.0)
    time.sleep(0.3)
    n0 = len(states)
    time.sleep(1.2)
    rate = (len(states) - n0) / 1.2
    assert 18 <= rate <= 30, rate
    link.request_message_interval("NAMED_VALUE_FLOAT", -1)
    assert wait_for(lambda: sim.stream_rates()["NAMED_VALUE_FLOAT"] == 0.0, 2.0)
    link.request_message_interval("ATTITUDE", 0)  # back to the vehicle's default
    assert wait_for(lambda: sim.stream_rates()["ATTITUDE"] == pytest.approx(10.0), 2.0)


def test_parameters_read_all_get_set(pair):
    sim, link, _ = pair()
    params = link.request_all_params(timeout=15)
    assert len(params) == 887
    assert params["SYSID_THISMAV"] == 1 and isinstance(params["SYSID_THISMAV"], int)
    assert params["SURFACE_DEPTH"] == -10.0
    assert link.get_param("JS_GAIN_DEFAULT") == pytest.approx(0.5)
    assert link.set_param("JS_GAIN_DEFAULT", 0.65) == pytest.approx(0.65, abs=1e-6)
    assert sim.param_by_name["JS_GAIN_DEFAULT"].value == pytest.approx(0.65, abs=1e-6)
    assert link.get_param("JS_GAIN_DEFAULT") == pytest.approx(0.65, abs=1e-6)
    assert link.set_param("FRAME_CONFIG", 1) == 1 and isinstance(link.params["FRAME_CONFIG"], int)
    assert link.param_info("JS_GAIN_DEFAULT").index == 53  # the index survives the set reply's 65535
    with pytest.raises(ParamError, match=r"FORMAT_VERSION: the vehicle did not accept 7; it reports 1"):
        link.set_param("FORMAT_VERSION", 7)
    with pytest.raises(ParamError, match=r"NO_SUCH_PARAM: the vehicle did not confirm 3 within 0.6 s"):
        link.set_param("NO_SUCH_PARAM", 3, timeout=0.6)
    with pytest.raises(ParamError, match=r"NO_SUCH_PARAM: the vehicle did not answer"):
        link.get_param("NO_SUCH_PARAM", timeout=0.6)
    with pytest.raises(ParamError, match="1..16 ASCII"):
        link.set_param("A_NAME_THAT_IS_TOO_LONG", 1)
    with pytest.raises(ParamError, match="not a finite number"):
        link.set_param("JS_GAIN_DEFAULT", float("nan"))


def test_parameters_with_packet_loss_are_rerequested(pair):
    sim, link, _ = pair(sim_kwargs={"seed": 3})
    sim.loss = 0.25
    params = link.request_all_params(timeout=25)
    sim.loss = 0.0
    assert len(params) == 887
    assert link.last_param_rerequests > 0
    for p in sim.params[::50]:
        assert params[p.name] == pytest.approx(p.value)


def test_parameter_list_times_out_with_a_clear_error(pair):
    sim, link, _ = pair()
    sim.drop_link(5.0)
    with pytest.raises(ParamError, match="parameter download incomplete after 0.8 s"):
        link.request_all_params(timeout=0.8)


def test_link_loss_and_recovery(pair):
    sim, link, states = pair(link_kwargs={"link_timeout_s": 0.6})
    events = []
    link.add_link_callback(events.append)
    commands_before = sim.counters.commands.get(511, 0)
    sim.drop_link(1.5)
    assert wait_for(lambda: link.health()["state"] == "lost", 3.0)
    n_lost = len(states)
    assert wait_for(lambda: link.health()["state"] == "connected", 5.0)
    assert events[:2] == ["lost", "connected"]
    h = link.health()
    assert h["losses"] == 1 and h["recoveries"] == 1
    assert wait_for(lambda: len(states) > n_lost + 3, 3.0)
    # message rates are asked for again after the recovery (a rebooted vehicle forgets them)
    assert wait_for(lambda: sim.counters.commands.get(511, 0) >= commands_before + 6, 3.0)


def test_malformed_packets_are_counted_and_skipped(pair):
    sim, link, states = pair(sim_kwargs={"corrupt": 0.2, "seed": 5})
    time.sleep(1.5)
    h = link.health()
    assert h["bad_packets"] > 0
    assert len(states) > 5
    for st in states:
        assert -180 <= st.roll_deg <= 180 and st.mode == "MANUAL"


def test_latency_knob(pair, scenario):
    sim, link, states = pair(sim_kwargs={"latency_s": 0.3})
    time.sleep(0.8)
    st = states[-1]
    # with 0.3 s latency the state matches the trajectory 0.3 s before its receive time
    errs = {d: _angle_err_deg(st.yaw_deg, math.degrees(scenario.attitude_rpy(scenario.live_time(st.time_unix - d))[2]))
            for d in (0.3,)}
    assert errs[0.3] < 1.0


def test_other_ground_stations_do_not_become_the_vehicle(pair):
    sim, link, states = pair()
    port = link.local_address[1]
    intruders = [mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=s, source_component=c,
                                            dialect="ardupilotmega") for s, c in ((254, 190), (1, 100))]
    stop = threading.Event()

    def spam():
        while not stop.is_set():
            for conn in intruders:
                conn.mav.heartbeat_send(6, 8, 192, 0, 4)
                conn.mav.attitude_send(0, 3.0, 3.0, 3.0, 0, 0, 0)  # 172 degrees: nothing like the pool
                conn.mav.vfr_hud_send(0, 0, 7, 0, -42.0, 0)
                conn.mav.sys_status_send(0, 0, 0, 0, 9000, 0, -1, 0, 0, 0, 0, 0, 0)
            time.sleep(0.02)

    th = threading.Thread(target=spam, daemon=True)
    th.start()
    try:
        time.sleep(1.5)
    finally:
        stop.set()
        th.join()
        for conn in intruders:
            conn.close()
    assert link.health()["ignored_messages"] > 50
    assert len(states) > 10
    assert all(abs(s.roll_deg) < 30 and (s.depth_m is None or s.depth_m < 2)
               and (s.battery_v is None or s.battery_v > 15) for s in states)
    assert link.vehicle_system == 1 and link.state.depth_m < 2


def test_recording_and_replay(pair, tmp_path):
    rec = tmp_path / "live.tlog"
    sim, link, states = pair(link_kwargs={"record": rec})
    time.sleep(1.2)
    link.stop()
    replayed = list(replay_states(rec))
    assert len(replayed) >= len(states) - 1 >= 5
    by_boot = {s.time_boot_ms: s for s in replayed}
    live = [s for s in states if s.time_boot_ms in by_boot]
    assert len(live) >= 5
    for s in live:
        assert by_boot[s.time_boot_ms].roll_deg == pytest.approx(s.roll_deg)
        assert by_boot[s.time_boot_ms].time_unix == pytest.approx(s.time_unix, abs=1e-5)


def test_tlog_connection_replays(shared_data):
    path = shared_data / "mavlink" / "ardusub_small.tlog"
    link = VehicleLink(str(path), realtime=False)
    states = []
    link.add_state_callback(states.append)
    link.start()
    try:
        assert link.replay_finished.wait(20)
        assert len(states) == 5245
        assert states[0].heading_deg == 225 and states[-1].mode == "MANUAL"
        assert link.health()["state"] == "finished" and link.health()["bad_packets"] == 4
        assert len(link.request_all_params()) == 887
        assert link.get_param("SYSID_MYGCS") == 255
        with pytest.raises(ParamError, match="tlog replay"):
            link.set_param("SYSID_MYGCS", 254)
    finally:
        link.stop()


def test_bad_connection_strings(tmp_path):
    with pytest.raises(LinkError, match="no such tlog"):
        VehicleLink(str(tmp_path / "none.tlog")).start()
    with pytest.raises(ValueError, match="unknown MAVLink message"):
        VehicleLink("udpin:127.0.0.1:0", message_rates_hz={"NOT_A_MESSAGE": 1.0})
    with pytest.raises(ValueError, match="udpout:HOST:PORT"):
        SimulatedArduSub(None, out="tcp:127.0.0.1")
    with pytest.raises(LinkError, match="udpin:127.0.0.1:notaport"):
        VehicleLink("udpin:127.0.0.1:notaport").start()


def test_tcp_stream_link_uses_the_stream_parser(shared_data):
    """A tcp: connection string: the real log's packets as one byte stream (split mid-packet), plus junk."""
    import socket

    from oaworkstation.sensors.mavlink.tlog import TlogReader

    raw = b"".join(r for _us, r in list(TlogReader(shared_data / "mavlink" / "ardusub_small.tlog").raw_records())[:2000])
    stream = raw[:5000] + b"\x00junk\xfd\x03" + raw[5000:]
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]

    def serve():
        conn, _ = server.accept()
        for i in range(0, len(stream), 777):  # chunks that cut packets in two
            conn.sendall(stream[i:i + 777])
            time.sleep(0.0005)
        time.sleep(2.0)
        conn.close()

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    link = VehicleLink(f"tcp:127.0.0.1:{port}", heartbeat_hz=0.0)
    states = []
    link.add_state_callback(states.append)
    link.start()
    try:
        assert wait_for(lambda: link.health()["packets"] >= 1990, 10), link.health()
        assert states and states[0].heading_deg == 225 and states[0].battery_v == pytest.approx(16.233)
        assert link.health()["bad_packets"] >= 1
    finally:
        link.stop()
        server.close()


def test_datagram_parser_frames_several_packets():
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    a = bytes(mav.attitude_encode(1, 0.1, 0.2, 0.3, 0, 0, 0).pack(mav))
    b = bytearray(mav.vfr_hud_encode(0, 0, 90, 0, -1.0, 0).pack(mav))
    b[-1] ^= 0xFF  # bad checksum
    c = bytes(mav.heartbeat_encode(12, 3, 81, 19, 3).pack(mav))
    parse = VehicleLink._datagram_parser(mavlink2.MAVLink(None))
    types = [m.get_type() for m in parse(a + bytes(b) + c)]
    assert types == ["ATTITUDE", "BAD_DATA", "HEARTBEAT"]
    # a cut packet at the end goes to the stream parser (which waits for the rest)
    assert [m.get_type() for m in parse(a + c[:5])] == ["ATTITUDE"]


def test_link_from_settings():
    from oaworkstation.settings import Settings

    s = Settings()
    s.set("vehicle.telemetry_rate_hz", 20.0)
    s.set("vehicle.vehicle_system", 3)
    link = VehicleLink.from_settings(s, connection="udpin:127.0.0.1:0")
    assert link.connection == "udpin:127.0.0.1:0"
    assert link.message_rates_hz["ATTITUDE"] == 20.0 and link.link_timeout_s == 3.0
    assert link._decoder.vehicle_system == 3 and link._decoder.locked
    assert VehicleLink.from_settings(Settings()).connection == "udpin:0.0.0.0:14550"


def _soak(scenario, seconds: float, drop_every_s: float) -> None:
    link = VehicleLink("udpin:127.0.0.1:0", link_timeout_s=1.0)
    states = []
    link.add_state_callback(states.append)
    link.start()
    sim = SimulatedArduSub(scenario, out=f"udpout:127.0.0.1:{link.local_address[1]}", loss=0.1, corrupt=0.05,
                           latency_s=0.05, seed=11).start()
    try:
        end = time.monotonic() + seconds
        drops = 0
        next_drop = time.monotonic() + drop_every_s
        while time.monotonic() < end:
            if time.monotonic() >= next_drop and end - time.monotonic() > 2.5:  # room to be seen lost
                sim.drop_link(1.6)
                drops += 1
                next_drop += drop_every_s
            time.sleep(0.05)
        assert wait_for(lambda: link.health()["state"] == "connected", 5.0)
        h = link.health()
        # every drop is seen as a loss and recovered; 10 % packet loss can cost a few more heartbeats
        assert h["losses"] >= drops >= 1 and h["recoveries"] == h["losses"]
        assert h["bad_packets"] > 0 and h["dropped"] > 0
        assert len(states) > 4 * seconds  # 10 Hz minus losses and link drops
        assert len(link.request_all_params(timeout=30)) == 887
    finally:
        sim.stop()
        link.stop()


def test_soak_faults_small(scenario):
    _soak(scenario, 5.0, drop_every_s=2.0)


@pytest.mark.slow
def test_soak_faults_long(scenario):
    _soak(scenario, 60.0, drop_every_s=8.0)


def test_recording_started_and_stopped_while_running(pair, tmp_path):
    sim, link, states = pair()
    assert wait_for(lambda: len(states) >= 3, 3.0)
    rec = tmp_path / "session" / "telemetry" / "telemetry.tlog"
    link.start_recording(rec)
    assert link.recording == rec
    n0 = len(states)
    time.sleep(1.2)
    link.stop_recording()
    n1 = len(states)
    assert link.recording is None
    time.sleep(0.3)
    replayed = list(replay_states(rec))
    assert n1 - n0 - 2 <= len(replayed) <= n1 - n0 + 2
    assert replayed[-1].mode == "MANUAL"  # a vehicle HEARTBEAT (1 Hz) was recorded
