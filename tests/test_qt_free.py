"""Everything outside oaworkstation/gui imports with PyQt5 and pyqtgraph unimportable."""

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
print(len(names))
"""


def test_core_imports_without_qt():
    out = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True, timeout=300,
                         cwd=Path(oaworkstation.__file__).parents[1])
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.strip().splitlines()[-1]) >= 20
