"""The UI thread ahead of its own process's other threads on the cores (Linux; Qt-free).

Linux schedules threads, not processes, and gives each its own niceness. In the workstation's
process the device threads (frame decoding, pilot assist on every ping), the children's
sender and reader threads and Qt's own all run at the UI thread's niceness, so on a
2-core laptop the UI thread queued behind them: bench_gui on the live pool with SLAM on,
worst stall 170-190 ms of which 107-149 ms waiting for a core. With every thread but the UI
thread at +4 the same run had 56 ms (36 ms waiting). The sensor twins run at +4 as well and
the background children at +8 (live/devices.py, live/child_process.py): the order is the UI,
then the in-process workers and the twins, then the children.
"""

from __future__ import annotations

import os
from pathlib import Path

WORKER_THREAD_NICENESS = 4  # below the UI thread, above the background children (+8)


def _lower_threads(target: int, keep_tid: int | None = None) -> int:
    """Every thread of this process but ``keep_tid`` to niceness ``target`` at least; how many
    were lowered. Threads that end meanwhile, or a refused call, are passed over."""
    try:
        tids = [int(p.name) for p in Path("/proc/self/task").iterdir()]
    except (OSError, ValueError):
        tids = [0]  # this thread alone
    lowered = 0
    for tid in tids:
        if tid == keep_tid:
            continue
        try:
            if os.getpriority(os.PRIO_PROCESS, tid) < target:
                os.setpriority(os.PRIO_PROCESS, tid, target)
                lowered += 1
        except OSError:
            continue
    return lowered


def lower_other_threads(keep_tid: int, increment: int = WORKER_THREAD_NICENESS) -> int:
    """Set every thread of this process but ``keep_tid`` to at least the UI's niceness plus
    ``increment``; returns how many were lowered now. Threads made later inherit their
    maker's niceness, so call it again from time to time (the main window's 2 Hz tick).
    A no-op where per-thread priorities are not available."""
    try:
        base = os.getpriority(os.PRIO_PROCESS, keep_tid)
    except (OSError, AttributeError):
        return 0
    return _lower_threads(min(base + int(increment), 19), keep_tid)


def nice_below_parent(increment: int) -> None:
    """Run this process at its parent's main-thread niceness plus ``increment`` (at least).

    Relative to the parent's main thread (the UI thread in the GUI), not to the thread that
    started this process: that one may itself have been lowered by ``lower_other_threads``,
    and a plain ``os.nice`` would then add both. Every thread already running is lowered too
    (the maths libraries start their pools at import, at the niceness of the moment: found at 0
    in a child at +8). A no-op where that is refused; a process can only be lowered, so one
    started lower stays there."""
    try:
        target = min(os.getpriority(os.PRIO_PROCESS, os.getppid()) + int(increment), 19)
    except (OSError, AttributeError):
        return
    _lower_threads(target)
