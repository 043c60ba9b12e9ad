"""sensors/mavlink: the BlueROV2 (ArduSub) over MAVLink, on pymavlink, Qt-free.

- state.py: ``VehicleState`` (what the pilot sees) and ``StateDecoder`` (the vehicle's own messages only).
- link.py: ``VehicleLink(connection)``: ``start/stop``, ``state``, ``add_state_callback``, ``health``,
  ``request_all_params``, ``get_param``, ``set_param`` (``ParamError`` when not confirmed).
- sim_vehicle.py: ``SimulatedArduSub(scenario, out)``: the live twin, real MAVLink over UDP, fault knobs.
- tlog.py: ``TlogReader``, ``replay_states(path)``, ``TlogWriter`` (crash-safe appends or atomic).
The telemetry of a simulated session is workflows/simulate_telemetry.py; `oaw vehicle sim |
listen | params` is commands/vehicle.py.
"""
