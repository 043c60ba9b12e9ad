"""Where the workstation keeps the user's files: never inside the installed package or the checkout."""

from __future__ import annotations

import os
from pathlib import Path


def config_dir() -> Path:
    """$XDG_CONFIG_HOME/oaworkstation (default ~/.config/oaworkstation)."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "oaworkstation"


def user_calib_dir() -> Path:
    """The user's active calibrations: $OAW_CALIB_DIR, else config_dir()/calib."""
    env = os.environ.get("OAW_CALIB_DIR")
    return Path(env) if env else config_dir() / "calib"


def shipped_dir() -> Path:
    """Files that ship inside the package (forms, icons, shipped calibrations, example configs)."""
    return Path(__file__).resolve().parents[1] / "resources"


def shipped_calib_dir() -> Path:
    """The calibrations that ship with the workstation (read-only: nothing writes here)."""
    return shipped_dir() / "calib"
