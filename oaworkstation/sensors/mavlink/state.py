"""The vehicle state the GUI shows, decoded from the vehicle's own MAVLink messages.

A MAVLink link carries more than the vehicle: the ground station's own
messages, other ground stations, cameras and companion components all share
it (the real ArduSub log starts with QGroundControl's HEARTBEAT). The
:class:`StateDecoder` therefore keeps to one (system, component): the
autopilot, component 1. Until the autopilot's first HEARTBEAT it accepts any
system's component 1 that is not a ground station, then it locks on to the
system of that HEARTBEAT.

Conventions (ArduSub): ATTITUDE is NED roll/pitch/yaw in radians, yaw in
[-pi, pi]; VFR_HUD ``alt`` and GLOBAL_POSITION_INT ``relative_alt`` are up
positive, so depth = -alt (the real log's VFR_HUD alt and LOCAL_POSITION_NED
z, which is down positive, move in opposite directions); VFR_HUD heading is
integer degrees 0..360.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

MAV_COMP_ID_AUTOPILOT1 = 1
MAV_TYPE_GCS = mavlink2.MAV_TYPE_GCS
MAV_AUTOPILOT_INVALID = mavlink2.MAV_AUTOPILOT_INVALID
MAV_MODE_FLAG_SAFETY_ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED

# ArduSub flight modes (custom_mode of the HEARTBEAT); pymavlink's table lacks the newest two.
ARDUSUB_MODES: dict[int, str] = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED",
                                 7: "CIRCLE", 9: "SURFACE", 16: "POSHOLD", 19: "MANUAL",
                                 20: "MOTOR_DETECT", 21: "SURFTRAK"}
ARDUSUB_MODE_NUMBERS: dict[str, int] = {v: k for k, v in ARDUSUB_MODES.items()}

# The keys `oaw vehicle listen` prints, in order (the issue fixes them).
LISTEN_KEYS = ("time_unix", "mode", "armed", "vehicle_type", "roll_deg", "pitch_deg", "yaw_deg",
               "heading_deg", "depth_m", "battery_v")


def vehicle_type_name(mav_type: int) -> str:
    """'submarine' for MAV_TYPE_SUBMARINE (12), 'type_N' for unknown numbers."""
    entry = mavlink2.enums["MAV_TYPE"].get(mav_type)
    if entry is None or not entry.name.startswith("MAV_TYPE_"):
        return f"type_{mav_type}"
    return entry.name[len("MAV_TYPE_"):].lower()


def mode_name(autopilot: int, mav_type: int, base_mode: int, custom_mode: int) -> str:
    """Flight-mode name; ArduSub's table for ArduPilot submarines, pymavlink's for the rest."""
    if autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA and mav_type == mavlink2.MAV_TYPE_SUBMARINE:
        return ARDUSUB_MODES.get(custom_mode, f"Mode({custom_mode})")
    from pymavlink import mavutil

    class _Hb:  # mode_string_v10 reads these attributes only
        autopilot: int
        type: int
        base_mode: int
        custom_mode: int

    hb = _Hb()
    hb.autopilot, hb.type, hb.base_mode, hb.custom_mode = autopilot, mav_type, base_mode, custom_mode
    try:
        return str(mavutil.mode_string_v10(hb))
    except Exception:  # unknown autopilot/type pair: report the number
        return f"Mode({custom_mode})"


@dataclass
class VehicleState:
    """A snapshot of the vehicle, stamped with the host receive time (or the tlog time).

    Units are in the names; ``None`` means "not reported yet".
    """

    time_unix: float = 0.0
    mode: str | None = None
    armed: bool | None = None
    vehicle_type: str | None = None
    roll_deg: float | None = None
    pitch_deg: float | None = None
    yaw_deg: float | None = None          # as ATTITUDE reports it, -180..180
    heading_deg: float | None = None      # 0..360 (VFR_HUD; from yaw until the first VFR_HUD)
    depth_m: float | None = None          # positive down, = -VFR_HUD.alt
    battery_v: float | None = None
    # identity and status
    system_id: int | None = None
    component_id: int | None = None
    autopilot: int | None = None
    base_mode: int | None = None
    custom_mode: int | None = None
    system_status: int | None = None
    time_boot_ms: int | None = None
    # attitude rates (body, deg/s)
    rollspeed_deg_s: float | None = None
    pitchspeed_deg_s: float | None = None
    yawspeed_deg_s: float | None = None
    # VFR_HUD
    altitude_m: float | None = None
    climb_m_s: float | None = None
    groundspeed_m_s: float | None = None
    throttle_pct: int | None = None
    # GLOBAL_POSITION_INT
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_msl_m: float | None = None
    relative_alt_m: float | None = None
    velocity_ned_m_s: tuple[float, float, float] | None = None
    # SCALED_PRESSURE (internal), SCALED_PRESSURE2 (external depth sensor), SCALED_PRESSURE3
    pressure_hpa: float | None = None
    temperature_c: float | None = None
    pressure2_hpa: float | None = None
    temperature2_c: float | None = None
    pressure3_hpa: float | None = None
    temperature3_c: float | None = None
    # SYS_STATUS / BATTERY_STATUS
    battery_current_a: float | None = None
    battery_remaining_pct: int | None = None
    battery_consumed_mah: int | None = None
    cpu_load_pct: float | None = None
    # NAMED_VALUE_FLOAT (CamTilt, Lights1, PilotGain, ...)
    named_values: dict[str, float] = field(default_factory=dict)

    def listen_dict(self) -> dict[str, Any]:
        """Exactly the keys `oaw vehicle listen` prints."""
        return {k: getattr(self, k) for k in LISTEN_KEYS}

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if d["velocity_ned_m_s"] is not None:
            d["velocity_ned_m_s"] = list(d["velocity_ned_m_s"])
        return d

    def copy(self) -> "VehicleState":
        c = copy.copy(self)
        c.named_values = dict(self.named_values)
        return c


def _deg(rad: float) -> float:
    return rad * (180.0 / math.pi)


class StateDecoder:
    """Folds the vehicle's messages into a :class:`VehicleState`; one snapshot per ATTITUDE.

    ``vehicle_system`` fixes the vehicle's system id; None locks on to the first
    autopilot HEARTBEAT. ``feed(msg, time_unix)`` returns the new snapshot when
    ``msg`` is the vehicle's ATTITUDE, else None.
    """

    def __init__(self, vehicle_system: int | None = None, vehicle_component: int = MAV_COMP_ID_AUTOPILOT1):
        self.vehicle_system = vehicle_system
        self.vehicle_component = vehicle_component
        self.locked = vehicle_system is not None
        self.state = VehicleState()
        self.ignored = 0          # messages from other systems/components
        self.last_accepted = False  # whether the last message fed was the vehicle's
        self.accepted = 0
        self.last_heartbeat_unix: float | None = None
        self._heading_from_yaw = False  # heading follows yaw until the first VFR_HUD
        self._handlers: dict[str, Callable[[Any], None]] = {
            "HEARTBEAT": self._heartbeat, "ATTITUDE": self._attitude, "VFR_HUD": self._vfr_hud,
            "GLOBAL_POSITION_INT": self._global_position, "SCALED_PRESSURE": self._pressure1,
            "SCALED_PRESSURE2": self._pressure2, "SCALED_PRESSURE3": self._pressure3,
            "SYS_STATUS": self._sys_status, "BATTERY_STATUS": self._battery_status,
            "NAMED_VALUE_FLOAT": self._named_value,
        }

    def is_vehicle(self, msg: Any) -> bool:
        """True for messages from the vehicle's autopilot (locking on at its first HEARTBEAT)."""
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if compid != self.vehicle_component:
            return False
        if self.locked:
            return sysid == self.vehicle_system
        if msg.get_type() == "HEARTBEAT":
            if msg.type == MAV_TYPE_GCS or msg.autopilot == MAV_AUTOPILOT_INVALID:
                return False
            self.vehicle_system = sysid
            self.locked = True
            return True
        # before the first autopilot HEARTBEAT: component 1 of a system other than a GCS's usual 255
        return sysid != 255 and sysid != 0

    def feed(self, msg: Any, time_unix: float) -> VehicleState | None:
        handler = self._handlers.get(msg.get_type())
        if handler is None:
            self.last_accepted = False
            return None
        if not self.is_vehicle(msg):
            self.ignored += 1
            self.last_accepted = False
            return None
        self.last_accepted = True
        self.accepted += 1
        st = self.state
        st.time_unix = time_unix
        st.system_id = msg.get_srcSystem()
        st.component_id = msg.get_srcComponent()
        handler(msg)
        if msg.get_type() == "HEARTBEAT":
            self.last_heartbeat_unix = time_unix
        if msg.get_type() == "ATTITUDE":
            return st.copy()
        return None

    # handlers ---------------------------------------------------------------
    def _heartbeat(self, m: Any) -> None:
        st = self.state
        st.vehicle_type = vehicle_type_name(m.type)
        st.autopilot = m.autopilot
        st.base_mode = m.base_mode
        st.custom_mode = m.custom_mode
        st.system_status = m.system_status
        st.armed = bool(m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        st.mode = mode_name(m.autopilot, m.type, m.base_mode, m.custom_mode)

    def _attitude(self, m: Any) -> None:
        st = self.state
        st.time_boot_ms = m.time_boot_ms
        st.roll_deg = _deg(m.roll)
        st.pitch_deg = _deg(m.pitch)
        st.yaw_deg = _deg(m.yaw)
        st.rollspeed_deg_s = _deg(m.rollspeed)
        st.pitchspeed_deg_s = _deg(m.pitchspeed)
        st.yawspeed_deg_s = _deg(m.yawspeed)
        if self._heading_from_yaw or st.heading_deg is None:
            self._heading_from_yaw = True
            st.heading_deg = st.yaw_deg % 360.0

    def _vfr_hud(self, m: Any) -> None:
        st = self.state
        self._heading_from_yaw = False
        st.heading_deg = float(m.heading % 360)
        st.altitude_m = float(m.alt)
        st.depth_m = -float(m.alt)
        st.climb_m_s = float(m.climb)
        st.groundspeed_m_s = float(m.groundspeed)
        st.throttle_pct = int(m.throttle)

    def _global_position(self, m: Any) -> None:
        st = self.state
        st.lat_deg = m.lat * 1e-7
        st.lon_deg = m.lon * 1e-7
        st.alt_msl_m = m.alt * 1e-3
        st.relative_alt_m = m.relative_alt * 1e-3
        st.velocity_ned_m_s = (m.vx * 0.01, m.vy * 0.01, m.vz * 0.01)
        if st.depth_m is None:  # no VFR_HUD yet
            st.depth_m = -st.relative_alt_m

    def _pressure1(self, m: Any) -> None:
        self.state.pressure_hpa = float(m.press_abs)
        self.state.temperature_c = m.temperature * 0.01

    def _pressure2(self, m: Any) -> None:
        self.state.pressure2_hpa = float(m.press_abs)
        self.state.temperature2_c = m.temperature * 0.01

    def _pressure3(self, m: Any) -> None:
        self.state.pressure3_hpa = float(m.press_abs)
        self.state.temperature3_c = m.temperature * 0.01

    def _sys_status(self, m: Any) -> None:
        st = self.state
        if m.voltage_battery != 65535:
            st.battery_v = m.voltage_battery * 1e-3
        if m.current_battery != -1:
            st.battery_current_a = m.current_battery * 0.01
        if m.battery_remaining != -1:
            st.battery_remaining_pct = int(m.battery_remaining)
        st.cpu_load_pct = m.load * 0.1

    def _battery_status(self, m: Any) -> None:
        st = self.state
        if m.id != 0:
            return
        cells = [v for v in m.voltages if v != 65535]
        if cells and st.battery_v is None:  # SYS_STATUS is the primary source; this fills in
            st.battery_v = sum(cells) * 1e-3
        if m.current_battery != -1:
            st.battery_current_a = m.current_battery * 0.01
        if m.current_consumed != -1:
            st.battery_consumed_mah = int(m.current_consumed)
        if m.battery_remaining != -1:
            st.battery_remaining_pct = int(m.battery_remaining)

    def _named_value(self, m: Any) -> None:
        name = m.name
        if isinstance(name, bytes):
            name = name.decode("ascii", "replace")
        self.state.named_values[name.rstrip("\x00")] = float(m.value)
