"""Settings of the simulated pool (the default start-up)."""

from oaworkstation.settings.schema import Param, declare

SECTION = declare("sim", "Simulated pool", [
    Param("enabled", bool, True, "run on the simulated pool instead of hardware"),
    Param("preset", str, "pool-calibration", "trajectory preset",
          choices=("pool-calibration", "pool-survey", "approach", "plate-survey")),
    Param("seed", int, 0, "random seed of the world and trajectory", minimum=0),
    Param("duration_s", float, 60.0, "trajectory length (live twins loop it)", "s", 5.0, 3600.0),
    Param("stereo_rate_hz", float, 5.0, "stereo frame rate in simulated sessions", "Hz", 0.5, 100.0),
    Param("sonar_rate_hz", float, 15.0, "sonar ping rate in simulated sessions", "Hz", 0.5, 40.0),
    Param("telemetry_rate_hz", float, 10.0, "telemetry rate in simulated sessions", "Hz", 1.0, 50.0),
    Param("stereo_latency_s", float, 0.045, "host receive latency of the camera", "s", 0.0, 1.0),
    Param("sonar_latency_s", float, 0.012, "host receive latency of the sonar", "s", 0.0, 1.0),
    Param("telemetry_latency_s", float, 0.020, "host receive latency of the telemetry", "s", 0.0, 1.0),
    Param("jitter_s", float, 0.003, "receive-time jitter (std) of every sensor", "s", 0.0, 0.5),
], "The simulated pool of the paper's section 6: sonar, stereo and vehicle from one ground truth.")
