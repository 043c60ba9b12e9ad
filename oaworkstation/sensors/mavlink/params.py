"""Settings of the MAVLink vehicle link."""

from oaworkstation.settings.schema import Param, declare

SECTION = declare("vehicle", "BlueROV2 (ArduSub MAVLink)", [
    Param("connection", str, "udpin:0.0.0.0:14550", "pymavlink connection string"),
    Param("heartbeat_hz", float, 1.0, "ground-station heartbeat rate", "Hz", 0.2, 10.0),
    Param("telemetry_rate_hz", float, 10.0, "requested ATTITUDE/VFR_HUD rate", "Hz", 1.0, 50.0),
    Param("link_timeout_s", float, 3.0, "no vehicle heartbeat for this long: link lost", "s", 0.5, 30.0),
    Param("vehicle_system", int, 0, "the vehicle's MAVLink system id (0: the first autopilot heard)",
          minimum=0, maximum=255),
    Param("param_timeout_s", float, 30.0, "time allowed for downloading every parameter", "s", 1.0, 300.0),
    Param("record_tlog", bool, True, "record the telemetry into the session (telemetry/telemetry.tlog)"),
    Param("sim_out", str, "udpout:127.0.0.1:14550", "where the simulated vehicle sends its MAVLink"),
])
