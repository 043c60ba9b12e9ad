"""Helpers of the oculus tests: free loopback ports (tests run in parallel)."""

from __future__ import annotations

import socket

import pytest


def _free_port(kind: int) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.fixture
def udp_port() -> int:
    return _free_port(socket.SOCK_DGRAM)


@pytest.fixture
def tcp_port() -> int:
    return _free_port(socket.SOCK_STREAM)


@pytest.fixture
def three_raw(shared_data):
    """The real three-ping capture (replayed by the simulated sonar)."""
    return shared_data / "oculus" / "three_pings_8bit.raw"
