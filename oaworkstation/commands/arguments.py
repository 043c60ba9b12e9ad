"""Argument types and checks shared by every `oaw` sub-command.

One validation layer so that every expected failure (a bad number, a missing
or unreadable file, an output folder that cannot be written) becomes one line
on stderr and exit status 2, and only real bugs give a traceback:

- the number types reject NaN, inf and values outside their range at parse time
  (``argparse.ArgumentTypeError``, reported by the parser as
  ``oaw CMD: error: argument --x: ...``); the range is named in the message and
  should be named in the option's help too (``help=f"... ({POSITIVE})"``);
- the path types name what is wrong (no such file, a folder where a file is
  expected, a file where a folder is expected, not writable);
- :func:`add_command` makes a sub-command's parser (and the parsers nested
  under it) report parse errors in one line instead of usage + error;
- :func:`staged_output` writes a command's outputs into a hidden folder beside
  the destination and moves them in only when the command finished, so an
  error or an interrupt never leaves a half-written result.

Commands written later (slam, ba, track, sonar detect, record, ...) use the
same helpers: ``p = add_command(sub, "name", help=...)`` then
``p.add_argument("--rate", type=positive_float, help=f"... ({POSITIVE})")``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path
from typing import NoReturn

from oaworkstation.errors import UsageError
from oaworkstation.workflows.staging import Interrupted, interrupts_raise, staged_output, writable_anchor

__all__ = ["Interrupted", "interrupts_raise", "staged_output", "writable_anchor"]  # re-exported for commands

# range phrases for help texts (the same words the errors use)
POSITIVE = "a finite number > 0"
NON_NEGATIVE = "a finite number >= 0"
POSITIVE_INT = "an integer >= 1"
NON_NEGATIVE_INT = "an integer >= 0"
PORT = "1-65535"


# --- parsers that report in one line ------------------------------------------------

class OneLineArgumentParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr (exit 2), like UsageError's.

    argparse's own error() prints the usage and then the message: two or more
    lines that scripts reading stderr cannot tell from a crash report.
    """

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def one_line_errors(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Make ``parser`` (and the sub-parsers it creates later) report errors in one line."""
    if not isinstance(parser, OneLineArgumentParser):
        # the dispatcher's sub-parsers action creates plain ArgumentParsers; switching the
        # class keeps every option already added and makes nested add_subparsers inherit it
        parser.__class__ = type("OneLine" + type(parser).__name__, (OneLineArgumentParser, type(parser)), {})
    return parser


def add_command(sub: argparse._SubParsersAction, name: str, **kwargs) -> argparse.ArgumentParser:
    """``sub.add_parser(name, **kwargs)`` with one-line errors (for every `oaw` sub-command)."""
    return one_line_errors(sub.add_parser(name, **kwargs))


# --- numbers ------------------------------------------------------------------------

def _number(text: str, kind: type) -> float | int:
    if kind is int:
        try:
            return int(text, 10)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


class NumberType:
    """An argparse type for a finite number within a range, that can name its range.

    A class rather than a closure so that ``describe`` and ``bounds`` are typed
    attributes (help texts and the hostile-input tests read them).
    """

    # argparse names the type in "invalid <name> value" messages
    __name__ = "number"

    def __init__(self, low: float | None, high: float | None, kind: type,
                 low_open: bool, high_open: bool, describe: str) -> None:
        self.describe = describe
        # the range itself, for tests and tools that generate values outside it
        self.bounds: tuple[float | None, float | None, bool, bool, type] = (low, high, low_open, high_open, kind)

    def __call__(self, text: str) -> float | int:
        low, high, low_open, high_open, kind = self.bounds
        value = _number(text, kind)
        if low is not None and (value < low or (low_open and value == low)):
            raise argparse.ArgumentTypeError(f"{text} is out of range: must be {self.describe}")
        if high is not None and (value > high or (high_open and value == high)):
            raise argparse.ArgumentTypeError(f"{text} is out of range: must be {self.describe}")
        return value

    def __repr__(self) -> str:
        return f"NumberType({self.describe!r})"


def number_in(low: float | None = None, high: float | None = None, *, kind: type = float,
              low_open: bool = False, high_open: bool = False, unit: str = "") -> NumberType:
    """An argparse type for a finite ``kind`` within [low, high] (open ends with low_open/high_open).

    The returned callable has ``.describe`` (e.g. "a finite number in (0, 1]") for help texts
    and ``.bounds`` = (low, high, low_open, high_open, kind).
    """
    noun = "an integer" if kind is int else "a finite number"
    u = f" {unit}" if unit else ""

    def fmt(x: float) -> str:
        return str(int(x)) if kind is int else f"{x:g}"

    if low is not None and high is not None:
        describe = f"{noun} in {'(' if low_open else '['}{fmt(low)}, {fmt(high)}{')' if high_open else ']'}{u}"
    elif low is not None:
        describe = f"{noun} {'>' if low_open else '>='} {fmt(low)}{u}"
    elif high is not None:
        describe = f"{noun} {'<' if high_open else '<='} {fmt(high)}{u}"
    else:
        describe = noun
    return NumberType(low, high, kind, low_open, high_open, describe)


finite_float = number_in()
positive_float = number_in(0.0, low_open=True)
non_negative_float = number_in(0.0)
probability = number_in(0.0, 1.0)
positive_int = number_in(1, kind=int)
non_negative_int = number_in(0, kind=int)
seed_int = number_in(0, 2**32 - 1, kind=int)  # numpy's seeds are unsigned 32-bit words
port = number_in(1, 65535, kind=int)
port_or_zero = number_in(0, 65535, kind=int)  # 0: let the system choose (servers)
SEED = seed_int.describe
PORT_OR_ZERO = "0-65535, 0 = any free port"


# --- paths --------------------------------------------------------------------------

def existing_file(text: str) -> Path:
    """An existing, readable regular file (a folder given here is named as a folder)."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: is a folder, not a file")
    if not path.exists():
        raise argparse.ArgumentTypeError(f"{text}: no such file")
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text}: not a regular file")
    if not os.access(path, os.R_OK):
        raise argparse.ArgumentTypeError(f"{text}: not readable")
    return path


def existing_folder(text: str) -> Path:
    """An existing folder (a file given here is named as a file)."""
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"{text}: no such folder")
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: is a file, not a folder")
    return path


def output_folder(text: str) -> Path:
    """A folder to write into: existing or creatable, never an existing file, writable."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: exists and is a file, not a folder")
    try:
        writable_anchor(path)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text}: not writable: {exc}") from None
    return path


def output_file(text: str) -> Path:
    """A file to create: not a folder, its folder existing or creatable and writable."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: is a folder, not a file")
    try:
        writable_anchor(path.parent if str(path.parent) else Path("."))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text}: not writable: {exc}") from None
    return path


def require_empty_folder(path: Path, flag: str, *, force: bool = False, force_flag: str | None = None) -> None:
    """Refuse a non-empty output folder unless ``force`` (the caller then replaces it)."""
    if path.is_dir() and any(path.iterdir()) and not force:
        hint = f"use {force_flag} to replace it" if force_flag else "choose a new or empty folder"
        raise UsageError(f"{flag} {path}: not empty ({hint})")


def say(command: str, message: str) -> None:
    """One diagnostic line on stderr in the dispatcher's format, ``oaw CMD: message``."""
    print(f"oaw {command}: {message}", file=sys.stderr, flush=True)
