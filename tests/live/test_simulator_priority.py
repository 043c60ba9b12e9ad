"""The simulated sensors' processes yield the cores to the workstation."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from oaworkstation.live.devices import SIMULATOR_NICENESS, _die_with_parent

REPO = Path(__file__).resolve().parents[2]


def test_simulator_processes_run_at_lower_priority() -> None:
    mine = os.getpriority(os.PRIO_PROCESS, 0)
    out = subprocess.run([sys.executable, "-c", "import os; print(os.getpriority(os.PRIO_PROCESS, 0))"],
                         capture_output=True, text=True, check=True, preexec_fn=_die_with_parent).stdout
    assert int(out) == min(mine + SIMULATOR_NICENESS, 19)


def test_background_children_wait_for_a_spare_core() -> None:
    """The 3D renderer and coarse model run SCHED_IDLE; SLAM and the candidate finder at niceness + 5."""
    code = ("import os\n"
            "from oaworkstation.live.child_process import run_below_the_ui\n"
            "import sys\n"
            "run_below_the_ui(idle=sys.argv[1] == 'idle')\n"
            "print(os.sched_getscheduler(0) == os.SCHED_IDLE, os.getpriority(os.PRIO_PROCESS, 0))\n")
    mine = os.getpriority(os.PRIO_PROCESS, 0)
    idle = subprocess.run([sys.executable, "-c", code, "idle"], capture_output=True, text=True, check=True).stdout
    assert idle.split()[0] == "True", idle
    niced = subprocess.run([sys.executable, "-c", code, "nice"], capture_output=True, text=True, check=True).stdout
    assert niced.split() == ["False", str(min(mine + 5, 19))], niced
    for module in ("oaworkstation/gui/render3d_proc.py", "oaworkstation/live/coarse_model.py"):
        assert "run_below_the_ui(idle=True)" in (REPO / module).read_text(), module
    for module in ("oaworkstation/live/slam_worker.py", "oaworkstation/live/marks.py"):
        assert "run_below_the_ui()" in (REPO / module).read_text(), module
