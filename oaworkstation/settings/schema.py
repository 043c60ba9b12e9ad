"""One typed settings schema: every device and module declares its parameters here.

A module declares a section at import time with :func:`declare`; the GUI's
parameter table is generated from :func:`schema`. Values are validated by
type, range and choices, and errors name the key (and the file it came from).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any

# Modules that declare settings sections (imported by schema()).
SETTINGS_MODULES = [
    "oaworkstation.sim.params",
    "oaworkstation.sensors.oculus.params",
    "oaworkstation.sensors.zed.params",
    "oaworkstation.sensors.mavlink.params",
    "oaworkstation.recording.params",
    "oaworkstation.calibration.params",
    "oaworkstation.settings.display_params",
    "oaworkstation.tracking.params",
    "oaworkstation.model.params",
    "oaworkstation.slam.params",
]


class SettingsError(ValueError):
    """A setting that does not fit its declaration; the message names the key."""


@dataclass(frozen=True)
class Param:
    name: str
    type: type
    default: Any
    description: str = ""
    unit: str = ""
    minimum: float | None = None
    maximum: float | None = None
    choices: tuple | None = None
    device: bool = False  # True: applied to a device, which confirms or rejects it

    def validate(self, value: Any, key: str = "", where: str = "") -> Any:
        """Coerce and check a value; raise SettingsError naming key and source."""
        label = f"{key or self.name}" + (f" (in {where})" if where else "")
        try:
            if self.type is bool:
                if isinstance(value, str):
                    low = value.strip().lower()
                    if low not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                        raise ValueError(value)
                    v: Any = low in ("true", "1", "yes", "on")
                elif isinstance(value, (bool, int)) and value in (0, 1, True, False):
                    v = bool(value)
                else:
                    raise ValueError(value)
            elif self.type is int:
                if isinstance(value, bool):
                    raise ValueError(value)
                if isinstance(value, float) and not value.is_integer():
                    raise ValueError(value)
                v = int(value) if not isinstance(value, str) else int(value.strip(), 0)
            elif self.type is float:
                if isinstance(value, bool):
                    raise ValueError(value)
                v = float(value)
                if v != v or v in (float("inf"), float("-inf")):
                    raise ValueError(value)
            else:
                v = self.type(value)
        except (TypeError, ValueError):
            raise SettingsError(f"{label}: {value!r} is not a valid {self.type.__name__}") from None
        if self.choices is not None and v not in self.choices:
            raise SettingsError(f"{label}: {v!r} is not one of {', '.join(map(str, self.choices))}")
        if self.minimum is not None and v < self.minimum:
            raise SettingsError(f"{label}: {v} is below the minimum {self.minimum} {self.unit}".rstrip())
        if self.maximum is not None and v > self.maximum:
            raise SettingsError(f"{label}: {v} is above the maximum {self.maximum} {self.unit}".rstrip())
        return v


@dataclass
class Section:
    name: str
    title: str
    params: list[Param] = field(default_factory=list)
    description: str = ""

    def param(self, name: str) -> Param:
        for p in self.params:
            if p.name == name:
                return p
        raise KeyError(name)


_REGISTRY: dict[str, Section] = {}


def declare(name: str, title: str, params: list[Param], description: str = "") -> Section:
    """Declare (or extend) a settings section. Re-declaring a parameter replaces it."""
    section = _REGISTRY.setdefault(name, Section(name, title, [], description))
    for p in params:
        section.params = [q for q in section.params if q.name != p.name] + [p]
    return section


def schema() -> dict[str, Section]:
    """All declared sections, after importing every declaring module."""
    for module in SETTINGS_MODULES:
        importlib.import_module(module)
    return dict(_REGISTRY)


def lookup(key: str) -> Param:
    section, _, name = key.partition(".")
    sections = schema()
    if section not in sections or not name:
        raise SettingsError(f"{key}: unknown setting (sections: {', '.join(sorted(sections))})")
    try:
        return sections[section].param(name)
    except KeyError:
        known = ", ".join(p.name for p in sections[section].params)
        raise SettingsError(f"{key}: unknown setting in [{section}] (known: {known})") from None
