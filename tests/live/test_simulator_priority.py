"""The simulated sensors' processes yield the cores to the workstation."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from oaworkstation.live.child_process import BACKGROUND_NICENESS
from oaworkstation.live.devices import SIMULATOR_NICENESS, _die_with_parent

REPO = Path(__file__).resolve().parents[2]


def test_simulator_processes_run_at_lower_priority() -> None:
    mine = os.getpriority(os.PRIO_PROCESS, 0)
    out = subprocess.run([sys.executable, "-c", "import os; print(os.getpriority(os.PRIO_PROCESS, 0))"],
                         capture_output=True, text=True, check=True, preexec_fn=_die_with_parent).stdout
    assert int(out) == min(mine + SIMULATOR_NICENESS, 19)


def test_background_children_run_below_the_ui() -> None:
    """SLAM, the coarse model, the candidate finder and the 3D renderer below the twins, never SCHED_IDLE."""
    code = ("import os\n"
            "from oaworkstation.live.child_process import run_below_the_ui\n"
            "run_below_the_ui()\n"
            "print(os.sched_getscheduler(0) == os.SCHED_IDLE, os.getpriority(os.PRIO_PROCESS, 0))\n")
    mine = os.getpriority(os.PRIO_PROCESS, 0)
    niced = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert niced.split() == ["False", str(min(mine + BACKGROUND_NICENESS, 19))], niced
    assert BACKGROUND_NICENESS > SIMULATOR_NICENESS
    for module in ("oaworkstation/gui/render3d_proc.py", "oaworkstation/live/coarse_model.py",
                   "oaworkstation/live/slam_worker.py", "oaworkstation/live/marks.py"):
        text = (REPO / module).read_text()
        assert "run_below_the_ui()" in text and "SCHED_IDLE" not in text, module
