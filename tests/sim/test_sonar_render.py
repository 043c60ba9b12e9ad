"""Sonar renderer: cylinder echoes at the truth, distinct blobs, shadows, modes, seeds."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.ndimage as ndi

from oaworkstation.geometry.sonar import oculus_like_bearings, sonar_to_polar
from oaworkstation.geometry.transforms import Transform
from oaworkstation.sim.scenario import PoolScenario
from oaworkstation.sim.sonar_render import SonarImage, SonarRenderConfig, SonarRenderer, save_png
from oaworkstation.sim.world import make_pool_world
from oaworkstation.specs import M750D_HF, M750D_LF

CLEAN = dict(speckle=False, noise=False)


@pytest.fixture(scope="module")
def scenario() -> PoolScenario:
    return PoolScenario.from_preset("pool-calibration")


@pytest.fixture(scope="module")
def station_times(scenario) -> list[float]:
    return [0.5 * (a + b) for _, a, b in scenario.trajectory.station_intervals()]


@pytest.fixture(scope="module")
def renderer(scenario) -> SonarRenderer:
    return SonarRenderer(scenario.world, seed=0)


def truth_pixels(scenario, sonar_to_world, image: SonarImage):
    """(fractional range bin, fractional beam, elevation rad) of every cylinder's top centre."""
    _, tops = scenario.world.cylinder_array()
    rng, az, el = sonar_to_polar(sonar_to_world.inverse().apply(tops))
    rbin = rng / image.range_resolution_m - 0.5
    beam = np.interp(np.degrees(az), image.bearings_deg, np.arange(image.n_beams))
    return rbin, beam, el


def blob_stats(image: SonarImage, rbin: float, beam: float, half_m: float = 0.05, half_deg: float = 2.5):
    """Peak pixel and background-subtracted centroid of the blob around (rbin, beam)."""
    img = image.intensity
    hr = int(round(half_m / image.range_resolution_m))
    step = float(np.diff(image.bearings_deg)[image.n_beams // 2])
    hb = int(round(half_deg / step))
    r0, b0 = int(round(rbin)) - hr, int(round(beam)) - hb
    win = img[r0:r0 + 2 * hr + 1, b0:b0 + 2 * hb + 1]
    pk = np.unravel_index(np.argmax(win), win.shape)
    thr = 0.5 * (float(win.max()) + float(np.median(win)))
    lab, _ = ndi.label(win > thr)
    region = lab == lab[pk]
    rr, bb = np.nonzero(region)
    w = win[region] - thr
    c_r = float((rr * w).sum() / w.sum()) + r0
    c_deg = float((np.interp(bb + b0, np.arange(image.n_beams), image.bearings_deg) * w).sum() / w.sum())
    c_b = float(np.interp(c_deg, image.bearings_deg, np.arange(image.n_beams)))
    return (pk[0] + r0, pk[1] + b0), (c_r, c_b)


# --- acceptance: echo peaks at the true range and azimuth -------------------
def test_cylinder_echo_peaks_at_true_range_and_azimuth(scenario, station_times, renderer):
    cfg = SonarRenderConfig(**CLEAN)
    for t in station_times:
        sonar_to_world = scenario.sonar_to_world(t)
        image = renderer.render(sonar_to_world, cfg)
        rbin, beam, _ = truth_pixels(scenario, sonar_to_world, image)
        for i in range(len(rbin)):
            (pr, pb), (cr, cb) = blob_stats(image, rbin[i], beam[i])
            assert abs(pr - rbin[i]) <= 1.0 and abs(pb - beam[i]) <= 1.0, (t, i, pr - rbin[i], pb - beam[i])
            # the centroid, too: the calibration's target point is the top centre
            assert abs(cr - rbin[i]) <= 0.5 and abs(cb - beam[i]) <= 0.5, (t, i, cr - rbin[i], cb - beam[i])


def test_echo_peaks_with_the_benchmark_grid_and_in_hf(scenario, station_times, renderer):
    """Explicit n_ranges (700) and the HF mode keep the echo on the truth."""
    t = station_times[0]
    sonar_to_world = scenario.sonar_to_world(t)
    for cfg in (SonarRenderConfig(n_ranges=700, **CLEAN), SonarRenderConfig(mode=M750D_HF, **CLEAN)):
        image = renderer.render(sonar_to_world, cfg)
        rbin, beam, el = truth_pixels(scenario, sonar_to_world, image)
        seen = np.abs(np.degrees(el)) < cfg.mode.vertical_aperture_deg / 2
        assert seen.sum() >= 3
        for i in np.flatnonzero(seen):
            (pr, pb), _ = blob_stats(image, rbin[i], beam[i])
            assert abs(pr - rbin[i]) <= 1.0 and abs(pb - beam[i]) <= 1.0, (cfg.mode.name, i)


def test_echo_follows_a_moved_cylinder():
    """Not tuned to the default layout: a cylinder moved by 10 cm moves its echo."""
    sc = PoolScenario.from_preset("pool-calibration", world=make_pool_world(
        0, ((1.0, 0.45), (0.85, 0.70), (1.30, 0.75), (0.95, 1.05), (1.2, 1.15))))
    t = 0.5 * sum(sc.trajectory.station_intervals()[0][1:])
    sonar_to_world = sc.sonar_to_world(t)
    image = SonarRenderer(sc.world).render(sonar_to_world, SonarRenderConfig(**CLEAN))
    rbin, beam, el = truth_pixels(sc, sonar_to_world, image)
    for i in np.flatnonzero(np.abs(np.degrees(el)) < 9):
        (pr, pb), _ = blob_stats(image, rbin[i], beam[i])
        assert abs(pr - rbin[i]) <= 1.0 and abs(pb - beam[i]) <= 1.0, i


# --- five distinct blobs at 2 m (paper Fig. 9) ----------------------------------------
def count_blobs(scenario, sonar_to_world, image: SonarImage, threshold: float, smooth: float, min_px: int = 0):
    """Connected components above threshold (of at least min_px pixels) around the cluster."""
    img = ndi.gaussian_filter(image.intensity, smooth) if smooth else image.intensity
    rbin, beam, _ = truth_pixels(scenario, sonar_to_world, image)
    rb, bb = np.rint(rbin).astype(int), np.rint(beam).astype(int)
    # the box around the cluster (60 mm and ~4 degrees of margin), not the tank walls
    margin_r = int(0.06 / image.range_resolution_m)
    r0, r1, b0, b1 = rb.min() - margin_r, rb.max() + margin_r + 1, bb.min() - 16, bb.max() + 17
    lab, _ = ndi.label(img[r0:r1, b0:b1] > threshold)
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    big = sizes >= max(min_px, 1)
    lab = np.where(big[lab], lab, 0)
    which = [int(lab[rb[i] - r0, bb[i] - b0]) for i in range(len(rb))]
    return int(big.sum()), which


def test_five_cylinders_are_five_distinct_blobs_at_2m(scenario, station_times, renderer):
    cfg = SonarRenderConfig(range_m=2.0, **CLEAN)
    for t in station_times:
        sonar_to_world = scenario.sonar_to_world(t)
        n, which = count_blobs(scenario, sonar_to_world, renderer.render(sonar_to_world, cfg), 0.65, 0)
        assert n == 5 and 0 not in which and len(set(which)) == 5, (t, n, which)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_five_blobs_survive_speckle_and_noise(scenario, station_times, seed):
    """The default (speckled, noisy) ping, lightly smoothed as a detector would: five blobs."""
    renderer = SonarRenderer(scenario.world, seed=seed)
    cfg = SonarRenderConfig(range_m=2.0)
    for t in station_times:
        sonar_to_world = scenario.sonar_to_world(t)
        n, which = count_blobs(scenario, sonar_to_world, renderer.render(sonar_to_world, cfg), 0.6, 2.0, 20)
        assert n == 5 and 0 not in which and len(set(which)) == 5, (t, n, which)


# --- shadows ----------------------------------------------------------------------------
def test_acoustic_shadow_behind_each_cylinder(scenario, station_times, renderer):
    cfg = SonarRenderConfig(**CLEAN)
    _, tops = scenario.world.cylinder_array()
    for t in station_times[::2]:
        sonar_to_world = scenario.sonar_to_world(t)
        image = renderer.render(sonar_to_world, cfg)
        _, beam, _ = truth_pixels(scenario, sonar_to_world, image)
        o = sonar_to_world.translation
        for i, top in enumerate(tops):
            away = (top[:2] - o[:2]) / np.linalg.norm(top[:2] - o[:2])
            rim = np.array([*(top[:2] + 0.045 * away), top[2]])      # far edge of the top
            land = o + (rim - o) * (o[2] / (o[2] - top[2]))           # where the grazing ray lands
            r_rim, r_land = np.linalg.norm(rim - o), np.linalg.norm(land - o)
            i0 = int((r_rim + 0.4 * (r_land - r_rim)) / image.range_resolution_m)
            i1 = int(r_land / image.range_resolution_m) - 1
            b = int(round(beam[i]))
            shadow = image.intensity[i0:i1 + 1, b - 3:b + 4].mean()
            side = np.median([image.intensity[i0:i1 + 1, b + d - 3:b + d + 4].mean() for d in (-20, 20)])
            assert shadow < 0.5 * side, (t, i, shadow, side)


def test_no_shadow_without_cylinders(scenario, station_times):
    """The same plate patch is lit when the cylinder is elsewhere: the shadow is the cylinder's."""
    t = station_times[0]
    sonar_to_world = scenario.sonar_to_world(t)
    cfg = SonarRenderConfig(**CLEAN)
    with_cyl = SonarRenderer(scenario.world).render(sonar_to_world, cfg)
    moved = make_pool_world(0, ((0.1, 0.1),))
    without = SonarRenderer(moved).render(sonar_to_world, cfg)
    _, tops = scenario.world.cylinder_array()
    rng, az, _ = sonar_to_polar(sonar_to_world.inverse().apply(tops[0]))
    b = int(round(np.interp(np.degrees(az), with_cyl.bearings_deg, np.arange(with_cyl.n_beams))))
    i = int((rng + 0.055) / with_cyl.range_resolution_m)
    patch = (slice(i - 1, i + 2), slice(b - 2, b + 3))
    assert with_cyl.intensity[patch].mean() < 0.5 * without.intensity[patch].mean()


# --- image structure ------------------------------------------------------------------
def test_near_range_is_dark_until_the_fan_reaches_the_bottom(scenario, station_times, renderer):
    t = station_times[0]
    sonar_to_world = scenario.sonar_to_world(t)
    image = renderer.render(sonar_to_world, SonarRenderConfig(**CLEAN))
    # steepest ray of the fan: boresight depression + the (extended) half aperture
    boresight = sonar_to_world.apply_vector(np.array([0.0, 1.0, 0.0]))
    depression = math.asin(-boresight[2])
    h = sonar_to_world.translation[2]
    first_bottom = h / math.sin(min(depression + math.radians(0.8 * 20.0), math.pi / 2))
    centre = np.abs(image.bearings_deg) < 25
    near = image.ranges_m < 0.9 * first_bottom
    far = (image.ranges_m > 1.3) & (image.ranges_m < 1.9)
    assert image.intensity[near][:, centre].max() < 0.02
    assert np.median(image.intensity[far][:, centre]) > 0.1


def test_bottom_has_texture(scenario, station_times, renderer):
    image = renderer.render(scenario.sonar_to_world(station_times[0]), SonarRenderConfig(**CLEAN))
    far = image.intensity[(image.ranges_m > 1.3) & (image.ranges_m < 1.9)][:, np.abs(image.bearings_deg) < 8]
    lit = far[far > 0.05]
    assert lit.std() / lit.mean() > 0.1  # seeded texture, not a flat grey


def test_plate_is_brighter_than_the_tank_floor():
    """Looking straight down over the plate's edge x = 2.2: plate on the left, floor on the right."""
    world = make_pool_world(0, ((0.1, 0.1),))
    down = np.column_stack([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # X -> x, Y -> -z, Z -> y
    image = SonarRenderer(world).render(Transform(down, [2.2, 0.75, 0.5]), SonarRenderConfig(**CLEAN))
    lit = (image.ranges_m > 0.55) & (image.ranges_m < 0.75)
    plate = image.intensity[lit][:, (image.bearings_deg > -40) & (image.bearings_deg < -8)].mean()
    floor = image.intensity[lit][:, (image.bearings_deg > 8) & (image.bearings_deg < 40)].mean()
    assert plate > 1.3 * floor > 0.0


def test_hf_mode_narrows_the_fan(scenario, station_times, renderer):
    sonar_to_world = scenario.sonar_to_world(station_times[0])
    lf = renderer.render(sonar_to_world, SonarRenderConfig(mode=M750D_LF, **CLEAN))
    hf = renderer.render(sonar_to_world, SonarRenderConfig(mode=M750D_HF, **CLEAN))
    assert lf.bearings_deg[0] == pytest.approx(-65.0) and lf.bearings_deg[-1] == pytest.approx(65.0)
    assert hf.bearings_deg[0] == pytest.approx(-35.0) and hf.bearings_deg[-1] == pytest.approx(35.0)
    np.testing.assert_allclose(hf.bearings_deg, oculus_like_bearings(512, 70.0))
    assert (lf.n_ranges, hf.n_ranges) == (500, 800)  # 4 mm and 2.5 mm over 2 m
    assert hf.range_resolution_m == pytest.approx(0.0025)

    def lit_span_deg(img: SonarImage) -> float:
        cols = img.intensity[(img.ranges_m > 1.2)].mean(axis=0) > 0.05
        return float(img.bearings_deg[cols].max() - img.bearings_deg[cols].min())

    assert lit_span_deg(hf) < 75.0 < lit_span_deg(lf)
    # the 12-degree vertical aperture lights a shorter range band than the 20-degree one
    lit_lf = (lf.intensity[:, np.abs(lf.bearings_deg) < 10].mean(axis=1) > 0.05).sum() * lf.range_resolution_m
    lit_hf = (hf.intensity[:, np.abs(hf.bearings_deg) < 10].mean(axis=1) > 0.05).sum() * hf.range_resolution_m
    assert lit_hf < lit_lf


def test_reproducible_with_a_seed(scenario, station_times):
    sonar_to_world = scenario.sonar_to_world(station_times[1])
    cfg = SonarRenderConfig()
    a = SonarRenderer(scenario.world, seed=5)
    b = SonarRenderer(scenario.world, seed=5)
    c = SonarRenderer(scenario.world, seed=6)
    first_a, first_b = a.render(sonar_to_world, cfg), b.render(sonar_to_world, cfg)
    np.testing.assert_array_equal(first_a.intensity, first_b.intensity)
    np.testing.assert_array_equal(a.render(sonar_to_world, cfg).intensity, b.render(sonar_to_world, cfg).intensity)
    assert not np.array_equal(first_a.intensity, c.render(sonar_to_world, cfg).intensity)
    # noise-free images do not depend on the seed at all
    clean = SonarRenderConfig(**CLEAN)
    np.testing.assert_array_equal(a.render(sonar_to_world, clean).intensity, c.render(sonar_to_world, clean).intensity)


def test_gain_brightens_monotonically(scenario, station_times, renderer):
    sonar_to_world = scenario.sonar_to_world(station_times[0])
    means = [renderer.render(sonar_to_world, SonarRenderConfig(gain_percent=g, **CLEAN)).intensity.mean()
             for g in (10.0, 50.0, 90.0)]
    assert means[0] < means[1] < means[2]


def test_image_type_range_and_samples(scenario, station_times, renderer):
    image = renderer.render(scenario.sonar_to_world(station_times[0]), SonarRenderConfig(n_ranges=700))
    assert image.intensity.dtype == np.float32 and image.intensity.shape == (700, 512)
    assert image.intensity.min() >= 0.0 and image.intensity.max() <= 1.0
    assert image.range_resolution_m == pytest.approx(2.0 / 700)
    assert image.ranges_m[0] == pytest.approx(0.5 * 2.0 / 700)
    for bits, dtype in ((8, np.uint8), (16, np.uint16), (32, np.uint32)):
        s = image.samples(bits)
        assert s.dtype == dtype and s.shape == (700, 512)
        assert int(s.max()) == int(round(float(image.intensity.max()) * (2 ** bits - 1)))
    with pytest.raises(ValueError, match="bits"):
        image.samples(12)


@pytest.mark.parametrize("kwargs, field", [
    (dict(range_m=0.05), "range_m"), (dict(range_m=150.0), "range_m"),
    (dict(mode=M750D_HF, range_m=60.0), "range_m"), (dict(n_beams=1), "n_beams"),
    (dict(n_beams=256.5), "n_beams"), (dict(n_ranges=0), "n_ranges"),
    (dict(gain_percent=120.0), "gain_percent"), (dict(mode="LF"), "mode"),
])
def test_config_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        SonarRenderConfig(**kwargs)


def test_pose_outside_the_tank_is_refused(scenario):
    r = SonarRenderer(scenario.world)
    with pytest.raises(ValueError, match="outside the water"):
        r.render(Transform(np.eye(3), np.array([1.0, 0.7, 2.0])), SonarRenderConfig())
    with pytest.raises(TypeError):
        r.render(np.eye(4), SonarRenderConfig())


def test_range_accumulation_is_exact():
    """The second-difference splat integrates a strip's uniform density exactly per bin."""
    r = SonarRenderer(make_pool_world(0))
    g = r.geometry(SonarRenderConfig(range_m=1.0, n_ranges=100, n_beams=64, **CLEAN))
    b = g.bin_m
    cols = np.array([3, 3, 5])
    t = np.array([10.3, 40.0, 50.0]) * b
    ext = np.array([4.6, 0.2, 1.0]) * b  # the narrow one is widened to one bin
    e = np.array([2.0, 1.0, 3.0])
    power = r._accumulate(g, [(cols, t, ext, e)])
    assert power.shape == (g.n_cols, 100)
    np.testing.assert_allclose(power.sum(axis=1)[[3, 5]], [3.0, 3.0], rtol=1e-6)
    edges = np.arange(101)
    lo, hi = 10.3 - 2.3, 10.3 + 2.3
    expect = 2.0 / 4.6 * np.clip(np.minimum(edges[1:], hi) - np.maximum(edges[:-1], lo), 0, None)
    np.testing.assert_allclose(power[3, :30], expect[:30], atol=1e-6)
    np.testing.assert_allclose(power[3, 38:42], [0.0, 0.5, 0.5, 0.0], atol=1e-6)  # box [39.5, 40.5]
    np.testing.assert_allclose(power[5, 48:52], [0.0, 1.5, 1.5, 0.0], atol=1e-6)  # box [49.5, 50.5]
    centred = r._accumulate(g, [(np.array([7]), np.array([20.5 * b]), np.array([0.0]), np.array([1.0]))])
    np.testing.assert_allclose(centred[7, 19:22], [0.0, 1.0, 0.0], atol=1e-6)  # a point at a bin centre


def test_save_png_polar_and_the_workstation_fan(tmp_path, scenario, station_times, renderer):
    import cv2

    from oaworkstation.sonar.fan import FanMapper

    image = renderer.render(scenario.sonar_to_world(station_times[0]), SonarRenderConfig())
    polar = cv2.imread(str(save_png(image, tmp_path / "polar.png")), cv2.IMREAD_GRAYSCALE)
    assert polar.shape == (image.n_ranges, image.n_beams)
    np.testing.assert_array_equal(polar[::-1], image.samples(8))  # far range at the top
    assert sorted(p.name for p in tmp_path.iterdir()) == ["polar.png"]  # no .part left
    # the simulated ping drawn by the workstation's one fan mapper: nothing outside the fan
    mapper = FanMapper(image.bearings_deg, image.n_ranges, image.range_resolution_m, (400, 300))
    fan = mapper.remap(image.samples(8))
    assert fan.dtype == np.uint8 and fan.shape == (300, 400)
    assert fan[0, 0] == 0 and fan[0, -1] == 0 and fan.max() > 0


def test_main_writes_a_png(tmp_path):
    from oaworkstation.sim.sonar_render import main

    assert main([str(tmp_path / "ping.png"), "--station", "2", "--mode", "HF", "--clean"]) == 0
    assert (tmp_path / "ping.png").stat().st_size > 1000


def _local_speckle_stats(samples: np.ndarray) -> tuple[float, float, float]:
    """(local contrast, lag-1 correlation along range, along beams) of an 8-bit patch."""
    a = samples.astype(float)
    x = a / np.maximum(ndi.uniform_filter(a, 15), 1.0) - 1.0
    x = x[10:-10, 10:-10]
    v = x.var()
    return float(x.std()), float((x[1:] * x[:-1]).mean() / v), float((x[:, 1:] * x[:, :-1]).mean() / v)


def test_speckle_looks_like_the_real_oculus_capture(shared_data, scenario, station_times):
    """Fully developed speckle, nearly white in range, correlated over a beam width, as recorded.

    The capture (../shared/data/oculus, a real high-frequency ping at 2 m, 256 beams,
    8-bit) is decoded here from its documented layout: image of 703 x 256 at offset 2048.
    """
    raw = (shared_data / "oculus" / "one_ping_8bit.raw").read_bytes()
    real = np.frombuffer(raw, np.uint8, count=703 * 256, offset=2048).reshape(703, 256)
    real_cv, real_rc, real_bc = _local_speckle_stats(real[300:400, 40:216])  # the lit bottom band
    image = SonarRenderer(scenario.world, seed=4).render(scenario.sonar_to_world(station_times[0]),
                                                         SonarRenderConfig(mode=M750D_HF, n_beams=256))
    lit = (image.ranges_m > 1.45) & (image.ranges_m < 1.85)
    sim_cv, sim_rc, sim_bc = _local_speckle_stats(image.samples(8)[lit][:, np.abs(image.bearings_deg) < 20])
    assert 0.6 * real_cv < sim_cv < 1.6 * real_cv, (sim_cv, real_cv)
    assert sim_rc < 0.4 and real_rc < 0.4  # nearly white along range at the datasheet resolution
    assert 0.4 < sim_bc < 0.9 and 0.4 < real_bc < 0.9  # beams overlap: neighbours correlate


def test_coherent_speckle_keeps_the_mean_image():
    """Averaged over pings, the speckled power equals the speckle-free power (no bias)."""
    r = SonarRenderer(make_pool_world(0), seed=2)
    g = r.geometry(SonarRenderConfig(n_ranges=700))
    power = np.zeros((g.n_cols, g.n_ranges), np.float32)
    power[:, 100:300] = 1.0
    expected = np.asarray(g.beam_matrix @ ndi.gaussian_filter1d(power, g.blur_sigma_bins, axis=1,
                                                                mode="constant", truncate=3.0))
    mean = sum(r._coherent_beams(g, power) for _ in range(100)) / 100.0
    band = expected > 0.5 * expected.max()
    assert mean[band].sum() / expected[band].sum() == pytest.approx(1.0, abs=0.02)
    single = r._coherent_beams(g, power)[band]
    assert 0.8 < single.std() / single.mean() < 1.2  # one look: exponential power, contrast 1


def test_config_cache_is_reused_and_bounded(scenario):
    r = SonarRenderer(scenario.world)
    cfg = SonarRenderConfig(n_ranges=700)
    assert r.geometry(cfg) is r.geometry(SonarRenderConfig(n_ranges=700, gain_percent=80.0, speckle=False))
    for i in range(12):
        r.geometry(SonarRenderConfig(range_m=1.0 + 0.1 * i))
    assert len(r._geometry) <= 8


def test_echo_peaks_hold_for_perturbed_poses(scenario, station_times, renderer):
    """Random poses around the stations (+-5 cm, +-3 deg): every seen echo stays on its truth."""
    from oaworkstation.geometry.rotations import opk_to_matrix

    rng = np.random.default_rng(7)
    cfg = SonarRenderConfig(**CLEAN)
    checked = 0
    for t in rng.choice(station_times, 5):
        base = scenario.sonar_to_world(float(t))
        tilt = opk_to_matrix(*rng.uniform(-3.0, 3.0, 3), degrees=True)
        sonar_to_world = Transform(base.rotation @ tilt, base.translation + rng.uniform(-0.05, 0.05, 3))
        image = renderer.render(sonar_to_world, cfg)
        rbin, beam, el = truth_pixels(scenario, sonar_to_world, image)
        for i in np.flatnonzero((np.abs(np.degrees(el)) < 8.0) & (rbin < image.n_ranges - 15)):
            (pr, pb), _ = blob_stats(image, rbin[i], beam[i])
            assert abs(pr - rbin[i]) <= 1.0 and abs(pb - beam[i]) <= 1.0, (t, i, pr - rbin[i], pb - beam[i])
            checked += 1
    assert checked >= 15
