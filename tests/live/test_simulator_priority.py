"""The simulated sensors' processes yield the cores to the workstation."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from oaworkstation.live.child_process import BACKGROUND_NICENESS
from oaworkstation.live.devices import CAMERA_SIMULATOR_NICENESS, SIMULATOR_NICENESS, _die_with_parent

REPO = Path(__file__).resolve().parents[2]


def test_simulator_processes_run_at_lower_priority() -> None:
    mine = os.getpriority(os.PRIO_PROCESS, 0)
    out = subprocess.run([sys.executable, "-c", "import os; print(os.getpriority(os.PRIO_PROCESS, 0))"],
                         capture_output=True, text=True, check=True, preexec_fn=_die_with_parent).stdout
    assert int(out) == min(mine + SIMULATOR_NICENESS, 19)


def test_the_camera_twin_streams_below_the_sonar_twin() -> None:
    """On two cores the camera twin cannot render 15 fps beside the workstation: once it streams
    it gives way to the sonar twin, whose every ping feeds the obstacle warning (live/devices.py)."""
    from oaworkstation.live.child_process import PipeConnection, end_child_process
    from oaworkstation.live.devices import camera_process_command, launch_camera_process
    from oaworkstation.settings import Settings

    mine = os.getpriority(os.PRIO_PROCESS, 0)
    proc = launch_camera_process(camera_process_command(Settings(), "VGA", 5.0))
    conn = PipeConnection(proc.stdout, proc.stdin)
    try:
        assert conn.recv()[0] == "ready"
        conn.recv()  # a frame: streaming
        assert os.getpriority(os.PRIO_PROCESS, proc.pid) == min(mine + CAMERA_SIMULATOR_NICENESS, 19)
    finally:
        end_child_process(conn, proc)
    assert CAMERA_SIMULATOR_NICENESS > SIMULATOR_NICENESS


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
