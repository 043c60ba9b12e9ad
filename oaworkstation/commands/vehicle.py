"""`oaw vehicle ...`: run the simulated ArduSub, listen to a vehicle, read and write its parameters."""

from __future__ import annotations

import argparse
import json
import math
import queue
import sys
import time
import warnings
from pathlib import Path

from oaworkstation.commands.arguments import (
    NON_NEGATIVE,
    POSITIVE,
    POSITIVE_INT,
    SEED,
    add_command,
    non_negative_float,
    number_in,
    positive_float,
    positive_int,
    probability,
    seed_int,
)

DEFAULT_CONNECTION = "udpin:0.0.0.0:14550"


def register(sub: argparse._SubParsersAction) -> None:
    p = add_command(sub, "vehicle", help="BlueROV2/ArduSub over MAVLink: simulated vehicle, telemetry, parameters",
                    description="Talk MAVLink to a BlueROV2 (ArduSub) or run its simulated twin.")
    vsub = p.add_subparsers(dest="vehicle_command", required=True, metavar="COMMAND")

    s = vsub.add_parser("sim", help="run the simulated ArduSub (real MAVLink over UDP)",
                        description="Stream a simulated ArduSub's MAVLink, following the simulated pool "
                                    "trajectory, and answer parameter and message-rate requests.")
    s.add_argument("--out", default="udpout:127.0.0.1:14550",
                   help="udpout:HOST:PORT (send to a ground station, default) or udpin:HOST:PORT (listen)")
    s.add_argument("--preset", default="pool-calibration", choices=("pool-calibration", "pool-survey", "approach"),
                   help="trajectory preset (default pool-calibration)")
    s.add_argument("--seed", type=seed_int, default=0, help=f"random seed ({SEED}; default 0)")
    s.add_argument("--duration", type=positive_float, default=None, metavar="SECONDS",
                   help=f"trajectory length, looped ({POSITIVE}; limits as `oaw simulate --duration`)")
    s.add_argument("--run-for", type=positive_float, default=None, metavar="SECONDS",
                   help=f"stop after SECONDS ({POSITIVE}; default: until interrupted)")
    s.add_argument("--loss", type=probability, default=0.0, metavar="P",
                   help="fault knob: probability a packet is not sent (0-1; default 0)")
    s.add_argument("--corrupt", type=probability, default=0.0, metavar="P",
                   help="fault knob: probability a packet is corrupted (0-1; default 0)")
    s.add_argument("--latency", type=non_negative_float, default=0.0, metavar="SECONDS",
                   help=f"fault knob: packet delay ({NON_NEGATIVE}; default 0)")
    s.add_argument("--system-id", type=number_in(1, 254, kind=int), default=1,
                   help="MAVLink system id of the vehicle (1-254; default 1)")
    s.set_defaults(func=run_sim)

    li = vsub.add_parser("listen", help="print the vehicle state as JSON lines, one per ATTITUDE",
                         description="Print one JSON line per vehicle ATTITUDE with time_unix, mode, armed, "
                                     "vehicle_type, roll_deg, pitch_deg, yaw_deg, heading_deg, depth_m, "
                                     "battery_v. Exits after --count lines or at the end of a .tlog. "
                                     "On a live link the lines start at the vehicle's first HEARTBEAT.")
    li.add_argument("--connect", default=DEFAULT_CONNECTION, metavar="CONNECTION",
                    help=f"pymavlink connection string or a .tlog file (default {DEFAULT_CONNECTION})")
    li.add_argument("--count", type=positive_int, default=None, metavar="N",
                    help=f"exit 0 after N lines ({POSITIVE_INT})")
    li.add_argument("--timeout", type=positive_float, default=None, metavar="SECONDS",
                    help=f"live links: exit 1 if no line came for SECONDS ({POSITIVE}; default: wait forever)")
    li.set_defaults(func=run_listen)

    pa = vsub.add_parser("params", help="read all parameters, or get/set some, as JSON",
                         description="Without --get/--set: download every parameter and print them as one "
                                     "JSON object. --set NAME=VALUE writes (with confirmation).")
    pa.add_argument("--connect", default=DEFAULT_CONNECTION, metavar="CONNECTION",
                    help=f"pymavlink connection string or a .tlog file (its recorded parameters; "
                         f"default {DEFAULT_CONNECTION})")
    pa.add_argument("--get", action="append", default=[], metavar="NAME",
                    help="read one parameter (repeat for several)")
    pa.add_argument("--set", dest="set_", action="append", default=[], metavar="NAME=VALUE",
                    help="write one parameter and wait for the vehicle's confirmation (repeat for several)")
    pa.add_argument("--timeout", type=positive_float, default=30.0, metavar="SECONDS",
                    help=f"give up after SECONDS ({POSITIVE}; default 30; at most 5 per --get/--set)")
    pa.set_defaults(func=run_params)


def _check_connection(conn: str) -> None:
    from oaworkstation.errors import UsageError
    from oaworkstation.sensors.mavlink.link import is_tlog_connection

    if is_tlog_connection(conn):
        if Path(conn).is_dir():
            raise UsageError(f"--connect {conn}: is a folder, not a tlog file")
        if not Path(conn).is_file():
            raise UsageError(f"--connect {conn}: no such tlog file")
        return
    head = conn.split(":", 1)[0]
    if head in ("udpin", "udpout", "udp", "udpbcast", "tcp", "tcpin") and conn.count(":") != 2:
        raise UsageError(f"--connect {conn}: use {head}:HOST:PORT")


def run_sim(args: argparse.Namespace) -> int:
    from oaworkstation.errors import UsageError
    from oaworkstation.sensors.mavlink.sim_vehicle import SimulatedArduSub
    from oaworkstation.workflows.simulate_session import scenario_for

    scenario = scenario_for(args.preset, args.seed, args.duration)
    try:
        sim = SimulatedArduSub(scenario, out=args.out, system_id=args.system_id, loss=args.loss,
                               corrupt=args.corrupt, latency_s=args.latency, seed=args.seed)
    except ValueError as exc:
        raise UsageError(f"--out: {exc}") from None
    try:
        sim.start()
    except OSError as exc:
        raise UsageError(f"--out {args.out}: cannot open the socket: {exc}") from None
    print(json.dumps({"out": args.out, "port": sim.port, "system_id": args.system_id}), flush=True)
    print(f"vehicle sim: simulated ArduSub ({args.preset}) on {args.out}, local port {sim.port}; Ctrl-C stops",
          file=sys.stderr, flush=True)
    end = math.inf if args.run_for is None else time.monotonic() + args.run_for
    try:
        while time.monotonic() < end and sim.running:
            time.sleep(min(0.2, max(end - time.monotonic(), 0.0)))
    finally:
        sim.stop()
    return 0


def _print_state(state) -> None:
    sys.stdout.write(json.dumps(state.listen_dict()) + "\n")
    sys.stdout.flush()


def run_listen(args: argparse.Namespace) -> int:
    from oaworkstation.errors import UsageError
    from oaworkstation.sensors.mavlink.link import LinkError, VehicleLink, is_tlog_connection
    from oaworkstation.sensors.mavlink.tlog import TlogError, TlogReader, TlogTruncatedWarning, replay_states

    _check_connection(args.connect)
    if is_tlog_connection(args.connect):
        reader = TlogReader(args.connect)
        n = 0
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", TlogTruncatedWarning)  # said below, once, in plain words
                for state in replay_states(reader):
                    _print_state(state)
                    n += 1
                    if args.count is not None and n >= args.count:
                        return 0
        except TlogError as exc:
            raise UsageError(str(exc)) from None
        st = reader.stats
        if n == 0:
            cut = f"; {reader.truncation_message()}" if st.truncated else ""
            raise UsageError(f"--connect {args.connect}: no vehicle ATTITUDE in {st.records} records "
                             f"({st.messages} messages, {st.bad_packets} bad packets, {st.size} bytes){cut}")
        if st.truncated:
            print(f"vehicle listen: {reader.truncation_message()}", file=sys.stderr)
        if st.bad_packets or st.skipped_bytes:
            print(f"vehicle listen: {args.connect}: skipped {st.bad_packets} bad packets and "
                  f"{st.skipped_bytes} unframed bytes", file=sys.stderr)
        return 0
    lines: queue.Queue = queue.Queue()
    link = VehicleLink(args.connect)
    link.add_state_callback(lines.put)
    try:
        link.start()
    except LinkError as exc:
        raise UsageError(str(exc)) from None
    n = 0
    try:
        while args.count is None or n < args.count:
            try:
                state = lines.get(timeout=args.timeout if args.timeout is not None else 1.0)
            except queue.Empty:
                if args.timeout is not None:
                    print(f"vehicle listen: no vehicle ATTITUDE on {args.connect} for {args.timeout:g} s "
                          f"(link {link.health()['state']})", file=sys.stderr)
                    return 1
                continue
            if state.vehicle_type is None:
                # joined mid-stream: until the vehicle's own HEARTBEAT the ATTITUDE cannot be told
                # from another system's, and mode/armed/type would print as null
                continue
            _print_state(state)
            n += 1
    finally:
        link.stop()
    return 0


def run_params(args: argparse.Namespace) -> int:
    from oaworkstation.errors import UsageError
    from oaworkstation.sensors.mavlink.link import LinkError, ParamError, VehicleLink, is_tlog_connection
    from oaworkstation.sensors.mavlink.tlog import TlogError, TlogReader, TlogTruncatedWarning

    _check_connection(args.connect)
    sets: list[tuple[str, float]] = []
    for item in args.set_:
        name, sep, value = item.partition("=")
        try:
            if not sep or not name:
                raise ValueError
            number = float(value)
            if not math.isfinite(number):
                raise ValueError
            sets.append((name.strip(), number))
        except ValueError:
            raise UsageError(f"--set {item!r}: use NAME=NUMBER (a finite number)") from None
    replay = is_tlog_connection(args.connect)
    if replay:  # the replay thread would print it in two lines; said below in one
        warnings.simplefilter("ignore", TlogTruncatedWarning)
    link = VehicleLink(args.connect, realtime=False)
    try:
        link.start()
    except LinkError as exc:
        raise UsageError(str(exc)) from None
    try:
        out: dict = {}
        if not sets and not args.get:
            out = link.request_all_params(timeout=args.timeout)
        for name in args.get:
            out[name] = link.get_param(name, timeout=min(args.timeout, 5.0))
        for name, value in sets:
            out[name] = link.set_param(name, value, timeout=min(args.timeout, 5.0))
    except TlogError as exc:
        raise UsageError(str(exc)) from None
    except ParamError as exc:
        if replay:
            raise UsageError(str(exc)) from None
        print(f"oaw vehicle params: error: {exc}", file=sys.stderr)
        return 1
    except LinkError as exc:
        print(f"oaw vehicle params: error: {exc}", file=sys.stderr)
        return 1
    finally:
        link.stop()
    cut = []
    if replay:
        scan = TlogReader(args.connect)
        for _ in scan.raw_records():
            pass
        if scan.stats.truncated:
            cut.append(scan.truncation_message())
    if replay and not out:
        raise UsageError(f"--connect {args.connect}: no parameters recorded in it"
                         f"{'; ' + cut[0] if cut else ''}")
    if cut:
        print(f"oaw vehicle params: warning: {cut[0]}", file=sys.stderr)
    print(json.dumps(out, sort_keys=True))
    return 0
