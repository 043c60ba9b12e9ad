"""Inputs of the hostile-input tests: real files, damaged copies of them, a small simulated session.

Everything is made once per test session in a temporary folder; each command run
gets its own empty working folder so that anything it leaves behind is seen.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

OAW = (sys.executable, "-m", "oaworkstation")
# no command may take longer than this on bad input (a hang is a failure, not a wait)
RUN_TIMEOUT_S = 45.0


def run_oaw(argv: list[str], cwd: Path, timeout: float = RUN_TIMEOUT_S) -> subprocess.CompletedProcess:
    """`oaw ARGV` in a subprocess (as a user runs it), offscreen Qt, never the user's settings."""
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen", PYTHONDONTWRITEBYTECODE="1",
               XDG_CONFIG_HOME=str(cwd.parent / "xdg-config"), OAW_CALIB_DIR=str(cwd.parent / "calib-dir"))
    return subprocess.run([*OAW, *argv], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


@pytest.fixture(scope="session")
def hostile_inputs(tmp_path_factory, shared_data) -> dict[str, Path]:
    """Named input files and folders: real, empty, random, truncated, a folder where a file is expected."""
    root = tmp_path_factory.mktemp("hostile-inputs")
    rng = np.random.default_rng(20261217)
    files: dict[str, Path] = {}

    def put(name: str, data: bytes) -> Path:
        path = root / name
        path.write_bytes(data)
        files[name] = path
        return path

    raw = (shared_data / "oculus" / "one_ping_8bit.raw").read_bytes()
    tlog = (shared_data / "mavlink" / "ardusub_small.tlog").read_bytes()
    bal = (shared_data / "bal" / "dubrovnik-3-7-pre.txt").read_bytes()
    files["raw"] = shared_data / "oculus" / "three_pings_8bit.raw"
    files["tlog"] = shared_data / "mavlink" / "ardusub_small.tlog"
    files["bal"] = shared_data / "bal" / "dubrovnik-3-7-pre.txt"
    for ext in ("", ".tlog", ".conf", ".txt", ".csv", ".jpg", ".json", ".raw"):
        put(f"empty{ext}", b"")
        put(f"random{ext}", rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
        (root / f"folder{ext}").mkdir()
        files[f"folder{ext}"] = root / f"folder{ext}"
        files[f"missing{ext}"] = root / f"missing{ext}"
    put("raw_cut.raw", raw[: len(raw) // 2])           # the only ping cut in half: nothing usable
    put("tlog_cut.tlog", tlog[:1000])                   # 25 records, no ATTITUDE yet, cut mid-record
    put("bal_cut.txt", bal[: len(bal) // 2])            # the observations end half-way
    put("big_number.txt", b"1e400 nan\n")

    session = root / "session"
    r = run_oaw(["simulate", str(session), "--duration", "3", "--seed", "3"], cwd=root)
    assert r.returncode == 0, r.stderr
    files["session"] = session
    conf = next((session / "stereo").glob("SN*.conf"))
    put("conf_cut.conf", conf.read_bytes()[:200])
    jpg = sorted((session / "stereo" / "left").glob("*.jpg"))[3].read_bytes()
    put("jpeg_cut.jpg", jpg[: len(jpg) // 2])
    # the session of issue 15: one truncated left JPEG
    cut = root / "session_cut_jpeg"
    shutil.copytree(session, cut)
    left = sorted((cut / "stereo" / "left").glob("*.jpg"))[4]
    left.write_bytes(left.read_bytes()[: left.stat().st_size // 2])
    files["session_cut_jpeg"] = cut
    files["cut_left_jpeg"] = left
    # a folder that is not a session, and one whose manifest is random bytes
    (root / "session_bad_manifest").mkdir()
    (root / "session_bad_manifest" / "session.json").write_bytes(rng.integers(0, 256, 300, dtype=np.uint8).tobytes())
    files["session_bad_manifest"] = root / "session_bad_manifest"
    # a file where an output folder is expected, and a place nothing can be created in (even as root)
    files["unwritable"] = Path("/proc/oaw-hostile/out")
    return files
