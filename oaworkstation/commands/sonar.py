"""`oaw sonar info|listen|serve`: inspect logs, talk to a sonar, run the simulated sonar."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sonar", help="Oculus sonar: inspect logs, listen to a sonar, run the simulated sonar",
                       description="Oculus M750d over its native network protocol.")
    ss = p.add_subparsers(dest="sonar_command", required=True)

    i = ss.add_parser("info", help="one JSON line per ping of a raw stream or .oculus log")
    i.add_argument("file", type=Path, metavar="FILE")
    i.set_defaults(func=run)

    di = ss.add_parser("discover", help="list the sonars broadcasting status (one JSON line each)")
    di.add_argument("--status-port", type=int, default=52102)
    di.add_argument("--timeout", type=float, default=3.0, metavar="SECONDS", help="how long to listen")
    di.set_defaults(func=run)

    li = ss.add_parser("listen", help="connect (discover when no --host), fire, print one JSON line per ping")
    li.add_argument("--host", default=None, help="sonar IP; default: the first sonar heard on --status-port")
    li.add_argument("--port", type=int, default=52100)
    li.add_argument("--status-port", type=int, default=52102)
    li.add_argument("--count", type=int, default=None, metavar="N", help="exit 0 after N pings")
    li.add_argument("--record", type=Path, default=None, metavar="FILE", help="record every message to an .oculus log (appends when FILE exists)")
    li.add_argument("--timeout", type=float, default=None, metavar="SECONDS",
                    help="give up (exit 1) when the pings have not arrived by then (default: wait forever)")
    li.add_argument("--times", action="store_true",
                    help="add host_monotonic_ns, host_wall_ns (receive time) and ping_start_time (sonar clock)")
    li.set_defaults(func=run)

    se = ss.add_parser("serve", help="run the simulated sonar until interrupted")
    se.add_argument("--host", default="127.0.0.1")
    se.add_argument("--port", type=int, default=52100)
    se.add_argument("--status-port", type=int, default=52102)
    src = se.add_mutually_exclusive_group(required=True)
    src.add_argument("--sim", action="store_true", help="render pings live from the simulated pool")
    src.add_argument("--replay", type=Path, default=None, metavar="FILE", help="replay a raw capture or .oculus log")
    se.add_argument("--preset", default="pool-calibration", choices=("pool-calibration", "pool-survey", "approach"))
    se.add_argument("--seed", type=int, default=0)
    se.add_argument("--duration", type=float, default=None, metavar="SECONDS",
                    help="with --sim: trajectory length (looped), as `oaw vehicle sim --duration`")
    se.add_argument("--drop-every", type=int, default=0, metavar="N", help="fault: drop the link every N pings")
    se.add_argument("--garbage-every", type=int, default=0, metavar="N", help="fault: send garbage every N pings")
    se.add_argument("--stall-every", type=int, default=0, metavar="N", help="fault: stall after every N pings")
    se.add_argument("--stall-s", type=float, default=0.0, metavar="SECONDS")
    se.add_argument("--latency", type=float, default=0.0, metavar="SECONDS", help="fault: delay before each ping")
    se.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    return {"info": _info, "discover": _discover, "listen": _listen, "serve": _serve}[args.sonar_command](args)


def _discover(args: argparse.Namespace) -> int:
    from oaworkstation.errors import UsageError
    from oaworkstation.sensors.oculus.discovery import discover

    _check_port("--status-port", args.status_port)
    if not args.timeout > 0:
        raise UsageError("--timeout must be positive")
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


def _info(args: argparse.Namespace) -> int:
    from oaworkstation.errors import UsageError
    from oaworkstation.sensors.oculus.codec import ping_summary
    from oaworkstation.sensors.oculus.log import LogError, read_pings

    if not args.file.is_file():
        raise UsageError(f"{args.file}: no such file")
    n = 0
    try:
        for rp in read_pings(args.file):
            _print(ping_summary(rp.ping))
            n += 1
    except LogError as exc:
        raise UsageError(str(exc)) from None
    if n == 0:
        print(f"oaw sonar info: {args.file}: no pings found", file=sys.stderr)
        return 1
    return 0


def _check_port(name: str, value: int, allow_zero: bool = False) -> None:
    from oaworkstation.errors import UsageError

    if not ((allow_zero and value == 0) or 1 <= value <= 65535):
        raise UsageError(f"{name}: {value} is not a port number (1-65535)")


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

    _check_port("--port", args.port)
    _check_port("--status-port", args.status_port, allow_zero=args.host is not None)
    if args.count is not None and args.count < 1:
        raise UsageError("--count must be at least 1")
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
        raise UsageError(f"{exc} (give --host to skip discovery)") from None
    print(f"oaw sonar listen: {'discovering on UDP ' + str(args.status_port) if args.host is None else args.host}"
          f", TCP port {args.port}", file=sys.stderr, flush=True)
    t0 = time.monotonic()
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
        client.stop()
    h = client.health()
    print(f"oaw sonar listen: {count[0]} pings, {h['bytes']} bytes, {h['malformed']} malformed, "
          f"{h['reconnects']} reconnects", file=sys.stderr)
    return 0


def _serve(args: argparse.Namespace) -> int:
    from oaworkstation.errors import UsageError
    from oaworkstation.sensors.oculus.simserver import Faults, SimulatedSonar

    _check_port("--port", args.port, allow_zero=True)
    _check_port("--status-port", args.status_port, allow_zero=True)
    for name in ("drop_every", "garbage_every", "stall_every"):
        if getattr(args, name) < 0:
            raise UsageError(f"--{name.replace('_', '-')} must not be negative")
    if args.stall_s < 0 or args.latency < 0:
        raise UsageError("--stall-s and --latency must not be negative")
    if args.duration is not None and not args.duration > 0:
        raise UsageError("--duration must be positive")
    scenario = None
    if args.replay is not None:
        if not args.replay.is_file():
            raise UsageError(f"--replay {args.replay}: no such file")
        if args.duration is not None:
            raise UsageError("--duration applies to --sim only (a replay runs at the recording's pace)")
    else:
        from oaworkstation.sim.scenario import PoolScenario

        scenario = PoolScenario.from_preset(args.preset, seed=args.seed, duration_s=args.duration)
    faults = Faults(args.drop_every, args.stall_every, args.stall_s, args.garbage_every, args.latency)
    sonar = SimulatedSonar(scenario, args.host, args.port, args.status_port, args.replay, faults=faults,
                           seed=args.seed)
    try:
        sonar.start()
    except (OSError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    stop = threading.Event()

    def on_signal(signum, frame) -> None:
        stop.set()

    old = signal.signal(signal.SIGTERM, on_signal)
    print(json.dumps({"serving": sonar.info()}), file=sys.stderr, flush=True)
    try:
        while not stop.wait(0.2):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, old)
        sonar.stop()
    print(json.dumps({"stopped": sonar.info()}), file=sys.stderr, flush=True)
    return 0
