"""Keep freed memory for reuse in the live processes (glibc malloc tuning; Qt-free).

The renderers and detectors make and drop arrays of 0.1-2 MB on every ping and frame. glibc
serves each of those with a fresh mmap and returns it at free, so every array's pages fault
in again: the simulated sonar took ~3,000 page faults a ping (113k minor faults over 30 pings
against 15k with the settings below), which on this virtual machine cost several ms a ping.
With a higher mmap threshold and trim threshold the heap keeps those pages.

The values bound what a process may hold unused: 64 MB at the heap's top before it is
trimmed, and arrays up to 16 MB from the heap.
"""

from __future__ import annotations

import ctypes
import os
import sys

MMAP_THRESHOLD_BYTES = 16 << 20
TRIM_THRESHOLD_BYTES = 64 << 20
TOP_PAD_BYTES = 16 << 20
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3  # glibc's mallopt parameters

ENVIRONMENT = {"MALLOC_MMAP_THRESHOLD_": str(MMAP_THRESHOLD_BYTES),
               "MALLOC_TRIM_THRESHOLD_": str(TRIM_THRESHOLD_BYTES),
               "MALLOC_TOP_PAD_": str(TOP_PAD_BYTES)}


def keep_freed_memory() -> bool:
    """Tune this process's malloc and give the same settings (by environment) to every process
    it starts from now on; False where the C library is not glibc (then nothing changes here,
    and the environment variables are ignored by other allocators)."""
    for key, value in ENVIRONMENT.items():
        os.environ.setdefault(key, value)
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    settings = ((_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES), (_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES),
                (_M_TOP_PAD, TOP_PAD_BYTES))
    return all([bool(mallopt(param, size)) for param, size in settings])
