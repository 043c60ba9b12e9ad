"""Soak: the simulated sonar drops the link every 50 pings; nothing sent is lost, fds do not grow."""

from __future__ import annotations

import os
import threading
import time
import zlib

import pytest

from oaworkstation.sensors.oculus.client import SonarClient
from oaworkstation.sensors.oculus.simserver import SimulatedSonar


def _open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def soak(n_pings: int, *, replay=None, scenario=None, rate_hz: float, udp_port: int) -> None:
    received = []
    fds = []
    lock = threading.Lock()

    def on_ping(rp):
        with lock:
            received.append((rp.ping.ping_id, zlib.crc32(rp.raw)))
            if len(received) % 50 == 25:  # mid-connection, after every reconnect
                fds.append(_open_fds())

    with SimulatedSonar(scenario, port=0, status_port=udp_port, replay=replay, rate_hz=rate_hz, drop_every=50,
                        status_interval_s=0.2) as srv:
        with SonarClient(None, srv.port, udp_port) as cl:
            cl.add_ping_callback(on_ping)
            assert cl.wait_for_pings(n_pings, n_pings / rate_hz * 4 + 30), cl.health()
            h = cl.health()
        time.sleep(0.3)
    sent = list(srv.sent)
    by_id = {s.ping_id: s.crc32 for s in sent}
    got = dict(received)
    # every ping the server finished sending before it closed a link arrived, intact, once
    sent_before = [s for s in sent if s.ping_id <= received[-1][0]]
    missing = [s.ping_id for s in sent_before if s.ping_id not in got]
    assert not missing, f"{len(missing)} pings lost: {missing[:10]}"
    assert len(got) == len(received), "duplicated pings"
    assert all(by_id[i] == crc for i, crc in received), "a ping arrived corrupted"
    expected_drops = len(received) // 50
    assert h["reconnects"] >= expected_drops - 1 and srv.counters["drops"] >= expected_drops
    never_sent = [i for i in range(received[0][0], received[-1][0]) if i not in by_id]
    assert h["ping_gaps"] == len(never_sent) and h["malformed"] == 0  # gaps: pings made while disconnected
    assert max(fds[2:]) - min(fds[2:]) <= 2, f"open file descriptors grew: {fds}"


def test_soak_small(three_raw, udp_port):
    soak(200, replay=three_raw, rate_hz=200, udp_port=udp_port)


@pytest.mark.slow
def test_soak_replay_2000(three_raw, udp_port):
    soak(2000, replay=three_raw, rate_hz=200, udp_port=udp_port)


@pytest.mark.slow
def test_soak_rendered_1000(udp_port):
    from oaworkstation.sim.scenario import PoolScenario

    soak(1000, scenario=PoolScenario.from_preset("pool-calibration"), rate_hz=40, udp_port=udp_port)
