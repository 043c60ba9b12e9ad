"""Benchmark: Oculus decoding throughput (target >= 50 x the worst case at 40 Hz) and loopback latency.

Run: .venv/bin/python benchmarks/bench_oculus.py [--pings N]
Worst case: 512 beams x 2000 ranges x 16-bit at 40 Hz (about 82 MB/s). Prints
- codec: SimplePing.decode of one whole message (v2, with and without gain rows);
- stream: the client's path, the same messages fed to StreamParser in 64 KB chunks
  (framing, validation, one copy of every byte), then decoded;
both in process CPU time (one core; the machine is shared, so wall time is printed
too) and as a ratio to 40 Hz against the 50 x target. Then the loopback latency
from the simulated sonar handing a ping's last byte to the kernel to SonarClient
delivering the decoded ping (median and 95th percentile; target <= 5 ms median).
Exits 0 (figures, not a pass/fail test).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from oaworkstation.sensors.oculus import codec
from oaworkstation.sensors.oculus.client import SonarClient
from oaworkstation.sensors.oculus.log import OculusLogWriter
from oaworkstation.sensors.oculus.simserver import SimulatedSonar
from oaworkstation.sensors.oculus.stream import StreamParser

RATE_HZ = 40.0
TARGET_RATIO = 50.0
TARGET_LATENCY_MS = 5.0


def worst_case_ping(gain: bool, n_ranges: int = 2000, n_beams: int = 512, bits: int = 16, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 2 ** bits, size=(n_ranges, n_beams), dtype=np.uint32)
    bearings = np.degrees(np.arcsin(np.linspace(-np.sin(np.radians(65)), np.sin(np.radians(65)), n_beams)))
    fire = codec.FireMessage(flags=codec.FLAG_RANGE_METRES | codec.FLAG_SIMPLE | codec.FLAG_512_BEAMS
                             | (codec.FLAG_16BIT if bits == 16 else 0), range=8.0)
    gains = np.arange(n_ranges, dtype=np.uint32) + 1000 if gain else None
    return codec.SimplePing.build(img, bearings, 0.004, fire, data_bits=bits, gains=gains, ping_id=1).encode()


def timed(fn, n: int) -> tuple[float, float]:
    """(CPU seconds, wall seconds) per call."""
    fn()
    c0, w0 = time.process_time(), time.perf_counter()
    for _ in range(n):
        fn()
    return (time.process_time() - c0) / n, (time.perf_counter() - w0) / n


def bench_decode(n: int) -> None:
    print(f"decoding, worst case 512 x 2000 x 16-bit ({RATE_HZ:g} Hz = {RATE_HZ * 2.05:.0f} MB/s), target "
          f">= {TARGET_RATIO:g} x")
    for gain in (False, True):
        raw = worst_case_ping(gain)
        cpu, wall = timed(lambda: codec.SimplePing.decode(raw), n)
        label = f"codec decode{' + gain rows' if gain else ''}"
        print(f"  {label:32s} {cpu * 1e3:7.3f} ms CPU ({wall * 1e3:7.3f} wall)  -> {1 / cpu:8.0f} pings/s = "
              f"{1 / cpu / RATE_HZ:7.1f} x 40 Hz (target ratio {1 / cpu / RATE_HZ / TARGET_RATIO:.2f})")
        chunks = [raw[i:i + 65536] for i in range(0, len(raw), 65536)]
        parser = StreamParser()

        def stream() -> None:
            for c in chunks:
                for m in parser.feed(c):
                    m.decode()

        cpu, wall = timed(stream, n)
        label = f"stream 64 KB chunks{' + gain rows' if gain else ''}"
        print(f"  {label:32s} {cpu * 1e3:7.3f} ms CPU ({wall * 1e3:7.3f} wall)  -> {1 / cpu:8.0f} pings/s = "
              f"{1 / cpu / RATE_HZ:7.1f} x 40 Hz (target ratio {1 / cpu / RATE_HZ / TARGET_RATIO:.2f})")


def bench_latency(n: int, n_ranges: int, bits: int, label: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "src.oculus"
        with OculusLogWriter(path) as w:
            for k in range(4):
                w.write_message(worst_case_ping(False, n_ranges=n_ranges, bits=bits, seed=k))
        delivered: dict[int, int] = {}
        lock = threading.Lock()

        def on_ping(rp) -> None:
            t = time.monotonic_ns()
            with lock:
                delivered[rp.ping.ping_id] = t

        with SimulatedSonar(port=0, status_port=0, replay=path, rate_hz=RATE_HZ) as srv:
            with SonarClient("127.0.0.1", srv.port, 0) as cl:
                cl.add_ping_callback(on_ping)
                cl.wait_for_pings(n + 5, n / RATE_HZ * 3 + 20)
        sent = {s.ping_id: s.sent_ns for s in srv.sent}
    lat = np.array([(delivered[i] - sent[i]) * 1e-6 for i in sorted(delivered)[5:] if i in sent])
    if lat.size == 0:
        print(f"  {label}: no pings measured")
        return
    med = float(np.median(lat))
    print(f"  {label:32s} median {med:6.2f} ms, p95 {np.percentile(lat, 95):6.2f} ms, max {lat.max():6.2f} ms "
          f"over {lat.size} pings -> target {TARGET_LATENCY_MS:g} ms / median = {TARGET_LATENCY_MS / med:.1f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pings", type=int, default=200, help="pings per figure")
    args = ap.parse_args()
    print(f"oculus benchmark ({os.cpu_count()} CPUs visible, load average {os.getloadavg()[0]:.2f})")
    bench_decode(args.pings)
    print(f"loopback latency at {RATE_HZ:g} Hz (last byte sent -> decoded ping delivered), target <= "
          f"{TARGET_LATENCY_MS:g} ms median")
    bench_latency(args.pings, 500, 8, "512 x 500 x 8-bit (LF 2 m)")
    bench_latency(args.pings, 2000, 16, "512 x 2000 x 16-bit (worst case)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
