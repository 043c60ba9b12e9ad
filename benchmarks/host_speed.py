"""A host-speed probe the benchmarks print beside their figures.

This host's speed swings up to 3.5 x between hours, idle both times (the same simulated
sonar ping took 17 ms at 14:40 and 59 ms in an earlier session's slow hour; the pilot-assist
ping 3.8 ms and 6.5 ms within one hour), and CPU time swings with it: a core is slower, not
only busier. So every benchmark that compares a time with a target prints this probe, and
a figure from a slow hour is told apart from a regression by it.
"""

from __future__ import annotations

import time

FAST_MS, SLOW_MS = 17.0, 59.0  # the probe's range measured on this host so far


def host_speed_probe(pings: int = 20) -> float:
    """Median ms of one simulated pool sonar ping (512 beams, 2 m), rendered here and now."""
    import numpy as np

    from oaworkstation.sim.scenario import PoolScenario
    from oaworkstation.sim.sonar_render import SonarRenderConfig, SonarRenderer

    scenario = PoolScenario.from_preset("pool-calibration", seed=0)
    renderer = SonarRenderer(scenario.world, seed=0)
    config = SonarRenderConfig(n_beams=512)
    renderer.render(scenario.sonar_to_world(0.0), config)
    times = []
    for k in range(pings):
        t0 = time.perf_counter()
        renderer.render(scenario.sonar_to_world(k / 15.0), config)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def host_speed_line(probe_ms: float) -> str:
    """The probe as the benchmarks print it."""
    return (f"host speed: {probe_ms:.1f} ms (a simulated pool sonar ping rendered alone; "
            f"{FAST_MS:.0f} ms in this host's fastest hour so far, {SLOW_MS:.0f} ms in its slowest)")
