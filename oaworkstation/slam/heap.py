"""Give freed heap memory back to the system after a large, rare allocation burst.

A global bundle adjustment (a loop closure, the offline pass) builds a solver
problem over every keyframe: a few hundred MB that are freed when it returns, but
glibc's allocator keeps the pages, so a long live survey's resident size grows by
that much at each closure (measured: +170 MB at one closure, 927 -> 691 MB after a
trim). ``malloc_trim`` returns them. Elsewhere (macOS, musl) this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
from functools import lru_cache
from typing import Any


@lru_cache(maxsize=1)
def _libc() -> Any:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return libc if hasattr(libc, "malloc_trim") else None
    except OSError:
        return None


def release_freed_memory() -> bool:
    """True when the allocator gave memory back (glibc's malloc_trim)."""
    libc = _libc()
    return bool(libc.malloc_trim(0)) if libc is not None else False
