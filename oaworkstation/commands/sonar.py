"""`oaw sonar info|listen|serve`: inspect logs, talk to a sonar, run the simulated sonar."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

from oaworkstation.commands.arguments import (
    NON_NEGATIVE,
    NON_NEGATIVE_INT,
    PORT,
    PORT_OR_ZERO,
    POSITIVE,
    POSITIVE_INT,
    SEED,
    add_command,
    existing_file,
    non_negative_float,
    non_negative_int,
    output_file,
    port,
    port_or_zero,
    positive_float,
    positive_int,
    seed_int,
)
from oaworkstation.stopflag import StopFlag


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "sonar", help="Oculus sonar: inspect logs, listen to a sonar, run the simulated sonar",
                    description="Oculus M750d over its native network protocol.")
    ss = p.add_subparsers(dest="sonar_command", required=True, metavar="COMMAND")
    from oaworkstation.commands.sonar_detect import register_detect

    register_detect(ss)  # `oaw sonar detect`: pilot-assist detection, owned by commands/sonar_detect.py

    i = ss.add_parser("info", help="one JSON line per ping of a raw stream or .oculus log",
                      description="Print one JSON line per ping. A file cut short or damaged is read as far as "
                                  "it goes and said so on stderr; a file with no ping at all is an error (exit 2).")
    i.add_argument("file", type=existing_file, metavar="FILE", help="raw TCP capture or .oculus log")
    i.set_defaults(func=run)

    di = ss.add_parser("discover", help="list the sonars broadcasting status (one JSON line each)")
    di.add_argument("--status-port", type=port, default=52102, help=f"UDP status port ({PORT}; default 52102)")
    di.add_argument("--timeout", type=positive_float, default=3.0, metavar="SECONDS",
                    help=f"how long to listen ({POSITIVE}; default 3)")
    di.set_defaults(func=run)

    li = ss.add_parser("listen", help="connect (discover when no --host), fire, print one JSON line per ping")
    li.add_argument("--host", default=None, help="sonar IP; default: the first sonar heard on --status-port")
    li.add_argument("--port", type=port, default=52100, help=f"sonar TCP data port ({PORT}; default 52100)")
    li.add_argument("--status-port", type=port_or_zero, default=52102,
                    help=f"UDP status port for discovery ({PORT}; default 52102; 0 = none, with --host)")
    li.add_argument("--count", type=positive_int, default=None, metavar="N",
                    help=f"exit 0 after N pings ({POSITIVE_INT})")
    li.add_argument("--record", type=output_file, default=None, metavar="FILE",
                    help="record every message to an .oculus log (appends when FILE exists)")
    li.add_argument("--timeout", type=positive_float, default=None, metavar="SECONDS",
                    help=f"give up (exit 1) when the pings have not arrived by then ({POSITIVE}; "
                         f"default: wait forever)")
    li.add_argument("--times", action="store_true",
                    help="add host_monotonic_ns, host_wall_ns (receive time) and ping_start_time (sonar clock)")
    li.set_defaults(func=run)

    se = ss.add_parser("serve", help="run the simulated sonar until interrupted")
    se.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    se.add_argument("--port", type=port_or_zero, default=52100, help=f"TCP data port ({PORT_OR_ZERO}; default 52100)")
    se.add_argument("--status-port", type=port_or_zero, default=52102,
                    help=f"UDP status broadcast port ({PORT_OR_ZERO}; default 52102)")
    src = se.add_mutually_exclusive_group(required=True)
    src.add_argument("--sim", action="store_true", help="render pings live from the simulated pool")
    src.add_argument("--replay", type=existing_file, default=None, metavar="FILE",
                     help="replay a raw capture or .oculus log")
    se.add_argument("--preset", default="pool-calibration", choices=("pool-calibration", "pool-survey", "approach"),
                    help="with --sim: trajectory preset (default pool-calibration)")
    se.add_argument("--seed", type=seed_int, default=0, help=f"with --sim: random seed ({SEED}; default 0)")
    se.add_argument("--duration", type=positive_float, default=None, metavar="SECONDS",
                    help="with --sim: trajectory length (looped), as `oaw vehicle sim --duration` "
                         "(limits as `oaw simulate --duration`)")
    se.add_argument("--drop-every", type=non_negative_int, default=0, metavar="N",
                    help=f"fault: drop the link every N pings ({NON_NEGATIVE_INT}; 0 = never)")
    se.add_argument("--garbage-every", type=non_negative_int, default=0, metavar="N",
                    help=f"fault: send garbage every N pings ({NON_NEGATIVE_INT}; 0 = never)")
    se.add_argument("--stall-every", type=non_negative_int, default=0, metavar="N",
                    help=f"fault: stall after every N pings ({NON_NEGATIVE_INT}; 0 = never)")
    se.add_argument("--stall-s", type=non_negative_float, default=0.0, metavar="SECONDS",
                    help=f"fault: length of each stall ({NON_NEGATIVE}; default 0)")
    se.add_argument("--latency", type=non_negative_float, default=0.0, metavar="SECONDS",
                    help=f"fault: delay before each ping ({NON_NEGATIVE}; default 0)")
    se.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    return {"info": _info, "discover": _discover, "listen": _listen, "serve": _serve}[args.sonar_command](args)


def _discover(args: argparse.Namespace) -> int:
    from oaworkstation.errors import UsageError
    from oaworkstation.sensors.oculus.discovery import discover

    try:
        infos = discover(args.status_port, args.timeout)
    except OSError as exc:
        raise UsageError(str(exc)) from None
    for info in infos:
        _print(info.as_dict())
    if not infos:
        print(f"oaw sonar discover: no sonar heard on UDP port {args.status_port} in {args.timeout:g} s",
              file=sys.stderr)
        return 1
    return 0


def _print(obj: dict) -> None:
    try:
        sys.stdout.write(json.dumps(obj) + "\n")
        sys.stdout.flush()
    except BrokenPipeError:  # `| head`: the reader left
        raise SystemExit(0) from None


def _read_pings(path, on_ping=None):
    """Read every ping of a log or capture; returns the ReadReport. No ping at all is a UsageError
    that says what the file held (empty, garbage, cut short, ...)."""
    from oaworkstation.errors import UsageError
    from oaworkstation.sensors.oculus.log import LogError, ReadReport, read_pings

    report = ReadReport(str(path), quiet=True)  # said here, in one line
    try:
        for rp in read_pings(path, report):
            if on_ping is not None:
                on_ping(rp)
    except LogError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise UsageError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if report.pings == 0:
        why = report.damage() or (f"{path}: empty file" if report.size == 0 else
                                  f"{path}: {report.messages} messages in {report.size} bytes, none a sonar ping")
        raise UsageError(f"no sonar ping found: {why}")
    return report


def _info(args: argparse.Namespace) -> int:
    from oaworkstation.sensors.oculus.codec import ping_summary

    report = _read_pings(args.file, lambda rp: _print(ping_summary(rp.ping)))
    damage = report.damage()
    if damage:
        print(f"oaw sonar info: warning: {damage}", file=sys.stderr)
    return 0


def _sonar_settings(args: argparse.Namespace) -> dict:
    """The [sonar] section from --config / --set of the top-level command."""
    from oaworkstation.errors import UsageError
    from oaworkstation.settings import Settings, SettingsError

    try:
        s = Settings.load(getattr(args, "config", None), getattr(args, "set", []) or [])
    except (SettingsError, OSError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    return s.section("sonar")


def _listen(args: argparse.Namespace) -> int:
    from oaworkstation.errors import UsageError
    from oaworkstation.sensors.oculus.client import SonarClient
    from oaworkstation.sensors.oculus.codec import ping_summary
    from oaworkstation.sensors.oculus.log import LogError
    from oaworkstation.settings import SettingsError

    if args.host is None and args.status_port == 0:
        raise UsageError("--status-port 0 needs --host (without --host the sonar is found by listening on it)")
    settings = _sonar_settings(args)
    done = threading.Event()
    lock = threading.Lock()
    count = [0]

    def on_ping(rp) -> None:
        with lock:
            if done.is_set():
                return
            rec = ping_summary(rp.ping)
            if args.times:
                rec["host_monotonic_ns"] = rp.stamp.monotonic_ns
                rec["host_wall_ns"] = rp.stamp.wall_ns
                rec["ping_start_time"] = float(rp.ping.ping_start_time)
            _print(rec)
            count[0] += 1
            if args.count is not None and count[0] >= args.count:
                done.set()

    try:
        client = SonarClient(args.host, args.port, args.status_port, settings, record=args.record)
    except SettingsError as exc:
        raise UsageError(str(exc)) from None
    client.add_ping_callback(on_ping)
    try:
        client.start()
    except LogError as exc:
        raise UsageError(f"--record: {exc}") from None
    except OSError as exc:
        hint = " (give --host to skip discovery)" if args.host is None else ""
        raise UsageError(f"{exc}{hint}") from None
    print(f"oaw sonar listen: {'discovering on UDP ' + str(args.status_port) if args.host is None else args.host}"
          f", TCP port {args.port}", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    # Ctrl-C / SIGINT ends the listening even where the caller started us with SIGINT ignored (a
    # background job of a non-interactive shell: Python then installs no KeyboardInterrupt handler)
    old_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        while not done.wait(0.1):
            if args.timeout is not None and time.monotonic() - t0 > args.timeout:
                h = client.health()
                print(f"oaw sonar listen: timeout after {args.timeout:g} s with {count[0]} pings "
                      f"(state {h['state']}, {h['last_error'] or 'no error'})", file=sys.stderr)
                return 1
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGINT, old_int)
        client.stop()
    h = client.health()
    print(f"oaw sonar listen: {count[0]} pings, {h['bytes']} bytes, {h['malformed']} malformed, "
          f"{h['reconnects']} reconnects", file=sys.stderr)
    return 0


def _serve(args: argparse.Namespace) -> int:
    from oaworkstation.errors import UsageError
    from oaworkstation.sensors.oculus.simserver import Faults, SimulatedSonar

    scenario = None
    if args.replay is not None:
        if args.duration is not None:
            raise UsageError("--duration applies to --sim only (a replay runs at the recording's pace)")
        damage = _read_pings(args.replay).damage()  # refuse a file with nothing to replay up front
        if damage:
            print(f"oaw sonar serve: warning: {damage}", file=sys.stderr)
    else:
        from oaworkstation.workflows.simulate_session import scenario_for

        scenario = scenario_for(args.preset, args.seed, args.duration)
    faults = Faults(args.drop_every, args.stall_every, args.stall_s, args.garbage_every, args.latency)
    sonar = SimulatedSonar(scenario, args.host, args.port, args.status_port, args.replay, faults=faults,
                           seed=args.seed)
    try:
        sonar.start()
    except (OSError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    stop = StopFlag(0.2)

    def on_signal(signum, frame) -> None:
        stop.set_from_signal()

    # SIGINT too, explicitly: a server started as a background job of a non-interactive shell (CI, a
    # script's `&`) inherits SIGINT ignored, and Python then installs no KeyboardInterrupt handler
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    print(json.dumps({"serving": sonar.info()}), file=sys.stderr, flush=True)
    try:
        while not stop.wait(0.2):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
        sonar.stop()
    print(json.dumps({"stopped": sonar.info()}), file=sys.stderr, flush=True)
    return 0
