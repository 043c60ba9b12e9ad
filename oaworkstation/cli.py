"""The `oaw` command line.

Each subsystem owns its sub-command in its own module, exposing
``register(subparsers)`` which adds a parser whose ``func(args) -> int`` runs it.
Modules are imported lazily so `oaw --help` stays fast and a broken optional
subsystem cannot take the others down. With no sub-command, `oaw` starts the GUI.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from oaworkstation.errors import UsageError

# (sub-command, module exposing register(subparsers))
SUBCOMMANDS: list[tuple[str, str]] = [
    ("simulate", "oaworkstation.commands.simulate"),
    ("sonar", "oaworkstation.commands.sonar"),
    ("zed", "oaworkstation.commands.zed"),
    ("vehicle", "oaworkstation.commands.vehicle"),
    ("stereo", "oaworkstation.commands.stereo"),
    ("calibrate", "oaworkstation.commands.calibrate"),
    ("record", "oaworkstation.commands.record"),
    ("slam", "oaworkstation.commands.slam"),
    ("ba", "oaworkstation.commands.ba"),
    ("track", "oaworkstation.commands.track"),
    ("model", "oaworkstation.commands.model"),
    ("export", "oaworkstation.commands.export"),
]


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    from oaworkstation.commands.arguments import OneLineArgumentParser, output_file, positive_float

    parser = OneLineArgumentParser(
        prog="oaw",
        description="Opto-acoustic workstation. Without a sub-command it starts the GUI "
        "(on the simulated pool unless --config names real hardware).",
    )
    parser.add_argument("--config", help="settings file (TOML or JSON) for real hardware")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one setting, e.g. --set sonar.range_m=5")
    parser.add_argument("--screenshot", type=output_file, metavar="FILE",
                        help="save a screenshot of the main window to FILE (PNG)")
    parser.add_argument("--quit-after", type=positive_float, default=None, metavar="SECONDS",
                        help=f"quit the GUI after SECONDS, {positive_float.describe} (with --screenshot: take it then)")
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command")
    for name, module in SUBCOMMANDS:
        if only is not None and name != only:
            continue
        importlib.import_module(module).register(sub)
    return parser


# top-level options that take a value: their value is not the sub-command
_VALUED_OPTIONS = ("--config", "--set", "--screenshot", "--quit-after")


def _first_positional(argv: list[str]) -> str | None:
    skip = False
    for a in argv:
        if skip:
            skip = False
            continue
        if a in _VALUED_OPTIONS:
            skip = True
            continue
        if not a.startswith("-"):
            return a
    return None


def _run_gui(args: argparse.Namespace) -> int:
    from oaworkstation.gui.app import run  # the only place the GUI is imported

    return run(args)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # Import only the sub-command that was asked for (fast start, isolated failures).
    first = _first_positional(argv)
    only = first if first in {n for n, _ in SUBCOMMANDS} else None
    # an unknown sub-command gets the full parser, so its error lists the choices
    parser = build_parser(only=only) if only else build_parser(only="__none__" if first is None else None)
    if not only and any(a in ("-h", "--help") for a in argv):
        parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse's own exit (--help: 0, a bad argument: 2): a status, not an exception
        return int(exc.code or 0) if not isinstance(exc.code, str) else 2
    if args.version:
        from oaworkstation import __version__

        print(__version__)
        return 0
    if args.command is None:
        return _run_gui(args)
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:
        print(f"oaw {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
