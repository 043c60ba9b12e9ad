"""The setup script: quick when nothing is missing; without root it names what to install."""

import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "sysdeps.sh"


@pytest.mark.skipif(shutil.which("dpkg-query") is None, reason="not a Debian system")
def test_nothing_missing_is_quick():
    t0 = time.monotonic()
    out = subprocess.run(["bash", str(SCRIPT)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert time.monotonic() - t0 < 10


@pytest.mark.skipif(shutil.which("dpkg-query") is None or os.geteuid() != 0 or shutil.which("setpriv") is None,
                    reason="needs root to drop to an unprivileged user")
def test_without_root_it_names_the_packages_and_stops():
    env = dict(os.environ, OAW_SYSDEPS_EXTRA="oaw-no-such-package-xyz", PATH="/usr/sbin:/usr/bin:/sbin:/bin")
    out = subprocess.run(["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", "bash", str(SCRIPT)],
                         capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 1
    assert "sudo apt-get install -y oaw-no-such-package-xyz" in out.stderr
