"""Names, default lengths and limits of the simulated presets, without the simulator.

`oaw --help` and every sub-command's parser describe the presets; importing the
scenarios themselves would pull in scipy.ndimage and the renderers (about 1.5 s
on this machine) on every start of the command line. The scenario modules take
these values from here, so there is one source.
"""

from __future__ import annotations

# the pool's trajectories (sim/scenario.py)
POOL_PRESETS: tuple[str, ...] = ("pool-calibration", "pool-survey", "approach", "plate-survey")
DEFAULT_DURATION_S: dict[str, float] = {"pool-calibration": 60.0, "pool-survey": 60.0, "approach": 30.0,
                                        "plate-survey": 120.0}

# the open-water approach (sim/open_water.py) and its default ping rate
OPEN_WATER_PRESET = "open-water-approach"
OPEN_WATER_PING_RATE_HZ = 10.0

# Longest trajectory each preset supports. pool-calibration places max(6, duration / 10)
# distinct stations that see all five cylinders: 20 fit for every seed tried (0-7),
# 30 fail for most seeds (a 20000-try search, ~25 s, then "could not find N stations").
# The others are bounded by the sim.duration_s setting's one hour.
# The open-water approach (search, then 30 m -> 1.5 m) lasts 80-120 s depending on the seeded
# speed; a shorter --duration cuts the approach short, a longer one changes nothing (the
# vehicle holds its station 3 s and the session ends), so its limit is only a sanity bound.
MAX_DURATION_S: dict[str, float] = {"pool-calibration": 200.0, "pool-survey": 3600.0, "approach": 3600.0,
                                    "plate-survey": 3600.0, OPEN_WATER_PRESET: 600.0}

# every preset `oaw simulate` writes; sonar serve and vehicle sim keep to the pool's
SESSION_PRESETS: tuple[str, ...] = POOL_PRESETS + (OPEN_WATER_PRESET,)

# sensors each preset can render (the pool's stereo renderer draws the pool, not open water)
PRESET_SENSORS: dict[str, tuple[str, ...]] = {OPEN_WATER_PRESET: ("sonar", "telemetry")}

# --clock-offset bound: a sonar whose stamps are seconds off is a broken setup, not an offset to estimate
MAX_CLOCK_OFFSET_S = 2.0
