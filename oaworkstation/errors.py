"""The error every command turns into one line on stderr and exit status 2."""

from __future__ import annotations


class UsageError(Exception):
    """A user mistake on the command line or in an input file: exit status 2."""
