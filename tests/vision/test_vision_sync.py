"""Sonar/stereo synchronisation by host timestamps, stillness and stations."""

import numpy as np
import pytest

from oaworkstation.vision.sync import (
    image_motion,
    nearest_pairs,
    pick_per_station,
    station_labels,
    still_at,
    still_from_image_motion,
    still_from_telemetry,
    synchronise,
)


def test_nearest_within_tolerance_one_ping_per_frame():
    stereo = np.arange(0, 10, 0.2)  # 5 Hz
    sonar = np.arange(0, 10, 1 / 15) + 0.013  # 15 Hz, offset
    pairs = nearest_pairs(stereo, sonar, 0.05)
    assert len(pairs) == len(stereo)
    for i, p, dt in pairs:
        assert abs(dt) <= 0.05
        assert dt == pytest.approx(sonar[p] - stereo[i])
        assert np.argmin(np.abs(sonar - stereo[i])) == p
    # a sonar stream with a hole: frames in the hole get no pair
    sparse = sonar[(sonar < 3) | (sonar > 5)]
    idx = {i for i, _, _ in nearest_pairs(stereo, sparse, 0.05)}
    assert not any(3.1 < stereo[i] < 4.9 for i in idx)
    # unsorted input is fine, and a ping is never used twice
    rng = np.random.default_rng(1)
    perm = rng.permutation(len(sonar))
    pairs2 = nearest_pairs(stereo, sonar[perm], 0.05)
    assert sorted(perm[p] for _, p, _ in pairs2) == sorted(p for _, p, _ in pairs)
    dense_stereo = np.arange(0, 2, 0.01)
    used = [p for _, p, _ in nearest_pairs(dense_stereo, sonar, 0.05)]
    assert len(used) == len(set(used))
    with pytest.raises(ValueError):
        nearest_pairs(stereo, sonar, 0.0)


def _telemetry(t):
    """Still for 4 s, moving 2 s (yaw turn), still 4 s, repeated."""
    phase = t % 6.0
    moving = phase >= 4.0
    seg = np.floor(t / 6.0)
    yaw = 20 * seg + np.where(moving, 20 * (phase - 4.0) / 2.0, 0.0)
    return yaw, moving


def test_stillness_and_stations_from_telemetry():
    t = np.arange(0, 18, 0.1)
    yaw, moving = _telemetry(t)
    still = still_from_telemetry(t, np.zeros_like(t), np.zeros_like(t), yaw, np.full_like(t, 0.5))
    assert not np.any(still & moving)
    assert still[(t % 6 > 0.7) & (t % 6 < 3.4)].all()
    labels = station_labels(t, still)
    assert set(labels) == {-1, 0, 1, 2}
    # a short still blip is not a station
    s2 = np.zeros(50, bool)
    s2[10:13] = True
    assert (station_labels(np.arange(50) * 0.1, s2) == -1).all()
    # query at other times
    q = np.array([1.0, 4.5, 7.5, 100.0])
    assert still_at(q, t, still).tolist() == [True, False, True, False]


def test_synchronise_at_stations_only():
    t_stereo = np.arange(0, 18, 0.2) + 0.045
    t_sonar = np.arange(0, 18, 1 / 15) + 0.012
    t_tel = np.arange(0, 18, 0.1)
    yaw, _ = _telemetry(t_tel)
    still_tel = still_from_telemetry(t_tel, 0 * t_tel, 0 * t_tel, yaw, 0 * t_tel + 0.5)
    still = still_at(t_stereo, t_tel, still_tel)
    pairs = synchronise(t_stereo, t_sonar, still=still)
    assert pairs and all(p.station >= 0 for p in pairs)
    assert {p.station for p in pairs} == {0, 1, 2}
    assert all(t_stereo[p.stereo_frame] % 6 < 4.0 for p in pairs)
    every = synchronise(t_stereo, t_sonar, still=still, stations_only=False)
    assert len(every) > len(pairs) and any(p.station == -1 for p in every)
    with pytest.raises(ValueError, match="stillness"):
        synchronise(t_stereo, t_sonar, still=None)
    one = pick_per_station(pairs, 1)
    assert [p.station for p in one] == [0, 1, 2]
    three = pick_per_station(pairs, 3)
    assert len(three) == 9 and len({p.stereo_frame for p in three}) == 9


def test_image_motion_separates_still_from_moving():
    rng = np.random.default_rng(0)
    base = (rng.random((376, 700)) * 255).astype(np.float32)
    import cv2
    base = cv2.GaussianBlur(base, (0, 0), 4)
    base = (base - base.min()) / (base.max() - base.min()) * 200 + 20
    frames = []
    for k in range(20):
        shift = 0 if k < 10 else 3 * (k - 9)
        img = np.roll(base, shift, axis=1) + rng.normal(0, 4, base.shape)
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
    m = image_motion(frames)
    assert m[1:10].max() < 1.0 < m[11:].min()
    st = still_from_image_motion(np.arange(20) * 0.2, m)
    assert st[:6].all() and not st[10:].any()
