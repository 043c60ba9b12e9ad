"""Offering a frame to a helper process never waits for the process to read it."""

from __future__ import annotations

import time

import numpy as np

from oaworkstation.live.child_process import IdleChildWorker

SLOW_CHILD = '''
import os, sys, time
from oaworkstation.live.child_process import PipeConnection

def child_main():
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    conn = PipeConnection(sys.stdin.buffer, out)
    delay = conn.recv()
    conn.send(("ready", None))
    while True:
        time.sleep(delay)  # busy elsewhere (a lower-priority child on a loaded machine)
        msg = conn.recv()
        if msg is None:
            return
        conn.send(("done", (msg.shape, int(msg.reshape(-1)[-1]))))
'''


class _Slow(IdleChildWorker):
    name = "slow-child"

    def __init__(self) -> None:
        super().__init__()
        self.replies: list = []

    def _on_reply(self, kind, payload) -> None:
        self.replies.append((kind, payload))


def test_a_large_offer_returns_at_once_and_arrives_whole(tmp_path, monkeypatch):
    (tmp_path / "slow_child_module.py").write_text(SLOW_CHILD)
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    worker = _Slow()
    worker._start_child("slow_child_module", 0.8)
    try:
        frame = np.full((1000, 1000, 3), 7, np.uint8)  # 3 MB: far more than a pipe holds
        t0 = time.monotonic()
        assert worker.send_if_idle(frame)
        offered_s = time.monotonic() - t0
        assert not worker.send_if_idle(frame)  # one in flight: the next is dropped, not queued
        assert offered_s < 0.3, offered_s  # the child reads only after 0.8 s
        end = time.monotonic() + 20
        while not worker.replies and time.monotonic() < end:
            time.sleep(0.02)
        assert worker.replies == [("done", ((1000, 1000, 3), 7))]
        assert worker.send_if_idle(frame[:10])  # idle again once it answered
    finally:
        worker.stop()
    assert worker.proc is None
