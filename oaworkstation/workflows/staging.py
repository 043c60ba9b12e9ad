"""Outputs that appear whole or not at all, and interrupts that clean up.

A command that writes a session or other outputs stages them in a hidden
folder beside the destination and renames it into place at the end; an error,
Ctrl-C or SIGTERM removes the staging folder instead. Used by the workflows
and, through oaworkstation.commands.arguments, by every command.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import tempfile
import threading
from pathlib import Path
from typing import Iterator

from oaworkstation.errors import UsageError


def writable_anchor(path: Path) -> Path:
    """The nearest existing ancestor of ``path``, checked to be a folder we can create entries in.

    Raises ValueError with the reason. The check creates and removes a probe
    folder, because permission bits lie (root, read-only mounts, /proc).
    """
    anchor = path
    while not anchor.exists() and not anchor.is_symlink():
        if anchor.parent == anchor:
            break
        anchor = anchor.parent
    if not anchor.is_dir():
        raise ValueError(f"{anchor} is a file, not a folder")
    try:
        probe = tempfile.mkdtemp(prefix=".oaw-probe-", dir=anchor)
    except OSError as exc:
        raise ValueError(f"cannot create anything in {anchor} ({exc.strerror or exc})") from None
    os.rmdir(probe)
    return anchor


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived while a command was writing its outputs."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@contextlib.contextmanager
def interrupts_raise() -> Iterator[None]:
    """Turn SIGTERM (and SIGINT) into :class:`Interrupted` in the main thread while the block runs.

    SIGINT already raises KeyboardInterrupt; SIGTERM would kill the process
    without running any cleanup, leaving half-written files.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame) -> None:
        raise Interrupted(signum)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextlib.contextmanager
def staged_output(out: str | Path, *, replace: bool = False, flag: str = "OUT_DIR",
                  force_flag: str | None = "--force") -> Iterator[Path]:
    """Yield a hidden staging folder beside ``out``; on success it becomes ``out``.

    On any exception (UsageError, an interrupt, a bug) the staging folder is
    removed and ``out`` is left as it was. ``out`` must not exist or be an empty
    folder, unless ``replace`` (then the old folder is removed only after the
    new result is complete).
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"{flag} {out}: exists and is a file, not a folder")
    if out.is_dir() and any(out.iterdir()) and not replace:
        hint = f"use {force_flag} to replace it" if force_flag else "choose a new or empty folder"
        raise UsageError(f"{flag} {out}: not empty ({hint})")
    try:
        writable_anchor(out.parent)
        out.parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
        umask = os.umask(0o022)
        os.umask(umask)
        stage.chmod(0o777 & ~umask)  # mkdtemp's 0700 would become the result's mode
    except (OSError, ValueError) as exc:
        raise UsageError(f"{flag} {out}: not writable: {exc}") from None
    try:
        yield stage
        old = None
        if out.is_dir():
            if any(out.iterdir()):
                old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
                os.replace(out, old / "previous")
            else:
                out.rmdir()
        os.replace(stage, out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
