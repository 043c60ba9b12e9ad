"""Sonar part of `oaw simulate`: sonar/sonar.oculus rendered from the session's scenario.

Ping k is rendered at simulation time t_k = k / rate_hz from ``scenario.sonar_to_world(t_k)``
(the same trajectory as the other sensors), encoded as the M750d would send it (LF,
130 deg, 512 beams, 8-bit, SimplePingResult v2; range ``scenario.sonar_range_m`` in the
pool, the range schedule's 40/10/3 m in open water) and
logged verbatim with the host receive stamp ``clock.stamp(t_k)``; pingStartTime is the
sonar's own clock, ``clock.device_time_s(t_k)``.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Any, Callable

from oaworkstation.sensors.oculus import codec
from oaworkstation.sensors.oculus.config import speed_of_sound_from_salinity
from oaworkstation.sensors.oculus.log import OculusLogWriter
from oaworkstation.sim.sonar_render import SonarImage
from oaworkstation.specs import M750D_LF, SonarMode

LOG_PATH = "sonar/sonar.oculus"
SIM_DEVICE_ID = 7892


def record_simulated(scenario, session, *, rate_hz: float, clock, seed: int = 0, resolution: str = "VGA",
                     gain_percent: float = 50.0, progress: Callable[[int, int], None] | None = None) -> int:
    """Write the simulated sonar log of a session; returns the number of pings.

    The pool presets render with the pool's ray-cast renderer at the scenario's fixed range;
    the open-water approach with its own closed-form renderer at the range the scenario's
    schedule gives at each ping (40 -> 10 -> 3 m as the vehicle closes). Both go through
    :func:`write_sonar_log`, so the log and the manifest entry are the same either way.
    """
    from oaworkstation.sim.open_water import OpenWaterScenario, OpenWaterSonarRenderer

    if not rate_hz > 0:
        raise ValueError(f"sonar rate must be positive, got {rate_hz}")
    mode = M750D_LF
    if isinstance(scenario, OpenWaterScenario):
        ow_renderer = OpenWaterSonarRenderer(scenario.world, seed=seed)

        def render_open_water(t: float) -> tuple[SonarImage, float]:
            range_m = scenario.range_at(t)
            return ow_renderer.render(scenario.sonar_to_world(t), range_m, t, mode), range_m

        render = render_open_water
        extra = {"range_steps": [{"start_s": float(a), "range_m": float(b)}
                                 for a, b in zip(scenario.range_times_s, scenario.range_values_m)],
                 "renderer": "open water (closed form)"}
    else:
        from oaworkstation.sim.sonar_render import SonarRenderConfig, SonarRenderer

        config = SonarRenderConfig(mode=mode, range_m=float(scenario.sonar_range_m), n_beams=512,
                                   gain_percent=gain_percent)
        pool_renderer = SonarRenderer(scenario.world, seed=seed)

        def render_pool(t: float) -> tuple[SonarImage, float]:
            return pool_renderer.render(scenario.sonar_to_world(t), config), float(scenario.sonar_range_m)

        render = render_pool
        extra = {}
    return write_sonar_log(session, scenario.duration, render, rate_hz=rate_hz, clock=clock, mode=mode,
                           gain_percent=gain_percent, progress=progress, **extra)


def write_sonar_log(session, duration_s: float, render: Callable[[float], tuple[SonarImage, float]], *,
                    rate_hz: float, clock, mode: SonarMode = M750D_LF, gain_percent: float = 50.0,
                    progress: Callable[[int, int], None] | None = None, **manifest_info: Any) -> int:
    """sonar/sonar.oculus: ``render(t_k) -> (image, range_m)`` at t_k = k / rate_hz, encoded as the
    M750d sends it (SimplePingResult v2, 8-bit, 512 beams; the fire message's range follows
    ``range_m`` ping by ping, as when an operator steps the range) and logged with the host
    receive stamp; registered in the manifest with ``manifest_info``. Written to a part file
    renamed at the end (an error or an interrupt leaves no log)."""
    fire = codec.FireMessage(master_mode=mode.master_mode, ping_rate=codec.PING_RATES["high"], gamma=127,
                             flags=codec.FLAG_RANGE_METRES | codec.FLAG_SIMPLE | codec.FLAG_512_BEAMS,
                             range=0.0, gain_percent=gain_percent, version=2)
    sos = speed_of_sound_from_salinity(0.0)
    echo = replace(fire, speed_of_sound=sos, ping_rate=195)  # the device echoes a garbage pingRate
    n = ping_count(duration_s, rate_hz)
    writer = OculusLogWriter(session.path(*LOG_PATH.split("/")), start=clock.epoch.stamp(0.0), atomic=True,
                             fsync_interval_s=None)
    t_start = time.monotonic()
    ranges: list[float] = []
    try:
        for k in range(n):
            t = k / rate_hz
            try:
                img, range_m = render(t)
            except ValueError as exc:
                raise ValueError(f"sonar ping {k} at t = {t:.3f} s: {exc}") from None
            if not ranges or ranges[-1] != range_m:
                ranges.append(range_m)
            ping = codec.SimplePing.build(
                img.samples(8), img.bearings_deg, img.range_resolution_m, replace(echo, range=float(range_m)),
                data_bits=8, ping_id=k + 1, frequency_hz=mode.frequency_hz, speed_of_sound_used=sos,
                ping_start_time=clock.device_time_s(t), src_device_id=SIM_DEVICE_ID, msg_version=2,
                temperature_c=20.0, pressure_bar=1.0)
            writer.write_message(ping.encode(), clock.stamp(t))
            if progress is not None:
                progress(k + 1, n)
    except BaseException:
        writer.abort()
        raise
    writer.close()
    session.add_sensor("sonar", "sonar", {"log": LOG_PATH}, rate_hz=rate_hz, pings=n, mode=mode.name,
                       range_m=ranges[0], **({"ranges_m": ranges} if len(ranges) > 1 else {}), n_beams=512, data_bits=8,
                       gain_percent=gain_percent, latency_s=getattr(clock, "latency_s", None),
                       render_seconds=round(time.monotonic() - t_start, 3), **manifest_info)
    return n


def ping_count(duration_s: float, rate_hz: float) -> int:
    """How many pings :func:`write_sonar_log` writes (for a progress bar's total)."""
    return int(math.floor(duration_s * rate_hz - 1e-9)) + 1
