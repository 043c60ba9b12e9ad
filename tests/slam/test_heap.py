"""Freed heap pages go back to the system after a burst (the global BA's), on glibc."""

import json
import subprocess
import sys

import pytest

BURST = """
import json, numpy as np, psutil
from oaworkstation.slam.heap import release_freed_memory
process = psutil.Process()
keep, burst = [], []
for _ in range(3000):  # 64 KB blocks (below the mmap threshold) pinned apart by small live ones
    burst.append(np.ones(8192))
    keep.append(np.ones(16))
del burst
freed = process.memory_info().rss
trimmed = release_freed_memory()
print(json.dumps({"trimmed": trimmed, "freed_mb": freed / 2**20, "after_mb": process.memory_info().rss / 2**20}))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc_trim")
def test_a_freed_burst_is_given_back():
    """In a fresh interpreter (the suite's own heap would blur the figures): freeing the 190 MB burst
    alone gives back a few MB (measured 7); the trim gives back the rest."""
    out = subprocess.run([sys.executable, "-c", BURST], capture_output=True, text=True, timeout=120, check=True)
    r = json.loads(out.stdout)
    assert r["trimmed"] and r["freed_mb"] - r["after_mb"] > 100, r
