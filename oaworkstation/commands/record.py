"""`oaw record`: record a session without a screen (the live core, no Qt).

    oaw record --sim | --config FILE [--duration S] --out DIR [--sensors stereo,sonar,telemetry]
               [--set KEY=VALUE ...] [--startup-timeout S] [--min-free-mb MB]

Writes the session layout the GUI's recorder writes (session.json, stereo/,
sonar/sonar.oculus, telemetry/telemetry.tlog) into DIR, which must be absent or
an empty folder. One progress line a second on stderr; at the end one JSON
summary on stdout. SIGINT or SIGTERM ends the session cleanly, like the end of
--duration (without --duration it records until one of them): the writers are
drained, the manifest says what ended it and its real duration, and the exit
status is 0 because DIR then holds a complete session. A signal before the
devices are live leaves nothing and exits 128 + the signal number.
Bad input exits 2 with one line, before anything is written.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
from pathlib import Path

from oaworkstation.errors import UsageError

STREAMS = ("stereo", "sonar", "telemetry")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "record", help="record a session headless (simulated pool or the configured hardware)",
        description="Record stereo, sonar and telemetry into one session folder without the GUI, in the layout "
                    "the GUI's recorder writes. Ends after --duration, or on SIGINT/SIGTERM, with a complete "
                    "session either way.")
    p.add_argument("--sim", action="store_true", help="record the simulated pool (default settings)")
    p.add_argument("--config", dest="record_config", metavar="FILE",
                   help="settings file (TOML or JSON) naming the hardware (sim.enabled = false)")
    # strings, checked in run(): a bad value is then one line and exit 2, like every other mistake
    p.add_argument("--duration", metavar="SECONDS", help="seconds to record (default: until SIGINT/SIGTERM)")
    p.add_argument("--out", metavar="DIR", help="session folder to create (absent or empty); required")
    p.add_argument("--sensors", default=",".join(STREAMS), metavar="LIST",
                   help="comma-separated subset of stereo,sonar,telemetry (default: all three)")
    p.add_argument("--set", dest="record_set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one setting, e.g. --set sonar.range_m=5")
    p.add_argument("--startup-timeout", default="60", metavar="SECONDS",
                   help="give up when a device has sent nothing after this long (default 60)")
    p.add_argument("--min-free-mb", default="100", metavar="MB",
                   help="end the session cleanly when the disk has less free space (default 100)")
    p.set_defaults(func=run)


def _number(text: str | None, flag: str, *, unit: str = "seconds", allow_zero: bool = False) -> float | None:
    if text is None:
        return None
    try:
        value = float(text)
    except ValueError:
        raise UsageError(f"{flag} must be a number of {unit}, got {text!r}") from None
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise UsageError(f"{flag} must be a finite number {'>= 0' if allow_zero else '> 0'}, got {text!r}")
    return value


def _streams(text: str) -> tuple[str, ...]:
    names = tuple(dict.fromkeys(s.strip() for s in text.split(",") if s.strip()))
    unknown = [n for n in names if n not in STREAMS]
    if unknown or not names:
        raise UsageError(f"--sensors {text!r}: expected a comma-separated subset of {','.join(STREAMS)}")
    return names


def check_out(out: Path) -> None:
    """--out must be absent or an empty folder, and creatable/writable: say which it is not."""
    if out.exists() or out.is_symlink():
        if not out.is_dir():
            raise UsageError(f"--out {out}: exists and is not a folder")
        try:
            if any(out.iterdir()):
                raise UsageError(f"--out {out}: the folder is not empty (a session needs a new or empty folder)")
        except PermissionError:
            raise UsageError(f"--out {out}: cannot read the folder") from None
        probe = out
    else:
        probe = out.parent
        while not probe.exists():
            probe = probe.parent
        if not probe.is_dir():
            raise UsageError(f"--out {out}: {probe} is not a folder")
    # the session is staged beside --out: that folder (or --out itself, a mount point) must take files
    if not os.access(probe, os.W_OK | os.X_OK):
        raise UsageError(f"--out {out}: {probe} is not writable")


def _settings(args: argparse.Namespace):
    from oaworkstation.settings import Settings, SettingsError

    config = args.record_config or getattr(args, "config", None)  # `oaw --config F record` too
    if args.sim == bool(config):
        raise UsageError("give exactly one of --sim (the simulated pool) and --config FILE (the hardware)")
    overrides = [*(getattr(args, "set", None) or []), *args.record_set]
    if config:
        path = Path(config)
        if not path.exists():
            raise UsageError(f"--config {config}: no such file")
        if not path.is_file():
            raise UsageError(f"--config {config}: not a file")
        if not os.access(path, os.R_OK):
            raise UsageError(f"--config {config}: cannot read the file")
    try:
        settings = Settings.load(config or None)
    except SettingsError as exc:
        msg = str(exc).splitlines()[0]
        raise UsageError(msg if str(config) in msg else f"--config {config}: {msg}") from None
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep:
            raise UsageError(f"--set {item!r}: expected KEY=VALUE")
        try:
            settings.set(key.strip(), value.strip(), where="--set")
        except SettingsError as exc:
            raise UsageError(f"--set {item}: {str(exc).splitlines()[0]}") from None
    if args.sim:
        settings.set("sim.enabled", True)
    return settings, config


def run(args: argparse.Namespace) -> int:
    from oaworkstation.live.headless import RecordError, RecordingInterrupted, record_session

    settings, config = _settings(args)
    duration = _number(args.duration, "--duration")
    startup = _number(args.startup_timeout, "--startup-timeout")
    min_free = _number(args.min_free_mb, "--min-free-mb", unit="MB", allow_zero=True)
    streams = _streams(args.sensors)
    if not args.out:
        raise UsageError("--out DIR is required (the session folder to create)")
    out = Path(args.out).expanduser()
    check_out(out)
    if config and settings["sim.enabled"]:
        print(f"oaw record: {config} leaves sim.enabled on: recording the simulated pool", file=sys.stderr)
    manifest = {"tool": "oaw record", "settings_file": str(Path(config).resolve()) if config else None}
    try:
        summary = record_session(settings, out, duration_s=duration, streams=streams, progress=sys.stderr,
                                 startup_timeout_s=startup or 60.0, min_free_mb=min_free or 0.0,
                                 manifest=manifest)
    except RecordError as exc:
        raise UsageError(str(exc)) from None
    except RecordingInterrupted as exc:
        print(f"oaw record: {exc}", file=sys.stderr)
        signum = getattr(signal.Signals, exc.reason, signal.SIGINT)
        return 128 + int(signum)
    print(f"oaw record: {summary.session}: {summary.frames} frames, {summary.pings} pings, {summary.states} "
          f"states in {summary.duration_s:.1f} s ({summary.bytes_written / 1e6:.1f} MB), ended by "
          f"{summary.ended_by}", file=sys.stderr)
    print(json.dumps(summary.to_dict()))
    return 0
