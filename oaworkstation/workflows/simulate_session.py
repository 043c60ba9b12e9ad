"""Simulate a whole session: ground truth, then each sensor's stream from one scenario.

Each sensor's writer (simulate_stereo, simulate_sonar, simulate_telemetry) samples
the same trajectory at its own rate and stamps with its own receive-time model, so
a simulated session has exactly the layout and timing quirks of a recorded one.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path
from typing import Any, Callable

from oaworkstation.errors import UsageError
from oaworkstation.recording.session import SessionError, SessionWriter
from oaworkstation.settings import Settings
from oaworkstation.sim.clock import SensorClock
from oaworkstation.sim.scenario import PoolScenario
from oaworkstation.timebase import SessionEpoch
from oaworkstation.workflows import simulate_sonar, simulate_stereo, simulate_telemetry

# sensor -> (writer of its stream, settings key of its rate, settings key of its latency)
SIM_RECORDERS: dict[str, tuple[Callable[..., Any], str, str]] = {
    "stereo": (simulate_stereo.record_simulated, "sim.stereo_rate_hz", "sim.stereo_latency_s"),
    "sonar": (simulate_sonar.record_simulated, "sim.sonar_rate_hz", "sim.sonar_latency_s"),
    "telemetry": (simulate_telemetry.record_simulated, "sim.telemetry_rate_hz", "sim.telemetry_latency_s"),
}


def simulate_session(out: Path, *, preset: str, seed: int = 0, duration_s: float | None = None,
                     rates: dict[str, float | None] | None = None, resolution: str = "VGA",
                     sensors: list[str] | None = None, force: bool = False,
                     settings: Settings | None = None) -> dict:
    """Write the session into ``out``; returns the summary `oaw simulate` prints."""
    sensors = list(SIM_RECORDERS) if sensors is None else sensors
    unknown = [s for s in sensors if s not in SIM_RECORDERS]
    if unknown:
        raise UsageError(f"--sensors: unknown {', '.join(unknown)} (choose from {', '.join(SIM_RECORDERS)})")
    settings = settings or Settings()
    for name, rate in (rates or {}).items():
        if rate is not None:
            settings.set(SIM_RECORDERS[name][1], rate, where=f"--{name}-rate")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not force:
            raise UsageError(f"{out}: not empty (use --force to replace it)")
        shutil.rmtree(out)
    scenario = PoolScenario.from_preset(preset, seed=seed, duration_s=duration_s)
    epoch = SessionEpoch.now()
    try:
        session = SessionWriter(out, source="simulated", epoch=epoch, extra={
            "simulation": {"preset": preset, "seed": seed, "duration_s": scenario.duration,
                           "resolution": resolution}})
    except SessionError as exc:
        raise UsageError(str(exc)) from None
    scenario.write_ground_truth(out, resolution)
    session.add_sensor("ground_truth", "ground_truth",
                       {"world": "ground_truth/world.json", "trajectory": "ground_truth/trajectory.csv"})
    jitter = settings["sim.jitter_s"]
    for i, name in enumerate(sensors):
        record, rate_key, latency_key = SIM_RECORDERS[name]
        clock = SensorClock(epoch, latency_s=settings[latency_key], jitter_s=jitter, seed=seed * 31 + i)
        print(f"simulate: {name} at {settings[rate_key]:g} Hz ...", file=sys.stderr, flush=True)
        record(scenario, session, rate_hz=settings[rate_key], clock=clock, seed=seed, resolution=resolution)
    stereo = session.manifest["sensors"].get("stereo")
    if stereo and "calibration" in stereo.get("files", {}):
        # the calibration used: the rig's true in-water stereo calibration (as if Dataset 1 had been run)
        session.manifest["calibration"] = {"stereo": stereo["files"]["calibration"],
                                           "source": "simulated ground truth", "opto_acoustic": None}
    session.finish()
    return {"session": str(out), "preset": preset, "seed": seed, "duration_s": scenario.duration,
            "sensors": sorted(session.manifest["sensors"])}
