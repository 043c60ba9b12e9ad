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


def pytest_collection_modifyitems(config, items):
    """Slow Monte Carlo / soak tests run only with OAW_SLOW=1 or -m slow."""
    marks = config.getoption("-m") or ""
    if os.environ.get("OAW_SLOW") == "1" or "slow" in marks.replace("not slow", ""):
        return
    skip = pytest.mark.skip(reason="slow: run with OAW_SLOW=1 (make test-slow)")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
