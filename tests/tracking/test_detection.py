"""Per-ping detection and the obstacle profile: synthetic echoes, real Oculus speckle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oaworkstation.geometry.sonar import oculus_like_bearings
from oaworkstation.tracking.detection import DetectorConfig, detect, tail_threshold
from oaworkstation.tracking.profile import CollisionMonitor, WarningConfig, obstacle_profile


def speckle_image(rng, n_ranges=800, n_beams=256, level=0.12):
    """Beam-correlated Rayleigh speckle with a TVG-like rise in range (8-bit)."""
    re = rng.standard_normal((n_ranges, n_beams + 4))
    im = rng.standard_normal((n_ranges, n_beams + 4))
    k = np.array([0.25, 0.5, 1.0, 0.5, 0.25])
    re = np.apply_along_axis(lambda r: np.convolve(r, k, "valid"), 1, re)
    im = np.apply_along_axis(lambda r: np.convolve(r, k, "valid"), 1, im)
    amp = np.sqrt(re ** 2 + im ** 2)
    amp /= amp.mean()
    ramp = np.linspace(0.6, 1.4, n_ranges)[:, None]
    return amp * level * ramp


def add_echo(img, row, col, sigma_r, sigma_b, peak):
    r = np.arange(img.shape[0])[:, None]
    c = np.arange(img.shape[1])[None, :]
    img += peak * np.exp(-0.5 * ((r - row) / sigma_r) ** 2 - 0.5 * ((c - col) / sigma_b) ** 2)


def to8(img):
    return (np.clip(img, 0, 1) * 255).round().astype(np.uint8)


def test_echoes_found_at_their_range_and_bearing_on_a_nonuniform_table():
    rng = np.random.default_rng(1)
    img = speckle_image(rng)
    bearings = oculus_like_bearings(256, 130.0)
    res = 0.01
    truth = [(200.0, 40.0), (450.0, 128.0), (700.0, 230.0)]  # (row, col)
    for row, col in truth:
        add_echo(img, row, col, 3.0, 2.0, 0.7)
    det = detect(to8(img), bearings, res)
    for row, col in truth:
        r_true = (row + 0.5) * res
        b_true = float(np.interp(col, np.arange(256), bearings))
        d = np.hypot(det.range_m - r_true, np.radians(det.bearing_deg - b_true) * r_true)
        j = int(np.argmin(d))
        assert d[j] < 0.03, (row, col, det.records())
        assert abs(det.bearing_deg[j] - b_true) < 0.3
        assert det.snr_db[j] > 10
    assert len(det) <= len(truth) + 2  # few false alarms on 200k speckle cells at pfa 1e-5


def test_false_alarm_rate_follows_the_configured_pfa_on_speckle():
    rng = np.random.default_rng(2)
    counts = {}
    for pfa in (1e-3, 1e-5):
        n = 0
        for _ in range(4):
            det = detect(to8(speckle_image(rng)), np.linspace(-30, 30, 256), 0.01,
                         DetectorConfig(pfa=pfa, min_cells=1, min_snr_db=0.0))
            n += int(det.mask.sum())
        counts[pfa] = n
    assert counts[1e-5] < counts[1e-3] / 10
    cells = 4 * 800 * 256 / 2  # pooled rows
    assert counts[1e-3] < 5e-3 * cells


def test_tail_threshold_is_exact_for_exponential_tails():
    rng = np.random.default_rng(3)
    x = rng.standard_exponential((1000, 400)).astype(np.float32)
    t = tail_threshold(x, 0, 1e-5)
    assert abs(t - (-math.log(1e-5))) < 1.0


def test_large_near_echo_found_by_the_coarse_scales():
    rng = np.random.default_rng(4)
    img = speckle_image(rng, 700, 512)
    add_echo(img, 350, 256, 10.0, 10.0, 3.0)  # a saturated blob larger than the full-resolution guard
    det = detect(to8(img), oculus_like_bearings(512, 130.0), 0.004)
    r_true = 350.5 * 0.004
    assert np.min(np.abs(det.range_m - r_true)) < 0.05, det.records()


def test_bad_geometry_is_refused():
    img = np.zeros((100, 50), np.uint8)
    with pytest.raises(ValueError, match="bearing table has"):
        detect(img, np.linspace(-10, 10, 49), 0.01)
    with pytest.raises(ValueError, match="increase"):
        detect(img, np.linspace(10, -10, 50), 0.01)
    with pytest.raises(ValueError, match="resolution"):
        detect(img, np.linspace(-10, 10, 50), 0.0)


def test_profile_finds_a_wall_leading_edge_and_leaves_clear_beams_empty():
    rng = np.random.default_rng(5)
    img = speckle_image(rng, 600, 256, level=0.05)
    img[400:, 100:160] += 0.5 * (1 + 0.3 * rng.standard_normal((200, 60)))  # a wall from row 400
    det = detect(to8(img), np.linspace(-30, 30, 256), 0.01, keep_normalised=True)
    prof = obstacle_profile(det, 0.01, 0.5)
    assert prof.shape == (256,)
    wall = prof[105:155]
    assert np.all(np.abs(wall - 4.005) < 0.1), wall
    assert np.mean(np.isfinite(prof[:80])) < 0.1


def test_real_oculus_pings_go_through_detection_and_profile(shared_data):
    from oaworkstation.sensors.oculus.log import read_pings

    n = 0
    for rp in read_pings(shared_data / "oculus" / "three_pings_8bit.raw"):
        p = rp.ping
        det = detect(p.image, p.bearings_deg, p.range_resolution_m, keep_normalised=True)
        prof = obstacle_profile(det, p.range_resolution_m, 0.5)
        assert prof.shape == (p.n_beams,)
        # real speckle on a bright seabed: the CFAR stays quiet (a handful of blobs at most)
        assert len(det) <= 8, det.records()
        valid = (p.n_ranges - int(0.5 / p.range_resolution_m)) * p.n_beams
        assert det.mask.sum() <= 3 * DetectorConfig().pfa * valid  # the measured cell false-alarm rate
        # the seabed's leading edge (~0.5-0.8 m in these captures) is found in most beams
        assert np.mean(np.isfinite(prof)) > 0.5
        assert 0.45 < float(np.nanmedian(prof)) < 0.85
        n += 1
    assert n == 3


def test_warning_on_a_closing_wall_not_on_a_constant_seabed():
    cfg = WarningConfig()
    bearings = np.linspace(-65, 65, 257)
    wall, seabed = CollisionMonitor(cfg), CollisionMonitor(cfg)
    fired_at = None
    for k in range(100):
        t = k * 0.1
        d = 6.0 - 0.5 * t
        s_wall = wall.update(t, np.full(257, d), bearings, (0.0, 0.5))
        s_bed = seabed.update(t, np.full(257, 2.5), bearings, (0.0, 0.5))
        assert not s_bed.warning
        if s_wall.warning and fired_at is None:
            fired_at = d
    assert fired_at is not None and fired_at > 1.0
    # time to contact 5 s at 0.5 m/s: 2.5 m, once the closing has been measured
    assert 2.0 < fired_at <= 2.6


def test_no_warning_from_a_one_ping_outlier_or_a_seabed_edge_closing_slower_than_the_vehicle():
    """The seabed's leading edge seen in a gentle descent closes at a fraction of the speed; a single
    ping's speckle edge nearer than the rest is an outlier; neither makes a time-to-contact warning."""
    bearings = np.linspace(-65, 65, 257)
    seabed, outlier = CollisionMonitor(), CollisionMonitor()
    for k in range(150):
        t = k * 0.1
        s = seabed.update(t, np.full(257, 4.0 - 0.2 * t * 0.5), bearings, (0.0, 0.5))  # closes at 0.1 m/s
        assert not s.warning or s.nearest_m < 1.0, (t, s)
        prof = np.full(257, 3.4)
        if k % 20 == 10:
            prof[120:140] = 2.3  # one ping: a speckle edge
        o = outlier.update(t, prof, bearings, (0.0, 0.5))
        assert not o.warning, (t, o)
