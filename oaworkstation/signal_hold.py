"""Hold Ctrl-C and SIGTERM across a step that must not be cut in half, then act on them.

Starting a child process (``multiprocessing`` spawn, a process pool growing a
worker) writes the child's pickled start-up data down a pipe and only then
records the child. An exception raised by a signal handler in between leaves
either a child reading a truncated pickle (a traceback on the shared stderr)
or a started child that its pool never learns of: it waits on the pool's
queue for ever and keeps the parent's stderr open, so whoever waits for the
command's output hangs. Inside :func:`interrupts_held` the Python handlers of
SIGINT and SIGTERM only note the signal; the first one noted is handed to its
own handler when the block ends, so the interrupt still happens, a moment later.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Any, Iterator

HELD_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def interrupts_held() -> Iterator[None]:
    """Defer SIGINT / SIGTERM handlers written in Python until the block ends.

    Only Python-level handlers are held (the default KeyboardInterrupt one, or a
    command's own); an ignored or default (killing) disposition is left alone.
    Outside the main thread this does nothing, since handlers run only there.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    noted: list[int] = []

    def note(signum: int, frame) -> None:
        noted.append(signum)

    held: dict[int, Any] = {}
    for s in HELD_SIGNALS:
        handler = signal.getsignal(s)
        if callable(handler):
            held[s] = handler
            signal.signal(s, note)
    try:
        yield
    finally:
        for signum, own in held.items():
            signal.signal(signum, own)
        if noted:
            held[noted[0]](noted[0], None)
