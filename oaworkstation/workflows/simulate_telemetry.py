"""The telemetry of a simulated session (`oaw simulate`): telemetry/telemetry.tlog.

The same :class:`~oaworkstation.sensors.mavlink.sim_vehicle.ArduSubModel` the
live twin streams, sampled at t_k = k / rate_hz over the scenario, each packet
stamped with the host receive time ``clock.stamp(t_k).wall_ns`` (what
QGroundControl would have written). Per sample: VFR_HUD, GLOBAL_POSITION_INT,
SCALED_PRESSURE2 then ATTITUDE (so the replayed state of each ATTITUDE carries
that sample's depth); once a second: HEARTBEAT, SYS_STATUS, BATTERY_STATUS,
SCALED_PRESSURE, SYSTEM_TIME and the NAMED_VALUE_FLOATs. Records are written in
receive-time order to a part file renamed at the end.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable

import numpy as np

from oaworkstation.sensors.mavlink.sim_vehicle import ArduSubModel
from oaworkstation.sensors.mavlink.tlog import TlogWriter

TLOG_REL = "telemetry/telemetry.tlog"
PER_SAMPLE = ("VFR_HUD", "GLOBAL_POSITION_INT", "SCALED_PRESSURE2", "ATTITUDE")
PER_SECOND = ("HEARTBEAT", "SYS_STATUS", "BATTERY_STATUS", "SCALED_PRESSURE", "SYSTEM_TIME", "NAMED_VALUE_FLOAT")
BOOT_BEFORE_SESSION_S = 120.0  # the vehicle was powered up this long before the session started


def write_simulated_tlog(scenario: Any, path: str | Path, *, rate_hz: float, clock: Any,
                         seed: int = 0, duration_s: float | None = None) -> int:
    """Write the simulated vehicle's tlog to ``path`` (atomically); returns the record count."""
    if not rate_hz > 0 or not math.isfinite(rate_hz):
        raise ValueError(f"telemetry rate must be positive, got {rate_hz}")
    duration = scenario.duration if duration_s is None else float(duration_s)
    n = int(math.floor(duration * rate_hz + 1e-9)) + 1
    ts = np.arange(n) / rate_hz
    model = ArduSubModel(scenario)
    kins = model.kinematics_many(ts)
    records: list[tuple[int, int, bytes]] = []  # (receive time us, order, packet)
    next_second = 0.0
    order = 0
    for k, t in enumerate(ts):
        stamp_us = clock.stamp(float(t)).wall_ns // 1000
        t_boot = float(t) + BOOT_BEFORE_SESSION_S
        names: list[str] = []
        if t >= next_second - 1e-9:
            names.extend(PER_SECOND)
            next_second += 1.0
        names.extend(PER_SAMPLE)
        for name in names:
            for msg in model.message(name, float(t), t_boot, kins[k], wall_time_s=stamp_us * 1e-6):
                records.append((stamp_us, order, model.pack(msg)))
                order += 1
    records.sort(key=lambda r: (r[0], r[1]))
    with TlogWriter(path, atomic=True) as writer:
        for us, _, raw in records:
            writer.write(raw, time_us=us)
    return len(records)


def record_simulated(scenario: Any, session: Any, *, rate_hz: float, clock: Any, seed: int = 0,
                     resolution: str = "VGA", progress: Callable[[int, int], None] | None = None) -> Path:
    """`oaw simulate`'s telemetry: telemetry/telemetry.tlog, registered in the session manifest.

    ``progress(done, total)`` is called once, with the record count, when the tlog is written
    (it is built in one vectorised pass: there is nothing to report before).
    """
    path = session.path(*TLOG_REL.split("/"))
    count = write_simulated_tlog(scenario, path, rate_hz=rate_hz, clock=clock, seed=seed)
    if progress is not None:
        progress(count, count)
    session.add_sensor("telemetry", "telemetry", {"tlog": TLOG_REL}, rate_hz=rate_hz, records=count,
                       latency_s=getattr(clock, "latency_s", None),
                       vehicle={"system_id": 1, "component_id": 1, "type": "submarine", "autopilot": "ArduSub"})
    return path
