"""`pip install .` gives a package that runs on its own: the shipped files are package data, and
`oaw --help`, `oaw simulate` and the GUI screenshot work from outside the checkout."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import oaworkstation

REPO = Path(oaworkstation.__file__).resolve().parents[1]


def _setuptools_is_recent() -> bool:
    try:
        import setuptools
    except ImportError:
        return False
    return int(setuptools.__version__.split(".")[0]) >= 77


@pytest.mark.skipif(not _setuptools_is_recent(), reason="building the wheel offline needs setuptools >= 77 "
                                                        "(make install brings it)")
def test_installed_package_runs_outside_the_checkout(tmp_path):
    src, site, elsewhere = tmp_path / "src", tmp_path / "site", tmp_path / "elsewhere"
    shutil.copytree(REPO / "oaworkstation", src / "oaworkstation",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    build = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                            "--target", str(site), str(src)], capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stderr[-2000:]
    assert (site / "oaworkstation" / "resources" / "ui" / "session_bar.ui").is_file()
    assert (site / "oaworkstation" / "resources" / "calib" / "SN28145137.conf").is_file()
    elsewhere.mkdir()
    # PYTHONFAULTHANDLER: a crash in native code (CI once saw the screenshot run end by SIGSEGV with
    # nothing on stderr) prints every thread's Python stack
    env = dict(os.environ, PYTHONPATH=str(site), QT_QPA_PLATFORM="offscreen",
               XDG_CONFIG_HOME=str(tmp_path / "config"), PYTHONFAULTHANDLER="1")

    def oaw(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "oaworkstation", *args], cwd=elsewhere, env=env,
                              capture_output=True, text=True, timeout=timeout)

    where = subprocess.run([sys.executable, "-c", "import oaworkstation; print(oaworkstation.__file__)"],
                           cwd=elsewhere, env=env, capture_output=True, text=True)
    assert Path(where.stdout.strip()).is_relative_to(site)
    assert oaw("--help").returncode == 0
    sim = oaw("simulate", "sess", "--duration", "2")
    assert sim.returncode == 0, sim.stderr[-2000:]
    assert set(json.loads(sim.stdout)["sensors"]) == {"ground_truth", "stereo", "sonar", "telemetry"}
    shot = oaw("--screenshot", "shot.png", "--quit-after", "8", timeout=180)
    assert shot.returncode == 0, shot.stderr[-2000:]
    assert (elsewhere / "shot.png").stat().st_size > 10_000
