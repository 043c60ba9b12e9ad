"""The live coarse model: grows frame by frame, lies on the true plate, runs in its own process."""

from __future__ import annotations

import time

import numpy as np
import pytest

from oaworkstation.live.coarse_model import CoarseModel, CoarseModelWorker, pose_of
from oaworkstation.sensors.zed.calibration import calibration_from_rig
from oaworkstation.sensors.zed.simulated import make_renderer, render_pair
from oaworkstation.sim.scenario import plate_survey_scenario


@pytest.fixture(scope="module")
def survey():
    sc = plate_survey_scenario(seed=0, duration_s=40.0)
    cal = calibration_from_rig(sc.rig, "VGA")
    renderer = make_renderer(sc, "VGA", seed=0, noise=True)
    frames = []
    for k, t in enumerate(np.linspace(1.0, 30.0, 8)):
        pose = sc.camera_to_world(float(t)).matrix
        left, right = render_pair(renderer, sc.camera_to_world(float(t)), k)
        frames.append((left, right, pose))
    return sc, cal, frames


def test_coarse_model_grows_and_lies_on_the_plate(survey) -> None:
    sc, cal, frames = survey
    model = CoarseModel(cal)
    counts = []
    for left, right, pose in frames:
        model.integrate(left, right, pose)
        counts.append(len(model.cloud(10 ** 6)[0]))
    assert counts[0] > 500 and counts[-1] > 2 * counts[0], counts  # it grows as the survey covers more
    pts, cols = model.cloud(5000)
    assert len(pts) == 5000 and cols.shape == (5000, 3) and 0.0 <= cols.min() and cols.max() <= 1.0
    on_plate = np.abs(pts[:, 2]) < 0.1  # the plate's top is z = 0 in the world
    assert on_plate.mean() > 0.5
    # most of the plate's points within a voxel of its plane (the cylinders stand 2 cm above it)
    assert np.median(np.abs(pts[on_plate, 2])) < 0.02


def test_worker_process_publishes_clouds_at_most_once_a_period(survey) -> None:
    _, cal, frames = survey
    worker = CoarseModelWorker(cal, period_s=0.5, publish_s=0.0)
    worker.start()
    try:
        sent, now = 0, 0.0
        for left, right, pose in frames[:4]:
            while not worker.offer(left, right, pose, now=now):  # busy, or within the period
                time.sleep(0.05)
                now += 0.1
            sent += 1
            now += 0.1
            assert not worker.offer(left, right, pose, now=now)  # within the period (or busy): not sent
        deadline = time.monotonic() + 60
        while worker.version < sent and time.monotonic() < deadline:
            time.sleep(0.05)
        cloud = worker.latest()
        assert cloud is not None and cloud.frames == sent and len(cloud.points_world) > 500
        assert worker.last_error is None
        assert not worker.offer(frames[0][0], frames[0][1], None, now=now + 10)  # no pose: nothing to fuse
    finally:
        worker.stop()


def test_the_surface_is_extracted_at_most_once_a_publish_period(survey) -> None:
    """Frames are fused at their period, the cloud (a walk of the whole grid) only every publish_s."""
    _, cal, frames = survey
    worker = CoarseModelWorker(cal, period_s=0.0, publish_s=60.0)
    worker.start()
    try:
        for left, right, pose in frames[:4]:
            deadline = time.monotonic() + 60
            while not worker.offer(left, right, pose) and time.monotonic() < deadline:
                time.sleep(0.02)
        deadline = time.monotonic() + 60
        while worker.fused < 4 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert worker.fused == 4 and worker.last_error is None
        assert worker.version == 1 and worker.latest().frames == 1  # the first frame's cloud only
    finally:
        worker.stop()


def test_pose_of_reads_the_sdk_pose() -> None:
    class F:
        metadata = {"sdk_pose": {"camera_to_world": np.eye(4).tolist()}}

    assert np.array_equal(pose_of(F()), np.eye(4))
    F.metadata = {}
    assert pose_of(F()) is None
