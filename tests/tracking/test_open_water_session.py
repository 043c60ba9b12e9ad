"""`oaw simulate --preset open-water-approach` then `oaw track` on the written session.

The session goes through the same files as a recording (sonar log, tlog) and the tracker's pose
comes from the telemetry with dead reckoning; the scores must agree with the in-memory path
(`run_simulated_approach`, true pose plus 2 cm / 0.2 deg of noise) on the same seed: the pings
are the same images, only the poses differ (telemetry quantisation and receive latency).
Kept short: 20 s (the 15 s search and the start of the approach) at 5 Hz.
"""

from __future__ import annotations

import json

import pytest

from oaworkstation import cli
from oaworkstation.recording.session import Session
from oaworkstation.workflows.track_session import run_simulated_approach

SCORE_KEYS = {"targets", "detected_targets", "pd", "false_tracks_per_min", "id_switches", "position_rmse_m"}
SEED, DURATION_S, RATE_HZ = 0, 20.0, 5.0


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("ow") / "session"
    assert cli.main(["simulate", str(root), "--preset", "open-water-approach", "--seed", str(SEED),
                     "--duration", f"{DURATION_S:g}", "--sonar-rate", f"{RATE_HZ:g}", "--quiet"]) == 0
    out = root.parent / "track"
    assert cli.main(["track", str(root), "--out", str(out), "--quiet"]) == 0
    return root, out


def test_the_session_has_the_pool_layout_without_stereo(written):
    root, _ = written
    s = Session(root)
    assert set(s.sensors) == {"ground_truth", "sonar", "telemetry"}
    assert s.manifest["simulation"]["preset"] == "open-water-approach"
    assert not any(p.name.startswith(".") for p in root.parent.iterdir())  # no staging folder left
    gt = s.ground_truth()
    assert gt is not None and 2 <= len(gt["targets"]) <= 3 and gt["fish_school"]["n_fish"] > 0
    assert s.sensors["sonar"]["pings"] == sum(1 for _ in s.sonar_pings())
    assert sum(1 for st in s.telemetry() if st.yaw_deg is not None) > 100


def test_track_detects_the_targets_and_scores_them(written):
    _, out = written
    summary = json.loads((out / "track_summary.json").read_text())
    assert SCORE_KEYS <= set(summary)
    assert summary["detected_targets"] == summary["targets"]
    assert summary["pd"] >= 0.9
    assert summary["id_switches"] == 0
    assert summary["false_tracks_per_min"] <= 0.2 * 3  # one false track in 20 s would be 3 per minute
    assert summary["position_rmse_over_bound"] <= 1.0  # 2 % of range + 5 cm
    assert summary["pose_source"].startswith("telemetry")


def test_the_written_session_scores_as_the_in_memory_run(written):
    _, out = written
    from_files = json.loads((out / "track_summary.json").read_text())
    in_memory = run_simulated_approach(seed=SEED, duration_s=DURATION_S, ping_rate_hz=RATE_HZ).summary
    assert from_files["pings"] == in_memory["pings"]
    for k in ("targets", "detected_targets", "id_switches"):
        assert from_files[k] == in_memory[k], k
    assert from_files["in_fan_pings_per_target"] == in_memory["in_fan_pings_per_target"]
    assert from_files["pd"] == pytest.approx(in_memory["pd"], abs=0.03)
    # dead reckoning and the telemetry's latency against a noisy true pose: a few cm either way
    assert from_files["position_rmse_m"] == pytest.approx(in_memory["position_rmse_m"], abs=0.05)


def test_track_progress_lines_and_quiet(written, tmp_path, capsys):
    root, _ = written
    assert cli.main(["track", str(root), "--out", str(tmp_path / "a"), "--progress-interval", "0"]) == 0
    n = Session(root).sensors["sonar"]["pings"]
    err = capsys.readouterr().err.splitlines()
    lines = [ln for ln in err if ln.startswith("oaw track: pings: ")]
    assert len(lines) >= 20 and lines[-1].startswith(f"oaw track: pings: {n}/{n} ")
    assert cli.main(["track", str(root), "--out", str(tmp_path / "b"), "--quiet"]) == 0
    assert capsys.readouterr().err == ""


def test_simulate_progress_lines_and_quiet(tmp_path, capsys):
    argv = ["simulate", "--preset", "open-water-approach", "--duration", "3", "--sonar-rate", "5"]
    assert cli.main(argv + [str(tmp_path / "a"), "--progress-interval", "0"]) == 0
    err = capsys.readouterr().err.splitlines()
    sonar = [ln for ln in err if ln.startswith("oaw simulate: sonar: ")]
    assert len(sonar) >= 10 and any(ln.startswith("oaw simulate: telemetry") for ln in err)
    assert cli.main(argv + [str(tmp_path / "b"), "--quiet"]) == 0
    assert capsys.readouterr().err == ""


def test_open_water_refuses_stereo_in_one_line(tmp_path, capsys):
    out = tmp_path / "s"
    code = cli.main(["simulate", str(out), "--preset", "open-water-approach", "--sensors", "stereo"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--sensors stereo" in err[0]
    assert not out.exists() and list(tmp_path.iterdir()) == []
