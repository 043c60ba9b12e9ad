"""The simulated pool's textures kept on disk between runs (a cache, never a source of truth).

Building the plate, floor and wall textures of one world takes 1-1.5 s of CPU, which every
process that renders the pool paid again: the workstation's camera process at start-up (a
third of its first frame's latency on two busy cores), `oaw simulate`, the tests' many
subprocesses. The textures are a pure function of the world, the texel density and the
code that draws them, so they are stored as plain ``.npz`` arrays (no pickle) under a key
hashed from all three (the caller adds :func:`fingerprint` of its source files and of numpy's
and OpenCV's versions): a change to the drawing code makes new files, never reads stale ones.

Where: ``$OAW_CACHE_DIR`` if set (empty: no disk cache), else ``$XDG_CACHE_HOME`` or
``~/.cache``, then ``oaworkstation/textures``. At most ``MAX_FILES`` files are kept (the
oldest go). Any failure to read or write (read-only home, a cut file) only costs the time
of building the texture again.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import zipfile
from dataclasses import fields
from functools import lru_cache
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

MAX_FILES = 24  # a world at one resolution: 3 files, 27 MB at VGA, ~90 MB at FHD
_T = TypeVar("_T")


def texture_dir() -> Path | None:
    """The directory of the stored textures, or None when the disk cache is off."""
    explicit = os.environ.get("OAW_CACHE_DIR")
    if explicit is not None:
        return Path(explicit) / "textures" if explicit else None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "oaworkstation" / "textures"


@lru_cache(maxsize=8)
def fingerprint(sources: tuple[str, ...]) -> str | None:
    """Hash of the source files that draw a texture and of the libraries whose output it holds:
    part of every key, so that changed drawing code never reads an old file. None when a source
    cannot be read (a frozen or zipped install): then nothing can tell old files from new, and
    the caller keeps off the disk cache."""
    import cv2

    h = hashlib.sha1()
    for source in sources:
        try:
            h.update(Path(source).read_bytes())
        except OSError:
            return None
    h.update(f"{np.__version__} {cv2.__version__}".encode())
    return h.hexdigest()


def _digest(key: tuple) -> str:
    h = hashlib.sha1()
    for part in key:
        h.update(part.tobytes() if isinstance(part, np.ndarray) else repr(part).encode())
        h.update(b"|")
    return h.hexdigest()[:24]


def load(kind: str, key: tuple, cls: type[_T]) -> _T | None:
    """The stored ``cls`` instance under ``key``, or None (not stored, unreadable, cache off)."""
    directory = texture_dir()
    if directory is None:
        return None
    path = directory / f"{kind}-{_digest(key)}.npz"
    try:
        with np.load(path, allow_pickle=False) as data:
            values: dict[str, Any] = {}
            for f in fields(cls):  # type: ignore[arg-type]
                v = data[f.name]
                values[f.name] = v if v.ndim > 1 else (tuple(float(x) for x in v) if v.ndim == 1 else float(v))
        os.utime(path)  # recently used: kept longest
        return cls(**values)
    except (OSError, KeyError, ValueError, TypeError, EOFError, zipfile.BadZipFile):
        return None


def store(kind: str, key: tuple, texture: Any) -> None:
    """Write ``texture`` (a dataclass of arrays, floats and float tuples) under ``key``; errors ignored."""
    directory = texture_dir()
    if directory is None:
        return
    path = directory / f"{kind}-{_digest(key)}.npz"
    tmp = None
    try:
        directory.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, Any] = {f.name: np.asarray(getattr(texture, f.name)) for f in fields(texture)}
        fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{kind}-", suffix=".npz")
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)  # whole or not at all, also with several writers at once
        tmp = None
        _trim(directory)
    except OSError:
        pass
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass


def _trim(directory: Path) -> None:
    files = sorted(directory.glob("*.npz"), key=lambda p: p.stat().st_mtime)
    for old in files[:-MAX_FILES]:
        try:
            old.unlink()
        except OSError:
            pass
