"""A stop request raised by a signal handler at the worst moment still ends the wait."""

import signal
import threading
import time

from oaworkstation.stopflag import StopFlag


def test_a_signal_inside_the_events_lock_does_not_deadlock():
    """The handler may run while the main thread holds the event's lock (leaving Event.wait):
    set_from_signal takes no lock, and the next wait sees the request."""
    flag = StopFlag(poll_s=0.01)
    with flag._event._cond:  # where Event.wait is between re-taking its lock and returning
        flag.set_from_signal()  # a plain Event.set() would block here for good
    t0 = time.monotonic()
    assert flag.wait(5.0)
    assert time.monotonic() - t0 < 1.0
    assert flag.is_set()


def test_wait_times_out_and_sees_a_thread_set():
    flag = StopFlag(poll_s=0.01)
    t0 = time.monotonic()
    assert not flag.wait(0.1)
    assert 0.09 <= time.monotonic() - t0 < 2.0
    threading.Timer(0.05, flag.set).start()
    assert flag.wait(5.0)


def test_real_signals_timed_to_the_waits_expiry_always_stop_the_loop():
    """SIGALRM sent when a once-a-period timed wait expires, as a test signals a progress loop."""
    if threading.current_thread() is not threading.main_thread():
        return
    for _ in range(20):
        flag = StopFlag(poll_s=0.002)
        old = signal.signal(signal.SIGALRM, lambda *_: flag.set_from_signal())
        try:
            signal.setitimer(signal.ITIMER_REAL, 0.01)
            end = time.monotonic() + 5.0
            while not flag.wait(0.01) and time.monotonic() < end:
                pass
            assert flag.is_set()
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old)
