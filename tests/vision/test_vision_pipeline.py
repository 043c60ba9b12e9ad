"""End to end on a short simulated session: pairs at stations, automatic marks, target 3D, observations."""

import json
import shutil

import numpy as np
import pytest

from oaworkstation.cli import main
from oaworkstation.geometry.sonar import sonar_to_polar
from oaworkstation.geometry.transforms import Transform
from oaworkstation.measures.marks import MarkSet
from oaworkstation.recording.session import Session
from oaworkstation.workflows.calibrate_session import (
    PipelineError,
    associate_echoes,
    build_observations,
    read_streams,
    session_pairs,
)


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("calsession") / "s"
    rc = main(["simulate", str(root), "--duration", "24", "--sonar-rate", "4", "--stereo-rate", "4", "--seed", "2"])
    assert rc == 0
    return root


@pytest.fixture(scope="module")
def observations(session_dir):
    return build_observations(session_dir)


def _truth(session_dir):
    s = Session(session_dir)
    gt = s.ground_truth()
    tops = np.array([c["xyz"] for c in gt["cylinders"]])
    s2c = Transform.from_dict(gt["sonar_to_camera"])
    return tops, s2c


def test_pairs_are_synchronised_and_still(session_dir):
    streams = read_streams(session_dir)
    assert streams.pose_source.startswith("simulator ground truth")
    assert "telemetry" in streams.still_source and "image motion" in streams.still_source
    pairs = session_pairs(streams)
    assert pairs and {p.station for p in pairs} == set(range(6))
    pos = {int(f): i for i, f in enumerate(streams.stereo_frames)}
    for p in pairs:
        assert abs(p.dt_s) <= 0.05
        md = streams.stereo.metadata(pos[p.stereo_frame])
        assert md["sim"]["station"] >= 0  # the simulator agrees the vehicle is still there
    every = session_pairs(streams, stations_only=False)
    assert len(every) > len(pairs)


def test_automatic_marks_match_ground_truth(session_dir, observations):
    tops, s2c = _truth(session_dir)
    assert len(observations) >= 25 and len(observations.targets) == 5
    assert observations.vertical_aperture_deg == 20.0
    id_map = {}
    for o in observations.observations:
        pose = Transform.from_matrix(np.array(observations.frames[o.frame]["camera_to_world"]))
        xyz_true = pose.inverse().apply(tops)
        j = int(np.argmin(np.linalg.norm(xyz_true - np.array(o.xyz_m), axis=1)))
        id_map.setdefault(o.target, set()).add(j)
        assert np.linalg.norm(np.array(o.xyz_m) - xyz_true[j]) < 0.003
        rng, az, _ = sonar_to_polar(s2c.inverse().apply(xyz_true[j]))
        # the simulated echoes err like a real sensor's (~4 mm, 0.19 deg per mark): 4 sigma
        assert abs(o.range_m - rng) < 0.016 and abs(o.azimuth_deg - np.degrees(az)) < 0.8
        assert o.cov_xyz_m2 is not None and np.all(np.linalg.eigvalsh(o.cov_xyz_m2) > 0)
    assert all(len(v) == 1 for v in id_map.values())  # one id, one cylinder
    assert len({next(iter(v)) for v in id_map.values()}) == 5
    assert observations.sonar_views and all(v.intensity.ndim == 2 for v in observations.sonar_views)
    observations.validate()


def test_marks_saved_reloaded_and_confirmed(session_dir, observations):
    marks = MarkSet.load(Session(session_dir).marks_path)
    assert marks.pairs and marks.select(sensor="sonar") and marks.select(sensor="left")
    assert all(m.source == "detected" and not m.confirmed for m in marks)
    again = build_observations(session_dir, detect="never", with_sonar_views=False)
    key = lambda o: (o.frame, o.target)  # noqa: E731
    assert sorted(map(key, again.observations)) == sorted(map(key, observations.observations))
    # once an operator confirms some sonar marks, only those are used
    for m in marks.select(sensor="sonar")[:12]:
        marks.confirm("sonar", m.frame, m.target)
    marks.save(Session(session_dir).marks_path)
    confirmed = build_observations(session_dir, detect="never", with_sonar_views=False)
    assert len(confirmed) == 12
    photo = build_observations(session_dir, detect="never", with_sonar_views=False, convention="photogrammetric")
    a = {key(o): o.xyz_m for o in confirmed.observations}
    for o in photo.observations:
        assert np.allclose(o.xyz_m, np.array(a[key(o)]) * [1, -1, -1])


def test_clicked_marks_without_pairs(session_dir):
    """marks.json as the GUI writes it: clicked marks, no pairs; the pipeline pairs them itself."""
    from dataclasses import replace

    path = Session(session_dir).marks_path
    auto = MarkSet.load(path)
    clicked = MarkSet([replace(m, source="clicked", confirmed=True, score=None) for m in auto])
    clicked.save(path)
    obs = build_observations(session_dir, detect="never", with_sonar_views=False)
    assert len(obs) == len(clicked.select(sensor="sonar")) >= 25
    auto.save(path)


def test_adjustment_of_the_automatic_observations_finds_the_true_sonar_to_camera(session_dir, observations):
    """The rows are good enough for the Helmert adjustment to land on the simulator's truth
    (the 3-sigma check of the full preset is tests/calibration's slow end-to-end test)."""
    from oaworkstation.calibration.adjustment import CalibrationOptions, solve

    _, s2c = _truth(session_dir)
    result = solve(observations, CalibrationOptions())
    est = np.asarray(result.parameters)
    truth = np.array([*s2c.translation, *s2c.opk(degrees=True), s2c.scale])
    assert np.all(np.abs(est - truth) <= 3 * result.stds), (est - truth) / result.stds
    assert np.all(result.stds[:3] < 0.02) and result.stds[6] < 0.005  # metres, unitless
    assert sum(o.rejected for o in result.observations) <= 2


def test_sdk_pose_without_ground_truth(session_dir, tmp_path):
    copy = tmp_path / "real"
    shutil.copytree(session_dir, copy)
    gt_poses = read_streams(session_dir, use_image_motion=False).poses
    shutil.rmtree(copy / "ground_truth")
    streams = read_streams(copy, use_image_motion=False)
    assert streams.pose_source.startswith("ZED SDK")
    f = sorted(streams.poses)[10]
    assert np.allclose(streams.poses[f].matrix, gt_poses[f].matrix, atol=1e-6)


def test_session_without_poses_stops_with_a_clear_message(session_dir, tmp_path):
    from oaworkstation.recording.session import SessionWriter
    from oaworkstation.recording.stereo_session import StereoSessionWriter
    from oaworkstation.sensors.zed.exif import build_metadata
    from oaworkstation.sensors.zed.types import StereoFrame
    from oaworkstation.timebase import SessionEpoch

    root = tmp_path / "noposes"
    epoch = SessionEpoch(0, 1_700_000_000_000_000_000)
    w = SessionWriter(root, source="live", epoch=epoch)
    sw = StereoSessionWriter(root, camera={"resolution": "VGA"})
    img = np.full((376, 672, 3), 90, np.uint8)
    for k in range(3):
        stamp = epoch.stamp(k * 0.2)
        sw.write(StereoFrame(k, img, img, stamp, build_metadata(k, stamp, camera={"resolution": "VGA"})))
    sw.close()
    shutil.copy(session_dir / "stereo" / "calibration.json", root / "stereo" / "calibration.json")
    w.add_sensor("stereo", "stereo", sw.files())
    (root / "sonar").mkdir()
    shutil.copy(session_dir / "sonar" / "sonar.oculus", root / "sonar" / "sonar.oculus")
    w.add_sensor("sonar", "sonar", {"log": "sonar/sonar.oculus"})
    w.finish()
    with pytest.raises(PipelineError, match="no camera poses"):
        build_observations(root)
    with pytest.raises(PipelineError, match="not a session"):
        build_observations(tmp_path / "nothing")


def test_cli_marks(session_dir, capsys):
    assert main(["stereo", "marks", str(session_dir)]) == 2  # marks.json exists
    assert "exists" in capsys.readouterr().err
    assert main(["stereo", "marks", str(session_dir), "--force"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["sonar"] >= 25 and out["left"] == out["right"] > 0
    # SESSION is checked by its argument type: one line, exit 2 (main returns argparse's status)
    assert main(["stereo", "marks", str(session_dir / "nope")]) == 2
    assert "no such folder" in capsys.readouterr().err


def test_echo_association_survives_offsets_and_clutter():
    rng = np.random.default_rng(3)
    layout = {1: np.array([0.0, 1.5]), 2: np.array([0.2, 1.3]), 3: np.array([-0.15, 1.7]),
              4: np.array([0.1, 1.75]), 5: np.array([-0.2, 1.4])}
    a = np.radians(4.0)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    shift = np.array([0.05, -0.3])  # a rough prior: 30 cm in range, 5 cm across
    det_ids = [3, 1, 5, 4]  # target 2 missed
    det = [rot @ layout[i] + shift + rng.normal(0, 0.004, 2) for i in det_ids]
    det += [np.array([0.6, 1.0]), np.array([-0.7, 1.9])]  # clutter
    got = associate_echoes(layout, np.array(det))
    assert got == {3: 0, 1: 1, 5: 2, 4: 3}


def test_operator_stereo_marks_are_never_overwritten(session_dir):
    path = Session(session_dir).marks_path
    marks = MarkSet.load(path)
    stereo_only = MarkSet([m for m in marks if m.sensor != "sonar"], pairs=marks.pairs)
    stereo_only.save(path)
    before = path.read_bytes()
    with pytest.raises(PipelineError, match="no sonar marks"):
        build_observations(session_dir, detect="never")
    obs = build_observations(session_dir, with_sonar_views=False)  # detects, uses, does not save
    assert len(obs) >= 25 and path.read_bytes() == before
    assert any("left as it was" in n for n in obs.notes)


def test_stillness_from_the_camera_imu_without_telemetry(session_dir, tmp_path):
    copy = tmp_path / "notel"
    shutil.copytree(session_dir, copy)
    manifest = json.loads((copy / "session.json").read_text())
    del manifest["sensors"]["telemetry"]
    (copy / "session.json").write_text(json.dumps(manifest))
    streams = read_streams(copy, use_image_motion=False)
    assert streams.still_source.startswith("camera IMU")
    gt = np.array([streams.stereo.metadata(i)["sim"]["station"] for i in range(len(streams.stereo))])
    assert not np.any(streams.still & (gt < 0)) and streams.still.sum() > 0.5 * (gt >= 0).sum()
    assert {p.station for p in session_pairs(streams)} == set(range(6))
