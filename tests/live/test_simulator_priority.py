"""The simulated sensors' processes yield the cores to the workstation."""

from __future__ import annotations

import os
import subprocess
import sys

from oaworkstation.live.devices import SIMULATOR_NICENESS, _die_with_parent


def test_simulator_processes_run_at_lower_priority() -> None:
    mine = os.getpriority(os.PRIO_PROCESS, 0)
    out = subprocess.run([sys.executable, "-c", "import os; print(os.getpriority(os.PRIO_PROCESS, 0))"],
                         capture_output=True, text=True, check=True, preexec_fn=_die_with_parent).stdout
    assert int(out) == min(mine + SIMULATOR_NICENESS, 19)
