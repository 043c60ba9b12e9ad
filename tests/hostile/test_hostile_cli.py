"""Every `oaw` sub-command on hostile input: one line on stderr, exit 2, no traceback, nothing left, no hang.

The sub-commands are discovered from the dispatcher's parser (oaworkstation.cli.SUBCOMMANDS), so a
command added later is covered as soon as it is registered; a registered module that does not exist
yet is skipped. Cases are generated from each option's type (numbers outside their range, NaN, inf;
files that are missing or folders; output folders that are files or cannot be created) and completed
by hand-written ones: the input readers on empty, random, truncated and folder inputs, and each
failure listed in issue 15's "Why".

All cases run once, in parallel subprocesses (`python -m oaworkstation ...`), in a session fixture;
each parametrised test then checks one case's result.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import importlib
import socket
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tests.hostile.conftest import RUN_TIMEOUT_S, run_oaw

NUMERIC_METAVARS = {"SECONDS", "HZ", "N", "MB", "M", "S", "DEG", "D", "F", "R0", "R1", "P"}


@dataclass(frozen=True)
class Case:
    """One bad invocation. argv may hold {name} (a hostile input), {out} (an output path in the
    case's empty working folder) and {port} (a closed local TCP port)."""

    id: str
    argv: tuple[str, ...]
    exit_codes: tuple[int, ...] = (2,)
    mention: tuple[str, ...] = ()          # each must appear in stderr
    absent: tuple[str, ...] = ()           # none may appear in stderr
    stdout_empty: bool = False
    out_is_file: bool = False              # {out} exists beforehand as a file (must stay unchanged)
    copy_input: str | None = None          # run on a private copy of this input (the command writes into it)
    one_line: bool = True                  # exit 2 -> exactly one line on stderr
    tags: tuple[str, ...] = field(default=())


# --- the sub-commands and their options, from the parser ------------------------------

def registered_leaves() -> dict[tuple[str, ...], argparse.ArgumentParser]:
    """Every runnable command path (("sonar", "info"), ("simulate",), ...) -> its parser."""
    from oaworkstation import cli

    leaves: dict[tuple[str, ...], argparse.ArgumentParser] = {}

    def walk(parser: argparse.ArgumentParser, path: tuple[str, ...]) -> None:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs and path:
            leaves[path] = parser
        for action in subs:
            for name, sub in action.choices.items():
                walk(sub, path + (name,))

    for name, module in cli.SUBCOMMANDS:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name == module:
                continue  # registered before its module was written: covered once it exists
            raise
        walk(cli.build_parser(only=name), ())
    return leaves


LEAVES = registered_leaves()
REGISTERED = {" ".join(p) for p in LEAVES}

# invocations that are valid apart from the one bad value appended to them (so that a value
# checked only in run() is reached); a command path not listed gets just its name
BASES: dict[str, list[str]] = {
    "simulate": ["simulate", "{out}", "--sensors", "none", "--duration", "1"],
    "sonar info": ["sonar", "info", "{raw}"],
    "sonar discover": ["sonar", "discover", "--timeout", "0.2"],
    "sonar listen": ["sonar", "listen", "--host", "127.0.0.1", "--port", "{port}", "--timeout", "1"],
    "sonar serve": ["sonar", "serve", "--sim", "--port", "0", "--status-port", "0", "--duration", "5"],
    "sonar detect": ["sonar", "detect", "{raw}"],
    "zed info": ["zed", "info", "{session}/stereo/calibration.json"],
    "zed record": ["zed", "record", "{out}", "--seconds", "1"],
    "vehicle sim": ["vehicle", "sim", "--out", "udpout:127.0.0.1:{port}", "--run-for", "1"],
    "vehicle listen": ["vehicle", "listen", "--connect", "{tlog}", "--count", "1"],
    "vehicle params": ["vehicle", "params", "--connect", "{tlog}"],
    "stereo calibrate": ["stereo", "calibrate", "--left", "{session}/stereo/left/*.jpg", "--right",
                         "{session}/stereo/right/*.jpg", "--board", "chessboard:9x6", "--square-size", "0.03",
                         "--out", "{out}"],
    "record": ["record", "--sim", "--out", "{out}", "--duration", "1"],
    "ba": ["ba", "{bal}"],
    "slam": ["slam", "{session}", "--out", "{out}"],
    "track": ["track", "{session}", "--out", "{out}"],
}


def _bad_numbers(action: argparse.Action) -> list[tuple[str, str]]:
    """(class, value) pairs this option must refuse."""
    kind = action.type
    bounds = getattr(kind, "bounds", None)
    out = [("nan", "nan"), ("inf", "inf")]
    if bounds is not None:
        # a range type of commands/arguments.py: its conversion is shared by every option and tested
        # in full on a few (the issue's cases); per option check that NaN and its range are applied
        low, high, low_open, _high_open, number = bounds
        ranged = []
        if low is not None and (low > 0 or (low == 0 and low_open)):
            ranged.append(("zero", "0"))
        if low is not None and low >= 0:
            ranged.append(("negative", "-1"))
        elif low is not None:
            ranged.append(("below", str(low - 1)))
        if high is not None:
            ranged.append(("huge", str(int(high) * 1000 + 1000) if number is int else f"{high * 1e6 + 1e6:g}"))
        return [("nan", "nan")] + ranged[:1] + [c for c in ranged[1:] if c[0] == "huge"]
    if kind is int:
        return [("nan", "nan"), ("fraction", "0.5")]
    if kind is float or (kind is None and action.metavar in NUMERIC_METAVARS):
        return out + ([("negative", "-1")] if kind is None else [])
    return []


def generated_cases() -> list[Case]:
    from oaworkstation.commands import arguments as A

    cases: list[Case] = []
    for path, parser in LEAVES.items():
        cmd = " ".join(path)
        base = BASES.get(cmd, list(path))
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction) or action.nargs == 0:
                continue
            flag = action.option_strings[0] if action.option_strings else None
            name = flag or action.metavar or action.dest
            # numbers out of range
            if flag is not None:
                for cls, value in _bad_numbers(action):
                    checked_at_parse = hasattr(action.type, "bounds") or action.type in (int, float)
                    cases.append(Case(f"{cmd} {flag} {cls}", (*base, flag, value),
                                      mention=(flag,) if checked_at_parse or cmd in BASES else ()))
            # paths by their type
            put = (lambda v: (*base, flag, v)) if flag else (lambda v: _positional_argv(path, v))
            if action.type is A.existing_file:
                cases.append(Case(f"{cmd} {name} missing", put("{missing}"), mention=("missing",)))
                cases.append(Case(f"{cmd} {name} folder", put("{folder}"), mention=("folder",)))
            elif action.type is A.existing_folder:
                cases.append(Case(f"{cmd} {name} missing", put("{missing}"), mention=("missing",)))
                cases.append(Case(f"{cmd} {name} a file", put("{random}"), mention=("random", "file")))
            elif action.type is A.output_folder:
                cases.append(Case(f"{cmd} {name} is a file", put("{out}"), out_is_file=True, mention=("file",)))
                cases.append(Case(f"{cmd} {name} unwritable", put("{unwritable}"), mention=("writable",)))
            elif action.type is A.output_file:
                cases.append(Case(f"{cmd} {name} is a folder", put("{folder}"), mention=("folder",)))
                cases.append(Case(f"{cmd} {name} unwritable", put("{unwritable}"), mention=("writable",)))
    return cases


def _positional_argv(path: tuple[str, ...], value: str) -> tuple[str, ...]:
    """The command with only this positional: its type refuses the value while parsing."""
    return (*path, value)


# --- readers on damaged input (hand-written: which file kind each command reads) -------

# command path -> (argv with {input}, file extension, the truncated real file or None)
FILE_READERS: dict[str, tuple[tuple[str, ...], str, str | None]] = {
    "sonar info": (("sonar", "info", "{input}"), ".raw", "raw_cut.raw"),
    "sonar serve": (("sonar", "serve", "--replay", "{input}", "--port", "0", "--status-port", "0"), ".raw",
                    "raw_cut.raw"),
    "sonar detect": (("sonar", "detect", "{input}"), ".raw", "raw_cut.raw"),
    "vehicle listen": (("vehicle", "listen", "--connect", "{input}"), ".tlog", "tlog_cut.tlog"),
    "vehicle params": (("vehicle", "params", "--connect", "{input}", "--timeout", "20"), ".tlog", "tlog_cut.tlog"),
    "zed info": (("zed", "info", "{input}"), ".conf", "conf_cut.conf"),
    "ba": (("ba", "{input}"), ".txt", "bal_cut.txt"),
    "calibrate": (("calibrate", "{input}", "--out", "{out}"), ".csv", None),
    "stereo calibrate": (("stereo", "calibrate", "--left", "{input}", "--right", "{input}", "--board",
                          "chessboard:9x6", "--square-size", "0.03", "--out", "{out}"), ".jpg", "jpeg_cut.jpg"),
}
# command path -> argv with {input} = a session folder
SESSION_READERS: dict[str, tuple[str, ...]] = {
    "stereo marks": ("stereo", "marks", "{input}"),
    "calibrate": ("calibrate", "--session", "{input}", "--out", "{out}"),
    "zed frames": ("zed", "frames", "{input}"),
    "zed rebuild-index": ("zed", "rebuild-index", "{input}"),
    "slam": ("slam", "{input}", "--out", "{out}"),
    "track": ("track", "{input}", "--out", "{out}"),
}


def reader_cases() -> list[Case]:
    cases = []
    for cmd, (argv, ext, truncated) in FILE_READERS.items():
        if cmd not in REGISTERED:
            continue
        inputs = {"missing": f"missing{ext}", "empty": f"empty{ext}", "folder": f"folder{ext}",
                  "random bytes": f"random{ext}"}
        if truncated:
            inputs["truncated real file"] = truncated
        for cls, name in inputs.items():
            mention = (name,) + (("folder",) if cls == "folder" else ())
            cases.append(Case(f"{cmd} input {cls}", tuple(a.replace("{input}", "{" + name + "}") for a in argv),
                              mention=mention))
    for cmd, argv in SESSION_READERS.items():
        if cmd not in REGISTERED:
            continue
        for cls, name in (("missing", "missing"), ("a file", "random"), ("empty folder", "folder"),
                          ("damaged manifest", "session_bad_manifest")):
            cases.append(Case(f"{cmd} session {cls}", tuple(a.replace("{input}", "{" + name + "}") for a in argv),
                              mention=(name,)))
    return cases


# --- each failure listed in issue 15's "Why" ---------------------------------------------

def issue_cases() -> list[Case]:
    c = [
        # tracebacks
        # (the frame is said in a warning line, then the session's own result or error)
        Case("why: calibrate --session with a truncated left JPEG", ("calibrate", "--session", "{session_cut_jpeg}",
             "--out", "{out}"), exit_codes=(0, 2), copy_input="session_cut_jpeg", one_line=False,
             mention=("000004.jpg",)),
        Case("why: stereo marks with a truncated left JPEG", ("stereo", "marks", "{session_cut_jpeg}"),
             exit_codes=(0, 2), copy_input="session_cut_jpeg", one_line=False, mention=("000004.jpg",)),
        Case("why: stereo marks --tolerance -1", ("stereo", "marks", "{session}", "--tolerance", "-1"),
             mention=("--tolerance",)),
        Case("why: simulate into an existing file", ("simulate", "{out}", "--duration", "1"), out_is_file=True,
             mention=("file",)),
        Case("why: simulate into an unwritable place", ("simulate", "{unwritable}", "--duration", "1"),
             mention=("writable",)),
        Case("why: simulate --duration inf", ("simulate", "{out}", "--duration", "inf"), mention=("--duration",)),
        Case("why: simulate pool-calibration --duration 400", ("simulate", "{out}", "--duration", "400"),
             mention=("200",)),
        Case("why: simulate --stereo-rate 0", ("simulate", "{out}", "--stereo-rate", "0"), mention=("--stereo-rate",)),
        Case("why: simulate --sonar-rate -5", ("simulate", "{out}", "--sonar-rate", "-5"), mention=("--sonar-rate",)),
        Case("why: simulate --seed -1", ("simulate", "{out}", "--seed", "-1"), mention=("--seed",)),
        Case("why: simulate open-water-approach --sensors stereo",
             ("simulate", "{out}", "--preset", "open-water-approach", "--sensors", "stereo,sonar"),
             mention=("--sensors", "stereo")),
        Case("why: simulate open-water-approach --duration 700",
             ("simulate", "{out}", "--preset", "open-water-approach", "--duration", "700"), mention=("600",)),
        Case("why: simulate --progress-interval -1", ("simulate", "{out}", "--progress-interval", "-1"),
             mention=("--progress-interval",)),
        Case("why: zed record into an existing file", ("zed", "record", "{out}", "--seconds", "1"), out_is_file=True,
             mention=("file",)),
        Case("why: vehicle listen --timeout -1", ("vehicle", "listen", "--connect", "tcp:127.0.0.1:{port}",
             "--timeout", "-1"), mention=("--timeout",)),
        # hangs
        Case("why: vehicle listen --timeout nan", ("vehicle", "listen", "--connect", "udpin:127.0.0.1:0",
             "--timeout", "nan"), mention=("--timeout",)),
        Case("why: sonar listen --timeout nan", ("sonar", "listen", "--host", "127.0.0.1", "--port", "{port}",
             "--timeout", "nan"), mention=("--timeout",)),
        # silent or wrong results
        Case("why: sonar info on a .raw cut mid-message warns", ("sonar", "info", "{raw_two_and_a_half}"),
             exit_codes=(0,), mention=("cut short", "2 pings")),
        Case("why: sonar info on a 100-byte file", ("sonar", "info", "{hundred_bytes}"), mention=("hundred.raw",)),
        Case("why: sonar info on a folder", ("sonar", "info", "{folder}"), mention=("folder",),
             absent=("no such file",)),
        Case("why: vehicle listen on an empty tlog", ("vehicle", "listen", "--connect", "{empty.tlog}"),
             mention=("empty",)),
        Case("why: vehicle listen on a refused TCP link keeps stdout clean", ("vehicle", "listen", "--connect",
             "tcp:127.0.0.1:{port}", "--count", "1"), stdout_empty=True, mention=("refused",)),
        Case("why: zed info with Baseline=0", ("zed", "info", "{baseline0.conf}"), mention=("Baseline",)),
        Case("why: zed info with a non-positive focal length", ("zed", "info", "{fx0.conf}"), mention=("fx",)),
        Case("why: zed info JSON with a zero baseline", ("zed", "info", "{baseline0.json}"), mention=("baseline",)),
        Case("why: stereo calibrate with a truncated JPEG names it", ("stereo", "calibrate", "--left",
             "{session_cut_jpeg}/stereo/left/*.jpg", "--right", "{session_cut_jpeg}/stereo/right/*.jpg", "--board",
             "chessboard:9x6", "--square-size", "0.03", "--out", "{out}"), mention=("000004.jpg", "truncated")),
        Case("why: sonar listen --timeout -1", ("sonar", "listen", "--host", "127.0.0.1", "--timeout", "-1"),
             mention=("--timeout",)),
        Case("why: sonar listen --host H --record DIR", ("sonar", "listen", "--host", "127.0.0.1", "--record",
             "{folder}"), mention=("folder",), absent=("give --host",)),
    ]
    return c


ALL_CASES = generated_cases() + reader_cases() + issue_cases()
assert len({c.id for c in ALL_CASES}) == len(ALL_CASES), "case ids must be unique"


# --- running ------------------------------------------------------------------------

@dataclass
class Outcome:
    returncode: int | None
    stdout: str
    stderr: str
    work: Path
    leftovers: list[str]
    timed_out: bool = False


def _closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nobody listens here any more: connections are refused
    return port


def _extra_inputs(inputs: dict[str, Path]) -> None:
    root = inputs["empty"].parent
    raw = inputs["raw"].read_bytes()
    # three pings of 182016 bytes each: two and a half survive
    (root / "two_and_a_half.raw").write_bytes(raw[: int(182016 * 2.5)])
    inputs["raw_two_and_a_half"] = root / "two_and_a_half.raw"
    (root / "hundred.raw").write_bytes(inputs["random"].read_bytes()[:100])
    inputs["hundred_bytes"] = root / "hundred.raw"
    conf = next((inputs["session"] / "stereo").glob("SN*.conf")).read_text()
    import re

    (root / "baseline0.conf").write_text(re.sub(r"(?im)^Baseline=.*$", "Baseline=0", conf))
    inputs["baseline0.conf"] = root / "baseline0.conf"
    (root / "fx0.conf").write_text(re.sub(r"(?im)^fx=.*$", "fx=0", conf, count=1))
    inputs["fx0.conf"] = root / "fx0.conf"
    import json

    cal = json.loads((inputs["session"] / "stereo" / "calibration.json").read_text())
    cal["translation_m"] = [0.0, 0.0, 0.0]
    (root / "baseline0.json").write_text(json.dumps(cal))
    inputs["baseline0.json"] = root / "baseline0.json"


def _run_case(case: Case, inputs: dict[str, Path], base: Path, index: int) -> Outcome:
    import shutil

    case_dir = base / f"case{index:04d}"
    work = case_dir / "work"
    work.mkdir(parents=True)
    values = {k: str(v) for k, v in inputs.items()}
    if case.copy_input:
        private = case_dir / "private"
        shutil.copytree(inputs[case.copy_input], private)
        values[case.copy_input] = str(private)
    values["out"] = str(work / "out")
    values["port"] = str(_closed_port())
    argv = []
    for token in case.argv:
        for k, v in values.items():
            token = token.replace("{" + k + "}", v)
        argv.append(token)
    if case.out_is_file:
        (work / "out").write_text("precious\n")
    try:
        r = run_oaw(argv, cwd=work, timeout=RUN_TIMEOUT_S)
        outcome = Outcome(r.returncode, r.stdout, r.stderr, work, [])
    except subprocess.TimeoutExpired as exc:
        outcome = Outcome(None, str(exc.stdout or ""), str(exc.stderr or ""), work, [], timed_out=True)
    left = sorted(p.name for p in work.iterdir())
    if case.out_is_file:
        if (work / "out").is_file() and (work / "out").read_text() == "precious\n":
            left.remove("out")
    outcome.leftovers = left
    return outcome


@pytest.fixture(scope="module")
def outcomes(hostile_inputs, tmp_path_factory) -> dict[str, Outcome]:
    inputs = dict(hostile_inputs)
    _extra_inputs(inputs)
    base = tmp_path_factory.mktemp("hostile-runs")
    with cf.ThreadPoolExecutor(max_workers=4) as pool:
        futures = {c.id: pool.submit(_run_case, c, inputs, base, i) for i, c in enumerate(ALL_CASES)}
        return {k: f.result() for k, f in futures.items()}


def _command_of(case: Case) -> str | None:
    """The registered command path the case runs (longest prefix of its argv), or None."""
    for n in range(len(case.argv), 0, -1):
        if tuple(case.argv[:n]) in LEAVES:
            return " ".join(case.argv[:n])
    return None


@pytest.mark.parametrize("case", ALL_CASES, ids=[c.id for c in ALL_CASES])
def test_hostile_input(case: Case, outcomes: dict[str, Outcome]) -> None:
    if _command_of(case) is None:
        pytest.skip(f"`oaw {' '.join(case.argv[:2])}` is not registered (yet)")
    o = outcomes[case.id]
    where = f"oaw {' '.join(case.argv)}\nexit {o.returncode}\nstderr:\n{o.stderr}\nstdout:\n{o.stdout[:500]}"
    assert not o.timed_out, f"no answer within {RUN_TIMEOUT_S:g} s (a hang)\n{where}"
    assert "Traceback" not in o.stderr, where
    assert o.returncode in case.exit_codes, where
    if o.returncode == 2 and case.one_line:
        lines = o.stderr.strip().splitlines()
        assert len(lines) == 1, f"expected exactly one line on stderr\n{where}"
        assert "error" in lines[0], where
    for text in case.mention:
        assert text in o.stderr, f"stderr does not name {text!r}\n{where}"
    for text in case.absent:
        assert text not in o.stderr, f"stderr says {text!r}\n{where}"
    if case.stdout_empty:
        assert o.stdout == "", f"something wrote into stdout\n{where}"
    if o.returncode != 0:
        assert o.leftovers == [], f"left behind in the output folder: {o.leftovers}\n{where}"


def test_every_registered_command_has_cases() -> None:
    """A new sub-command cannot slip through: each gets generated or hand-written cases."""
    covered = {_command_of(c) for c in ALL_CASES}
    missing = sorted(cmd for cmd in REGISTERED if cmd not in covered)
    assert not missing, f"sub-commands without hostile-input cases: {missing}"


@pytest.mark.parametrize("path", sorted(LEAVES), ids=[" ".join(p) for p in sorted(LEAVES)])
def test_help_for_every_option_and_positional(path: tuple[str, ...]) -> None:
    parser = LEAVES[path]
    undocumented = [a.option_strings[0] if a.option_strings else (a.metavar or a.dest)
                    for a in parser._actions if not isinstance(a, argparse._HelpAction)
                    and a.help != argparse.SUPPRESS and not (a.help or "").strip()]
    assert not undocumented, f"oaw {' '.join(path)}: no help text for {undocumented}"


def test_simulate_duration_help_names_default_and_limit() -> None:
    action = next(a for a in LEAVES[("simulate",)]._actions if "--duration" in a.option_strings)
    from oaworkstation.sim.presets import MAX_DURATION_S

    assert "default" in action.help and f"{MAX_DURATION_S['pool-calibration']:g} s" in action.help
