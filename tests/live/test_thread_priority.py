"""The UI thread stays ahead of its process's other threads (live/thread_priority.py)."""

from __future__ import annotations

import os
import sys
import threading

import pytest

from oaworkstation.live.thread_priority import WORKER_THREAD_NICENESS, lower_other_threads

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread niceness is Linux's")


def test_every_other_thread_is_lowered_and_the_ui_thread_is_not():
    ui = threading.get_native_id()
    base = os.getpriority(os.PRIO_PROCESS, ui)
    ready, done = threading.Event(), threading.Event()
    tid: list[int] = []

    def worker() -> None:
        tid.append(threading.get_native_id())
        ready.set()
        done.wait(10)

    t = threading.Thread(target=worker, daemon=True)
    t.start()
    ready.wait(5)
    try:
        assert lower_other_threads(ui) >= 1
        assert os.getpriority(os.PRIO_PROCESS, tid[0]) == min(base + WORKER_THREAD_NICENESS, 19)
        assert os.getpriority(os.PRIO_PROCESS, ui) == base
        assert lower_other_threads(ui) == 0  # already lowered: nothing to do the second time
    finally:
        done.set()
        t.join(5)
