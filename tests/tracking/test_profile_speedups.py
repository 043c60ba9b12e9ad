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
