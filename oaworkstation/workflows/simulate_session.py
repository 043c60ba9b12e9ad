"""Simulate a whole session: ground truth, then each sensor's stream from one scenario.

Each sensor's writer (simulate_stereo, simulate_sonar, simulate_telemetry) samples
the same trajectory at its own rate and stamps with its own receive-time model, so
a simulated session has exactly the layout and timing quirks of a recorded one.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Callable

from oaworkstation.errors import UsageError
from oaworkstation.recording.session import SessionError, SessionWriter
from oaworkstation.settings import Settings, SettingsError
from oaworkstation.sim.clock import SensorClock
from oaworkstation.sim.scenario import PoolScenario
from oaworkstation.timebase import SessionEpoch
from oaworkstation.workflows import simulate_sonar, simulate_stereo, simulate_telemetry
from oaworkstation.workflows.staging import interrupts_raise, staged_output

# sensor -> (writer of its stream, settings key of its rate, settings key of its latency)
SIM_RECORDERS: dict[str, tuple[Callable[..., Any], str, str]] = {
    "stereo": (simulate_stereo.record_simulated, "sim.stereo_rate_hz", "sim.stereo_latency_s"),
    "sonar": (simulate_sonar.record_simulated, "sim.sonar_rate_hz", "sim.sonar_latency_s"),
    "telemetry": (simulate_telemetry.record_simulated, "sim.telemetry_rate_hz", "sim.telemetry_latency_s"),
}

# Longest trajectory each preset supports. pool-calibration places max(6, duration / 10)
# distinct stations that see all five cylinders: 20 fit for every seed tried (0-7),
# 30 fail for most seeds (a 20000-try search, ~25 s, then "could not find N stations").
# The others are bounded by the sim.duration_s setting's one hour.
MAX_DURATION_S: dict[str, float] = {"pool-calibration": 200.0, "pool-survey": 3600.0, "approach": 3600.0}


def scenario_for(preset: str, seed: int, duration_s: float | None) -> PoolScenario:
    """The preset's scenario, its duration refused up front past what the preset supports;
    every command that simulates the pool (simulate, sonar serve, vehicle sim) builds it here."""
    limit = MAX_DURATION_S.get(preset)
    if duration_s is not None and limit is not None and not 0 < duration_s <= limit:
        raise UsageError(f"--duration {duration_s:g}: the {preset} preset supports durations up to {limit:g} s")
    try:
        return PoolScenario.from_preset(preset, seed=seed, duration_s=duration_s)
    except (ValueError, RuntimeError) as exc:  # RuntimeError: no trajectory fits (too many stations)
        raise UsageError(f"--preset {preset} --seed {seed}: {exc}") from None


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
            try:
                settings.set(SIM_RECORDERS[name][1], rate, where=f"--{name}-rate")
            except SettingsError as exc:
                raise UsageError(str(exc)) from None
    scenario = scenario_for(preset, seed, duration_s)
    out = Path(out)
    # written in a staging folder beside out and moved in when complete: an error, Ctrl-C or
    # SIGTERM leaves out as it was (no half session that a rerun would refuse as "not empty")
    with interrupts_raise(), staged_output(out, replace=force) as stage:
        summary = _write_session(stage, scenario, preset=preset, seed=seed, resolution=resolution,
                                 sensors=sensors, settings=settings)
    return {"session": str(out), **summary}


def _write_session(root: Path, scenario: PoolScenario, *, preset: str, seed: int, resolution: str,
                   sensors: list[str], settings: Settings) -> dict:
    epoch = SessionEpoch.now()
    try:
        session = SessionWriter(root, source="simulated", epoch=epoch, extra={
            "simulation": {"preset": preset, "seed": seed, "duration_s": scenario.duration,
                           "resolution": resolution}})
    except SessionError as exc:
        raise UsageError(str(exc)) from None
    scenario.write_ground_truth(root, resolution)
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
    return {"preset": preset, "seed": seed, "duration_s": scenario.duration,
            "sensors": sorted(session.manifest["sensors"])}
