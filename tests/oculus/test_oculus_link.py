"""Discovery, client and simulated sonar over real loopback sockets (no mocks)."""

from __future__ import annotations

import threading
import time
import zlib

import numpy as np
import pytest

from oaworkstation.recording.session import wait_for
from oaworkstation.sensors.oculus.client import SonarClient
from oaworkstation.sensors.oculus.discovery import discover
from oaworkstation.sensors.oculus.log import read_pings
from oaworkstation.sensors.oculus.simserver import SimulatedSonar
from oaworkstation.settings import SettingsError


@pytest.fixture(scope="module")
def scenario():
    from oaworkstation.sim.scenario import PoolScenario

    return PoolScenario.from_preset("pool-calibration", seed=0)


class Collector:
    def __init__(self):
        self.pings = []
        self.lock = threading.Lock()

    def __call__(self, rp):
        with self.lock:
            self.pings.append(rp)

    def __len__(self):
        return len(self.pings)


def test_discovery_lists_the_sonar(udp_port, three_raw):
    with SimulatedSonar(port=0, status_port=udp_port, replay=three_raw, status_interval_s=0.1, device_id=4242):
        infos = discover(udp_port, timeout_s=3.0, first=True)
    assert len(infos) == 1
    i = infos[0]
    assert i.ip == "127.0.0.1" and i.status_ip == "127.0.0.1" and i.device_id == 4242
    assert i.part_number == 1032 and i.model == "M750d"
    assert set(i.status) == {"master_state", "pause_reason", "high_temperature", "over_temperature",
                             "transmit_error"}
    assert i.as_dict()["mac"] == "00:11:22:33:44:55"


def test_live_rendered_pings_follow_the_settings(scenario, udp_port):
    got = Collector()
    with SimulatedSonar(scenario, port=0, status_port=udp_port, status_interval_s=0.2, rate_hz=30) as srv:
        with SonarClient(None, srv.port, udp_port, {"ping_rate": "highest"}) as cl:
            cl.add_ping_callback(got)
            assert cl.wait_for_pings(3, 20), cl.health()
            p = got.pings[-1].ping
            assert (p.n_beams, p.data_bits, p.master_mode, p.image.dtype) == (512, 8, 1, np.uint8)
            assert p.bearings_deg[0] == pytest.approx(-65.0, abs=0.02) and p.range_m == 2.0
            assert p.n_ranges == 500 and p.range_resolution_m == pytest.approx(0.004)
            assert p.fire.ping_rate == 195  # the device's garbage echo
            assert p.src_device_id == 7892 and p.msg_version == 2 and p.image.mean() > 1
            rp = got.pings[-1]
            assert abs(rp.stamp.wall_ns * 1e-9 - time.time()) < 5 and p.ping_start_time > 0
            cl.apply_settings(mode="HF", beams=256, data_bits=16, gain_rows=True, range_m=3.0, gain_percent=50)
            assert wait_for(lambda: got.pings[-1].ping.master_mode == 2, 20)
            n = len(got)
            assert wait_for(lambda: len(got) > n + 1, 20)
            q = got.pings[-1].ping
            assert (q.n_beams, q.data_bits, q.image.dtype, q.has_gain) == (256, 16, np.uint16, True)
            assert q.bearings_deg[-1] == pytest.approx(35.0, abs=0.02) and q.range_m == 3.0
            assert q.gain_percent == pytest.approx(70.0)  # HF gain echo rescaled to 40-100 %
            assert q.gains.shape == (q.n_ranges,) and np.all(np.diff(q.gains.astype(int)) >= 0)
            h = cl.health()
            assert h["state"] == "streaming" and h["fires_sent"] >= 2 and h["malformed"] == 0
            assert h["ping_rate_hz"] > 5
            assert cl.current_settings()["mode"] == "HF"
            with pytest.raises(SettingsError, match="sonar.beams"):
                cl.apply_settings(beams=300)
            with pytest.raises(SettingsError, match="sonar.nonsense"):
                cl.apply_settings(nonsense=1)


def test_garbage_and_reconnect_lose_nothing_and_recording_is_verbatim(tmp_path, udp_port, three_raw):
    got = Collector()
    rec = tmp_path / "rec.oculus"
    with SimulatedSonar(port=0, status_port=udp_port, replay=three_raw, rate_hz=100, garbage_every=7,
                        drop_every=25, status_interval_s=0.2) as srv:
        with SonarClient("127.0.0.1", srv.port, udp_port, record=rec) as cl:
            cl.add_ping_callback(got)
            assert cl.wait_for_pings(60, 30), cl.health()
            h = cl.health()
    assert h["malformed"] + h["garbage_bytes"] > 0 and h["reconnects"] >= 2
    sent = {s.ping_id: s.crc32 for s in srv.sent}
    ids = [rp.ping.ping_id for rp in got.pings]
    # the sonar keeps pinging while we reconnect: the only gaps are pings that went to nobody
    never_sent = [i for i in range(ids[0], ids[-1]) if i not in sent]
    assert h["ping_gaps"] == len(never_sent)
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    assert all(zlib.crc32(rp.raw) == sent[rp.ping.ping_id] for rp in got.pings)
    logged = list(read_pings(rec))
    assert [r.ping.ping_id for r in logged] == ids
    assert all(a.raw == b.raw and a.stamp.monotonic_ns == pytest.approx(b.stamp.monotonic_ns, abs=2000)
               for a, b in zip(logged, got.pings))


def test_watchdog_reconnects_after_a_stall(udp_port, three_raw):
    got = Collector()
    with SimulatedSonar(port=0, status_port=udp_port, replay=three_raw, rate_hz=50, stall_every=5, stall_s=30,
                        status_interval_s=0.1) as srv:
        with SonarClient("127.0.0.1", srv.port, udp_port, ping_timeout_s=0.6) as cl:
            cl.add_ping_callback(got)
            assert cl.wait_for_pings(12, 20), cl.health()
            h = cl.health()
    assert h["watchdog_reconnects"] >= 2 and h["reconnects"] >= 2
    assert srv.counters["fires"] >= 3  # fired again after each reconnect


def test_status_timeout_marks_the_sonar_lost(udp_port, three_raw):
    srv = SimulatedSonar(port=0, status_port=udp_port, replay=three_raw, rate_hz=20, status_interval_s=0.1).start()
    try:
        with SonarClient(None, srv.port, udp_port, status_timeout_s=0.5) as cl:
            assert cl.wait_for_pings(2, 20)
            assert not cl.health()["sonar_lost"]
            srv.faults.mute_status = True
            assert wait_for(lambda: cl.health()["sonar_lost"], 5)
            srv.faults.mute_status = False
            assert wait_for(lambda: not cl.health()["sonar_lost"], 5)
    finally:
        srv.stop()


def test_backoff_until_the_sonar_appears(tcp_port, three_raw):
    with SonarClient("127.0.0.1", tcp_port, 0, reconnect_max_s=0.3) as cl:
        assert wait_for(lambda: cl.health()["connect_failures"] >= 3, 10)
        assert cl.state in ("connecting", "reconnecting")
        with SimulatedSonar(port=tcp_port, status_port=0, replay=three_raw, rate_hz=50):
            assert cl.wait_for_pings(3, 10), cl.health()
    assert cl.health()["state"] == "stopped"


def test_standby_sends_dummies_until_fired(tcp_port, three_raw):
    import socket

    from oaworkstation.sensors.oculus.stream import StreamParser

    with SimulatedSonar(port=tcp_port, status_port=0, replay=three_raw, dummy_interval_s=0.05):
        s = socket.create_connection(("127.0.0.1", tcp_port), timeout=5)
        parser = StreamParser()
        end = time.monotonic() + 3
        while parser.stats.dummy < 3 and time.monotonic() < end:
            assert parser.feed(s.recv(4096)) == []
        s.close()
    assert parser.stats.dummy >= 3


@pytest.mark.parametrize("settings, version, bits", [({"fire_version": 1, "data_bits": 16}, 1, 16),
                                                     ({"fire_version": 2, "data_bits": 32}, 2, 32)])
def test_fire_versions_and_sample_depths(scenario, tcp_port, settings, version, bits):
    got = Collector()
    with SimulatedSonar(scenario, port=tcp_port, status_port=0, rate_hz=20) as srv:
        with SonarClient("127.0.0.1", tcp_port, 0, {**settings, "beams": 256, "range_m": 1.0}) as cl:
            cl.add_ping_callback(got)
            assert cl.wait_for_pings(2, 20), cl.health()
    p = got.pings[-1].ping
    assert p.version == version and p.msg_version == (0 if version == 1 else 2)  # v1 replies say 0, like the captures
    assert p.data_bits == bits and p.image.dtype == {16: np.uint16, 32: np.uint32}[bits]
    assert p.n_beams == 256 and p.n_ranges == 250 and p.range_m == 1.0
    assert srv.counters["fires"] >= 1


def test_speed_of_sound_change_takes_effect_later(scenario, tcp_port):
    got = Collector()
    with SimulatedSonar(scenario, port=tcp_port, status_port=0, rate_hz=25, sound_speed_delay_s=1.0):
        with SonarClient("127.0.0.1", tcp_port, 0, {"speed_of_sound": 1500.0, "beams": 256}) as cl:
            cl.add_ping_callback(got)
            assert cl.wait_for_pings(2, 20)
            assert got.pings[-1].ping.speed_of_sound_used == 1500.0
            cl.apply_settings(speed_of_sound=1450.0)
            t_change = time.monotonic()
            assert wait_for(lambda: got.pings[-1].ping.speed_of_sound_used == 1450.0, 10)
            assert time.monotonic() - t_change > 0.8
            cl.apply_settings(speed_of_sound=0.0, salinity_ppt=35.0)  # 0: the sonar computes it from salinity
            assert wait_for(lambda: got.pings[-1].ping.speed_of_sound_used > 1515.0, 10)


def test_standby_setting_keeps_the_link_without_watchdog(tcp_port, three_raw):
    with SimulatedSonar(port=tcp_port, status_port=0, replay=three_raw, dummy_interval_s=0.05) as srv:
        with SonarClient("127.0.0.1", tcp_port, 0, {"ping_rate": "standby"}, ping_timeout_s=0.5) as cl:
            time.sleep(1.5)
            h = cl.health()
            assert h["pings"] == 0 and h["dummy"] >= 5 and h["watchdog_reconnects"] == 0
            cl.apply_settings(ping_rate="highest")
            assert cl.wait_for_pings(3, 10)
    assert srv.counters["connections"] == 1


def test_two_clients_get_the_same_ping_stream(scenario, tcp_port):
    a, b = Collector(), Collector()
    with SimulatedSonar(scenario, port=tcp_port, status_port=0, rate_hz=20) as srv:
        with SonarClient("127.0.0.1", tcp_port, 0, {"beams": 256}) as ca, \
                SonarClient("127.0.0.1", tcp_port, 0, {"beams": 256}) as cb:
            ca.add_ping_callback(a)
            cb.add_ping_callback(b)
            assert ca.wait_for_pings(8, 20) and cb.wait_for_pings(8, 20)
    common = {rp.ping.ping_id: rp.raw for rp in a.pings}.keys() & {rp.ping.ping_id for rp in b.pings}
    assert len(common) >= 5  # one rendering per ping, sent to both clients
    raw_a = {rp.ping.ping_id: bytes(rp.raw) for rp in a.pings}
    raw_b = {rp.ping.ping_id: bytes(rp.raw) for rp in b.pings}
    assert all(raw_a[i] == raw_b[i] for i in common)
    assert srv.counters["connections"] == 2


def test_pings_iterator_and_status_callbacks(udp_port, three_raw):
    statuses = []
    with SimulatedSonar(port=0, status_port=udp_port, replay=three_raw, rate_hz=50, status_interval_s=0.1) as srv:
        cl = SonarClient(None, srv.port, udp_port)
        cl.add_status_callback(statuses.append)
        with cl:
            ids = []
            for rp in cl.pings(timeout_s=10):
                ids.append(rp.ping.ping_id)
                if len(ids) == 5:
                    break
            assert ids == sorted(ids) and len(ids) == 5
            cl.fire(gain_percent=20.0)
            assert cl.current_settings()["gain_percent"] == 20.0
    assert statuses and statuses[0].model == "M750d" and statuses[0].device_id == 7892
    assert list(cl.pings(timeout_s=0.1)) == []  # stopped: the iterator simply ends
