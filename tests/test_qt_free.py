"""Everything outside oaworkstation/gui imports with PyQt5 and pyqtgraph unimportable."""

import json
import subprocess
import sys
from pathlib import Path

import oaworkstation

CHECK = r"""
import importlib, pkgutil, sys, os
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('PyQt5', 'pyqtgraph', 'PySide2', 'PySide6', 'PyQt6'):
            raise ImportError('blocked for the Qt-free test: ' + name)
        return None
sys.meta_path.insert(0, Block())
os.environ.pop('DISPLAY', None)
import oaworkstation
names = []
for m in pkgutil.walk_packages(oaworkstation.__path__, 'oaworkstation.'):
    if m.name.startswith('oaworkstation.gui') or m.name.endswith('__main__'):
        continue  # __main__ runs the program (and the GUI) when imported
    importlib.import_module(m.name)
    names.append(m.name)
import oaworkstation.settings
oaworkstation.settings.schema()
assert not any(k.split('.')[0] in ('PyQt5', 'pyqtgraph') for k in sys.modules)
import json
print(json.dumps(names))
"""


def _modules_outside_gui() -> set[str]:
    """Every module file of the package outside gui/ (what the check must have imported)."""
    root = Path(oaworkstation.__file__).parent
    names = set()
    for path in root.rglob("*.py"):
        rel = path.relative_to(root.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[1:2] == ["gui"] or parts[-1] == "__main__":
            continue
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if len(parts) > 1:
            names.add(".".join(parts))
    return names


def test_core_imports_without_qt():
    out = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True, timeout=300,
                         cwd=Path(oaworkstation.__file__).parents[1])
    assert out.returncode == 0, out.stderr
    imported = set(json.loads(out.stdout.strip().splitlines()[-1]))
    missing = _modules_outside_gui() - imported
    assert not missing, f"modules outside gui/ not covered: {sorted(missing)}"
    assert {"oaworkstation.live.devices", "oaworkstation.live.recorder", "oaworkstation.live.models",
            "oaworkstation.live.marks", "oaworkstation.workflows.calibrate_session"} <= imported
