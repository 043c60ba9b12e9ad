"""Typed settings: the schema every module declares into, and the value store."""

from oaworkstation.settings.schema import Param, Section, SettingsError, declare, lookup, schema
from oaworkstation.settings.store import Settings, default_settings_path

__all__ = ["Param", "Section", "Settings", "SettingsError", "declare", "default_settings_path", "lookup", "schema"]
