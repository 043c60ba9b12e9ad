"""MAVLink decoding speed: target >= 20,000 messages/s.

Three figures on the real ArduSub log (../shared/data/mavlink/ardusub_small.tlog,
35,916 records):
  1. tlog replay: framing + pymavlink decode + vehicle-state decoding (replay_states);
  2. the live path: pymavlink's stream parser (parse_buffer, one datagram per packet,
     as the link receives UDP) + vehicle-state decoding;
  3. end to end over loopback UDP: the recorded packets sent as datagrams to a
     running VehicleLink, counted by its receive thread.
Run: .venv/bin/python benchmarks/bench_mavlink.py
"""

from __future__ import annotations

import os
import socket
import sys
import time
import warnings
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from oaworkstation.sensors.mavlink.link import VehicleLink
from oaworkstation.sensors.mavlink.state import StateDecoder
from oaworkstation.sensors.mavlink.tlog import TlogReader, replay_states

TARGET = 20_000.0
REPO = Path(__file__).resolve().parents[1]


def _tlog() -> Path:
    shared = Path(os.environ.get("OAW_SHARED_DIR", REPO.parent / "shared"))
    p = shared / "data" / "mavlink" / "ardusub_small.tlog"
    if not p.is_file():
        sys.exit(f"bench_mavlink: {p} is missing (set OAW_SHARED_DIR)")
    return p


def bench_replay(path: Path, repeats: int = 3) -> tuple[float, int]:
    best = 0.0
    n = 0
    for _ in range(repeats):
        reader = TlogReader(path)
        t0 = time.perf_counter()
        states = sum(1 for _ in replay_states(reader))
        dt = time.perf_counter() - t0
        n = reader.stats.messages + reader.stats.bad_packets
        best = max(best, n / dt)
    assert states == 5245
    return best, n


def bench_stream_parser(path: Path, repeats: int = 3) -> float:
    packets = [raw for _us, raw in TlogReader(path).raw_records()]
    best = 0.0
    for _ in range(repeats):
        mav = mavlink2.MAVLink(None)
        mav.robust_parsing = True
        dec = StateDecoder()
        n = 0
        t0 = time.perf_counter()
        for i, raw in enumerate(packets):
            for msg in mav.parse_buffer(raw) or ():
                n += 1
                if msg.get_type() != "BAD_DATA":
                    dec.feed(msg, i * 1e-3)
        dt = time.perf_counter() - t0
        best = max(best, n / dt)
    return best


def bench_udp_link(path: Path) -> tuple[float, int, int]:
    """Send the log's packets as datagrams to a VehicleLink and time its receive thread."""
    packets = [raw for _us, raw in TlogReader(path).raw_records()]
    link = VehicleLink("udpin:127.0.0.1:0", heartbeat_hz=0.0)
    link.start()
    port = link.local_address[1]
    link._conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 23)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    total = 0
    t0 = time.perf_counter()
    chunk = 200  # pace the sender so loopback buffers do not overflow
    for i in range(0, len(packets), chunk):
        for raw in packets[i:i + chunk]:
            tx.sendto(raw, ("127.0.0.1", port))
        total += len(packets[i:i + chunk])
        while link.packets_received < total - 2000:
            time.sleep(0.001)
    end = time.monotonic() + 10
    while link.packets_received < total and time.monotonic() < end:
        time.sleep(0.001)
    dt = time.perf_counter() - t0
    h = link.health()
    link.stop()
    tx.close()
    got = h["packets"] + h["bad_packets"]
    return got / dt, got, total


def main() -> int:
    warnings.simplefilter("ignore")
    path = _tlog()
    print(f"bench_mavlink: {path.name}, {path.stat().st_size} bytes, {os.cpu_count()} CPUs")
    rate, n = bench_replay(path)
    print(f"tlog replay (frame + decode + vehicle state): {rate:,.0f} messages/s over {n} records "
          f"-> {rate / TARGET:.2f} x the {TARGET:,.0f}/s target")
    rate2 = bench_stream_parser(path)
    print(f"stream parser (parse_buffer per datagram + vehicle state): {rate2:,.0f} messages/s "
          f"-> {rate2 / TARGET:.2f} x target")
    rate3, got, total = bench_udp_link(path)
    print(f"VehicleLink over loopback UDP (send + receive thread): {rate3:,.0f} messages/s, "
          f"{got} of {total} received -> {rate3 / TARGET:.2f} x target")
    print(f"a BlueROV2 sends ~140 messages/s (the real log: 35,916 in 263 s): "
          f"replay decodes {rate / 140:,.0f} x faster than real time")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
