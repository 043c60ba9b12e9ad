"""Freed memory is kept for reuse in the live processes (live/allocator.py)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from oaworkstation.live import allocator

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")

# a child that, 100 times, makes eight 1 MB arrays and drops them together (as a ping's
# intermediate arrays are), and reports its page faults
CHURN = ("import resource, numpy as np\n"
         "{setup}"
         "a = np.ones(1)\n"
         "before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
         "for _ in range(100):\n"
         "    held = [np.ones(1 << 17) * k for k in range(8)]\n"
         "    del held\n"
         "print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)\n")


def _faults(setup: str, env: dict) -> int:
    out = subprocess.run([sys.executable, "-c", CHURN.format(setup=setup)], capture_output=True, text=True,
                         check=True, env=env).stdout
    return int(out.split()[-1])


def test_arrays_made_and_dropped_stop_faulting_in_and_children_inherit_it():
    plain = {k: v for k, v in os.environ.items() if k not in allocator.ENVIRONMENT}
    default = _faults("", plain)
    tuned = _faults("from oaworkstation.live.allocator import keep_freed_memory\nassert keep_freed_memory()\n", plain)
    inherited = _faults("", {**plain, **allocator.ENVIRONMENT})
    # freed together, they leave the heap's top free and glibc trims it: every round faults in again
    assert default > 20000, default
    assert tuned < default / 10 and inherited < default / 10, (default, tuned, inherited)
