"""The per-ping fast paths compute what the library calls they replace computed."""

from __future__ import annotations

import numpy as np
from scipy.stats import theilslopes

from oaworkstation.tracking.detection import pool_rows, pooled_float, row_median, to_float
from oaworkstation.tracking.profile import theil_sen


def test_theil_sen_matches_scipy_with_ties() -> None:
    rng = np.random.default_rng(3)
    for _ in range(300):
        n = int(rng.integers(2, 30))
        t = np.sort(rng.uniform(0.0, 2.0, n))
        r = np.round(rng.normal(5.0 - 0.3 * t, 0.1), int(rng.integers(1, 3)))  # quantised: tied ranges
        ref = theilslopes(r, t, alpha=0.9)
        assert np.allclose(theil_sen(t, r, 0.9), (ref.slope, ref.low_slope, ref.high_slope), equal_nan=True)


def test_row_median_and_pooling_match_numpy() -> None:
    rng = np.random.default_rng(4)
    for cols in (7, 8, 103):
        x = rng.random((50, cols)).astype(np.float32)
        assert np.array_equal(row_median(x[:, ::1]), np.median(x, axis=1).astype(np.float32))
    for dtype, factor in ((np.uint8, 2), (np.uint16, 3), (np.uint8, 1), (np.float32, 4)):
        top = np.iinfo(dtype).max if np.issubdtype(dtype, np.integer) else 1.0
        img = (rng.random((101, 40)) * top).astype(dtype)
        assert np.allclose(pooled_float(img, factor), pool_rows(to_float(img), factor), rtol=1e-6, atol=1e-7)


def test_shadow_boxes_summed_directly_equal_the_cumulative_table(monkeypatch) -> None:
    """A ping with a few blobs sums its shadow boxes directly; many blobs use the integral image."""
    from oaworkstation.tracking import detection

    rng = np.random.default_rng(5)
    z = rng.exponential(1.0, (400, 256)).astype(np.float32)
    n = 20
    r_max = rng.integers(0, 400, n)
    c_min = rng.integers(-3, 250, n)
    c_max = c_min + rng.integers(0, 12, n)
    depth = rng.uniform(0.02, 0.3, n)
    cfg = detection.DetectorConfig()
    direct = detection._shadow_scores(z, r_max, c_min, c_max, depth, 0.01, cfg)
    monkeypatch.setattr(detection, "SHADOW_DIRECT_MAX", 0)
    table = detection._shadow_scores(z, r_max, c_min, c_max, depth, 0.01, cfg)
    assert np.allclose(direct, table, rtol=1e-9, atol=1e-9)


def test_an_echo_with_a_shadow_scores_high_and_one_without_scores_low() -> None:
    """The shadow score (1 - behind / beside) of a solid target against a speckle-filled one."""
    from oaworkstation.geometry.sonar import oculus_like_bearings
    from oaworkstation.tracking.detection import detect

    rng = np.random.default_rng(6)
    img = rng.rayleigh(0.12, (800, 256))
    rows, cols = np.arange(800)[:, None], np.arange(256)[None, :]
    for col in (60, 190):
        img += 0.7 * np.exp(-0.5 * ((rows - 300) / 3.0) ** 2 - 0.5 * ((cols - col) / 2.0) ** 2)
    img[310:420, 55:66] *= 0.05  # behind the first echo the target blocks the sound
    det = detect((np.clip(img, 0, 1) * 255).round().astype(np.uint8), oculus_like_bearings(256, 130.0), 0.01)
    centre = np.interp([60, 190], np.arange(256), oculus_like_bearings(256, 130.0))
    shadowed = int(np.argmin(np.abs(det.bearing_deg - centre[0])))
    clear = int(np.argmin(np.abs(det.bearing_deg - centre[1])))
    assert det.shadow[shadowed] > 0.7 and det.shadow[clear] < 0.3, det.records()


def test_upper_order_statistics_equal_a_full_partition() -> None:
    from oaworkstation.tracking.detection import upper_order_statistics

    rng = np.random.default_rng(7)
    for n in (100, 5000, 28044, 100000):
        for a in (rng.exponential(1.0, n).astype(np.float32), np.round(rng.normal(0, 1, n), 1),
                  np.r_[np.zeros(n - n // 50), rng.random(n // 50)]):  # ties, and a tail of a few values
            ranks = (int(0.99 * (n - 1)), int(0.999 * (n - 1)))
            assert np.array_equal(upper_order_statistics(a, ranks), np.sort(a)[list(ranks)])
