"""Sonar part of `oaw simulate`: sonar/sonar.oculus rendered from the session's scenario.

Ping k is rendered at simulation time t_k = k / rate_hz from ``scenario.sonar_to_world(t_k)``
(the same trajectory as the other sensors), encoded as the M750d would send it (LF,
130 deg, 512 beams, 8-bit, range ``scenario.sonar_range_m``, SimplePingResult v2) and
logged verbatim with the host receive stamp ``clock.stamp(t_k)``; pingStartTime is the
sonar's own clock, ``clock.device_time_s(t_k)``.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import replace

from oaworkstation.sensors.oculus import codec
from oaworkstation.sensors.oculus.config import speed_of_sound_from_salinity
from oaworkstation.sensors.oculus.log import OculusLogWriter
from oaworkstation.specs import M750D_LF

LOG_PATH = "sonar/sonar.oculus"
SIM_DEVICE_ID = 7892


def record_simulated(scenario, session, *, rate_hz: float, clock, seed: int = 0, resolution: str = "VGA",
                     gain_percent: float = 50.0, progress: bool = False) -> int:
    """Write the simulated sonar log of a session; returns the number of pings."""
    from oaworkstation.sim.sonar_render import SonarRenderConfig, SonarRenderer

    if not rate_hz > 0:
        raise ValueError(f"sonar rate must be positive, got {rate_hz}")
    mode = M750D_LF
    config = SonarRenderConfig(mode=mode, range_m=float(scenario.sonar_range_m), n_beams=512,
                               gain_percent=gain_percent)
    renderer = SonarRenderer(scenario.world, seed=seed)
    fire = codec.FireMessage(master_mode=mode.master_mode, ping_rate=codec.PING_RATES["high"], gamma=127,
                             flags=codec.FLAG_RANGE_METRES | codec.FLAG_SIMPLE | codec.FLAG_512_BEAMS,
                             range=float(scenario.sonar_range_m), gain_percent=gain_percent, version=2)
    sos = speed_of_sound_from_salinity(0.0)
    echo = replace(fire, speed_of_sound=sos, ping_rate=195)  # the device echoes a garbage pingRate
    n = int(math.floor(scenario.duration * rate_hz - 1e-9)) + 1
    writer = OculusLogWriter(session.path(*LOG_PATH.split("/")), start=clock.epoch.stamp(0.0), atomic=True,
                             fsync_interval_s=None)
    t_start = time.monotonic()
    try:
        for k in range(n):
            t = k / rate_hz
            try:
                img = renderer.render(scenario.sonar_to_world(t), config)
            except ValueError as exc:
                raise ValueError(f"sonar ping {k} at t = {t:.3f} s: {exc}") from None
            ping = codec.SimplePing.build(
                img.samples(8), img.bearings_deg, img.range_resolution_m, echo, data_bits=8, ping_id=k + 1,
                frequency_hz=mode.frequency_hz, speed_of_sound_used=sos, ping_start_time=clock.device_time_s(t),
                src_device_id=SIM_DEVICE_ID, msg_version=2, temperature_c=20.0, pressure_bar=1.0)
            writer.write_message(ping.encode(), clock.stamp(t))
            if progress and k % 100 == 0:
                print(f"  sonar {k}/{n} pings", file=sys.stderr, flush=True)
    except BaseException:
        writer.abort()
        raise
    writer.close()
    session.add_sensor("sonar", "sonar", {"log": LOG_PATH}, rate_hz=rate_hz, pings=n, mode=mode.name,
                       range_m=float(scenario.sonar_range_m), n_beams=512, data_bits=8,
                       gain_percent=gain_percent, latency_s=getattr(clock, "latency_s", None),
                       render_seconds=round(time.monotonic() - t_start, 3))
    return n
