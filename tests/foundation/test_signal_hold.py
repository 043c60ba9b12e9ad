"""interrupts_held: a signal during a child's start waits until the start is whole, then acts."""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time

import pytest

from oaworkstation.signal_hold import interrupts_held


class Stop(Exception):
    pass


def _raise_stop(signum, frame) -> None:
    raise Stop(signal.Signals(signum).name)


def _child_sum(data: bytes) -> None:
    # exits 0 only if the whole start-up pickle arrived
    raise SystemExit(0 if len(data) == 64 * 2**20 else 3)


def test_sigint_inside_the_block_raises_after_it() -> None:
    # Python's own Ctrl-C handler, whatever this process inherited (CI and pytest-xdist workers
    # start with SIGINT ignored)
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    reached = False
    try:
        with pytest.raises(KeyboardInterrupt):
            with interrupts_held():
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.05)  # the handler would run here without the hold
                reached = True
        assert reached
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, old)


def test_held_sigterm_goes_to_the_commands_own_handler_once() -> None:
    old = signal.signal(signal.SIGTERM, _raise_stop)
    try:
        with pytest.raises(Stop, match="SIGTERM"):
            with interrupts_held():
                os.kill(os.getpid(), signal.SIGTERM)
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.05)
        assert signal.getsignal(signal.SIGTERM) is _raise_stop
    finally:
        signal.signal(signal.SIGTERM, old)


def test_ignored_and_default_dispositions_are_left_alone() -> None:
    old = signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        with interrupts_held():
            assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN
            os.kill(os.getpid(), signal.SIGTERM)  # ignored, as outside the block
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGTERM, old)


def test_a_signal_mid_spawn_leaves_a_whole_child() -> None:
    """64 MB of start-up data: the pipe write is long, and the signal lands inside it."""
    old = signal.signal(signal.SIGTERM, _raise_stop)
    ctx = multiprocessing.get_context("spawn")
    proc = ctx.Process(target=_child_sum, args=(b"x" * (64 * 2**20),))
    timer = threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGTERM))
    try:
        timer.start()
        with pytest.raises(Stop):
            with interrupts_held():
                proc.start()  # the child needs well over 0.3 s to start and read 64 MB
                assert proc.pid is not None
        proc.join(60)
        assert proc.exitcode == 0, f"child exit status {proc.exitcode}: its start-up data was cut"
    finally:
        timer.cancel()
        signal.signal(signal.SIGTERM, old)
        if proc.pid is not None and proc.is_alive():
            proc.kill()
            proc.join()
