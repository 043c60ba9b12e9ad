"""Helpers for the SLAM tests: run a sub-command module the way the `oaw` dispatcher does."""

from __future__ import annotations

import argparse
import importlib

import pytest

from oaworkstation.errors import UsageError


def run_command(module: str, argv: list[str], capsys=None) -> int:
    """Parse argv with the module's own parser and run it; UsageError -> 2, as oaworkstation.cli does."""
    parser = argparse.ArgumentParser(prog="oaw")
    sub = parser.add_subparsers(dest="command")
    importlib.import_module(module).register(sub)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:
        import sys
        print(f"oaw {args.command}: error: {exc}", file=sys.stderr)
        return 2


@pytest.fixture
def oaw():
    return run_command
