"""Sonar settings <-> fire messages: what the client asks for and what the server reads back."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from oaworkstation.sensors.oculus import codec
from oaworkstation.sensors.oculus.params import SECTION
from oaworkstation.settings.schema import SettingsError
from oaworkstation.specs import M750D_MODES, SonarMode

# settings of the [sonar] section that go into the fire message
DEVICE_KEYS = tuple(p.name for p in SECTION.params if p.device) + ("fire_version",)
MODE_NUMBER = {"LF": 1, "HF": 2}


def default_settings() -> dict[str, Any]:
    return {p.name: p.default for p in SECTION.params}


def validate_settings(changes: dict[str, Any], base: dict[str, Any] | None = None) -> dict[str, Any]:
    """Merge and validate changes against the [sonar] schema; errors name the key."""
    out = dict(base if base is not None else default_settings())
    for key, value in changes.items():
        try:
            param = SECTION.param(key)
        except KeyError:
            known = ", ".join(p.name for p in SECTION.params)
            raise SettingsError(f"sonar.{key}: unknown sonar setting (known: {known})") from None
        out[key] = param.validate(value, f"sonar.{key}")
    if out["data_bits"] == 32 and out["fire_version"] != 2:
        raise SettingsError("sonar.data_bits: 32-bit samples need sonar.fire_version 2")
    mode = M750D_MODES[MODE_NUMBER[out["mode"]]]
    if out["range_m"] > mode.max_range_m:
        raise SettingsError(f"sonar.range_m: {out['range_m']} m is above the {mode.name} maximum "
                            f"{mode.max_range_m:g} m")
    return out


def fire_from_settings(s: dict[str, Any]) -> codec.FireMessage:
    """The SimpleFire message for validated settings (range always in metres)."""
    flags = codec.FLAG_RANGE_METRES | codec.FLAG_SIMPLE
    if s["data_bits"] == 16:
        flags |= codec.FLAG_16BIT
    if s["beams"] == 512:
        flags |= codec.FLAG_512_BEAMS
    if s.get("gain_rows"):
        flags |= codec.FLAG_SEND_GAIN
    if s.get("gain_assist"):
        flags |= codec.FLAG_GAIN_ASSIST
    version = int(s["fire_version"])
    return codec.FireMessage(
        master_mode=MODE_NUMBER[s["mode"]], ping_rate=codec.PING_RATES[s["ping_rate"]],
        network_speed=int(s.get("network_speed", 255)), gamma=int(s["gamma"]), flags=flags,
        range=float(s["range_m"]), gain_percent=float(s["gain_percent"]),
        speed_of_sound=float(s["speed_of_sound"]), salinity=float(s["salinity_ppt"]),
        ext_flags=codec.EXT_FLAG_32BIT if (version == 2 and s["data_bits"] == 32) else 0, version=version)


@dataclass(frozen=True)
class Requested:
    """What a fire message asks the sonar for, as the simulated sonar interprets it."""

    mode: SonarMode
    range_m: float
    n_beams: int
    data_bits: int
    gain_rows: bool
    gain_percent: float
    ping_rate_hz: float
    speed_of_sound: float
    version: int


def speed_of_sound_from_salinity(salinity_ppt: float, temperature_c: float = 20.0) -> float:
    """A simple empirical sound speed (Medwin 1975 at the surface) used when the fire sends 0."""
    t, s = temperature_c, salinity_ppt
    return 1449.2 + 4.6 * t - 0.055 * t * t + 0.00029 * t ** 3 + (1.34 - 0.010 * t) * (s - 35.0)


def requested(fire: codec.FireMessage) -> Requested:
    mode = M750D_MODES.get(fire.master_mode, M750D_MODES[1])
    rng = fire.range if fire.range_in_metres else fire.range / 100.0 * mode.max_range_m
    rng = min(max(rng, mode.min_range_m), mode.max_range_m)
    sos = fire.speed_of_sound if fire.speed_of_sound > 0 else speed_of_sound_from_salinity(fire.salinity)
    return Requested(mode, float(rng), 512 if fire.beams_512 else 256, fire.data_bits, fire.send_gain,
                     min(max(fire.gain_percent, 0.0), 100.0), codec.PING_RATE_HZ.get(fire.ping_rate, 10.0),
                     float(sos), fire.version)
