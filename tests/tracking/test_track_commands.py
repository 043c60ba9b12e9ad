"""`oaw track` and `oaw sonar detect` through their own parsers: outputs, JSON lines, bad input."""

from __future__ import annotations

import argparse
import csv
import json

import cv2
import numpy as np
import pytest

from oaworkstation.commands import sonar_detect, track
from oaworkstation.errors import UsageError

TRACK_COLUMNS = ["time_s", "track_id", "status", "range_m", "bearing_deg", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s",
                 "sigma_xy_m"]


def parse(argv, which):
    p = argparse.ArgumentParser(prog="oaw")
    sub = p.add_subparsers(dest="command")
    if which == "track":
        track.register(sub)
    else:
        s = sub.add_parser("sonar")
        ss = s.add_subparsers(dest="sonar_command")
        sonar_detect.register_detect(ss)
    return p.parse_args(argv)


def run(argv, which="track"):
    args = parse(argv, which)
    return args.func(args)


def write_sequence(folder, n=12, shape=(400, 128), target=(250, 70)):
    rng = np.random.default_rng(0)
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        img = rng.rayleigh(0.08, shape)
        r = np.arange(shape[0])[:, None]
        c = np.arange(shape[1])[None, :]
        img += 0.8 * np.exp(-0.5 * ((r - target[0]) / 3.0) ** 2 - 0.5 * ((c - target[1]) / 2.0) ** 2)
        cv2.imwrite(str(folder / f"{k:04d}.png"), (np.clip(img, 0, 1) * 255).astype(np.uint8))


def test_sonar_detect_real_capture_one_json_line_per_ping(shared_data, capsys):
    assert run(["sonar", "detect", str(shared_data / "oculus" / "three_pings_8bit.raw")], "sonar") == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3
    for line in lines:
        rec = json.loads(line)
        assert set(rec) == {"image", "detections", "profile"}
        assert len(rec["profile"]) == 256
        for d in rec["detections"]:
            assert set(d) == {"range_m", "bearing_deg", "peak", "snr_db", "extent_m"}


def test_sonar_detect_images_finds_the_echo(tmp_path, capsys):
    write_sequence(tmp_path / "seq", n=2)
    assert run(["sonar", "detect", "--images", str(tmp_path / "seq" / "*.png"), "--fov-deg", "60",
                "--min-range", "1", "--max-range", "5"], "sonar") == 0
    recs = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert [r["image"] for r in recs] == ["0000.png", "0001.png"]
    r_true = 1.0 + 250 * 4.0 / 399
    b_true = -30.0 + 70 * 60.0 / 127
    best = min(recs[0]["detections"], key=lambda d: abs(d["range_m"] - r_true))
    assert abs(best["range_m"] - r_true) < 0.03 and abs(best["bearing_deg"] - b_true) < 0.5


def test_track_images_writes_the_three_outputs(tmp_path, capsys):
    write_sequence(tmp_path / "seq", n=20)  # a steady echo: confirmed after 17 hits (the SPRT of tracker.py)
    out = tmp_path / "out"
    assert run(["track", "--images", str(tmp_path / "seq" / "*.png"), "--fov-deg", "60", "--min-range", "1",
                "--max-range", "5", "--fps", "5", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert sorted(p.name for p in out.iterdir()) == ["detections.csv", "track_summary.json", "tracks.csv"]
    with open(out / "tracks.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == TRACK_COLUMNS
    assert summary["confirmed_tracks"] == 1 and summary["pings"] == 20
    assert json.loads((out / "track_summary.json").read_text())["detections"] == summary["detections"]
    confirmed = {r[1] for r in rows[1:] if r[2] == "confirmed"}
    assert len(confirmed) == 1


@pytest.mark.parametrize("mutate, message", [
    ("size", "pixels, but the sequence started with"),
    ("noimage", "not an image"),
])
def test_bad_image_sequences_name_the_file_and_write_nothing(tmp_path, mutate, message):
    write_sequence(tmp_path / "seq", n=3)
    if mutate == "size":
        cv2.imwrite(str(tmp_path / "seq" / "0002.png"), np.zeros((300, 128), np.uint8))
    else:
        (tmp_path / "seq" / "0002.png").write_bytes(b"this is not a png")
    out = tmp_path / "out"
    with pytest.raises(UsageError, match=message) as exc:
        run(["track", "--images", str(tmp_path / "seq" / "*.png"), "--fov-deg", "60", "--min-range", "1",
             "--max-range", "5", "--fps", "5", "--out", str(out)])
    assert "0002.png" in str(exc.value) and "\n" not in str(exc.value)
    assert not out.exists()
    with pytest.raises(UsageError, match=message):
        run(["sonar", "detect", "--images", str(tmp_path / "seq" / "*.png"), "--fov-deg", "60", "--min-range", "1",
             "--max-range", "5"], "sonar")


@pytest.mark.parametrize("extra, message", [
    (["--fov-deg", "0", "--min-range", "1", "--max-range", "5"], "--fov-deg must be positive"),
    (["--fov-deg", "-10", "--min-range", "1", "--max-range", "5"], "--fov-deg must be positive"),
    (["--fov-deg", "60", "--min-range", "5", "--max-range", "5"], "must be below --max-range"),
    (["--fov-deg", "60", "--min-range", "6", "--max-range", "5"], "must be below --max-range"),
])
def test_bad_geometry_is_one_line(tmp_path, extra, message):
    write_sequence(tmp_path / "seq", n=1)
    with pytest.raises(UsageError, match=message):
        run(["sonar", "detect", "--images", str(tmp_path / "seq" / "*.png"), *extra], "sonar")
    with pytest.raises(UsageError, match=message):
        run(["track", "--images", str(tmp_path / "seq" / "*.png"), *extra, "--fps", "5", "--out",
             str(tmp_path / "o")])


def test_bearing_table_must_match_the_columns(tmp_path):
    write_sequence(tmp_path / "seq", n=1)
    (tmp_path / "b.txt").write_text("\n".join(str(v) for v in np.linspace(-30, 30, 100)))
    with pytest.raises(UsageError, match="100 bearings for images of 128 columns"):
        run(["sonar", "detect", "--images", str(tmp_path / "seq" / "*.png"), "--bearings", str(tmp_path / "b.txt"),
             "--min-range", "1", "--max-range", "5"], "sonar")


def test_the_exit_status_through_the_dispatcher_is_2(tmp_path):
    import subprocess
    import sys

    write_sequence(tmp_path / "seq", n=1)
    code = ("import sys, argparse\n"
            "from oaworkstation.commands import track\n"
            "from oaworkstation.errors import UsageError\n"
            "p = argparse.ArgumentParser(prog='oaw'); s = p.add_subparsers(); track.register(s)\n"
            "a = p.parse_args(sys.argv[1:])\n"
            "try:\n    sys.exit(a.func(a))\n"
            "except UsageError as e:\n    print(f'oaw track: error: {e}', file=sys.stderr); sys.exit(2)\n")
    r = subprocess.run([sys.executable, "-c", code, "track", "--images", str(tmp_path / "seq" / "*.png"),
                        "--fov-deg", "0", "--min-range", "1", "--max-range", "5", "--fps", "5", "--out",
                        str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "--fov-deg" in r.stderr
