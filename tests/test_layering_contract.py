"""The layering contract (pyproject.toml, run by `make lint`) is live: it passes on the tree and
fails on a copy that breaks a layer."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import oaworkstation

REPO = Path(oaworkstation.__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")

pytestmark = pytest.mark.skipif(not LINT.exists(), reason="import-linter is not installed (make install)")


def _copy(tmp_path: Path) -> Path:
    root = tmp_path / "tree"
    shutil.copytree(REPO / "oaworkstation", root / "oaworkstation",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "resources"))
    shutil.copy(REPO / "pyproject.toml", root / "pyproject.toml")
    return root


def _lint(root: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(root))
    return subprocess.run([str(LINT), "--no-cache"], cwd=root, env=env, capture_output=True, text=True, timeout=300)


def _append(path: Path, line: str) -> None:
    path.write_text(path.read_text(encoding="utf-8") + f"\n{line}\n", encoding="utf-8")


def test_contract_holds_on_the_tree_and_breaks_on_violations(tmp_path):
    root = _copy(tmp_path)
    clean = _lint(root)
    assert clean.returncode == 0, clean.stdout[-2000:]

    # a device importing the simulator's clock
    _append(root / "oaworkstation/sensors/oculus/client.py", "from oaworkstation.sim.clock import SensorClock")
    broken = _lint(root)
    assert broken.returncode != 0
    assert "Devices never import the simulator" in broken.stdout and "BROKEN" in broken.stdout
    assert "oaworkstation.sensors.oculus.client -> oaworkstation.sim.clock" in broken.stdout

    # processing importing the GUI (and so Qt)
    root = _copy(tmp_path / "second")
    _append(root / "oaworkstation/vision/cylinders.py", "import oaworkstation.gui.hud")
    broken = _lint(root)
    assert broken.returncode != 0
    assert "oaworkstation.vision is not allowed to import oaworkstation.gui" in broken.stdout
