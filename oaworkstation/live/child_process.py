"""The workstation's helper processes (simulated camera, 3D renderer, candidate finder): their pipe, their end."""

from __future__ import annotations

from typing import Any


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
