"""`oaw simulate --preset plate-survey` with a blackout and a return to the start: the options SLAM is tested with."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import cv2
import numpy as np

from oaworkstation.sim.scenario import PoolScenario


def oaw(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "oaworkstation", *args], capture_output=True, text=True, timeout=600)


def test_blackout_frames_are_dark_and_slam_is_lost_during_them(tmp_path):
    session, out = tmp_path / "s", tmp_path / "slam"
    r = oaw("simulate", str(session), "--preset", "plate-survey", "--duration", "12", "--stereo-rate", "5",
            "--sensors", "stereo", "--blackout", "5", "--blackout-duration", "2", "--quiet")
    assert r.returncode == 0, r.stderr
    world = json.loads((session / "ground_truth" / "world.json").read_text())
    assert world["preset"] == "plate-survey" and world["blackout_s"] == [5.0, 7.0]
    with open(session / "stereo" / "index.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 60
    means = np.array([cv2.imread(str(session / "stereo" / "left" / f"{k:06d}.jpg"), cv2.IMREAD_GRAYSCALE).mean()
                      for k in range(len(rows))])
    dark = (np.arange(len(rows)) / 5.0 >= 5.0) & (np.arange(len(rows)) / 5.0 < 7.0)
    assert means[dark].max() < 10 and means[~dark].min() > 40, means
    r = oaw("slam", str(session), "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "slam.json").read_text())
    assert summary["lost_events"] >= 1 and summary["tracked_fraction"] <= 1.0 - 10 / 60  # the 10 dark frames


def test_return_to_start_ends_where_it_began():
    sc = PoolScenario.from_preset("plate-survey", duration_s=60.0, return_to_start=True)
    start, end = sc.camera_to_world(0.0).translation, sc.camera_to_world(sc.duration - 1e-6).translation
    assert np.linalg.norm(end - start) < 0.05
    plain = PoolScenario.from_preset("plate-survey", duration_s=60.0)
    assert np.linalg.norm(plain.camera_to_world(plain.duration - 1e-6).translation - start) > 0.3


def test_bad_options_are_refused_in_one_line(tmp_path):
    for args, words in ((("--preset", "pool-survey", "--return-to-start"), "--return-to-start"),
                        (("--preset", "plate-survey", "--duration", "10", "--blackout", "9"), "--blackout"),
                        (("--preset", "open-water-approach", "--blackout", "3"), "--blackout")):
        r = oaw("simulate", str(tmp_path / "x"), *args, "--quiet")
        assert r.returncode == 2 and words in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert not (tmp_path / "x").exists()
