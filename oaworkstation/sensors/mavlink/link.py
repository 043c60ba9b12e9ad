"""The workstation's link to the vehicle: telemetry, link health and parameters over MAVLink.

:class:`VehicleLink` owns a pymavlink connection (any connection string
pymavlink takes: ``udpin:0.0.0.0:14550`` as QGroundControl listens,
``udpout:HOST:PORT``, ``tcp:HOST:PORT``, a serial device, or a ``.tlog`` file,
replayed). A receive thread decodes the vehicle's messages into a
:class:`VehicleState` (only the vehicle's own system and component count, see
``state.StateDecoder``), sends the ground-station HEARTBEAT at 1 Hz, asks for
message rates with MAV_CMD_SET_MESSAGE_INTERVAL when the vehicle appears (and
again after a link loss), and declares the link lost when no vehicle HEARTBEAT
came for ``link_timeout_s``. The parameter protocol (read all with re-requests
of missing indices, read one, set with confirmation) runs in the caller's
thread and waits on what the receive thread hears.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from oaworkstation.sensors.mavlink.state import StateDecoder, VehicleState
from oaworkstation.sensors.mavlink.tlog import TlogReader, TlogWriter, packet_length

M = mavlink2
GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = M.MAV_COMP_ID_MISSIONPLANNER  # 190, as QGroundControl
DEFAULT_MESSAGE_RATES_HZ: dict[str, float] = {
    "ATTITUDE": 10.0, "VFR_HUD": 5.0, "GLOBAL_POSITION_INT": 5.0, "SYS_STATUS": 2.0,
    "BATTERY_STATUS": 2.0, "SCALED_PRESSURE2": 5.0,
}
_VEHICLE_REPLIES = frozenset({"PARAM_VALUE", "COMMAND_ACK"})
_INT_TYPES = {M.MAV_PARAM_TYPE_UINT8, M.MAV_PARAM_TYPE_INT8, M.MAV_PARAM_TYPE_UINT16, M.MAV_PARAM_TYPE_INT16,
              M.MAV_PARAM_TYPE_UINT32, M.MAV_PARAM_TYPE_INT32}


class LinkError(Exception):
    """The link cannot do what was asked (no vehicle, a closed link, a read-only replay)."""


class ParamError(LinkError):
    """A parameter read or write the vehicle did not answer or confirm; the message says which."""


@dataclass
class ParamInfo:
    value: float
    type: int
    index: int

    @property
    def typed_value(self) -> float | int:
        return int(round(self.value)) if self.type in _INT_TYPES else self.value


def _float32(x: float) -> float:
    return float(np.float32(x))


def _param_name(param_id: Any) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", "replace")
    return str(param_id).rstrip("\x00")


def _quiet_pymavlink(mavutil: Any) -> None:
    """Send pymavlink's print() calls ("Connection refused sleeping", reconnect notes) to logging.

    mavutil prints from its connection and receive code straight to stdout, where
    `oaw vehicle listen` writes its JSON lines. Shadowing the module's ``print``
    builtin is thread-safe (unlike swapping sys.stdout) and reaches every call site.
    """
    if getattr(mavutil, "print", None) is not _pymavlink_print:
        mavutil.print = _pymavlink_print


def _pymavlink_print(*values: Any, **_kwargs: Any) -> None:
    import logging

    logging.getLogger("pymavlink").info(" ".join(str(v) for v in values))


def is_tlog_connection(connection: str | os.PathLike) -> bool:
    """A recorded .tlog file (replayed) rather than a live connection string."""
    return str(connection).lower().endswith(".tlog")


class VehicleLink:
    """Live vehicle link with a thread inside and callbacks out (Qt-free).

    ``vehicle_system`` None locks on to the first autopilot HEARTBEAT.
    ``message_rates_hz`` maps message names to the rate to ask for (0 = leave
    the vehicle's default). ``record`` names a .tlog to which every packet
    heard and sent is appended. For a .tlog ``connection``, ``realtime``
    paces the replay at the recorded speed (False: as fast as it decodes).
    """

    def __init__(self, connection: str = "udpin:0.0.0.0:14550", *, vehicle_system: int | None = None,
                 heartbeat_hz: float = 1.0, link_timeout_s: float = 3.0,
                 message_rates_hz: dict[str, float] | None = None, record: str | os.PathLike | None = None,
                 realtime: bool = True, baud: int = 115200):
        self.connection = str(connection)
        self.heartbeat_hz = float(heartbeat_hz)
        self.link_timeout_s = float(link_timeout_s)
        self.message_rates_hz = dict(DEFAULT_MESSAGE_RATES_HZ if message_rates_hz is None else message_rates_hz)
        for name in self.message_rates_hz:
            if f"MAVLINK_MSG_ID_{name}" not in vars(M):
                raise ValueError(f"message_rates_hz: unknown MAVLink message {name!r}")
        self.realtime = realtime
        self.baud = baud
        self.is_replay = is_tlog_connection(connection)
        self._decoder = StateDecoder(vehicle_system=vehicle_system)
        self._record_path = Path(record) if record is not None else None
        self._recorder: TlogWriter | None = None
        self._owns_recorder = False  # True: opened by start_recording, so ours to close
        self._rec_lock = threading.Lock()
        self._conn: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._send_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._cv = threading.Condition()
        self._callbacks: list[Callable[[VehicleState], None]] = []
        self._link_callbacks: list[Callable[[str], None]] = []
        # link health
        self._link_state = "waiting"
        self._last_vehicle_hb: float | None = None  # on the link clock (monotonic, or file time in replay)
        self._packets = 0
        self._bad_packets = 0
        self._vehicle_messages = 0
        self._states = 0
        self._losses = 0
        self._recoveries = 0
        self._rate_marks: deque[tuple[float, int]] = deque(maxlen=16)  # (monotonic, vehicle_messages)
        self._last_seq: int | None = None
        self._seq_lost = 0  # gaps in the vehicle's sequence numbers
        self._interval_pending: dict[str, tuple[float, int]] = {}  # name -> (sent at, tries)
        self.interval_results: dict[str, int] = {}  # name -> MAV_RESULT of the COMMAND_ACK
        self._next_heartbeat = 0.0
        self._local_address: tuple[str, int] | None = None
        self._replay_reader: TlogReader | None = None
        self._replay_error: str | None = None
        self.last_param_rerequests = 0
        self.replay_finished = threading.Event()
        # parameters
        self._params: dict[str, ParamInfo] = {}
        self._param_count: int | None = None
        self._param_indices: set[int] = set()
        self._param_seq: dict[str, int] = {}
        self._param_events = 0
        self._last_param_time = 0.0

    @classmethod
    def from_settings(cls, settings: Any, **overrides: Any) -> "VehicleLink":
        """A link configured from the ``vehicle.*`` settings (see params.py)."""
        rate = float(settings["vehicle.telemetry_rate_hz"])
        rates = dict(DEFAULT_MESSAGE_RATES_HZ)
        rates["ATTITUDE"] = rate
        rates["VFR_HUD"] = min(rate, DEFAULT_MESSAGE_RATES_HZ["VFR_HUD"])
        kwargs: dict[str, Any] = {
            "heartbeat_hz": settings["vehicle.heartbeat_hz"], "link_timeout_s": settings["vehicle.link_timeout_s"],
            "vehicle_system": settings["vehicle.vehicle_system"] or None, "message_rates_hz": rates}
        connection = overrides.pop("connection", settings["vehicle.connection"])
        kwargs.update(overrides)
        return cls(connection, **kwargs)

    # lifecycle -------------------------------------------------------------------
    def start(self) -> "VehicleLink":
        if self._thread is not None:
            return self
        self._stop.clear()
        if self.is_replay:
            path = Path(self.connection)
            if not path.is_file():
                raise LinkError(f"{path}: no such tlog")
            self._replay_reader = TlogReader(path)
            target = self._run_replay
        else:
            from pymavlink import mavutil

            _quiet_pymavlink(mavutil)
            try:
                self._conn = mavutil.mavlink_connection(
                    self.connection, source_system=GCS_SYSTEM_ID, source_component=GCS_COMPONENT_ID,
                    dialect="ardupilotmega", robust_parsing=True, autoreconnect=True, baud=self.baud)
            except ImportError as exc:  # pymavlink's serial support needs pyserial
                raise LinkError(f"cannot open MAVLink connection {self.connection!r}: {exc} "
                                "(serial links need the pyserial package)") from None
            except Exception as exc:  # bad address, busy port, missing serial device
                raise LinkError(f"cannot open MAVLink connection {self.connection!r}: {exc}") from None
            port = getattr(self._conn, "port", None)
            if port is not None and hasattr(port, "getsockname"):
                try:
                    self._local_address = port.getsockname()
                except OSError:
                    pass
            target = self._run_live
        if self._record_path is not None:  # only once the connection is open: no empty tlog on failure
            self.start_recording(self._record_path)
        self._thread = threading.Thread(target=target, name="vehicle-link", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
            self._thread = None
        if self._conn is not None:
            try:
                self._conn.close()
            except Exception:
                pass
            self._conn = None
        self.stop_recording()

    def __enter__(self) -> "VehicleLink":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # recording -------------------------------------------------------------------------
    def start_recording(self, path: str | os.PathLike) -> None:
        """Append every packet heard and sent to the .tlog ``path`` (until :meth:`stop_recording`)."""
        writer = TlogWriter(path, append=True)
        with self._rec_lock:
            old, self._recorder = self._recorder, writer
            owned, self._owns_recorder = self._owns_recorder, True
        if old is not None and owned:
            old.close()

    def set_recorder(self, writer: TlogWriter | None) -> None:
        """Append every packet to ``writer`` (owned and closed by the caller), or stop with None.

        For a recorder that manages the session's files itself (the GUI's); a writer
        started by :meth:`start_recording` is closed when replaced.
        """
        with self._rec_lock:
            old, self._recorder = self._recorder, writer
            owned, self._owns_recorder = self._owns_recorder, False
        if old is not None and owned and old is not writer:
            old.close()

    def stop_recording(self) -> None:
        with self._rec_lock:
            old, self._recorder = self._recorder, None
            owned, self._owns_recorder = self._owns_recorder, False
        if old is not None and owned:
            old.close()

    @property
    def recording(self) -> Path | None:
        rec = self._recorder
        return rec.path if rec is not None else None

    def _record(self, raw: bytes, time_unix: float) -> None:
        with self._rec_lock:
            if self._recorder is not None and raw:
                self._recorder.write(raw, time_unix)

    @property
    def local_address(self) -> tuple[str, int] | None:
        """(host, port) of the local UDP socket (the port bound for ``udpin:127.0.0.1:0``)."""
        return self._local_address

    # observers -------------------------------------------------------------------------
    @property
    def state(self) -> VehicleState:
        """The latest vehicle state (a copy, updated by every vehicle message)."""
        with self._state_lock:
            return self._decoder.state.copy()

    def add_state_callback(self, cb: Callable[[VehicleState], None]) -> None:
        """``cb(state)`` from the link thread after each vehicle ATTITUDE; keep it short."""
        self._callbacks.append(cb)

    def add_link_callback(self, cb: Callable[[str], None]) -> None:
        """``cb(link_state)`` on every change: 'connected', 'lost', 'finished'."""
        self._link_callbacks.append(cb)

    @property
    def packets_received(self) -> int:
        """Packets heard so far, good and bad (cheap, for polling)."""
        return self._packets + self._bad_packets

    @property
    def vehicle_system(self) -> int | None:
        return self._decoder.vehicle_system if self._decoder.locked else None

    def health(self) -> dict[str, Any]:
        """Link state and counters for the GUI's status bar."""
        now = time.monotonic()
        marks = list(self._rate_marks)
        rate = 0.0
        if marks:
            t_old, n_old = next(((t, n) for t, n in marks if now - t <= 2.5), marks[-1])
            if now - t_old > 0.2:
                rate = (self._vehicle_messages - n_old) / (now - t_old)
        age = None
        if self._last_vehicle_hb is not None:
            age = (self._clock() - self._last_vehicle_hb)
        rs = self._replay_reader.stats if self._replay_reader is not None else None
        return {
            "state": self._link_state,
            "connection": self.connection,
            "vehicle_system": self.vehicle_system,
            "packets": self._packets,
            "vehicle_messages": self._vehicle_messages,
            "ignored_messages": self._decoder.ignored,
            "bad_packets": self._bad_packets + (rs.bad_packets if rs else 0),
            "dropped": self._seq_lost,
            "message_rate_hz": rate,
            "states": self._states,
            "heartbeat_age_s": age,
            "losses": self._losses,
            "recoveries": self._recoveries,
            "message_intervals": dict(self.interval_results),
            "truncated": bool(rs.truncated) if rs else False,
            "error": self._replay_error,
        }

    # receive side ---------------------------------------------------------------------
    def _clock(self) -> float:
        if self.is_replay:
            return self._decoder.state.time_unix
        return time.monotonic()

    def _set_link_state(self, new: str) -> None:
        if new == self._link_state:
            return
        old, self._link_state = self._link_state, new
        if new == "lost":
            self._losses += 1
        elif new == "connected" and old == "lost":
            self._recoveries += 1
        for cb in list(self._link_callbacks):
            try:
                cb(new)
            except Exception:  # an observer's bug must not stop the link
                pass

    def _on_message(self, msg: Any, time_unix: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self._bad_packets += 1
            return
        self._packets += 1
        if self._recorder is not None:
            self._record(msg.get_msgbuf(), time_unix)
        dec = self._decoder
        with self._state_lock:
            snapshot = dec.feed(msg, time_unix)
        if not dec.last_accepted:
            # PARAM_VALUE and COMMAND_ACK are not folded into the state: the locked vehicle's only
            if mtype not in _VEHICLE_REPLIES or not dec.locked or msg.get_srcSystem() != dec.vehicle_system \
                    or msg.get_srcComponent() != dec.vehicle_component:
                return
        self._vehicle_messages += 1
        seq = msg.get_seq()
        if self._last_seq is not None:
            self._seq_lost += (seq - self._last_seq - 1) % 256
        self._last_seq = seq
        if mtype == "HEARTBEAT":
            self._last_vehicle_hb = self._clock()
            if self._link_state != "connected":
                self._set_link_state("connected")
                if not self.is_replay:
                    self._request_intervals()
        elif mtype == "PARAM_VALUE":
            self._on_param_value(msg)
        elif mtype == "COMMAND_ACK" and msg.command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._on_interval_ack(msg)
        if snapshot is not None:
            self._states += 1
            for cb in self._callbacks:
                try:
                    cb(snapshot)
                except Exception:  # an observer's bug must not stop the link
                    pass

    def _run_live(self) -> None:
        """Read what the transport has, parse it with pymavlink's stream parser, fold it in."""
        from pymavlink import mavutil

        conn = self._conn
        parse = conn.mav.parse_buffer
        if isinstance(conn, mavutil.mavudp):  # datagrams hold whole packets: frame them, decode directly
            parse = self._datagram_parser(conn.mav)
        while not self._stop.is_set():
            try:
                conn.select(0.05)
            except Exception:
                time.sleep(0.05)
            for _ in range(512):  # drain what is there, then do the periodic work
                try:
                    data = conn.recv(4096)
                except Exception:  # a serial device unplugged, a TCP reset: pymavlink reconnects
                    time.sleep(0.05)
                    break
                if not data:
                    break
                now = time.time()
                for msg in parse(data) or ():
                    self._on_message(msg, now)
            self._periodic()

    @staticmethod
    def _datagram_parser(mav: Any) -> Callable[[bytes], list]:
        """Parse a UDP datagram by MAVLink framing (2x pymavlink's byte-wise parser).

        A datagram that does not frame cleanly goes to pymavlink's stream parser,
        which resynchronises and reports BAD_DATA.
        """
        decode = mav.decode
        stream = mav.parse_buffer
        bad = M.MAVLink_bad_data

        def parse(data: bytes) -> list:
            out: list = []  # pymavlink messages (its classes are untyped)
            n = len(data)
            pos = 0
            while pos < n:
                length = packet_length(data, pos) if n - pos >= 3 else 0
                if not length or pos + length > n:
                    out.extend(stream(bytes(data[pos:])) or ())
                    break
                try:
                    out.append(decode(bytearray(data[pos:pos + length])))
                except Exception as exc:  # bad CRC, unknown id
                    out.append(bad(bytearray(data[pos:pos + length]), str(exc)))
                pos += length
            return out

        return parse

    def _periodic(self) -> None:
        now = time.monotonic()
        if not self._rate_marks or now - self._rate_marks[-1][0] >= 0.25:
            self._rate_marks.append((now, self._vehicle_messages))
        if self.heartbeat_hz > 0 and now >= self._next_heartbeat:
            self._next_heartbeat = now + 1.0 / self.heartbeat_hz
            self._send(self._conn.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 192, 0,
                                                       M.MAV_STATE_ACTIVE))
        if self._link_state == "connected" and self._last_vehicle_hb is not None \
                and now - self._last_vehicle_hb > self.link_timeout_s:
            self._set_link_state("lost")
        for name, (sent, tries) in list(self._interval_pending.items()):
            if now - sent > 1.0:
                if tries >= 3:
                    self._interval_pending.pop(name, None)
                    self.interval_results.setdefault(name, -1)  # never acknowledged
                else:
                    self._send_interval(name, tries + 1)

    def _run_replay(self) -> None:
        reader = self._replay_reader
        assert reader is not None
        t0_file: float | None = None
        t0_wall = time.monotonic()
        try:
            for t, msg in reader.messages():
                if self._stop.is_set():
                    return
                if self.realtime:
                    if t0_file is None:
                        t0_file = t
                    delay = (t - t0_file) - (time.monotonic() - t0_wall)
                    if delay > 0 and self._stop.wait(delay):
                        return
                self._on_message(msg, t)
                if self._packets % 256 == 0:
                    now = time.monotonic()
                    if not self._rate_marks or now - self._rate_marks[-1][0] >= 0.25:
                        self._rate_marks.append((now, self._vehicle_messages))
                if self._link_state == "connected" and self._last_vehicle_hb is not None \
                        and t - self._last_vehicle_hb > self.link_timeout_s:
                    self._set_link_state("lost")
        except Exception as exc:  # an unreadable file: say so in health
            self._replay_error = str(exc)
        finally:
            self._set_link_state("finished")
            self.replay_finished.set()

    # send side ------------------------------------------------------------------------------
    def _send(self, msg: Any) -> None:
        if self._conn is None:
            raise LinkError("the link is not started (or is a tlog replay)")
        with self._send_lock:
            try:
                self._conn.mav.send(msg)
            except OSError:  # UDP: no peer yet; the next heartbeat tries again
                return
            if self._recorder is not None:
                self._record(msg.get_msgbuf(), time.time())

    def _target(self) -> tuple[int, int]:
        if not self._decoder.locked:
            raise LinkError("no vehicle heard yet (no autopilot HEARTBEAT)")
        return self._decoder.vehicle_system, self._decoder.vehicle_component  # type: ignore[return-value]

    def _request_intervals(self) -> None:
        for name, hz in self.message_rates_hz.items():
            if hz > 0:
                self._send_interval(name, 1)

    def _send_interval(self, name: str, tries: int) -> None:
        sysid, compid = self._target()
        msg_id = getattr(M, f"MAVLINK_MSG_ID_{name}")
        interval_us = 1e6 / self.message_rates_hz[name]
        self._interval_pending[name] = (time.monotonic(), tries)
        self._send(self._conn.mav.command_long_encode(sysid, compid, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                      msg_id, interval_us, 0, 0, 0, 0, 0))

    def _on_interval_ack(self, msg: Any) -> None:
        # the ACK does not say which message it was for; the oldest pending one it is
        if not self._interval_pending:
            return
        name = min(self._interval_pending, key=lambda n: self._interval_pending[n][0])
        self._interval_pending.pop(name, None)
        self.interval_results[name] = int(msg.result)

    def request_message_interval(self, name: str, rate_hz: float) -> None:
        """Ask the vehicle to send ``name`` at ``rate_hz`` (0: its default, <0: stop)."""
        if f"MAVLINK_MSG_ID_{name}" not in vars(M):
            raise ValueError(f"unknown MAVLink message {name!r}")
        sysid, compid = self._target()
        interval = 0.0 if rate_hz == 0 else (-1.0 if rate_hz < 0 else 1e6 / rate_hz)
        self._send(self._conn.mav.command_long_encode(sysid, compid, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                      getattr(M, f"MAVLINK_MSG_ID_{name}"), interval,
                                                      0, 0, 0, 0, 0))

    # parameters ------------------------------------------------------------------------------
    def _on_param_value(self, msg: Any) -> None:
        name = _param_name(msg.param_id)
        with self._cv:
            info = ParamInfo(float(msg.param_value), int(msg.param_type), int(msg.param_index))
            old = self._params.get(name)
            if info.index == 65535 and old is not None:  # the reply to a PARAM_SET carries no index
                info.index = old.index
            self._params[name] = info
            if 0 <= msg.param_index < 65535:
                self._param_indices.add(int(msg.param_index))
            if msg.param_count not in (0, 65535):
                self._param_count = int(msg.param_count)
            self._param_seq[name] = self._param_seq.get(name, 0) + 1
            self._param_events += 1
            self._last_param_time = time.monotonic()
            self._cv.notify_all()

    @property
    def params(self) -> dict[str, float | int]:
        """Every parameter heard so far (typed: int for integer parameters)."""
        with self._cv:
            return {n: p.typed_value for n, p in self._params.items()}

    def param_info(self, name: str) -> ParamInfo | None:
        with self._cv:
            return self._params.get(name)

    def _wait_vehicle(self, timeout: float) -> None:
        end = time.monotonic() + timeout
        while not self._decoder.locked and time.monotonic() < end and not self._stop.is_set():
            time.sleep(0.02)
        self._target()  # raises if still none

    def _check_live(self, what: str) -> None:
        if self._thread is None:
            raise LinkError(f"{what}: the link is not started")
        if self.is_replay:
            raise ParamError(f"{what}: {self.connection} is a tlog replay (read-only)")

    def request_all_params(self, timeout: float = 30.0) -> dict[str, float | int]:
        """Read every parameter (PARAM_REQUEST_LIST, then PARAM_REQUEST_READ for missing indices)."""
        if self.is_replay:
            from oaworkstation.sensors.mavlink.tlog import read_params

            return {n: (int(round(v)) if t in _INT_TYPES else v) for n, (v, t, _i) in
                    read_params(self.connection, vehicle_system=self.vehicle_system).items()}
        self._check_live("request_all_params")
        start = time.monotonic()
        end = start + timeout
        self._wait_vehicle(timeout)
        sysid, compid = self._target()
        with self._cv:
            self._param_indices.clear()
            self._param_count = None
        self._send(self._conn.mav.param_request_list_encode(sysid, compid))
        last_request = time.monotonic()
        rerequests = 0
        while True:
            with self._cv:
                self._cv.wait(timeout=0.05)
                count = self._param_count
                have = len(self._param_indices)
                quiet = time.monotonic() - max(self._last_param_time, last_request)
                missing: list[int] = [] if count is None else [i for i in range(count) if i not in self._param_indices]
            if count is not None and not missing:
                self.last_param_rerequests = rerequests
                return self.params
            now = time.monotonic()
            if now > end:
                raise ParamError(
                    f"parameter download incomplete after {timeout:g} s: {have} of "
                    f"{count if count is not None else '?'} received"
                    + (f" (missing indices {missing[:10]}{'...' if len(missing) > 10 else ''})" if missing else
                       " (the vehicle never answered PARAM_REQUEST_LIST)"))
            if quiet > 0.3:
                last_request = now
                if count is None:
                    self._send(self._conn.mav.param_request_list_encode(sysid, compid))
                else:
                    for i in missing[:100]:  # re-request a batch of missing indices
                        rerequests += 1
                        self._send(self._conn.mav.param_request_read_encode(sysid, compid, b"", i))

    def _await_param(self, name: str, seq_before: int, deadline: float) -> ParamInfo | None:
        with self._cv:
            while self._param_seq.get(name, 0) <= seq_before:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cv.wait(timeout=min(left, 0.05))
            return self._params[name]

    @staticmethod
    def _check_name(name: str) -> bytes:
        if not isinstance(name, str) or not name or len(name) > 16 or not name.isascii():
            raise ParamError(f"parameter name {name!r}: must be 1..16 ASCII characters")
        return name.encode("ascii")

    def get_param(self, name: str, timeout: float = 3.0) -> float | int:
        """Read one parameter from the vehicle (PARAM_REQUEST_READ by name)."""
        if self.is_replay:
            params = self.request_all_params()
            if name not in params:
                raise ParamError(f"{self.connection}: no parameter {name!r} in this tlog")
            return params[name]
        self._check_live(f"get_param({name})")
        raw = self._check_name(name)
        deadline = time.monotonic() + timeout
        self._wait_vehicle(timeout)
        sysid, compid = self._target()
        tries = 0
        while time.monotonic() < deadline:
            with self._cv:
                seq = self._param_seq.get(name, 0)
            self._send(self._conn.mav.param_request_read_encode(sysid, compid, raw, -1))
            tries += 1
            info = self._await_param(name, seq, min(deadline, time.monotonic() + max(timeout / 3, 0.2)))
            if info is not None:
                return info.typed_value
        raise ParamError(f"parameter {name}: the vehicle did not answer {tries} PARAM_REQUEST_READ within "
                         f"{timeout:g} s (no such parameter, or the link is down)")

    def set_param(self, name: str, value: float, timeout: float = 3.0) -> float | int:
        """Write one parameter; returns the value the vehicle confirms in its PARAM_VALUE.

        Raises :class:`ParamError` when no PARAM_VALUE comes back in ``timeout``
        (unknown parameter, link down) or when the vehicle reports another value
        (read-only, out of range).
        """
        self._check_live(f"set_param({name})")
        raw = self._check_name(name)
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise ParamError(f"parameter {name}: {value!r} is not a number") from None
        if not math.isfinite(value):
            raise ParamError(f"parameter {name}: {value} is not a finite number")
        deadline = time.monotonic() + timeout
        self._wait_vehicle(timeout)
        sysid, compid = self._target()
        known = self.param_info(name)
        ptype = known.type if known is not None else M.MAV_PARAM_TYPE_REAL32
        expected = float(round(value)) if ptype in _INT_TYPES else _float32(value)
        tries = 0
        while time.monotonic() < deadline:
            with self._cv:
                seq = self._param_seq.get(name, 0)
            self._send(self._conn.mav.param_set_encode(sysid, compid, raw, value, ptype))
            tries += 1
            info = self._await_param(name, seq, min(deadline, time.monotonic() + max(timeout / 3, 0.2)))
            if info is None:
                continue
            if abs(info.value - expected) <= 1e-6 * max(1.0, abs(expected)):
                return info.typed_value
            raise ParamError(f"parameter {name}: the vehicle did not accept {value:g}; it reports "
                             f"{info.typed_value} (read-only or out of range)")
        raise ParamError(f"parameter {name}: the vehicle did not confirm {value:g} within {timeout:g} s "
                         f"({tries} PARAM_SET sent, no PARAM_VALUE back: unknown parameter or link down)")
