"""Settings of the MAVLink vehicle link."""

from oaworkstation.settings.schema import Param, declare

SECTION = declare("vehicle", "BlueROV2 (ArduSub MAVLink)", [
    Param("connection", str, "udpin:0.0.0.0:14550", "pymavlink connection string"),
    Param("heartbeat_hz", float, 1.0, "ground-station heartbeat rate", "Hz", 0.2, 10.0),
    Param("telemetry_rate_hz", float, 10.0, "requested ATTITUDE/VFR_HUD rate", "Hz", 1.0, 50.0),
    Param("link_timeout_s", float, 3.0, "no vehicle heartbeat for this long: link lost", "s", 0.5, 30.0),
])
