"""A simulated ArduSub BlueROV2: real MAVLink v2 over UDP, following the simulated pool.

The twin is faked at the transport: it binds a UDP socket on loopback and
speaks the same MAVLink a BlueROV2 (ArduSub 4.1 behind BlueOS) sends to a
ground station on port 14550, so the workstation's real :class:`VehicleLink`
is what the tests exercise. Its motion is the shared pool trajectory at
``scenario.live_time()``, so the simulated sonar and camera (other processes)
agree with it without talking to it.

It streams HEARTBEAT, ATTITUDE, VFR_HUD, GLOBAL_POSITION_INT, SCALED_PRESSURE/2,
SYS_STATUS, BATTERY_STATUS, SYSTEM_TIME and NAMED_VALUE_FLOAT at ArduSub-like
rates; honours MAV_CMD_SET_MESSAGE_INTERVAL and MAV_CMD_REQUEST_MESSAGE;
answers the parameter protocol from a real ArduSub parameter set (PARAM_SET
replies carry index 65535, as ArduPilot's do); arms/disarms and changes mode.
Fault knobs (changeable while running): ``loss`` (probability a packet is not
sent), ``corrupt`` (probability a packet goes out with a flipped byte),
``latency_s`` (delay of every packet), :meth:`drop_link` (silence both ways).
"""

from __future__ import annotations

import heapq
import math
import select
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from oaworkstation.sensors.mavlink.ardusub_params import ARDUSUB_PARAMS
from oaworkstation.sensors.mavlink.state import ARDUSUB_MODE_NUMBERS, ARDUSUB_MODES

M = mavlink2
# Rates (Hz) close to what a BlueROV2 sends QGroundControl (measured on the real tlog).
DEFAULT_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0, "ATTITUDE": 10.0, "VFR_HUD": 4.0, "GLOBAL_POSITION_INT": 3.0,
    "SYS_STATUS": 2.0, "BATTERY_STATUS": 2.0, "SCALED_PRESSURE": 2.0, "SCALED_PRESSURE2": 2.0,
    "SYSTEM_TIME": 1.0, "NAMED_VALUE_FLOAT": 2.0,
}
# Messages the twin can stream (also at a rate asked for with SET_MESSAGE_INTERVAL).
STREAMABLE: dict[int, str] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: "HEARTBEAT", M.MAVLINK_MSG_ID_SYS_STATUS: "SYS_STATUS",
    M.MAVLINK_MSG_ID_SYSTEM_TIME: "SYSTEM_TIME", M.MAVLINK_MSG_ID_ATTITUDE: "ATTITUDE",
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: "GLOBAL_POSITION_INT", M.MAVLINK_MSG_ID_VFR_HUD: "VFR_HUD",
    M.MAVLINK_MSG_ID_SCALED_PRESSURE: "SCALED_PRESSURE", M.MAVLINK_MSG_ID_SCALED_PRESSURE2: "SCALED_PRESSURE2",
    M.MAVLINK_MSG_ID_SCALED_PRESSURE3: "SCALED_PRESSURE3", M.MAVLINK_MSG_ID_BATTERY_STATUS: "BATTERY_STATUS",
    M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: "NAMED_VALUE_FLOAT",
}
STREAM_IDS = {v: k for k, v in STREAMABLE.items()}
NAMED_VALUES: dict[str, float] = {"CamTilt": 0.5, "CamPan": 0.5, "TetherTrn": 0.0, "Lights1": 0.0,
                                  "Lights2": 0.0, "PilotGain": 0.5, "InputHold": 0.0, "RollPitch": 0.0}
READ_ONLY_PARAMS = frozenset({"FORMAT_VERSION", "STAT_BOOTCNT", "STAT_RUNTIME", "STAT_FLTTIME",
                              "INS_ACC_ID", "INS_GYR_ID", "COMPASS_DEV_ID", "BARO1_DEVID", "BARO2_DEVID"})
_INT_RANGES = {M.MAV_PARAM_TYPE_UINT8: (0, 255), M.MAV_PARAM_TYPE_INT8: (-128, 127),
               M.MAV_PARAM_TYPE_UINT16: (0, 65535), M.MAV_PARAM_TYPE_INT16: (-32768, 32767),
               M.MAV_PARAM_TYPE_UINT32: (0, 2**32 - 1), M.MAV_PARAM_TYPE_INT32: (-2**31, 2**31 - 1)}
EARTH_RADIUS_M = 6_378_137.0
WATER_DENSITY = 1000.0  # kg/m^3, a fresh-water pool (ArduSub's default for fresh water is 1000 too)
G = 9.80665
SURFACE_PRESSURE_HPA = 1013.25
PARAM_BATCH = 25            # PARAM_VALUEs per batch of a list transfer...
PARAM_BATCH_INTERVAL_S = 0.005  # ...and the pause between batches (keeps the receiver's UDP buffer happy)


class _Capture:
    """File-like sink for pymavlink's encoder (we send the bytes ourselves)."""

    def write(self, data: bytes) -> None:  # pragma: no cover - not used: we call pack()
        pass


def float32(x: float) -> float:
    return float(np.float32(x))


@dataclass
class Param:
    name: str
    value: float
    type: int
    index: int


class ArduSubModel:
    """The vehicle's telemetry at simulation time t: pymavlink messages, packed as MAVLink v2.

    Shared by the live twin (:class:`SimulatedArduSub`) and by the session
    recorder (``simulated.record_simulated``), so both send the same numbers.
    """

    def __init__(self, scenario: Any, *, system_id: int = 1, component_id: int = 1,
                 origin_lat_deg: float = 43.29395, origin_lon_deg: float = 5.37220,
                 surface_alt_msl_m: float = 10.0, battery_full_v: float = 16.2,
                 battery_drain_v_per_h: float = 0.8, mode: str = "MANUAL", armed: bool = False):
        self.scenario = scenario
        self.mav = mavlink2.MAVLink(_Capture(), srcSystem=system_id, srcComponent=component_id)
        self.system_id, self.component_id = system_id, component_id
        self.origin_lat_deg, self.origin_lon_deg = origin_lat_deg, origin_lon_deg
        self.surface_alt_msl_m = surface_alt_msl_m
        self.battery_full_v, self.battery_drain_v_per_h = battery_full_v, battery_drain_v_per_h
        self.custom_mode = ARDUSUB_MODE_NUMBERS[mode]
        self.armed = armed
        self.named_values = dict(NAMED_VALUES)

    # kinematics --------------------------------------------------------------
    def kinematics(self, t: float) -> dict[str, Any]:
        """Attitude (rad), body rates (rad/s), depth (m), ENU position and velocity at t."""
        sc = self.scenario
        h = 0.01
        t0, t1 = (t - h, t + h) if t + h <= sc.duration else (t - 2 * h, t)
        t0 = max(t0, 0.0)
        pos, _ = sc.trajectory.body_state([t0, t, t1])
        vel_world = (pos[2] - pos[0]) / max(t1 - t0, 1e-9)
        rates = sc.trajectory.angular_velocity_body([t])[0]
        return {"rpy": sc.attitude_rpy(t), "rates": rates, "depth": sc.depth_m(t),
                "position_world": pos[1], "velocity_world": vel_world}

    def kinematics_many(self, ts: np.ndarray) -> list[dict[str, Any]]:
        """:meth:`kinematics` at many times at once (vectorised; for recorded sessions)."""
        sc = self.scenario
        ts = np.asarray(ts, dtype=float)
        h = 0.01
        t0 = np.clip(ts - h, 0.0, sc.duration)
        t1 = np.clip(ts + h, 0.0, sc.duration)
        p0, _ = sc.trajectory.body_state(t0)
        p1, _ = sc.trajectory.body_state(t1)
        pos, rpy = sc.trajectory.body_state(ts)
        vel = (p1 - p0) / np.maximum(t1 - t0, 1e-9)[:, None]
        rpy = rpy.copy()
        rpy[:, 2] = (rpy[:, 2] + np.pi) % (2 * np.pi) - np.pi
        rates = sc.trajectory.angular_velocity_body(ts)
        depth = sc.world.water_surface_z_m - pos[:, 2]
        return [{"rpy": rpy[i], "rates": rates[i], "depth": float(depth[i]), "position_world": pos[i],
                 "velocity_world": vel[i]} for i in range(len(ts))]

    def battery_v(self, t_boot_s: float) -> float:
        return self.battery_full_v - self.battery_drain_v_per_h * t_boot_s / 3600.0

    # messages -----------------------------------------------------------------
    def base_mode(self) -> int:
        return (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
                | M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0))

    def message(self, name: str, t: float, t_boot_s: float, kin: dict[str, Any] | None = None,
                wall_time_s: float | None = None) -> list[Any]:
        """The message(s) ``name`` at simulation time t (``t_boot_s`` since the vehicle booted)."""
        boot_ms = int(t_boot_s * 1000) & 0xFFFFFFFF
        mav = self.mav
        if name == "HEARTBEAT":
            return [mav.heartbeat_encode(M.MAV_TYPE_SUBMARINE, M.MAV_AUTOPILOT_ARDUPILOTMEGA, self.base_mode(),
                                         self.custom_mode,
                                         M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY)]
        if name == "SYSTEM_TIME":
            wall = time.time() if wall_time_s is None else wall_time_s
            return [mav.system_time_encode(int(wall * 1e6), boot_ms)]
        if name == "NAMED_VALUE_FLOAT":
            return [mav.named_value_float_encode(boot_ms, k.encode(), v) for k, v in self.named_values.items()]
        volts = self.battery_v(t_boot_s)
        if name in ("SYS_STATUS", "BATTERY_STATUS"):
            amps = 0.42 + (3.0 if self.armed else 0.0)
            if name == "SYS_STATUS":
                sensors = 0x0121_0F2F
                return [mav.sys_status_encode(sensors, sensors, sensors, 180, int(round(volts * 1000)),
                                              int(round(amps * 100)), -1, 0, 0, 0, 0, 0, 0)]
            cells = [int(round(volts * 1000))] + [65535] * 9
            return [mav.battery_status_encode(0, M.MAV_BATTERY_FUNCTION_UNKNOWN, M.MAV_BATTERY_TYPE_UNKNOWN,
                                              32767, cells, int(round(amps * 100)),
                                              int(amps * t_boot_s / 3.6), -1, -1)]
        kin = kin or self.kinematics(t)
        depth = kin["depth"]
        if name == "SCALED_PRESSURE":  # the internal barometer in the electronics tube
            return [mav.scaled_pressure_encode(boot_ms, 1006.5 + 0.3 * depth, 0.0, 2930)]
        if name in ("SCALED_PRESSURE2", "SCALED_PRESSURE3"):  # the Bar30 depth sensor in the water
            press = SURFACE_PRESSURE_HPA + WATER_DENSITY * G * depth / 100.0
            enc = mav.scaled_pressure2_encode if name == "SCALED_PRESSURE2" else mav.scaled_pressure3_encode
            return [enc(boot_ms, press, 0.0, 1850)]
        roll, pitch, yaw = (float(a) for a in kin["rpy"])
        if name == "ATTITUDE":
            p, q, r = (float(a) for a in kin["rates"])
            return [mav.attitude_encode(boot_ms, roll, pitch, yaw, p, q, r)]
        heading = int(round(math.degrees(yaw))) % 360
        v_e, v_n, v_u = (float(a) for a in kin["velocity_world"])
        if name == "VFR_HUD":
            return [mav.vfr_hud_encode(0.0, math.hypot(v_e, v_n), heading, 0, -depth, v_u)]
        if name == "GLOBAL_POSITION_INT":
            x_e, y_n = float(kin["position_world"][0]), float(kin["position_world"][1])
            lat = self.origin_lat_deg + math.degrees(y_n / EARTH_RADIUS_M)
            lon = self.origin_lon_deg + math.degrees(x_e / (EARTH_RADIUS_M * math.cos(math.radians(self.origin_lat_deg))))
            return [mav.global_position_int_encode(
                boot_ms, int(round(lat * 1e7)), int(round(lon * 1e7)),
                int(round((self.surface_alt_msl_m - depth) * 1000)), int(round(-depth * 1000)),
                int(round(v_n * 100)), int(round(v_e * 100)), int(round(-v_u * 100)),
                int(round(math.degrees(yaw) % 360 * 100)) % 36000)]
        raise KeyError(f"ArduSubModel: cannot make {name}")

    def pack(self, msg: Any) -> bytes:
        """MAVLink v2 bytes of ``msg`` with this vehicle's ids and the next sequence number."""
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return bytes(buf)


def _parse_endpoint(out: str) -> tuple[str, str, int]:
    """'udpout:HOST:PORT' / 'udpin:HOST:PORT' -> (kind, host, port)."""
    parts = out.split(":")
    if len(parts) != 3 or parts[0] not in ("udpout", "udpin", "udp"):
        raise ValueError(f"simulated vehicle endpoint {out!r}: use udpout:HOST:PORT or udpin:HOST:PORT")
    try:
        port = int(parts[2])
    except ValueError:
        raise ValueError(f"simulated vehicle endpoint {out!r}: port {parts[2]!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"simulated vehicle endpoint {out!r}: port {port} out of range")
    return ("udpin" if parts[0] in ("udpin", "udp") else "udpout"), parts[1], port


@dataclass
class SimCounters:
    sent: int = 0
    dropped: int = 0         # by the loss knob or while the link is down
    corrupted: int = 0
    received: int = 0
    bad_received: int = 0
    gcs_heartbeats: int = 0
    param_values_sent: int = 0
    commands: dict[int, int] = field(default_factory=dict)


class SimulatedArduSub:
    """The live twin: a thread streaming the vehicle's MAVLink over UDP and answering requests.

    ``out="udpout:127.0.0.1:14550"`` sends to a ground station listening there
    (as BlueOS does) and hears its replies on the same socket; ``udpin:HOST:PORT``
    listens and answers whoever talks to it (``port`` 0 picks a free port,
    see :attr:`port`).
    """

    def __init__(self, scenario: Any = None, out: str = "udpout:127.0.0.1:14550", *, system_id: int = 1,
                 component_id: int = 1, rates_hz: dict[str, float] | None = None, loss: float = 0.0,
                 corrupt: float = 0.0, latency_s: float = 0.0, seed: int = 0, mode: str = "MANUAL",
                 armed: bool = False, params: tuple[tuple[str, float, int], ...] = ARDUSUB_PARAMS):
        if scenario is None:
            from oaworkstation.sim.scenario import PoolScenario

            scenario = PoolScenario.from_preset("pool-calibration")
        if mode not in ARDUSUB_MODE_NUMBERS:
            raise ValueError(f"unknown ArduSub mode {mode!r}; choose one of {', '.join(ARDUSUB_MODE_NUMBERS)}")
        self.scenario = scenario
        self.kind, self.host, self._port = _parse_endpoint(out)
        self.out = out
        self.model = ArduSubModel(scenario, system_id=system_id, component_id=component_id, mode=mode, armed=armed)
        self.loss, self.corrupt, self.latency_s = float(loss), float(corrupt), float(latency_s)
        self.rng = np.random.default_rng(seed)
        self.params: list[Param] = [Param(n, float32(v), t, i) for i, (n, v, t) in enumerate(params)]
        self.param_by_name = {p.name: p for p in self.params}
        rates = dict(DEFAULT_RATES_HZ)
        rates.update(rates_hz or {})
        self.default_rates = dict(rates)
        self._streams: dict[str, list[float]] = {}  # name -> [interval_s, next_due]
        for name, hz in rates.items():
            self._set_rate(name, hz, time.monotonic())
        self.counters = SimCounters()
        self._sock: socket.socket | None = None
        self._peers: list[tuple[str, int]] = []
        self._delayed: list[tuple[float, int, bytes, tuple[str, int]]] = []
        self._delay_seq = 0
        self._param_queue: list[int] = []
        self._next_param_batch = 0.0
        self._link_down_until = 0.0
        self._boot = time.monotonic()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True

    # lifecycle -----------------------------------------------------------------
    @property
    def port(self) -> int:
        """The local UDP port (the one bound when ``udpin:...:0`` asked for a free one)."""
        return self._sock.getsockname()[1] if self._sock else self._port

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> "SimulatedArduSub":
        if self.running:
            return self
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        if self.kind == "udpin":
            sock.bind((self.host, self._port))
        else:
            sock.bind(("127.0.0.1" if self.host in ("127.0.0.1", "localhost") else "0.0.0.0", 0))
            self._peers = [(socket.gethostbyname(self.host), self._port)]
        sock.setblocking(False)
        self._sock = sock
        self._boot = time.monotonic()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sim-ardusub", daemon=True)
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

    def __enter__(self) -> "SimulatedArduSub":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # fault knobs ---------------------------------------------------------------
    def drop_link(self, duration_s: float) -> None:
        """Silence the link both ways for ``duration_s`` (a tether unplugged, a router reboot)."""
        self._link_down_until = time.monotonic() + float(duration_s)

    @property
    def link_down(self) -> bool:
        return time.monotonic() < self._link_down_until

    def stream_rates(self) -> dict[str, float]:
        """Current rate (Hz) of every streamed message (0 = off)."""
        with self._lock:
            return {n: (1.0 / iv if iv > 0 else 0.0) for n, (iv, _) in self._streams.items()}

    # internals -------------------------------------------------------------------
    def _set_rate(self, name: str, hz: float, now: float) -> None:
        if hz <= 0:
            self._streams[name] = [0.0, math.inf]
        else:
            self._streams[name] = [1.0 / hz, now]

    def _send(self, buf: bytes, now: float) -> None:
        if self.link_down:
            self.counters.dropped += 1
            return
        if self.loss > 0 and self.rng.random() < self.loss:
            self.counters.dropped += 1
            return
        if self.corrupt > 0 and self.rng.random() < self.corrupt:
            b = bytearray(buf)
            i = int(self.rng.integers(10, len(b)))  # a payload or checksum byte: a bad CRC
            b[i] ^= 0xFF
            buf = bytes(b)
            self.counters.corrupted += 1
        for peer in self._peers:
            if self.latency_s > 0:
                self._delay_seq += 1
                heapq.heappush(self._delayed, (now + self.latency_s, self._delay_seq, buf, peer))
            else:
                self._sendto(buf, peer)

    def _sendto(self, buf: bytes, peer: tuple[str, int]) -> None:
        try:
            self._sock.sendto(buf, peer)  # type: ignore[union-attr]
            self.counters.sent += 1
        except OSError:  # nobody listening yet (ECONNREFUSED) or a full buffer: UDP drops it
            self.counters.dropped += 1

    def _emit(self, msg: Any, now: float) -> None:
        self._send(self.model.pack(msg), now)

    def _run(self) -> None:
        sock = self._sock
        assert sock is not None
        while not self._stop.is_set():
            now = time.monotonic()
            with self._lock:
                due = min((nd for _, nd in self._streams.values()), default=now + 0.05)
            if self._param_queue:
                due = min(due, self._next_param_batch)
            if self._delayed:
                due = min(due, self._delayed[0][0])
            timeout = min(max(due - now, 0.0), 0.05)
            try:
                readable, _, _ = select.select([sock], [], [], timeout)
            except (OSError, ValueError):
                break
            if readable:
                self._receive(sock)
            now = time.monotonic()
            self._send_streams(now)
            self._send_param_batch(now)
            while self._delayed and self._delayed[0][0] <= now:
                _, _, buf, peer = heapq.heappop(self._delayed)
                self._sendto(buf, peer)

    def _send_streams(self, now: float) -> None:
        with self._lock:
            due = [n for n, (iv, nd) in self._streams.items() if nd <= now]
            for n in due:
                iv, nd = self._streams[n]
                self._streams[n][1] = nd + iv if nd + iv > now else now + iv  # no burst after a stall
        if not due:
            return
        # HEARTBEAT first, ATTITUDE last: the state a ground station shows for that ATTITUDE is complete
        due.sort(key=lambda n: (n != "HEARTBEAT", n == "ATTITUDE"))
        t = self.scenario.live_time()
        t_boot = now - self._boot
        kin = None
        for name in due:
            if name in ("ATTITUDE", "VFR_HUD", "GLOBAL_POSITION_INT", "SCALED_PRESSURE", "SCALED_PRESSURE2",
                        "SCALED_PRESSURE3") and kin is None:
                kin = self.model.kinematics(t)
            for msg in self.model.message(name, t, t_boot, kin):
                self._emit(msg, now)

    def _receive(self, sock: socket.socket) -> None:
        for _ in range(256):
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ECONNREFUSED from an earlier send: nothing to read
                return
            if self.link_down:
                continue
            if self.kind == "udpin" and addr not in self._peers:
                self._peers.append(addr)
                with self._lock:  # a new ground station gets every stream now, HEARTBEAT first
                    for stream in self._streams.values():
                        if stream[0] > 0:
                            stream[1] = time.monotonic()
            for msg in self._parser.parse_buffer(data) or []:
                if msg.get_type() == "BAD_DATA":
                    self.counters.bad_received += 1
                    continue
                self.counters.received += 1
                try:
                    self._handle(msg)
                except Exception:  # a malformed request must not kill the vehicle
                    self.counters.bad_received += 1

    def _for_me(self, msg: Any, field_name: str = "target_system") -> bool:
        target = getattr(msg, field_name, 0)
        return target in (0, self.model.system_id)

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        now = time.monotonic()
        if kind == "HEARTBEAT":
            if msg.type == M.MAV_TYPE_GCS:
                self.counters.gcs_heartbeats += 1
            return
        if kind in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET", "COMMAND_LONG") \
                and not self._for_me(msg):
            return
        if kind == "PARAM_REQUEST_LIST":
            self._param_queue = list(range(len(self.params)))
            self._next_param_batch = now
        elif kind == "PARAM_REQUEST_READ":
            p = None
            if msg.param_index >= 0:
                if msg.param_index < len(self.params):
                    p = self.params[msg.param_index]
            else:
                p = self.param_by_name.get(_param_name(msg.param_id))
            if p is not None:  # ArduPilot does not answer unknown names
                self._send_param(p, p.index, now)
        elif kind == "PARAM_SET":
            p = self.param_by_name.get(_param_name(msg.param_id))
            if p is None:
                return  # unknown parameter: no reply, the ground station times out
            if p.name not in READ_ONLY_PARAMS and math.isfinite(msg.param_value):
                value = float(msg.param_value)
                if p.type in _INT_RANGES:
                    lo, hi = _INT_RANGES[p.type]
                    value = float(min(max(round(value), lo), hi))
                p.value = float32(value)
            self._send_param(p, 65535, now)
        elif kind == "COMMAND_LONG":
            self._command(msg, now)
        elif kind == "SET_MODE":
            if self._for_me(msg) and msg.custom_mode in ARDUSUB_MODES:
                self.model.custom_mode = msg.custom_mode

    def _send_param(self, p: Param, index: int, now: float) -> None:
        self._emit(self.model.mav.param_value_encode(p.name.encode(), p.value, p.type, len(self.params), index), now)
        self.counters.param_values_sent += 1

    def _send_param_batch(self, now: float) -> None:
        if not self._param_queue or now < self._next_param_batch:
            return
        batch, self._param_queue = self._param_queue[:PARAM_BATCH], self._param_queue[PARAM_BATCH:]
        for i in batch:
            self._send_param(self.params[i], i, now)
        self._next_param_batch = now + PARAM_BATCH_INTERVAL_S

    def _command(self, msg: Any, now: float) -> None:
        cmd = msg.command
        self.counters.commands[cmd] = self.counters.commands.get(cmd, 0) + 1
        result = M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = STREAMABLE.get(int(msg.param1))
            interval_us = msg.param2
            if name is None or name == "HEARTBEAT":
                result = M.MAV_RESULT_DENIED if name == "HEARTBEAT" else M.MAV_RESULT_UNSUPPORTED
            else:
                with self._lock:
                    if interval_us == -1:
                        self._set_rate(name, 0.0, now)
                    elif interval_us == 0:
                        self._set_rate(name, self.default_rates.get(name, 0.0), now)
                    elif interval_us > 0:
                        self._set_rate(name, min(1e6 / interval_us, 200.0), now)
                    else:
                        result = M.MAV_RESULT_DENIED
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE:
            name = STREAMABLE.get(int(msg.param1))
            if name is None:
                result = M.MAV_RESULT_UNSUPPORTED
            else:
                t = self.scenario.live_time()
                for m in self.model.message(name, t, now - self._boot):
                    self._emit(m, now)
        elif cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            self.model.armed = msg.param1 >= 0.5
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            mode = int(msg.param2)
            if mode in ARDUSUB_MODES:
                self.model.custom_mode = mode
            else:
                result = M.MAV_RESULT_DENIED
        else:
            result = M.MAV_RESULT_UNSUPPORTED
        src = msg.get_srcSystem(), msg.get_srcComponent()
        self._emit(self.model.mav.command_ack_encode(cmd, result, 0, 0, src[0], src[1]), now)


def _param_name(param_id: Any) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", "replace")
    return str(param_id).rstrip("\x00")
