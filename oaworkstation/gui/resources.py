"""Where the GUI finds its Designer forms and icons, and loading them.

Both ship inside the package (oaworkstation/resources/ui and .../icons, package
data), so an installed copy finds them wherever it runs; a missing form is a
clear error naming the path.
"""

from __future__ import annotations

from pathlib import Path

from oaworkstation.settings.paths import shipped_dir

RESOURCES_DIR = shipped_dir()
UI_DIR = RESOURCES_DIR / "ui"


def ui_path(name: str) -> Path:
    p = UI_DIR / name
    if not p.is_file():
        raise FileNotFoundError(f"{p}: Qt Designer form missing (the forms ship with oaworkstation as package data)")
    return p


def load_form(widget, name: str):
    """Build a Designer form into ``widget`` (its named children become attributes)."""
    from PyQt5 import uic

    return uic.loadUi(str(ui_path(name)), widget)


def app_icon():
    """The application icon, or an empty QIcon when it is missing."""
    from PyQt5.QtGui import QIcon

    p = RESOURCES_DIR / "icons" / "oaworkstation.svg"
    return QIcon(str(p)) if p.is_file() else QIcon()
