"""Live SLAM in its own process: on simulated survey frames it tracks, finds the plate's datum
and its keyframes lie on the true trajectory; reset starts a new map."""

from __future__ import annotations

import time

import numpy as np
import pytest

from oaworkstation.live.slam_worker import LiveSlamWorker
from oaworkstation.sensors.zed.calibration import calibration_from_rig
from oaworkstation.sensors.zed.simulated import make_renderer, render_pair
from oaworkstation.sim.scenario import plate_survey_scenario


def _wait(predicate, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


@pytest.fixture(scope="module")
def survey():
    sc = plate_survey_scenario(seed=0, duration_s=40.0)
    renderer = make_renderer(sc, "VGA", seed=0, noise=True)
    times = 0.5 + np.arange(75) / 7.5  # 10 s at 7.5 fps: the rate live SLAM keeps on two cores
    frames = [render_pair(renderer, sc.camera_to_world(float(t)), k) for k, t in enumerate(times)]
    return sc, calibration_from_rig(sc.rig, "VGA"), times, frames


def test_live_slam_tracks_sets_the_plate_datum_and_follows_the_truth(survey) -> None:
    sc, cal, times, frames = survey
    _, coded = sc.world.coded_target_array()
    ids, _ = sc.world.coded_target_array()
    worker = LiveSlamWorker(cal, plate={int(i): xyz for i, xyz in zip(ids, coded)})
    worker.start()
    try:
        states = []
        for k, ((left, right), t) in enumerate(zip(frames, times)):
            version = worker.version
            assert worker.offer(left, right, float(t), k)
            assert not worker.offer(left, right, float(t), k)  # busy with this frame: not queued
            _wait(lambda: worker.version > version, 30.0, f"frame {k}")
            states.append(worker.latest()[0].state)
        assert worker.last_error is None
        latest, with_keyframes = worker.latest()
        assert states.count("LOST") <= 1 and latest.state != "LOST", states  # only the first (no map yet)
        assert with_keyframes.datum.startswith("coded plate"), with_keyframes.datum
        truth = np.array([sc.camera_to_world(float(t)).matrix[:3, 3] for t in with_keyframes.keyframe_times])
        err = np.linalg.norm(with_keyframes.keyframe_poses[:, :3, 3] - truth, axis=1)
        after = with_keyframes.keyframe_times >= with_keyframes.keyframe_times[len(err) // 2]
        assert len(err) >= 4 and float(np.max(err[after])) < 0.02, err
        assert np.linalg.norm(latest.camera_to_world[:3, 3] - sc.camera_to_world(float(times[-1])).matrix[:3, 3]) < 0.02
        assert len(with_keyframes.points_world) > 100
        # the plate's targets were compared with the map on its keyframes, as `oaw slam` does
        assert latest.extra["datum_revisits"] >= 1, latest.extra
        assert 0 <= latest.extra["datum_corrections"] <= latest.extra["datum_revisits"]
        worker.reset()
        _wait(lambda: worker.latest()[0] is None, 30.0, "the reset")
        version = worker.version
        _wait(lambda: worker.offer(frames[0][0], frames[0][1], 100.0, 1000), 30.0, "an idle worker after reset")
        _wait(lambda: worker.version > version, 30.0, "the first frame of the new map")
        assert worker.latest()[0].frames == 1
    finally:
        worker.stop()
