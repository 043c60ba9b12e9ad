"""`oaw track SESSION --out DIR` on a recorded-format session: a simulated pool survey.

The session is written by `oaw simulate` (sonar log, telemetry tlog, ground truth) and read
back by the same readers as a recorded one; the tracker's poses come from the telemetry.
"""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from oaworkstation import cli
from oaworkstation.geometry.transforms import Transform
from oaworkstation.recording.session import Session
from oaworkstation.workflows.track_session import DETECTION_COLUMNS, TRACK_COLUMNS

SUMMARY_KEYS = {"pings", "detections", "confirmed_tracks"}


@pytest.fixture(scope="module")
def pool_session(tmp_path_factory):
    root = tmp_path_factory.mktemp("pool") / "session"
    assert cli.main(["simulate", str(root), "--preset", "pool-survey", "--duration", "20",
                     "--sensors", "sonar,telemetry"]) == 0
    out = root.parent / "track"
    assert cli.main(["track", str(root), "--out", str(out)]) == 0
    return root, out


def read_csv(path):
    with open(path) as fh:
        rows = list(csv.reader(fh))
    return rows[0], [dict(zip(rows[0], r)) for r in rows[1:]]


def test_track_writes_the_three_outputs_of_a_recorded_session(pool_session):
    root, out = pool_session
    assert sorted(p.name for p in out.iterdir()) == ["detections.csv", "track_summary.json", "tracks.csv"]
    head, tracks = read_csv(out / "tracks.csv")
    assert tuple(head) == TRACK_COLUMNS
    head, dets = read_csv(out / "detections.csv")
    assert tuple(head) == DETECTION_COLUMNS
    summary = json.loads((out / "track_summary.json").read_text())
    assert SUMMARY_KEYS <= set(summary)
    n_pings = sum(1 for _ in Session(root).sonar_pings())
    assert summary["pings"] == n_pings > 100
    assert summary["detections"] == len(dets) > 0
    confirmed = {r["track_id"] for r in tracks if r["status"] in ("confirmed", "coasting")}
    assert summary["confirmed_tracks"] == len(confirmed) >= 1
    for r in tracks:
        assert r["status"] in ("tentative", "confirmed", "coasting")
        assert all(math.isfinite(float(r[c])) for c in TRACK_COLUMNS if c not in ("track_id", "status"))


def test_every_pool_cylinder_is_detected_where_the_ground_truth_puts_it(pool_session):
    """Each of the five cylinders is detected at its true range and bearing on some pings
    (the sonar pose from the session's ground-truth trajectory at each detection's time)."""
    root, out = pool_session
    s = Session(root)
    gt = s.ground_truth()
    times, camera_to_world = s.ground_truth_trajectory()
    sonar_to_camera = Transform.from_matrix(np.asarray(gt["sonar_to_camera"]["matrix"], dtype=float))
    cylinders = np.array([c["xyz"] for c in gt["cylinders"]], dtype=float)
    assert len(cylinders) == 5
    _, dets = read_csv(out / "detections.csv")
    found = np.zeros(len(cylinders), dtype=int)
    for d in dets:
        t = float(d["time_s"])
        sonar_to_world = Transform.from_matrix(camera_to_world[int(np.argmin(np.abs(times - t)))]) @ sonar_to_camera
        q = sonar_to_world.inverse().apply(cylinders)
        rng = np.linalg.norm(q, axis=1)
        brg = np.degrees(np.arctan2(q[:, 0], q[:, 1]))
        r, b = float(d["range_m"]), float(d["bearing_deg"])
        miss = np.hypot(rng - r, np.radians(brg - b) * rng)
        found += miss < 0.06  # within a cylinder's radius plus a few range bins
    assert np.all(found >= 1), found
