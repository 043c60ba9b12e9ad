"""The bounded writer pool: every item written or counted as dropped, per policy."""

from __future__ import annotations

import threading
import time

import pytest

from oaworkstation.recording.writer_pool import WriterPool


def _gated_pool(policy, queue_size=3):
    gate = threading.Event()
    done, dropped = [], []

    def work(item):
        gate.wait(5)
        return item

    pool = WriterPool(work, threads=1, queue_size=queue_size, policy=policy,
                      on_done=lambda item, _: done.append(item), on_drop=dropped.append)
    return pool, gate, done, dropped


def test_drop_newest_refuses_and_counts():
    pool, gate, done, dropped = _gated_pool("drop-newest")
    pool.submit(0)
    time.sleep(0.05)  # the worker holds item 0
    results = [pool.submit(i) for i in range(1, 8)]
    assert results == [True, True, True, False, False, False, False]
    gate.set()
    stats = pool.close()
    assert sorted(done) == [0, 1, 2, 3] and dropped == [4, 5, 6, 7]
    assert stats["dropped"] == 4 and stats["completed"] == 4 and stats["submitted"] == 8
    assert stats["max_queued"] == 3


def test_drop_oldest_discards_queued():
    pool, gate, done, dropped = _gated_pool("drop-oldest")
    pool.submit(0)
    time.sleep(0.05)
    assert all(pool.submit(i) for i in range(1, 8))
    gate.set()
    stats = pool.close()
    assert sorted(done) == [0, 5, 6, 7] and dropped == [1, 2, 3, 4] and stats["dropped"] == 4


def test_block_loses_nothing_and_times_out():
    pool, gate, done, dropped = _gated_pool("block", queue_size=2)
    pool.submit(0)
    time.sleep(0.05)
    pool.submit(1), pool.submit(2)
    t0 = time.monotonic()
    assert pool.submit(3, timeout=0.1) is False  # still full after the timeout: counted
    assert time.monotonic() - t0 >= 0.09
    threading.Timer(0.1, gate.set).start()
    assert pool.submit(4) is True  # waits for room
    stats = pool.close()
    assert sorted(done) == [0, 1, 2, 4] and dropped == [3] and stats["dropped"] == 1


def test_failures_are_counted_and_pool_survives():
    seen = []

    def work(i):
        if i % 3 == 0:
            raise OSError(f"disk full at {i}")
        return i

    pool = WriterPool(work, threads=2, queue_size=100, on_error=lambda item, exc: seen.append(item))
    for i in range(10):
        pool.submit(i)
    stats = pool.close()
    assert stats["failed"] == 4 and stats["completed"] == 6 and sorted(seen) == [0, 3, 6, 9]
    assert "disk full" in pool.errors[0]
    with pytest.raises(RuntimeError):
        pool.submit(1)


def test_bad_arguments():
    with pytest.raises(ValueError, match="drop policy"):
        WriterPool(lambda x: x, policy="lossy")
    with pytest.raises(ValueError):
        WriterPool(lambda x: x, threads=0)


def test_cost_bound_applies_with_the_count_bound():
    gate = threading.Event()
    pool = WriterPool(lambda item: gate.wait(5), threads=1, queue_size=100, policy="drop-oldest",
                      cost=lambda item: item[1], max_cost=10.0)
    pool.submit(("busy", 1.0))
    time.sleep(0.05)
    for name in "abc":
        assert pool.submit((name, 4.0))
    stats = pool.stats()
    assert stats["dropped"] == 1 and stats["queued"] == 2 and stats["queued_cost"] == 8.0
    assert pool.submit(("huge", 50.0))  # larger than the bound: evicts everything, then fits alone
    assert pool.stats()["queued"] == 1 and pool.stats()["dropped"] == 3
    gate.set()
    assert pool.close()["completed"] == 2
