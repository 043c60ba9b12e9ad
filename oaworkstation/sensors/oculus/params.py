"""Settings of the Oculus sonar link (sent to the sonar as fire messages)."""

from oaworkstation.settings.schema import Param, declare

SECTION = declare("sonar", "Oculus sonar", [
    Param("host", str, "", "sonar IP address; empty: discover by UDP status broadcast"),
    Param("port", int, 52100, "sonar TCP data port", minimum=1, maximum=65535),
    Param("status_port", int, 52102, "UDP status broadcast port", minimum=1, maximum=65535),
    Param("mode", str, "LF", "frequency mode: LF 750 kHz / 130 deg, HF 1.2 MHz / 70 deg",
          choices=("LF", "HF"), device=True),
    Param("range_m", float, 2.0, "maximum range", "m", 0.1, 120.0, device=True),
    Param("gain_percent", float, 50.0, "receiver gain", "%", 0.0, 100.0, device=True),
    Param("gamma", int, 127, "gamma correction byte (255 = 1.0, 127 = 0.5)", minimum=0, maximum=255,
          device=True),
    Param("ping_rate", str, "high", "ping rate", choices=("normal", "high", "highest", "low", "lowest",
                                                          "standby"), device=True),
    Param("data_bits", int, 8, "sample depth (32: v2 'scientific' samples, TVG off)", choices=(8, 16, 32),
          device=True),
    Param("beams", int, 512, "number of beams", choices=(256, 512), device=True),
    Param("speed_of_sound", float, 0.0, "speed of sound; 0: computed from salinity", "m/s", 0.0, 1600.0,
          device=True),
    Param("salinity_ppt", float, 0.0, "water salinity (0 fresh, 35 sea)", "ppt", 0.0, 50.0, device=True),
    Param("fire_version", int, 2, "fire message version", choices=(1, 2)),
    Param("gain_rows", bool, False, "ask the sonar for a gain word at the start of each image row", device=True),
    Param("gain_assist", bool, False, "let the sonar adjust the gain (gain assist flag)", device=True),
    Param("network_speed", int, 255, "link speed cap sent to the sonar (255: link speed)", "Mbit/s", 0, 255,
          device=True),
    Param("status_timeout_s", float, 5.0, "no status broadcast for this long: sonar lost", "s", 0.5, 60.0),
    Param("ping_timeout_s", float, 10.0, "no ping for this long: reconnect and fire again", "s", 0.5, 120.0),
    Param("reconnect_max_s", float, 5.0, "longest wait between reconnection attempts", "s", 0.05, 60.0),
])
