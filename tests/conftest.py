"""Shared fixtures: the real recordings in ../shared/data, the slow-test switch."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def _shared_dir() -> Path:
    env = os.environ.get("OAW_SHARED_DIR")
    return Path(env) if env else REPO_ROOT.parent / "shared"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data: real recordings (Oculus captures, an ArduSub tlog, BAL problems)."""
    d = _shared_dir() / "data"
    if not d.is_dir():
        pytest.fail(f"the shared data folder {d} is missing (set OAW_SHARED_DIR to the shared/ folder)")
    return d


# Tests that run devices, links or the GUI against the wall clock (rates, start-up times, live
# tracking). `make test` runs them in a pass of their own, one at a time, after the rest has run on
# two workers (pytest-xdist): beside another worker they would measure the machine, not the code.
REALTIME_PATHS = ("tests/gui/", "tests/live/", "tests/oculus/", "tests/mavlink/", "tests/zed/", "tests/recording/",
                  "tests/hostile/test_hostile_interrupt.py")


def pytest_itemcollected(item) -> None:
    rel = Path(str(item.path)).resolve().relative_to(REPO_ROOT).as_posix()
    if rel.startswith(REALTIME_PATHS):
        item.add_marker(pytest.mark.realtime)


def pytest_collection_modifyitems(config, items):
    """Slow Monte Carlo / soak tests run only with OAW_SLOW=1 or -m slow."""
    marks = config.getoption("-m") or ""
    if os.environ.get("OAW_SLOW") == "1" or "slow" in marks.replace("not slow", ""):
        return
    skip = pytest.mark.skip(reason="slow: run with OAW_SLOW=1 (make test-slow)")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session", autouse=True)
def texture_cache(tmp_path_factory) -> Path:
    """The simulated pool's texture cache (sim/texture_store.py) of this test run, shared by every
    test and subprocess of it, never the user's ~/.cache. OAW_CACHE_DIR set by the caller wins."""
    if "OAW_CACHE_DIR" not in os.environ:
        os.environ["OAW_CACHE_DIR"] = str(tmp_path_factory.getbasetemp() / "oaw-cache")
    return Path(os.environ["OAW_CACHE_DIR"])
