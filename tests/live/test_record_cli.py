"""`oaw record`: a headless session on the simulated pool that the calibration pipeline and the
GUI's playback read; SIGINT and SIGTERM end it cleanly; bad input is one line and exit 2.

The recordings run `python -m oaworkstation record` as a child process (the real
command, its real signal handling), each with the simulated sonar and camera as
their own processes, as in the GUI.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from oaworkstation import cli

PROGRESS = re.compile(r"^recording +(?P<t>[\d.]+)(?: / [\d.]+)? s: (?P<frames>\d+) frames, (?P<pings>\d+) pings, "
                      r"(?P<states>\d+) states, (?P<mb>[\d.]+) MB written, (?P<free>\d+) MB free")


QT_BLOCKER: dict[str, Path] = {}  # set by the qt_blocker fixture


@pytest.fixture(scope="module", autouse=True)
def qt_blocker(tmp_path_factory):
    """Stand-in PyQt5 and pyqtgraph packages first on the children's path: importing either leaves a
    note (and fails), so a recording proves that the live core runs without Qt."""
    root = tmp_path_factory.mktemp("no-qt")
    note = root / "qt-imported.txt"
    for name in ("PyQt5", "pyqtgraph"):
        (root / name).mkdir()
        (root / name / "__init__.py").write_text(
            f"open({str(note)!r}, 'a').write({name!r} + '\\n')\n"
            f"raise ImportError('oaw record must run without {name}')\n")
    QT_BLOCKER.update(path=root, note=note)
    yield note
    assert not note.exists(), f"a recording imported {note.read_text().split()}"
    QT_BLOCKER.clear()


class Recording:
    """`oaw record` in a child process; stderr read line by line as it comes."""

    def __init__(self, *args: str) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        if QT_BLOCKER:
            env["PYTHONPATH"] = os.pathsep.join([str(QT_BLOCKER["path"]), *filter(None, [env.get("PYTHONPATH")])])
        self.proc = subprocess.Popen([sys.executable, "-m", "oaworkstation", "record", *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        self.lines: list[tuple[float, str]] = []  # (monotonic time, line)
        self._new = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            with self._new:
                self.lines.append((time.monotonic(), line.rstrip("\n")))
                self._new.notify_all()

    def wait_for_line(self, pattern: re.Pattern, timeout_s: float) -> float:
        """The time the first line matching ``pattern`` arrived."""
        end = time.monotonic() + timeout_s
        with self._new:
            while True:
                for t, line in self.lines:
                    if pattern.search(line):
                        return t
                left = end - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    self.finish(5)
                    raise AssertionError(f"no line matching {pattern.pattern!r} in {left + timeout_s:.0f} s: "
                                         f"{self.stderr}")
                self._new.wait(min(left, 0.2))

    def finish(self, timeout_s: float) -> tuple[int, str]:
        """Exit status and stdout (one JSON line: nothing fills the pipe); stderr stays with the reader."""
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"oaw record did not end within {timeout_s} s: {self.stderr}") from None
        assert self.proc.stdout is not None
        out = self.proc.stdout.read()
        self.proc.stdout.close()
        self._reader.join(5)
        return self.proc.returncode, out

    @property
    def stderr(self) -> str:
        return "\n".join(line for _, line in self.lines)

    def progress(self) -> list[dict]:
        return [{k: float(v) for k, v in m.groupdict().items()} for _, line in self.lines
                if (m := PROGRESS.match(line))]


def assert_readable_session(root: Path, *, min_s: float) -> dict:
    """What `oaw calibrate --session` and the GUI's playback need: stereo, sonar, telemetry."""
    from oaworkstation.recording.playback_camera import PlaybackStereoCamera
    from oaworkstation.recording.session import Session
    from oaworkstation.sensors.zed.types import EndOfStream
    from oaworkstation.workflows.calibrate_session import read_streams

    session = Session(root)
    assert set(session.sensors) == {"stereo", "sonar", "telemetry"}
    assert session.manifest.get("finished")
    stereo = session.stereo()
    pings = list(session.sonar_pings())
    states = list(session.telemetry())
    # the machine is shared: rates are lower than the devices' own (15 fps, ~15 Hz), never zero
    assert len(stereo) >= 2 * min_s and len(pings) >= 1.5 * min_s and len(states) >= 5 * min_s, \
        (len(stereo), len(pings), len(states))
    assert session.sensors["stereo"]["frames"] == len(stereo)
    assert session.sensors["sonar"]["pings"] == len(pings)
    assert stereo.load(len(stereo) - 1).left.shape == (376, 672, 3)  # the last frame is whole too
    ids = [p.ping.ping_id for p in pings]
    assert all(b - a == 1 for a, b in zip(ids, ids[1:])), "a ping between the first and the last is missing"
    span = session.time_s(pings[-1].stamp.monotonic_ns) - session.time_s(pings[0].stamp.monotonic_ns)
    assert span >= min_s - 1.5
    # the calibration pipeline's reader opens it
    streams = read_streams(root, use_image_motion=False)
    assert len(streams.stereo_frames) == len(stereo) and streams.sonar_ping_count == len(pings)
    assert streams.calibration is not None and streams.poses and streams.still is not None
    # the GUI's playback plays every frame
    camera = PlaybackStereoCamera(root, speed=None)
    camera.open()
    played = 0
    with pytest.raises(EndOfStream):
        while True:
            if camera.grab(1.0) is not None:
                played += 1
    assert played == len(stereo) and not camera.skipped
    return session.manifest


@pytest.fixture(scope="module")
def ten_seconds(tmp_path_factory):
    out = tmp_path_factory.mktemp("record") / "session"
    rec = Recording("--sim", "--duration", "10", "--out", str(out))
    rc, stdout = rec.finish(120)
    return out, rec, rc, stdout


def test_ten_seconds_on_the_simulated_pool(ten_seconds):
    out, rec, rc, stdout = ten_seconds
    assert rc == 0, rec.stderr
    manifest = assert_readable_session(out, min_s=10)
    assert manifest["recording"]["ended_by"] == "duration"
    assert manifest["duration_s"] == pytest.approx(10.0, abs=0.5)
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["session"] == str(out) and summary["frames"] == manifest["sensors"]["stereo"]["frames"]
    # nothing beside the session: the staging folder was renamed onto --out
    assert sorted(p.name for p in out.parent.iterdir()) == ["session"]


@pytest.mark.slow
def test_oaw_calibrate_on_the_recording(ten_seconds, tmp_path):
    """The whole `oaw calibrate --session` (about 30 s here). Ten seconds of a moving pool may hold too
    few stations for a solution: then the error is about the observations, never the session layout."""
    out, rec, rc, _ = ten_seconds
    assert rc == 0, rec.stderr
    env = dict(os.environ, OAW_CALIB_DIR=str(tmp_path / "calib"), XDG_CONFIG_HOME=str(tmp_path / "config"))
    done = subprocess.run([sys.executable, "-m", "oaworkstation", "calibrate", "--session", str(out),
                           "--out", str(tmp_path / "cal")], capture_output=True, text=True, env=env, timeout=600)
    if done.returncode == 0:
        result = json.loads((tmp_path / "cal" / "calibration.json").read_text())
        assert result
    else:
        assert done.returncode == 2, done.stderr
        layout = ("session.json", "not a session", "no stereo stream", "no sonar stream", "manifest", "index.csv")
        assert not any(w in done.stderr for w in layout), done.stderr


def test_progress_every_second(ten_seconds):
    out, rec, rc, _ = ten_seconds
    progress = rec.progress()
    times = [p["t"] for p in progress]
    # due on the second (1.0, 2.0, ... 9.0); when the loaded, shared machine starves the process for
    # over a second, that tick is skipped rather than reported twice
    assert len(times) >= 7 and times[0] < 2.5 and times[-1] >= 8.0, rec.stderr
    assert all(0 < b - a <= 2.5 for a, b in zip(times, times[1:])), rec.stderr
    for a, b in zip(progress, progress[1:]):
        assert b["frames"] >= a["frames"] and b["pings"] >= a["pings"] and b["mb"] >= a["mb"]
    last = progress[-1]
    assert last["frames"] > 0 and last["pings"] > 0 and last["states"] > 0 and last["free"] > 0
    # "MB written" is the size of the files on disk, not an estimate
    on_disk = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1e6
    assert 0.6 * on_disk < last["mb"] <= on_disk


def test_sigint_at_5_s_leaves_a_complete_session(tmp_path):
    out = tmp_path / "interrupted"
    rec = Recording("--sim", "--duration", "60", "--out", str(out))
    started = rec.wait_for_line(PROGRESS, 90) - 1.0  # the first progress line comes 1 s into the recording
    time.sleep(max(0.0, started + 5.0 - time.monotonic()))
    rec.proc.send_signal(signal.SIGINT)
    rc, stdout = rec.finish(60)
    # 0: a complete session is in --out (the manifest says a signal ended it)
    assert rc == 0, rec.stderr
    manifest = assert_readable_session(out, min_s=4)
    assert manifest["recording"]["ended_by"] == "SIGINT"
    assert manifest["recording"]["requested_duration_s"] == 60
    assert manifest["duration_s"] == pytest.approx(5.0, abs=1.0)
    assert json.loads(stdout.strip().splitlines()[-1])["ended_by"] == "SIGINT"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["interrupted"]


def test_sigterm_before_the_devices_are_live_leaves_nothing(tmp_path):
    out = tmp_path / "never"
    rec = Recording("--sim", "--sensors", "sonar,telemetry", "--out", str(out))
    rec.wait_for_line(re.compile("^waiting for the devices"), 60)
    rec.proc.send_signal(signal.SIGTERM)
    rc, stdout = rec.finish(60)
    assert rc == 128 + signal.SIGTERM, rec.stderr
    assert "nothing recorded" in rec.stderr and not stdout.strip()
    assert list(tmp_path.iterdir()) == []


def test_config_file_and_a_subset_of_sensors_ended_by_sigterm(tmp_path):
    """--config with the simulated pool left on (said on stderr), telemetry only; SIGTERM ends it like SIGINT."""
    from oaworkstation.recording.session import Session

    cfg = tmp_path / "pool.toml"
    cfg.write_text("[sim]\nenabled = true\nseed = 3\n")
    out = tmp_path / "telemetry-only"
    out.mkdir()  # an empty folder is taken (the staged session replaces it)
    rec = Recording("--config", str(cfg), "--sensors", "telemetry", "--out", str(out))
    first = rec.wait_for_line(PROGRESS, 60)
    time.sleep(max(0.0, first + 1.0 - time.monotonic()))
    rec.proc.send_signal(signal.SIGTERM)
    rc, _ = rec.finish(30)
    assert rc == 0, rec.stderr
    assert "leaves sim.enabled on" in rec.stderr
    session = Session(out)
    assert set(session.sensors) == {"telemetry"}
    assert session.manifest["recording"]["ended_by"] == "SIGTERM"
    assert session.manifest["recording"]["settings_file"] == str(cfg.resolve())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pool.toml", "telemetry-only"]
    states = list(session.telemetry())
    assert len(states) >= 5 and all(s.depth_m is not None for s in states[-3:])


def test_a_device_that_cannot_start_leaves_nothing(tmp_path):
    cfg = tmp_path / "hw.toml"
    cfg.write_text('[sim]\nenabled = false\n[vehicle]\nconnection = "nonsense:xyz"\n')
    rec = Recording("--config", str(cfg), "--sensors", "telemetry", "--duration", "5", "--out", str(tmp_path / "s"),
                    "--startup-timeout", "5")
    rc, stdout = rec.finish(30)
    assert rc == 2 and rec.lines[-1][1].startswith("oaw record: error: vehicle did not start: "), rec.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hw.toml"] and not stdout.strip()


# ------------------------------------------------------------------------------ bad input
def run_cli(capsys, *args: str) -> tuple[int, list[str]]:
    code = cli.main(["record", *args])
    captured = capsys.readouterr()
    return code, captured.err.strip().splitlines()


@pytest.mark.parametrize("duration", ["nan", "inf", "-inf", "0", "-3", "ten", ""])
def test_bad_duration(tmp_path, capsys, duration):
    code, err = run_cli(capsys, "--sim", f"--duration={duration}", "--out", str(tmp_path / "s"))
    assert code == 2 and len(err) == 1 and err[0].startswith("oaw record: error: --duration"), err
    assert list(tmp_path.iterdir()) == []


def test_out_is_a_file_or_not_empty(tmp_path, capsys):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    code, err = run_cli(capsys, "--sim", "--duration", "5", "--out", str(a_file))
    assert code == 2 and len(err) == 1 and "not a folder" in err[0], err
    full = tmp_path / "full"
    full.mkdir()
    (full / "old.txt").write_text("keep")
    code, err = run_cli(capsys, "--sim", "--duration", "5", "--out", str(full))
    assert code == 2 and len(err) == 1 and "not empty" in err[0], err
    code, err = run_cli(capsys, "--sim", "--duration", "5", "--out", str(a_file / "below"))
    assert code == 2 and len(err) == 1 and "is not a folder" in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "full"]
    assert [p.name for p in full.iterdir()] == ["old.txt"] and a_file.read_text() == "x"


def test_out_unwritable(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    if os.geteuid() == 0:  # root writes through permission bits: use a place no one can create folders in
        target = Path("/proc") / f"oaw-record-{os.getpid()}" / "s"
    else:
        locked.chmod(0o555)
        target = locked / "s"
    try:
        code, err = run_cli(capsys, "--sim", "--duration", "5", "--out", str(target))
    finally:
        locked.chmod(0o755)
    assert code == 2 and len(err) == 1 and err[0].startswith("oaw record: error: "), err
    assert str(target.parent) in err[0] or str(target) in err[0]
    assert not target.parent.exists() or not any(target.parent.iterdir())


@pytest.mark.parametrize("which", ["neither", "both"])
def test_exactly_one_source(tmp_path, capsys, which):
    cfg = tmp_path / "hw.toml"
    cfg.write_text("[sim]\nenabled = false\n")
    args = ["--sim", "--config", str(cfg)] if which == "both" else []
    code, err = run_cli(capsys, *args, "--duration", "5", "--out", str(tmp_path / "s"))
    assert code == 2 and len(err) == 1 and "exactly one of --sim" in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hw.toml"]


@pytest.mark.parametrize("content", [None, "[sim\nenabled = false\n", "[sonar]\nrange_m = 'far'\n",
                                     "[nosuch]\nkey = 1\n", "directory"])
def test_config_that_cannot_be_read(tmp_path, capsys, content):
    cfg = tmp_path / "hw.toml"
    if content == "directory":
        cfg.mkdir()
    elif content is not None:
        cfg.write_text(content)
    code, err = run_cli(capsys, "--config", str(cfg), "--duration", "5", "--out", str(tmp_path / "s"))
    assert code == 2 and len(err) == 1 and str(cfg) in err[0], err
    assert not (tmp_path / "s").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".s.recording")]


def test_bad_sensor_list_and_override(tmp_path, capsys):
    code, err = run_cli(capsys, "--sim", "--sensors", "stereo,lidar", "--out", str(tmp_path / "s"))
    assert code == 2 and len(err) == 1 and "--sensors" in err[0], err
    code, err = run_cli(capsys, "--sim", "--set", "sonar.range_m=-4", "--out", str(tmp_path / "s"))
    assert code == 2 and len(err) == 1 and "sonar.range_m" in err[0], err
    code, err = run_cli(capsys, "--sim", "--duration", "5")
    assert code == 2 and len(err) == 1 and "--out DIR is required" in err[0], err
    assert list(tmp_path.iterdir()) == []


def test_progress_line_format():
    """The line the tests parse is the one the recorder prints (free space unknown included)."""
    from oaworkstation.live.headless import Progress

    line = Progress(3.04, 10.0, 45, 41, 30, 12_345_678, 51.2e9, {"stereo": 2}).line()
    m = PROGRESS.match(line)
    assert m and m["frames"] == "45" and m["mb"] == "12.3" and m["free"] == "51200", line
    assert line.endswith("(dropped: 2 stereo)")
    assert "free space unknown" in Progress(1.0, None, 0, 0, 0, 0, math.nan).line()
