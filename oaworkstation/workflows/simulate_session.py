"""Simulate a whole session: ground truth, then each sensor's stream from one scenario.

Each sensor's writer (simulate_stereo, simulate_sonar, simulate_telemetry) samples
the same trajectory at its own rate and stamps with its own receive-time model, so
a simulated session has exactly the layout and timing quirks of a recorded one.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any, Callable, Union

from oaworkstation.errors import UsageError
from oaworkstation.fileio import write_json_atomic
from oaworkstation.progress import Progress
from oaworkstation.recording.session import SessionError, SessionWriter
from oaworkstation.settings import Settings, SettingsError
from oaworkstation.sim.clock import SensorClock
from oaworkstation.sim.open_water import OpenWaterScenario
from oaworkstation.sim.presets import MAX_CLOCK_OFFSET_S, MAX_DURATION_S, OPEN_WATER_PRESET, PRESET_SENSORS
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

Scenario = Union[PoolScenario, OpenWaterScenario]

# ground_truth/clock.json (clock_truth): the receive-time models and the sonar-camera offset
CLOCK_TRUTH_PATH = "ground_truth/clock.json"


def scenario_for(preset: str, seed: int, duration_s: float | None, *, return_to_start: bool = False,
                 blackout_s: tuple[float, float] | None = None) -> PoolScenario:
    """The preset's scenario, its duration refused up front past what the preset supports;
    every command that simulates the pool (simulate, sonar serve, vehicle sim) builds it here."""
    limit = MAX_DURATION_S.get(preset)
    if duration_s is not None and limit is not None and not 0 < duration_s <= limit:
        raise UsageError(f"--duration {duration_s:g}: the {preset} preset supports durations up to {limit:g} s")
    if return_to_start and preset != "plate-survey":
        raise UsageError(f"--return-to-start: only the plate-survey preset returns to its start, not {preset}")
    try:
        return PoolScenario.from_preset(preset, seed=seed, duration_s=duration_s, return_to_start=return_to_start,
                                        blackout_s=blackout_s)
    except (ValueError, RuntimeError) as exc:  # RuntimeError: no trajectory fits (too many stations)
        where = "--blackout" if blackout_s is not None and "blackout" in str(exc) else f"--preset {preset} --seed {seed}"
        raise UsageError(f"{where}: {exc}") from None


def session_scenario_for(preset: str, seed: int, duration_s: float | None, *, return_to_start: bool = False,
                         blackout_s: tuple[float, float] | None = None) -> Scenario:
    """:func:`scenario_for`, plus the open-water approach (a session-only preset)."""
    if preset != OPEN_WATER_PRESET:
        return scenario_for(preset, seed, duration_s, return_to_start=return_to_start, blackout_s=blackout_s)
    if return_to_start or blackout_s is not None:
        raise UsageError(f"--return-to-start and --blackout are pool options; {preset} has no camera")
    limit = MAX_DURATION_S[preset]
    if duration_s is not None and not 0 < duration_s <= limit:
        raise UsageError(f"--duration {duration_s:g}: the {preset} preset supports durations up to {limit:g} s")
    try:
        return OpenWaterScenario.from_preset(seed=seed, duration_s=duration_s)
    except ValueError as exc:
        raise UsageError(f"--preset {preset} --seed {seed}: {exc}") from None


def clock_truth(clocks: dict[str, SensorClock], settings: Settings, clock_offset_s: float) -> dict:
    """ground_truth/clock.json: the receive-time model of each sensor and the sonar-camera offset.

    ``sonar_minus_camera_offset_s`` is what `oaw calibrate --clock-offset` estimates: the sonar's
    host stamp minus the camera's host stamp of one instant, on average. It is the simulated
    ``--clock-offset`` plus the latency difference of the two models (sim.sonar_latency_s -
    sim.stereo_latency_s: 0.012 - 0.045 = -0.033 s by default); both sensors' half-normal jitters
    have the same mean and cancel. Null when the session lacks either sensor.
    """
    def model(name: str) -> dict:
        latency_key = SIM_RECORDERS[name][2]
        c = clocks.get(name)
        return {"latency_s": float(settings[latency_key]), "jitter_s": float(settings["sim.jitter_s"]),
                "stamp_offset_s": float(c.stamp_offset_s) if c else 0.0,
                "mean_stamp_delay_s": float(c.mean_stamp_delay_s()) if c else None, "simulated": c is not None}

    sensors = {name: model(name) for name in SIM_RECORDERS}
    both = "sonar" in clocks and "stereo" in clocks
    effective = clocks["sonar"].mean_stamp_delay_s() - clocks["stereo"].mean_stamp_delay_s() if both else None
    return {"schema_version": 1, "sonar_clock_offset_s": float(clock_offset_s),
            "sonar_minus_camera_offset_s": None if effective is None else float(effective),
            "definition": "sonar host stamp minus camera host stamp of one instant (mean): the simulated "
                          "sonar clock offset plus sonar latency minus camera latency; the equal jitters cancel",
            "sensors": sensors}


def default_sensors(preset: str) -> list[str]:
    """The sensors a session of ``preset`` gets when --sensors is not given."""
    return list(PRESET_SENSORS.get(preset, tuple(SIM_RECORDERS)))


def _sample_count(name: str, duration_s: float, rate_hz: float) -> int | None:
    """Frames (stereo) or pings (sonar) a recorder will write, for the progress total."""
    if name == "stereo":
        return int(math.ceil(duration_s * rate_hz - 1e-9))
    if name == "sonar":
        return simulate_sonar.ping_count(duration_s, rate_hz)
    return None  # telemetry: written in one pass


def simulate_session(out: Path, *, preset: str, seed: int = 0, duration_s: float | None = None,
                     rates: dict[str, float | None] | None = None, resolution: str = "VGA",
                     sensors: list[str] | None = None, force: bool = False,
                     settings: Settings | None = None, quiet: bool = False,
                     progress_interval_s: float = 5.0, return_to_start: bool = False,
                     blackout_s: tuple[float, float] | None = None, clock_offset_s: float = 0.0) -> dict:
    """Write the session into ``out``; returns the summary `oaw simulate` prints.

    Progress (a bar on a terminal, plain lines every ``progress_interval_s`` otherwise) goes
    to stderr unless ``quiet``. ``clock_offset_s``: the sonar's host stamps are that much later
    than its latency model gives (negative: earlier); ground_truth/clock.json records it with
    the offset a calibration should find (:func:`clock_truth`).
    """
    sensors = default_sensors(preset) if sensors is None else sensors
    unknown = [s for s in sensors if s not in SIM_RECORDERS]
    if unknown:
        raise UsageError(f"--sensors: unknown {', '.join(unknown)} (choose from {', '.join(SIM_RECORDERS)})")
    if not math.isfinite(clock_offset_s) or abs(clock_offset_s) > MAX_CLOCK_OFFSET_S:
        raise UsageError(f"--clock-offset {clock_offset_s:g}: give seconds within +-{MAX_CLOCK_OFFSET_S:g}")
    if clock_offset_s != 0 and "sonar" not in sensors:
        raise UsageError(f"--clock-offset {clock_offset_s:g}: offsets the sonar's stamps, but the session has no sonar")
    allowed = PRESET_SENSORS.get(preset)
    if allowed is not None:
        refused = [s for s in sensors if s not in allowed]
        if refused:
            raise UsageError(f"--sensors {','.join(refused)}: the {preset} preset renders only "
                             f"{' and '.join(allowed)} (the stereo renderer draws the pool, not open water)")
    settings = settings or Settings()
    for name, rate in (rates or {}).items():
        if rate is not None:
            try:
                settings.set(SIM_RECORDERS[name][1], rate, where=f"--{name}-rate")
            except SettingsError as exc:
                raise UsageError(str(exc)) from None
    scenario = session_scenario_for(preset, seed, duration_s, return_to_start=return_to_start, blackout_s=blackout_s)
    if isinstance(scenario, OpenWaterScenario):
        # the approach's own ping rate unless one is given (the pool's 15 Hz default would make
        # a 40 m, 1000-bin log half as large again for nothing); the ground truth records it
        if (rates or {}).get("sonar") is None:
            settings.set("sim.sonar_rate_hz", scenario.ping_rate_hz, where="open-water-approach")
        scenario.ping_rate_hz = float(settings["sim.sonar_rate_hz"])
    out = Path(out)
    # written in a staging folder beside out and moved in when complete: an error, Ctrl-C or
    # SIGTERM leaves out as it was (no half session that a rerun would refuse as "not empty")
    with interrupts_raise(), staged_output(out, replace=force) as stage:
        summary = _write_session(stage, scenario, preset=preset, seed=seed, resolution=resolution,
                                 sensors=sensors, settings=settings, quiet=quiet,
                                 progress_interval_s=progress_interval_s, clock_offset_s=clock_offset_s)
    return {"session": str(out), **summary}


def _write_session(root: Path, scenario: Scenario, *, preset: str, seed: int, resolution: str,
                   sensors: list[str], settings: Settings, quiet: bool = False,
                   progress_interval_s: float = 5.0, clock_offset_s: float = 0.0) -> dict:
    epoch = SessionEpoch.now()
    try:
        session = SessionWriter(root, source="simulated", epoch=epoch, extra={
            "simulation": {"preset": preset, "seed": seed, "duration_s": scenario.duration,
                           "resolution": resolution, "sonar_clock_offset_s": float(clock_offset_s)}})
    except SessionError as exc:
        raise UsageError(str(exc)) from None
    if isinstance(scenario, OpenWaterScenario):
        gt_files = scenario.write_ground_truth(root, resolution)
    else:
        scenario.write_ground_truth(root, resolution)
        gt_files = {"world": "ground_truth/world.json", "trajectory": "ground_truth/trajectory.csv"}
    jitter = settings["sim.jitter_s"]
    clocks = {name: SensorClock(epoch, latency_s=settings[SIM_RECORDERS[name][2]], jitter_s=jitter, seed=seed * 31 + i,
                                stamp_offset_s=clock_offset_s if name == "sonar" else 0.0)
              for i, name in enumerate(sensors)}
    (root / CLOCK_TRUTH_PATH).parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(root / CLOCK_TRUTH_PATH, clock_truth(clocks, settings, clock_offset_s))
    session.add_sensor("ground_truth", "ground_truth", {**gt_files, "clock": CLOCK_TRUTH_PATH})
    for name in sensors:
        record, rate_key, _ = SIM_RECORDERS[name]
        rate = settings[rate_key]
        clock = clocks[name]
        if not quiet:
            print(f"oaw simulate: {name} at {rate:g} Hz ...", file=sys.stderr, flush=True)
        unit = {"stereo": "frame", "sonar": "ping"}.get(name, "record")
        with Progress(_sample_count(name, scenario.duration, rate), name, command="simulate", quiet=quiet,
                      interval_s=progress_interval_s, unit=unit) as bar:
            def step(done: int, total: int, bar: Progress = bar) -> None:
                bar.update(done - bar.count)

            record(scenario, session, rate_hz=rate, clock=clock, seed=seed, resolution=resolution,
                   progress=step)
    stereo = session.manifest["sensors"].get("stereo")
    if stereo and "calibration" in stereo.get("files", {}):
        # the calibration used: the rig's true in-water stereo calibration (as if Dataset 1 had been run)
        session.manifest["calibration"] = {"stereo": stereo["files"]["calibration"],
                                           "source": "simulated ground truth", "opto_acoustic": None}
    session.finish()
    summary: dict = {"preset": preset, "seed": seed, "duration_s": scenario.duration,
                     "sensors": sorted(session.manifest["sensors"])}
    if isinstance(scenario, OpenWaterScenario):
        summary.update({"targets": len(scenario.world.targets), "fish_school": scenario.world.school is not None,
                        "range_steps": [{"start_s": float(a), "range_m": float(b)}
                                        for a, b in zip(scenario.range_times_s, scenario.range_values_m)],
                        "stereo": "none: the stereo renderer draws the pool only"})
    return summary
