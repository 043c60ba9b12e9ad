"""Settings values: defaults, then a user file (TOML or JSON), then overrides.

Observers (the GUI's parameter table, device workers) subscribe to changes;
the store itself knows nothing of Qt.
"""

from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path
from typing import Any, Callable, Iterable

from oaworkstation.fileio import write_text_atomic
from oaworkstation.settings.schema import SettingsError, lookup, schema


def default_settings_path() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or os.path.join(os.path.expanduser("~"), ".config")
    return Path(base) / "oaworkstation" / "settings.json"


class Settings:
    def __init__(self) -> None:
        self._values: dict[str, Any] = {}
        self._observers: list[Callable[[str, Any], None]] = []
        for section in schema().values():
            for p in section.params:
                self._values[f"{section.name}.{p.name}"] = p.default

    # loading ---------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path | None = None, overrides: Iterable[str] = ()) -> "Settings":
        s = cls()
        if path is not None:
            s.update_from_file(Path(path))
        for item in overrides:
            key, sep, value = item.partition("=")
            if not sep:
                raise SettingsError(f"override {item!r}: expected KEY=VALUE")
            s.set(key.strip(), value.strip(), where="command line")
        return s

    def update_from_file(self, path: Path) -> None:
        try:
            raw = path.read_bytes()
        except OSError as exc:
            raise SettingsError(f"{path}: cannot read settings ({exc.strerror})") from None
        try:
            if path.suffix.lower() == ".toml":
                data = tomllib.loads(raw.decode("utf-8"))
            else:
                data = json.loads(raw.decode("utf-8"))
        except (ValueError, UnicodeDecodeError) as exc:
            raise SettingsError(f"{path}: not valid {path.suffix.lstrip('.') or 'JSON'}: {exc}") from None
        if not isinstance(data, dict):
            raise SettingsError(f"{path}: expected a table of sections")
        pending = {}
        for section, values in data.items():
            if not isinstance(values, dict):
                raise SettingsError(f"{path}: [{section}] must be a table")
            for name, value in values.items():
                key = f"{section}.{name}"
                pending[key] = lookup(key).validate(value, key, str(path))
        for key, value in pending.items():  # all or nothing
            self._set_validated(key, value)

    # access ----------------------------------------------------------------
    def __getitem__(self, key: str) -> Any:
        if key not in self._values:
            lookup(key)  # raises with the known names
        return self._values[key]

    def get(self, key: str, default: Any = None) -> Any:
        return self._values.get(key, default)

    def section(self, name: str) -> dict[str, Any]:
        prefix = name + "."
        return {k[len(prefix):]: v for k, v in self._values.items() if k.startswith(prefix)}

    def set(self, key: str, value: Any, where: str = "") -> Any:
        v = lookup(key).validate(value, key, where)
        self._set_validated(key, v)
        return v

    def _set_validated(self, key: str, value: Any) -> None:
        old = self._values.get(key)
        self._values[key] = value
        if old != value:
            for cb in list(self._observers):
                cb(key, value)

    def subscribe(self, callback: Callable[[str, Any], None]) -> Callable[[], None]:
        self._observers.append(callback)
        return lambda: self._observers.remove(callback) if callback in self._observers else None

    def to_dict(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for key, value in self._values.items():
            section, _, name = key.partition(".")
            out.setdefault(section, {})[name] = value
        return out

    def save(self, path: str | Path) -> None:
        """Write all values as JSON atomically (temp file, then rename)."""
        write_text_atomic(path, json.dumps(self.to_dict(), indent=2, sort_keys=True), make_parents=True)
