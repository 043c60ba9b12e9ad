"""A pool of writer threads behind a bounded queue with an explicit, counted drop policy.

Capture must never wait for the disk. Work items (e.g. a stereo frame to encode
and write) go into a bounded queue served by N threads (JPEG encoding and file
I/O release the GIL, so threads use both cores). When the queue is full the
policy decides, and every drop is counted and reported to ``on_drop``:

- ``drop-newest``: refuse the incoming item (the default for live capture: what
  is queued is older and will be written in order);
- ``drop-oldest``: discard the oldest queued item to make room;
- ``block``: wait for room (offline producers such as simulated sessions, which
  must not lose anything and can run slower).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any, Callable, Generic, TypeVar

T = TypeVar("T")

POLICIES = ("drop-newest", "drop-oldest", "block")


class WriterPool(Generic[T]):
    """``submit(item)`` returns at once (or blocks under ``block``); ``close()`` drains."""

    def __init__(self, work: Callable[[T], Any], *, threads: int = 2, queue_size: int = 256,
                 policy: str = "drop-newest", on_done: Callable[[T, Any], None] | None = None,
                 on_error: Callable[[T, BaseException], None] | None = None,
                 on_drop: Callable[[T], None] | None = None, name: str = "writer",
                 cost: Callable[[T], float] | None = None, max_cost: float | None = None):
        if policy not in POLICIES:
            raise ValueError(f"drop policy {policy!r} is not one of {', '.join(POLICIES)}")
        if threads < 1 or queue_size < 1:
            raise ValueError("threads and queue_size must be >= 1")
        self._work, self._on_done, self._on_error, self._on_drop = work, on_done, on_error, on_drop
        self.policy, self.queue_size = policy, int(queue_size)
        # Optional second bound, e.g. bytes of queued images: full when either bound is reached
        # (an item larger than max_cost alone is still accepted into an empty queue).
        self._cost, self.max_cost = cost, max_cost
        self._queued_cost = 0.0
        self._queue: deque[tuple[T, float]] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self._busy = 0
        self.submitted = self.completed = self.dropped = self.failed = 0
        self.max_queued = 0
        self.busy_s = 0.0  # summed worker time (to report headroom)
        self.errors: list[str] = []
        self._threads = [threading.Thread(target=self._run, name=f"{name}-{i}", daemon=True) for i in range(threads)]
        for t in self._threads:
            t.start()

    # producer side -----------------------------------------------------------
    def submit(self, item: T, timeout: float | None = None) -> bool:
        """Queue one item; False when the drop policy refused it (counted)."""
        dropped_items: list[T] = []
        refused = False
        with self._cond:
            if self._closed:
                raise RuntimeError("writer pool is closed")
            self.submitted += 1
            c = float(self._cost(item)) if self._cost is not None else 0.0
            if self._full(c):
                if self.policy == "drop-newest":
                    self.dropped += 1
                    refused = True
                elif self.policy == "drop-oldest":
                    while self._queue and self._full(c):
                        old, oc = self._queue.popleft()
                        self._queued_cost -= oc
                        self.dropped += 1
                        dropped_items.append(old)
                else:
                    end = None if timeout is None else time.monotonic() + timeout
                    while self._full(c) and not self._closed:
                        left = None if end is None else end - time.monotonic()
                        if left is not None and left <= 0:
                            break
                        self._cond.wait(left)
                    if self._full(c):
                        self.dropped += 1
                        refused = True
            if not refused:
                self._queue.append((item, c))
                self._queued_cost += c
                self.max_queued = max(self.max_queued, len(self._queue))
                self._cond.notify_all()
        if self._on_drop is not None:
            for d in ([item] if refused else dropped_items):
                self._on_drop(d)
        return not refused

    def _full(self, incoming_cost: float) -> bool:
        if len(self._queue) >= self.queue_size:
            return True
        return (self.max_cost is not None and bool(self._queue)
                and self._queued_cost + incoming_cost > self.max_cost)

    @property
    def queued(self) -> int:
        with self._cond:
            return len(self._queue)

    def stats(self) -> dict:
        with self._cond:
            return {"submitted": self.submitted, "completed": self.completed, "dropped": self.dropped,
                    "failed": self.failed, "queued": len(self._queue), "in_progress": self._busy,
                    "max_queued": self.max_queued, "queue_size": self.queue_size, "policy": self.policy,
                    "queued_cost": self._queued_cost, "max_cost": self.max_cost,
                    "threads": len(self._threads), "busy_s": round(self.busy_s, 6)}

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until everything queued so far is done."""
        end = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self._queue or self._busy:
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def close(self, timeout: float | None = None) -> dict:
        """Drain the queue, stop the threads, return the final counters."""
        self.flush(timeout)
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        for t in self._threads:
            t.join(timeout)
        return self.stats()

    # worker side ---------------------------------------------------------------
    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._closed:
                    self._cond.wait()
                if not self._queue:
                    return
                item, c = self._queue.popleft()
                self._queued_cost -= c
                self._busy += 1
                self._cond.notify_all()
            t0 = time.perf_counter()
            try:
                result = self._work(item)
            except BaseException as exc:  # a failed write must not kill the pool
                with self._cond:
                    self.failed += 1
                    if len(self.errors) < 100:
                        self.errors.append(f"{type(exc).__name__}: {exc}")
                if self._on_error is not None:
                    self._on_error(item, exc)
            else:
                with self._cond:
                    self.completed += 1
                if self._on_done is not None:
                    try:
                        self._on_done(item, result)
                    except BaseException as exc:
                        with self._cond:
                            self.failed += 1
                            self.errors.append(f"on_done {type(exc).__name__}: {exc}")
            finally:
                with self._cond:
                    self.busy_s += time.perf_counter() - t0
                    self._busy -= 1
                    self._cond.notify_all()
