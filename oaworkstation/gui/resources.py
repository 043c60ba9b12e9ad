"""Where the GUI finds its Designer forms (ui/) and icons (resources/), and loading them.

Both folders sit at the repository root (next to the package, for the editable
install) and are looked up relative to this file; a missing form is a clear
error naming the path.
"""

from __future__ import annotations

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
UI_DIR = REPO_ROOT / "ui"
RESOURCES_DIR = REPO_ROOT / "resources"


def ui_path(name: str) -> Path:
    p = UI_DIR / name
    if not p.is_file():
        raise FileNotFoundError(f"{p}: Qt Designer form missing (the ui/ folder ships with oaworkstation)")
    return p


def load_form(widget, name: str):
    """Build a Designer form into ``widget`` (its named children become attributes)."""
    from PyQt5 import uic

    return uic.loadUi(str(ui_path(name)), widget)


def app_icon():
    """The application icon, or an empty QIcon when resources/ is not there."""
    from PyQt5.QtGui import QIcon

    p = RESOURCES_DIR / "icons" / "oaworkstation.svg"
    return QIcon(str(p)) if p.is_file() else QIcon()
