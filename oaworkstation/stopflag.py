"""A stop request that a signal handler may raise without deadlocking the main thread.

``threading.Event.set()`` takes the event's internal lock. A Python signal
handler runs in the main thread between two bytecodes, and if the main thread
was just leaving ``Event.wait()`` (the lock re-taken, not yet released) the
handler's ``set()`` waits for a lock its own thread holds: the process hangs
for good. That window is narrow but is hit on purpose by anyone who signals a
loop right when its timed wait expires (a once-a-second progress line).

:class:`StopFlag` keeps the event for the threads that wait on it and adds a
plain attribute that the handler sets without any lock; waiters in the main
thread wake in slices short enough that the request is seen within
``poll_s``.
"""

from __future__ import annotations

import threading
import time


class StopFlag:
    """``set()`` from any thread, ``set_from_signal()`` from a signal handler; ``wait()`` sees both."""

    def __init__(self, poll_s: float = 0.05) -> None:
        self.poll_s = poll_s
        self._event = threading.Event()
        self._signalled = False  # written by signal handlers: no lock taken

    def set(self) -> None:
        self._event.set()

    def set_from_signal(self) -> None:
        """Safe inside a signal handler: assigns one attribute and returns."""
        self._signalled = True

    def is_set(self) -> bool:
        return self._signalled or self._event.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        """True once set (by a thread or a signal), False when ``timeout`` passed first."""
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            if self.is_set():
                return True
            left = self.poll_s if end is None else min(self.poll_s, end - time.monotonic())
            if left <= 0:
                return self.is_set()
            if self._event.wait(left):
                return True
