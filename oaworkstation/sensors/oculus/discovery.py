"""UDP discovery: listen for the sonars' status broadcasts on port 52102.

Each sonar broadcasts an OculusStatusMsg about once a second. We list every
sonar seen with the address its datagrams come from (reachable even when the
ipAddr it reports sits on another subnet, a common complaint with other
drivers), its device id, part number, model name and decoded status bits.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from dataclasses import dataclass
from typing import Callable

from oaworkstation.sensors.oculus import codec

log = logging.getLogger(__name__)

DEFAULT_STATUS_PORT = 52102


@dataclass
class SonarInfo:
    ip: str  # where the status datagrams come from (what we connect to)
    status_ip: str  # ipAddr as the sonar reports it
    device_id: int
    src_device_id: int  # header srcDeviceId: pings must carry the same id
    part_number: int
    model: str
    status_word: int
    status: dict
    last_seen: float  # host monotonic seconds
    message: codec.StatusMessage

    def as_dict(self) -> dict:
        return {"ip": self.ip, "status_ip": self.status_ip, "device_id": self.device_id,
                "part_number": self.part_number, "model": self.model, "status_word": self.status_word,
                "status": self.status, "ip_mask": self.message.ip_mask,
                "connected_ip": self.message.connected_ip_addr,
                "mac": ":".join(f"{b:02x}" for b in self.message.mac_address)}


def _bind_status_socket(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    if hasattr(socket, "SO_REUSEPORT"):
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        except OSError:
            pass
    try:
        s.bind(("", port))
    except OSError as exc:
        s.close()
        raise OSError(f"cannot listen for sonar status on UDP port {port}: {exc}") from None
    s.settimeout(0.2)
    return s


class StatusListener:
    """A thread collecting status broadcasts; :attr:`sonars` maps device id -> SonarInfo."""

    def __init__(self, port: int = DEFAULT_STATUS_PORT, callback: Callable[[SonarInfo], None] | None = None):
        self.port = port
        self.callback = callback
        self.sonars: dict[int, SonarInfo] = {}
        self.messages = 0
        self.malformed = 0
        self.last_status: float | None = None
        self._sock: socket.socket | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def start(self) -> "StatusListener":
        self._sock = _bind_status_socket(self.port)
        self._thread = threading.Thread(target=self._run, name="oculus-status", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def seen(self, within_s: float | None = None) -> list[SonarInfo]:
        now = time.monotonic()
        with self._lock:
            infos = list(self.sonars.values())
        return [i for i in infos if within_s is None or now - i.last_seen <= within_s]

    def _run(self) -> None:
        assert self._sock is not None
        while not self._stop.is_set():
            try:
                data, addr = self._sock.recvfrom(4096)
            except socket.timeout:
                continue
            except OSError:
                return
            info = parse_status_datagram(data, addr[0])
            if info is None:
                self.malformed += 1
                continue
            with self._lock:
                self.messages += 1
                self.last_status = info.last_seen
                self.sonars[info.device_id] = info
            if self.callback is not None:
                try:
                    self.callback(info)
                except Exception:  # a consumer's bug must not stop discovery
                    log.exception("status callback failed")


def parse_status_datagram(data: bytes, source_ip: str) -> SonarInfo | None:
    """A SonarInfo from one datagram, or None when it is not an Oculus status message."""
    try:
        msg = codec.StatusMessage.decode(data)
    except codec.ProtocolError:
        return None
    assert msg.header is not None
    return SonarInfo(source_ip, msg.ip_addr, msg.device_id, msg.header.src_device_id, msg.part_number, msg.model,
                     msg.status, msg.status_bits(), time.monotonic(), msg)


def discover(status_port: int = DEFAULT_STATUS_PORT, timeout_s: float = 3.0, first: bool = False) -> list[SonarInfo]:
    """Every sonar heard within timeout_s (with first=True: return as soon as one is heard)."""
    listener = StatusListener(status_port).start()
    try:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if first and listener.sonars:
                break
            time.sleep(0.02)
        return listener.seen()
    finally:
        listener.stop()
