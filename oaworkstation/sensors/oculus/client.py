"""The live sonar link: discovery, TCP stream, fire messages, watchdog, reconnects, health.

Threads inside, callbacks out, no Qt: ``SonarClient.start()`` runs a status
listener (UDP 52102) and a connection thread that discovers the sonar (when no
host is given), connects to TCP 52100, sends the fire message built from the
settings (and again on every change and every reconnect), parses the stream and
hands each ping to the callbacks as a :class:`ReceivedPing` stamped with the host
receive time on both clocks, beside the sonar's own pingStartTime.

Watchdog (oculus-protocol.md): no status for ``status_timeout_s`` (5 s) marks the
sonar lost; no ping for ``ping_timeout_s`` (10 s) while connected closes the link,
reconnects and fires again. Connection failures back off exponentially up to
``reconnect_max_s``; after a link that was delivering pings the first retry is
immediate, so a dropped connection costs one round trip.
"""

from __future__ import annotations

import abc
import logging
import queue
import socket
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable, Iterator

from oaworkstation.sensors.oculus import codec
from oaworkstation.sensors.oculus.config import fire_from_settings, validate_settings
from oaworkstation.sensors.oculus.discovery import SonarInfo, StatusListener
from oaworkstation.sensors.oculus.log import OculusLogWriter
from oaworkstation.sensors.oculus.stream import StreamParser
from oaworkstation.sensors.oculus.types import ReceivedPing
from oaworkstation.timebase import Stamp

log = logging.getLogger(__name__)

PingCallback = Callable[[ReceivedPing], None]

__all__ = ["ImagingSonar", "ReceivedPing", "SonarClient"]


class ImagingSonar(abc.ABC):
    """The imaging-sonar interface: validating public methods over ``_do_*`` hooks."""

    def __init__(self, settings: dict | None = None):
        self._settings = validate_settings(settings or {})
        self._callbacks: list[PingCallback] = []
        self._cb_lock = threading.Lock()

    def add_ping_callback(self, cb: PingCallback) -> None:
        if not callable(cb):
            raise TypeError("ping callback must be callable")
        with self._cb_lock:
            self._callbacks.append(cb)

    def remove_ping_callback(self, cb: PingCallback) -> None:
        with self._cb_lock:
            self._callbacks = [c for c in self._callbacks if c is not cb]

    def fire(self, **settings: Any) -> dict[str, Any]:
        """The same as :meth:`apply_settings` (the interface's name for sending a fire message)."""
        return self.apply_settings(**settings)

    def pings(self, timeout_s: float | None = None, max_queue: int = 64) -> Iterator[ReceivedPing]:
        """Iterate over pings as they arrive (for scripts); ends after timeout_s without a ping.

        A queue between the capture thread and the caller holds up to max_queue pings;
        older ones are dropped when the caller is slower (the callbacks still get all).
        """
        q: "queue.Queue[ReceivedPing]" = queue.Queue(maxsize=max_queue)

        def put(rp: ReceivedPing) -> None:
            while True:
                try:
                    q.put_nowait(rp)
                    return
                except queue.Full:
                    try:
                        q.get_nowait()
                    except queue.Empty:
                        pass

        self.add_ping_callback(put)
        try:
            while True:
                try:
                    yield q.get(timeout=timeout_s)
                except queue.Empty:
                    return
        finally:
            self.remove_ping_callback(put)

    def current_settings(self) -> dict[str, Any]:
        return dict(self._settings)

    def apply_settings(self, **changes: Any) -> dict[str, Any]:
        """Validate (errors name the key), store and resend the fire message; returns the settings."""
        new = validate_settings(changes, self._settings)
        self._settings = new
        self._do_fire(fire_from_settings(new))
        return dict(new)

    def start(self) -> "ImagingSonar":
        self._do_start()
        return self

    def stop(self) -> None:
        self._do_stop()

    def _deliver(self, rp: ReceivedPing) -> None:
        with self._cb_lock:
            cbs = list(self._callbacks)
        for cb in cbs:
            try:
                cb(rp)
            except Exception:  # a consumer's bug must not kill the capture thread
                log.exception("ping callback failed")

    @abc.abstractmethod
    def _do_start(self) -> None: ...

    @abc.abstractmethod
    def _do_stop(self) -> None: ...

    @abc.abstractmethod
    def _do_fire(self, fire: codec.FireMessage) -> None: ...

    @abc.abstractmethod
    def health(self) -> dict: ...


class SonarClient(ImagingSonar):
    """An Oculus sonar over its native protocol (host=None: the first sonar discovered by UDP)."""

    def __init__(self, host: str | None = None, port: int = 52100, status_port: int = 52102,
                 settings: dict | None = None, *, record: str | Path | OculusLogWriter | None = None,
                 status_timeout_s: float | None = None, ping_timeout_s: float | None = None,
                 reconnect_max_s: float | None = None, connect_timeout_s: float = 2.0, listen_status: bool = True):
        super().__init__(settings)
        s = self._settings
        self.host = host or None
        self.port = int(port)
        self.status_port = int(status_port)
        self.status_timeout_s = float(status_timeout_s if status_timeout_s is not None else s["status_timeout_s"])
        self.ping_timeout_s = float(ping_timeout_s if ping_timeout_s is not None else s["ping_timeout_s"])
        self.reconnect_max_s = float(reconnect_max_s if reconnect_max_s is not None else s["reconnect_max_s"])
        self.connect_timeout_s = connect_timeout_s
        self.listen_status = listen_status and self.status_port > 0
        self._record_arg = record
        self._writer: OculusLogWriter | None = None
        self._own_writer = False
        self._listener: StatusListener | None = None
        self._thread: threading.Thread | None = None
        self._stop_evt = threading.Event()
        self._sock: socket.socket | None = None
        self._sock_lock = threading.Lock()
        self._state = "stopped"
        self._sonar: SonarInfo | None = None
        self._rates: deque[int] = deque(maxlen=64)
        self._counters = {"pings": 0, "bytes": 0, "malformed": 0, "garbage_bytes": 0, "dummy": 0, "unknown": 0,
                          "reconnects": 0, "connections": 0, "connect_failures": 0, "watchdog_reconnects": 0,
                          "fires_sent": 0, "ping_gaps": 0}
        self._last_ping_id: int | None = None
        self._last_ping_ns: int | None = None
        self._last_error = ""
        self._status_callbacks: list[Callable[[SonarInfo], None]] = []

    # lifecycle ---------------------------------------------------------------
    def _do_start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("sonar client already started")
        if isinstance(self._record_arg, OculusLogWriter):
            self._writer = self._record_arg
        elif self._record_arg is not None:
            self._writer = OculusLogWriter(self._record_arg, append=True)  # stop/start continues the file
            self._own_writer = True
        if self.listen_status:
            try:
                self._listener = StatusListener(self.status_port, self._on_status).start()
            except OSError as exc:
                if self.host is None:
                    raise
                log.warning("%s; continuing without status (watchdog on pings only)", exc)
                self._listener = None
        self._stop_evt.clear()
        self._state = "discovering" if self.host is None else "connecting"
        self._thread = threading.Thread(target=self._run, name="oculus-client", daemon=True)
        self._thread.start()

    def _do_stop(self) -> None:
        self._stop_evt.set()
        self._close_socket()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._listener is not None:
            self._listener.stop()
            self._listener = None
        if self._writer is not None and self._own_writer:
            self._writer.close()
        self._writer = None
        self._state = "stopped"

    def __enter__(self) -> "SonarClient":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # public views ------------------------------------------------------------
    @property
    def state(self) -> str:
        return self._state

    @property
    def sonar(self) -> SonarInfo | None:
        """The sonar we talk to, as last seen in its status broadcast."""
        if self._listener is not None and self._sonar is not None:
            return self._listener.sonars.get(self._sonar.device_id, self._sonar)
        return self._sonar

    def sonars(self) -> list[SonarInfo]:
        return self._listener.seen() if self._listener else []

    def health(self) -> dict:
        now_ns = time.monotonic_ns()
        stamps = list(self._rates)
        rate = 0.0
        if len(stamps) >= 2 and now_ns - stamps[-1] < 2e9:
            rate = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) * 1e-9)
        status_age = None
        if self._listener is not None and self._listener.last_status is not None:
            status_age = time.monotonic() - self._listener.last_status
        h: dict[str, Any] = dict(self._counters)
        h.update({"ping_rate_hz": rate, "state": self._state,
                  "sonar_lost": status_age is not None and status_age > self.status_timeout_s,
                  "status_age_s": status_age,
                  "last_ping_age_s": None if self._last_ping_ns is None else (now_ns - self._last_ping_ns) * 1e-9,
                  "host": self.host, "port": self.port, "last_error": self._last_error})
        return h

    def wait_for_pings(self, n: int, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self._counters["pings"] >= n:
                return True
            time.sleep(0.01)
        return self._counters["pings"] >= n

    def add_status_callback(self, cb: Callable[[SonarInfo], None]) -> None:
        """cb(SonarInfo) for every status broadcast heard (temperatures, alarms, connected IP)."""
        if not callable(cb):
            raise TypeError("status callback must be callable")
        self._status_callbacks.append(cb)

    def _on_status(self, info: SonarInfo) -> None:
        for cb in list(self._status_callbacks):
            try:
                cb(info)
            except Exception:
                log.exception("status callback failed")

    # fire ----------------------------------------------------------------------
    def _do_fire(self, fire: codec.FireMessage) -> None:
        with self._sock_lock:
            sock = self._sock
            if sock is None:
                return  # sent on (re)connection
            dst = self._sonar.device_id & 0xFFFF if self._sonar else 0
            try:
                sock.sendall(fire.encode(0, dst))
                self._counters["fires_sent"] += 1
            except OSError as exc:
                self._last_error = f"fire: {exc}"

    # connection thread --------------------------------------------------------
    def _close_socket(self) -> None:
        with self._sock_lock:
            sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            sock.close()

    def _target(self) -> str | None:
        if self.host is not None:
            return self.host
        if self._listener is None:
            return None
        seen = self._listener.seen(within_s=self.status_timeout_s)
        if not seen:
            return None
        self._sonar = seen[0]
        return seen[0].ip

    def _run(self) -> None:
        attempt = 0
        ever_connected = False
        while not self._stop_evt.is_set():
            host = self._target()
            if host is None:
                self._state = "discovering"
                self._stop_evt.wait(0.05)
                continue
            if self._listener is not None and self._sonar is None:
                infos = [i for i in self._listener.seen() if i.ip == host]
                self._sonar = infos[0] if infos else None
            self._state = "connecting"
            try:
                sock = socket.create_connection((host, self.port), timeout=self.connect_timeout_s)
            except OSError as exc:
                self._counters["connect_failures"] += 1
                self._last_error = f"connect {host}:{self.port}: {exc}"
                delay = min(self.reconnect_max_s, 0.1 * 2 ** attempt)
                attempt += 1
                self._state = "reconnecting"
                self._stop_evt.wait(delay)
                continue
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(0.2)
            with self._sock_lock:
                self._sock = sock
            self._counters["connections"] += 1
            if ever_connected:
                self._counters["reconnects"] += 1
            ever_connected = True
            self._state = "connected"
            self._do_fire(fire_from_settings(self._settings))
            got = self._stream(sock)
            self._close_socket()
            if self._stop_evt.is_set():
                break
            self._state = "reconnecting"
            if got:
                attempt = 0  # the link was good: retry at once
            else:
                self._stop_evt.wait(min(self.reconnect_max_s, 0.1 * 2 ** attempt))
                attempt += 1

    def _stream(self, sock: socket.socket) -> bool:
        """Read until the link ends or the watchdog fires; True when pings arrived."""
        parser = StreamParser()
        last_data = time.monotonic()
        pings_here = 0
        buf = bytearray(1 << 20)
        view = memoryview(buf)
        while not self._stop_evt.is_set():
            try:
                n = sock.recv_into(view)
            except socket.timeout:
                n = -1
            except OSError as exc:
                self._last_error = f"receive: {exc}"
                break
            now = time.monotonic()
            if n == 0:
                self._last_error = "connection closed by the sonar"
                break
            if n < 0:
                if now - last_data > self.ping_timeout_s:
                    self._counters["watchdog_reconnects"] += 1
                    self._last_error = f"no ping for {self.ping_timeout_s:g} s: reconnecting"
                    log.warning("sonar watchdog: %s", self._last_error)
                    break
                self._update_lost_state()
                continue
            stamp = Stamp(time.monotonic_ns(), time.time_ns())
            self._counters["bytes"] += n
            if self._settings["ping_rate"] == "standby":
                last_data = now  # in standby only dummies come: any data shows the link is alive
            before = (parser.stats.malformed, parser.stats.garbage_bytes, parser.stats.dummy,
                      parser.stats.unknown)
            msgs = parser.feed(view[:n])
            st = parser.stats
            self._counters["malformed"] += st.malformed - before[0]
            self._counters["garbage_bytes"] += st.garbage_bytes - before[1]
            self._counters["dummy"] += st.dummy - before[2]
            self._counters["unknown"] += st.unknown - before[3]
            for m in msgs:
                if self._writer is not None:
                    try:
                        self._writer.write_message(m.data, stamp)
                    except (OSError, ValueError) as exc:
                        self._last_error = f"recording: {exc}"
                if m.header.msg_id != codec.MSG_SIMPLE_PING_RESULT:
                    continue
                ping = m.decode()
                assert isinstance(ping, codec.SimplePing)
                last_data = now
                pings_here += 1
                self._on_ping(ping, stamp, m.data)
        return pings_here > 0

    def _update_lost_state(self) -> None:
        h_age = None
        if self._listener is not None and self._listener.last_status is not None:
            h_age = time.monotonic() - self._listener.last_status
        if h_age is not None and h_age > self.status_timeout_s:
            self._state = "lost"
        elif self._state == "lost":
            self._state = "connected"

    def _on_ping(self, ping: codec.SimplePing, stamp: Stamp, raw: bytes | bytearray) -> None:
        c = self._counters
        if self._last_ping_id is not None and ping.ping_id > self._last_ping_id + 1:
            c["ping_gaps"] += ping.ping_id - self._last_ping_id - 1
        self._last_ping_id = ping.ping_id
        self._last_ping_ns = stamp.monotonic_ns
        self._rates.append(stamp.monotonic_ns)
        c["pings"] += 1
        self._state = "streaming"
        self._deliver(ReceivedPing(ping, stamp, raw))
