"""The workstation's helper processes (simulated camera, 3D renderer, candidate finder): their pipe, their end."""

from __future__ import annotations

from typing import Any

# Helper processes that work back to back (SLAM, the coarse model, the candidate finder, the 3D
# renderer) run this much below the UI. On two saturated cores bench_gui's worst UI stalls were
# mostly time the UI thread spent runnable but waiting for a core (its schedstat: 20-49 ms of a
# 30-60 ms stall), not work of its own.
BACKGROUND_NICENESS = 8


def run_below_the_ui(increment: int = BACKGROUND_NICENESS) -> None:
    """Lower this (child) process's scheduling priority to the UI's plus ``increment``; a no-op
    where that is refused.

    Not SCHED_IDLE, though it gave bench_gui --replay shorter stalls (docs/internals.md): on the
    simulated pool the sensor twins fill both cores, and idle children did not run
    at all there: no candidate in 30 s, no second coarse cloud in 60 s (both CI failures), no 3D
    render, and a quit waiting minutes for a child's start.
    """
    from oaworkstation.live.thread_priority import nice_below_parent

    nice_below_parent(increment)


def end_child_process(conn: Any, proc: Any, reader: Any = None, timeout_s: float = 10.0) -> None:
    """Ask a child to exit (None over its pipe), wait, kill it if it hangs, close the pipe.

    ``reader``: a thread reading the pipe, joined before the pipe closes under it.

    Each child treats None as "clean up and exit" (the 3D renderer clears its
    scene first), so a kill is only the fallback.
    """
    if conn is not None:
        try:
            conn.send(None)
        except (OSError, ValueError):
            pass
    if proc is not None:
        try:
            proc.wait(timeout_s)
        except Exception:
            proc.kill()
            proc.wait(5)
    if reader is not None:
        reader.join(5)
    if conn is not None:
        conn.close()


class PipeConnection:
    """Pickled messages over a pair of binary file objects (the child's stdin/stdout)."""

    def __init__(self, rfile: Any, wfile: Any) -> None:
        self.rfile, self.wfile = rfile, wfile

    def send(self, obj: Any) -> None:
        import pickle

        pickle.dump(obj, self.wfile, protocol=pickle.HIGHEST_PROTOCOL)
        self.wfile.flush()

    def recv(self) -> Any:
        import pickle

        return pickle.load(self.rfile)  # EOFError when the other side is gone

    def close(self) -> None:
        for f in (self.rfile, self.wfile):
            try:
                f.close()
            except OSError:
                pass


class IdleChildWorker:
    """A child process fed one message at a time, only when it has answered the last (Qt-free).

    The live coarse model and live SLAM share this: ``start`` launches ``module``'s
    ``child_main`` and sends it ``config``; the child answers ("ready", None) or ("error",
    text), then one (kind, payload) reply per message. ``send_if_idle`` drops a message
    while one is in flight, so the child keeps its own rate and never queues behind a
    sensor. Subclasses keep their results in ``_on_reply`` (called under ``_lock``).

    The pipe is written by a sender thread of its own, never by the caller: a stereo pair
    is 1.5 MB through a 64 KB pipe, so the write lasts until the (lower-priority) child has
    read it all, and the UI thread that offers frames measured 30 ms stalls there on a busy
    machine. The caller's arrays are pickled later, so it must not change them afterwards
    (the live frames are never changed once delivered).
    """

    name = "child"

    def __init__(self) -> None:
        import queue
        import threading

        self.proc: Any = None
        self.conn: Any = None
        self._reader: Any = None
        self._sender: Any = None
        self._outbox: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self._busy = self._ready = self._stopping = False
        self.version = 0          # bumps with every result the child published
        self.offered = 0
        self.last_error: str | None = None

    def _start_child(self, module: str, config: Any) -> None:
        import subprocess
        import sys
        import threading

        cmd = [sys.executable, "-c", f"from {module} import child_main; child_main()"]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
        self.conn = PipeConnection(self.proc.stdout, self.proc.stdin)
        self.conn.send(config)
        kind, payload = self.conn.recv()
        if kind != "ready" or self._stopping:  # a bad configuration, or stopped while starting
            self.stop()
            if kind != "ready":
                raise RuntimeError(f"{self.name} process: {payload}")
            return
        self._reader = threading.Thread(target=self._read, name=self.name, daemon=True)
        self._reader.start()
        self._sender = threading.Thread(target=self._send_loop, name=f"{self.name}-sender", daemon=True)
        self._sender.start()
        self._ready = True

    def _send_loop(self) -> None:
        """Write the queued messages in order; a broken pipe releases the claim and ends the loop."""
        while True:
            message = self._outbox.get()
            if message is _STOP_SENDING:
                return
            try:
                self.conn.send(message)
            except (OSError, ValueError, AttributeError):  # the child is gone (or the pipe closed)
                with self._lock:
                    self._busy = False
                return

    def _read(self) -> None:
        while True:
            try:
                kind, payload = self.conn.recv()
            except (EOFError, OSError, ValueError):
                return
            with self._lock:
                self._busy = False
                if kind == "error":
                    self.last_error = str(payload)
                else:
                    self._on_reply(kind, payload)

    def _on_reply(self, kind: str, payload: Any) -> None:
        raise NotImplementedError

    def _claim(self) -> bool:
        """Mark the child busy if it is ready and idle (call under ``_lock``)."""
        if not self._ready or self._busy:
            return False
        self._busy = True
        return True

    def _send_claimed(self, message: Any) -> bool:
        """Queue a message after ``_claim`` for the sender thread (a broken pipe releases the claim)."""
        if self._sender is None:
            with self._lock:
                self._busy = False
            return False
        self._outbox.put(message)
        self.offered += 1
        return True

    def send_if_idle(self, message: Any) -> bool:
        with self._lock:
            if not self._claim():
                return False
        return self._send_claimed(message)

    def stop(self) -> None:
        was_ready = self._ready
        self._ready, self._stopping = False, True
        proc = self.proc
        if not was_ready and proc is not None and proc.poll() is None:
            # still starting (it has not said ready): it holds nothing, and below the UI it may
            # wait long for a core before it could read the stop; its starter thread then
            # sees the pipe close
            proc.kill()
        if self._sender is not None:  # what was queued goes first, then the sender ends
            self._outbox.put(_STOP_SENDING)
            self._sender.join(10)
        end_child_process(self.conn, self.proc, self._reader)
        self.conn = self.proc = self._reader = self._sender = None


_STOP_SENDING = object()  # the sender thread's end-of-queue mark
