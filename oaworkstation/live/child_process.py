"""Ending the workstation's helper processes (simulated camera, 3D renderer, candidate finder)."""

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
