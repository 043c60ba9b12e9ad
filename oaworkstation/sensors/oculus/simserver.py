"""The simulated Oculus M750d: a real UDP + TCP server on loopback speaking the sonar's protocol.

It behaves like the device as far as a client can tell: it broadcasts status
messages by UDP, accepts TCP connections, sends dummy messages until a fire
message arrives, then streams SimplePingResult messages at the requested rate,
rendered live from the simulated pool (``scenario.live_time()``, so it agrees
with every other live twin) or replayed from a raw capture / .oculus log.
Like the device there is one ping stream: each ping is rendered once and sent to
every connected client that has fired (it keeps pinging while a client reconnects,
so a client sees ping-id gaps across reconnects, never within a connection unless
it falls 8 pings behind). Device quirks: a garbage pingRate echo, HF gain echo rescaled to 40-100 %,
speed-of-sound changes that take effect ~6 s later, dummies in standby.
Fault knobs (:class:`Faults`, changeable while running) make robustness testable.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import zlib
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from oaworkstation.sensors.oculus import codec
from oaworkstation.sensors.oculus.config import Requested, requested
from oaworkstation.sensors.oculus.stream import StreamParser

if TYPE_CHECKING:
    from oaworkstation.sim.sonar_render import SonarRenderer

log = logging.getLogger(__name__)

GARBAGE_PING_RATE_ECHO = 195  # what the real captures echo in place of pingRate
SOUND_SPEED_DELAY_S = 6.0


@dataclass
class Faults:
    """Fault knobs; 0 disables each. They apply to every connection and can change at any time."""

    drop_every: int = 0  # close the TCP connection after every N pings sent on it
    stall_every: int = 0  # after every N pings, send nothing for stall_s (connection kept open)
    stall_s: float = 0.0
    garbage_every: int = 0  # send random bytes after every N pings
    latency_s: float = 0.0  # wait this long between rendering a ping and sending it
    mute_status: bool = False  # stop the UDP status broadcast


@dataclass(frozen=True)
class SentPing:
    ping_id: int
    connection: int  # serial number of the TCP connection it went out on
    sent_ns: int  # host monotonic time just after the last byte was handed to the kernel
    crc32: int  # of the whole message, to check it arrived intact


class _Conn:
    """One client connection: its socket, its queue of pings to send and its counters."""

    QUEUE = 8  # pings waiting for a slow (or stalled) client; older ones are dropped, never sent

    def __init__(self, serial: int, sock: socket.socket):
        self.serial = serial
        self.sock = sock
        self.closed = threading.Event()
        self.fired = False
        self.sent = 0
        self.stalled = False
        self._queue: deque[bytes] = deque(maxlen=self.QUEUE)
        self._ready = threading.Condition()

    def put(self, msg: bytes) -> None:
        if self.stalled:
            return  # a stalled device sends nothing; these pings are simply never sent
        with self._ready:
            self._queue.append(msg)
            self._ready.notify()

    def get(self, timeout: float) -> bytes | None:
        with self._ready:
            if not self._queue:
                self._ready.wait(timeout)
            return self._queue.popleft() if self._queue else None


def _is_loopback(host: str) -> bool:
    return host in ("localhost", "") or host.startswith("127.")


class SimulatedSonar:
    """A simulated sonar on (host, port) broadcasting status to status_port (0: no status).

    ``port=0`` picks a free port; read the real one from :attr:`port` after :meth:`start`.
    On a loopback host the status goes to 127.0.0.1:status_port only (never on the LAN).
    """

    def __init__(self, scenario=None, host: str = "127.0.0.1", port: int = 52100, status_port: int = 52102,
                 replay: str | Path | None = None, *, device_id: int = 7892, part_number: int = 1032,
                 status_interval_s: float = 1.0, dummy_interval_s: float = 0.25, faults: Faults | None = None,
                 rate_hz: float | None = None, seed: int = 0, status_host: str | None = None,
                 drop_every: int = 0, stall_every: int = 0, stall_s: float = 0.0, garbage_every: int = 0,
                 latency_s: float = 0.0, sound_speed_delay_s: float = SOUND_SPEED_DELAY_S):
        self.scenario = scenario
        self.host = host
        self._requested_port = int(port)
        self.status_port = int(status_port)
        self.replay = Path(replay) if replay is not None else None
        self.device_id = device_id
        self.part_number = part_number
        self.status_interval_s = status_interval_s
        self.dummy_interval_s = dummy_interval_s
        self.faults = faults or Faults(drop_every, stall_every, stall_s, garbage_every, latency_s)
        self.rate_hz = rate_hz  # test knob: pace pings at this rate instead of the fire's pingRate
        self.seed = seed
        self.sound_speed_delay_s = sound_speed_delay_s  # the device takes ~6 s to apply a new speed of sound
        self.status_host = status_host or ("127.0.0.1" if _is_loopback(host) else "255.255.255.255")
        self.sent: deque[SentPing] = deque(maxlen=200_000)
        self.counters = {"connections": 0, "fires": 0, "pings": 0, "drops": 0, "garbage": 0, "stalls": 0,
                         "status": 0}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._conns: dict[int, _Conn] = {}
        self._wake = threading.Event()
        self._listen: socket.socket | None = None
        self._status_sock: socket.socket | None = None
        self._fire: codec.FireMessage | None = None
        self._sos_used = 1481.0
        self._sos_pending: tuple[float, float] | None = None  # (value, when it takes effect)
        self._ping_id = 1
        self._t0 = time.monotonic()
        self._rng = np.random.default_rng(seed)
        self._replay_pings: list[codec.SimplePing] = []
        self._replay_index = 0
        self._renderer: SonarRenderer | None = None  # built by start() unless replaying
        self._render_lock = threading.Lock()
        self.port = self._requested_port

    # lifecycle ---------------------------------------------------------------
    def start(self) -> "SimulatedSonar":
        if self.replay is not None:
            self._load_replay()
        else:
            self._prepare_renderer()
        ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            ls.bind((self.host, self._requested_port))
        except OSError as exc:
            ls.close()
            raise OSError(f"simulated sonar: cannot listen on {self.host}:{self._requested_port}: {exc}") from None
        ls.listen(4)
        ls.settimeout(0.2)
        self._listen = ls
        self.port = ls.getsockname()[1]
        if self.status_port:
            us = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            if not _is_loopback(self.status_host):
                us.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            self._status_sock = us
        self._spawn(self._accept_loop, "oculus-sim-accept")
        self._spawn(self._pinger_loop, "oculus-sim-pinger")
        if self._status_sock is not None:
            self._spawn(self._status_loop, "oculus-sim-status")
        return self

    def stop(self) -> None:
        self._stop.set()
        with self._lock:
            conns = list(self._conns.values())
        for c in conns:
            c.closed.set()
            try:
                c.sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        # one deadline for all the threads: a stop takes at most 5 s however many are stuck (5 s each
        # made a stop with several busy threads outlast a caller's 30 s wait)
        deadline = time.monotonic() + 5.0
        for t in self._threads:
            t.join(timeout=max(deadline - time.monotonic(), 0.0))
        self._threads.clear()
        for s in (self._listen, self._status_sock):
            if s is not None:
                s.close()
        self._listen = self._status_sock = None

    def __enter__(self) -> "SimulatedSonar":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _spawn(self, target, name: str, *args) -> threading.Thread:
        t = threading.Thread(target=target, name=name, args=args, daemon=True)
        t.start()
        self._threads = [x for x in self._threads if x.is_alive()] + [t]
        return t

    # ping sources ----------------------------------------------------------
    def _load_replay(self) -> None:
        from oaworkstation.sensors.oculus.log import read_pings

        assert self.replay is not None  # start() replays only when a replay file was given
        self._replay_pings = [r.ping for r in read_pings(self.replay)]
        if not self._replay_pings:
            raise ValueError(f"{self.replay}: no pings to replay")

    def _prepare_renderer(self) -> None:
        if self.scenario is None:
            from oaworkstation.sim.scenario import PoolScenario

            self.scenario = PoolScenario.from_preset("pool-calibration", seed=self.seed)
        from oaworkstation.sim.sonar_render import SonarRenderer

        self._renderer = SonarRenderer(self.scenario.world, seed=self.seed)

    def _render(self, req: Requested) -> tuple[np.ndarray, np.ndarray, float]:
        """(samples (n_ranges, n_beams), bearings_deg, range_resolution_m) at the live simulation time."""
        from oaworkstation.sim.sonar_render import SonarRenderConfig

        n_ranges = int(round(req.range_m / req.mode.range_resolution_m))
        config = SonarRenderConfig(mode=req.mode, range_m=req.range_m, n_beams=req.n_beams,
                                   n_ranges=min(n_ranges, 2000) if n_ranges > 2000 else None,
                                   gain_percent=req.gain_percent)
        assert self._renderer is not None  # start() prepared it (no replay file)
        t = self.scenario.live_time()
        with self._render_lock:
            img = self._renderer.render(self.scenario.sonar_to_world(t), config)
        return img.samples(req.data_bits), np.asarray(img.bearings_deg), float(img.range_resolution_m)

    def _next_ping(self) -> bytes:
        """The next ping, rendered and echoed from one snapshot of the fire settings.

        (Taking the settings once here, not when the pinger started waiting, keeps a
        ping's header and image consistent across a settings change.)
        """
        with self._lock:
            ping_id = self._ping_id
            self._ping_id += 1
            now = time.monotonic()
            if self._sos_pending is not None and now >= self._sos_pending[1]:
                self._sos_used = self._sos_pending[0]
                self._sos_pending = None
            sos_used = self._sos_used
            fire = self._fire
        uptime = now - self._t0
        req = requested(fire) if fire is not None else None
        if self._replay_pings:
            src = self._replay_pings[self._replay_index % len(self._replay_pings)]
            self._replay_index += 1
            head = replace(src.header, src_device_id=self.device_id & 0xFFFF)
            ping = replace(src, ping_id=ping_id, header=head,
                           ping_start_time=uptime if src.version == 2 else int(uptime * 1000) & 0xFFFFFFFF)
            return ping.encode()
        assert fire is not None and req is not None
        samples, bearings, res = self._render(req)
        gains = None
        if req.gain_rows:
            # a TVG-like gain word per row (grows with range); samples are already gained
            r = (np.arange(samples.shape[0]) + 0.5) / samples.shape[0]
            gains = np.round(1000.0 * (1.0 + 15.0 * r * r)).astype(np.uint32)
        echo = replace(fire, header=None, ping_rate=GARBAGE_PING_RATE_ECHO, speed_of_sound=sos_used)
        if req.mode.master_mode == 2:
            echo.gain_percent = 40.0 + 0.6 * req.gain_percent  # the device's HF gain echo
        ping = codec.SimplePing.build(
            samples, bearings, res, echo, data_bits=req.data_bits, gains=gains, ping_id=ping_id,
            frequency_hz=req.mode.frequency_hz, speed_of_sound_used=sos_used,
            ping_start_time=uptime if req.version == 2 else int(uptime * 1000) & 0xFFFFFFFF,
            src_device_id=self.device_id & 0xFFFF, msg_version=2 if req.version == 2 else 0,
            temperature_c=20.0 + 0.5 * np.sin(uptime / 60.0), pressure_bar=1.1)
        return ping.encode()

    # network ---------------------------------------------------------------
    def _status_message(self) -> bytes:
        with self._lock:
            connected = bool(self._conns)
        ip = self.host if not _is_loopback(self.host) and self.host != "0.0.0.0" else "127.0.0.1"
        msg = codec.StatusMessage(device_id=self.device_id, part_number=self.part_number,
                                  status=1 if connected else 0, ip_addr=ip, ip_mask="255.255.255.0",
                                  connected_ip_addr="127.0.0.1" if connected else "0.0.0.0",
                                  mac_address=(0x00, 0x11, 0x22, 0x33, 0x44, 0x55),
                                  temperatures=(21.0,) * 8, pressure=1.1,
                                  version_info=(0x02010001, 20200101, 0x02010001, 20200101, 0x0100, 20200101))
        return msg.encode()

    def _status_loop(self) -> None:
        assert self._status_sock is not None
        while not self._stop.is_set():
            if not self.faults.mute_status:
                try:
                    self._status_sock.sendto(self._status_message(), (self.status_host, self.status_port))
                    self.counters["status"] += 1
                except OSError as exc:
                    log.debug("status broadcast failed: %s", exc)
            self._stop.wait(self.status_interval_s)

    def _accept_loop(self) -> None:
        assert self._listen is not None
        while not self._stop.is_set():
            try:
                sock, addr = self._listen.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(0.2)
            with self._lock:
                self.counters["connections"] += 1
                conn = _Conn(self.counters["connections"], sock)
                self._conns[conn.serial] = conn
            self._spawn(self._reader, f"oculus-sim-read{conn.serial}", conn)
            self._spawn(self._sender, f"oculus-sim-send{conn.serial}", conn)

    def _reader(self, conn: "_Conn") -> None:
        parser = StreamParser()
        try:
            while not conn.closed.is_set():
                try:
                    data = conn.sock.recv(65536)
                except socket.timeout:
                    continue
                if not data:
                    break
                for m in parser.feed(data):
                    if m.header.msg_id != codec.MSG_SIMPLE_FIRE:
                        continue
                    try:
                        fire = codec.FireMessage.decode(m.data)
                    except codec.ProtocolError as exc:
                        log.warning("simulated sonar: bad fire message: %s", exc)
                        continue
                    self._on_fire(fire)
                    conn.fired = True
                    self._wake.set()
        except OSError:
            pass
        finally:
            conn.closed.set()

    def _on_fire(self, fire: codec.FireMessage) -> None:
        req = requested(fire)
        with self._lock:
            self.counters["fires"] += 1
            first = self._fire is None
            self._fire = fire
            if first:
                self._sos_used = req.speed_of_sound
            elif abs(req.speed_of_sound - self._sos_used) > 1e-9:
                self._sos_pending = (req.speed_of_sound, time.monotonic() + self.sound_speed_delay_s)

    def _pinger_loop(self) -> None:
        """One ping stream, like the device: each ping is rendered once and queued to every fired client."""
        next_t = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                fire = self._fire
                targets = [c for c in self._conns.values() if c.fired and not c.closed.is_set()]
            req = requested(fire) if fire is not None else None
            rate = self.rate_hz if self.rate_hz else (req.ping_rate_hz if req else 0.0)
            if req is None or rate <= 0 or not targets:
                self._wake.wait(0.05)
                self._wake.clear()
                next_t = time.monotonic()
                continue
            now = time.monotonic()
            if next_t > now and self._stop.wait(next_t - now):
                break
            next_t = max(next_t + 1.0 / rate, time.monotonic() - 1.0 / rate)
            try:
                msg = self._next_ping()
            except Exception:  # a rendering failure must not kill the device
                log.exception("simulated sonar: ping generation failed")
                self._stop.wait(0.5)
                continue
            for c in targets:
                c.put(msg)

    def _sender(self, conn: "_Conn") -> None:
        """Send one client its pings (with the fault knobs) or dummies while it has not fired."""
        sock = conn.sock
        try:
            while not self._stop.is_set() and not conn.closed.is_set():
                with self._lock:
                    fire = self._fire
                standby = fire is None or not conn.fired or (not self.rate_hz and
                                                             requested(fire).ping_rate_hz <= 0)
                msg = conn.get(self.dummy_interval_s)
                if msg is None:
                    if standby:
                        sock.sendall(codec.Header(codec.MSG_DUMMY, 0, 0, self.device_id & 0xFFFF).encode())
                    continue
                f = self.faults
                if f.latency_s > 0:
                    time.sleep(f.latency_s)
                sock.settimeout(10.0)
                sock.sendall(msg)
                t_sent = time.monotonic_ns()
                sock.settimeout(0.2)
                self.sent.append(SentPing(_ping_id_of(msg), conn.serial, t_sent, zlib.crc32(msg)))
                with self._lock:
                    self.counters["pings"] += 1
                conn.sent += 1
                if f.garbage_every and conn.sent % f.garbage_every == 0:
                    sock.sendall(self._rng.integers(0, 256, size=int(self._rng.integers(1, 3000)),
                                                    dtype=np.uint8).tobytes())
                    self.counters["garbage"] += 1
                if f.drop_every and conn.sent % f.drop_every == 0:
                    self.counters["drops"] += 1
                    break
                if f.stall_every and f.stall_s > 0 and conn.sent % f.stall_every == 0:
                    self.counters["stalls"] += 1
                    conn.stalled = True
                    if conn.closed.wait(f.stall_s):
                        break
                    conn.stalled = False
        except OSError as exc:
            log.debug("simulated sonar: connection %d ended: %s", conn.serial, exc)
        finally:
            try:
                sock.shutdown(socket.SHUT_WR)  # FIN after the data already queued: nothing sent is lost
            except OSError:
                pass
            conn.closed.wait(1.0)  # let the client see the end and close its side
            conn.closed.set()
            with self._lock:
                self._conns.pop(conn.serial, None)
            # the reader leaves within its 0.2 s receive timeout; close once it has
            deadline = time.monotonic() + 2.0
            while any(t.name == f"oculus-sim-read{conn.serial}" and t.is_alive() for t in self._threads) \
                    and time.monotonic() < deadline:
                time.sleep(0.02)
            sock.close()

    def info(self) -> dict:
        return {"host": self.host, "port": self.port, "status_port": self.status_port,
                "source": str(self.replay) if self.replay else "simulated pool",
                **({} if self.replay or self.scenario is None else
                   {"preset": self.scenario.preset, "duration_s": float(self.scenario.duration)}),
                "device_id": self.device_id, "pid": os.getpid(), **self.counters}


def _ping_id_of(msg: bytes) -> int:
    """pingId straight from the bytes (v1 at 53, v2 at 89)."""
    h = codec.Header.decode(msg)
    off = codec.FIRE_V2_SIZE if h.msg_version == 2 else codec.FIRE_V1_SIZE
    return int.from_bytes(msg[off:off + 4], "little")
