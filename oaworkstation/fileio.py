"""Atomic file writes: nothing half-written is ever left under a file's real name.

Write to ``NAME.part`` in the same folder, flush and fsync, then rename over
NAME (atomic on POSIX). A crash leaves either the old file or the new one,
plus at most a stale .part that readers ignore.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


def part_path(path: str | Path) -> Path:
    path = Path(path)
    return path.with_name(path.name + ".part")


def write_bytes_atomic(path: str | Path, data: bytes, *, fsync: bool = True, make_parents: bool = False) -> Path:
    path = Path(path)
    if make_parents:
        path.parent.mkdir(parents=True, exist_ok=True)
    tmp = part_path(path)
    with open(tmp, "wb") as fh:
        fh.write(data)
        if fsync:
            fh.flush()
            os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


def write_text_atomic(path: str | Path, text: str, *, fsync: bool = True, make_parents: bool = False) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"), fsync=fsync, make_parents=make_parents)


def write_json_atomic(path: str | Path, data: Any, *, indent: int = 1, make_parents: bool = False,
                      trailing_newline: bool = False) -> Path:
    text = json.dumps(data, indent=indent) + ("\n" if trailing_newline else "")
    return write_text_atomic(path, text, make_parents=make_parents)
