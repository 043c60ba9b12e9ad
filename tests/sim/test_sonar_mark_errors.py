"""The automatic sonar marks err against the truth like a real imaging sonar's.

Pings of the pool-calibration stations are rendered straight from the simulator
(8-bit samples, as the Oculus log carries them), the cylinder echoes are found
and refined by the workstation's detector (sonar/detect.py, as
detect_session_marks uses it) and compared with the truth: each cylinder's top
centre in the sonar frame at the ping's time. Real imaging sonars of this class
mark calibration targets with about 3.4 mm in range and 0.19 deg in azimuth; the
marks must land in 2-5 mm and 0.15-0.3 deg at 1-2 m, in both M750d modes, on
three seeds, with a small bias. The speckle-free renderer's marks must not (the
test can fail). docs/sonar-echo-model.md has the model and the figures.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from oaworkstation.geometry.sonar import sonar_to_polar
from oaworkstation.sim.scenario import PoolScenario
from oaworkstation.sim.sonar_render import SonarRenderConfig, SonarRenderer
from oaworkstation.sim.world import make_pool_world
from oaworkstation.sonar.detect import detect_cylinder_echoes
from oaworkstation.specs import M750D_HF, M750D_LF, SonarMode

SEEDS = (0, 1, 2)
PINGS_PER_STATION = 3
GATE_M = 0.03  # a candidate further than this from a top centre is not its mark
RANGE_STD_M = (0.002, 0.005)
AZIMUTH_STD_DEG = (0.15, 0.30)


def mark_errors(seed: int, mode: SonarMode, *, speckle: bool = True, noise: bool = True,
                pings_per_station: int = PINGS_PER_STATION) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Detected minus true (range m, azimuth deg) of every cylinder in the fan, their true ranges,
    and how many cylinders in the fan got no mark within GATE_M."""
    scenario = PoolScenario.from_preset("pool-calibration", seed=seed)
    renderer = SonarRenderer(scenario.world, seed=seed)
    config = SonarRenderConfig(mode=mode, range_m=scenario.sonar_range_m, speckle=speckle, noise=noise)
    _, tops_world = scenario.world.cylinder_array()
    d_range, d_azimuth, true_range, missed = [], [], [], 0
    for _, t0, t1 in scenario.trajectory.station_intervals():
        for t in np.linspace(t0 + 0.2 * (t1 - t0), t1 - 0.2 * (t1 - t0), pings_per_station):
            sonar_to_world = scenario.sonar_to_world(float(t))
            image = renderer.render(sonar_to_world, config)
            rng, az, el = sonar_to_polar(sonar_to_world.inverse().apply(tops_world))
            in_fan = ((np.abs(np.degrees(el)) < 0.5 * mode.vertical_aperture_deg)
                      & (np.abs(np.degrees(az)) < 0.5 * mode.horizontal_aperture_deg - 3.0))
            cands = detect_cylinder_echoes(image.samples(8), image.bearings_deg, image.range_resolution_m)
            fan = np.array([c.fan_xy for c in cands]).reshape(-1, 2)
            for i in np.flatnonzero(in_fan):
                dist = np.hypot(fan[:, 0] - rng[i] * math.sin(az[i]), fan[:, 1] - rng[i] * math.cos(az[i]))
                if dist.size == 0 or dist.min() > GATE_M:
                    missed += 1
                    continue
                c = cands[int(np.argmin(dist))]
                d_range.append(c.range_m - rng[i])
                d_azimuth.append(c.azimuth_deg - math.degrees(az[i]))
                true_range.append(rng[i])
    return np.array(d_range), np.array(d_azimuth), np.array(true_range), missed


@pytest.fixture(scope="module", params=[M750D_LF, M750D_HF], ids=lambda m: m.name)
def errors(request):
    return request.param, {seed: mark_errors(seed, request.param) for seed in SEEDS}


def test_marks_err_like_a_real_sonar_at_1_to_2_m(errors):
    """Per seed and pooled. LF is the mode the pool-calibration preset records: every seed's
    sample lies in the windows. HF's azimuth error sits lower (its beam is 0.6 deg): its pooled
    figures lie in the windows, each seed's within the spread of a 50-70-mark sample (+-15 %)."""
    mode, per_seed = errors
    band = 1.0 if mode is M750D_LF else 0.85
    for seed, (dr, da, rng, missed) in per_seed.items():
        assert rng.min() > 0.9 and rng.max() < 2.0, (mode.name, seed, rng.min(), rng.max())
        assert dr.size >= 45 and missed <= 0.25 * (dr.size + missed), (mode.name, seed, dr.size, missed)
        sr, sa = dr.std(ddof=1), da.std(ddof=1)
        assert band * RANGE_STD_M[0] < sr < RANGE_STD_M[1] / band, (mode.name, seed, sr)
        assert band * AZIMUTH_STD_DEG[0] < sa < AZIMUTH_STD_DEG[1] / band, (mode.name, seed, sa)
    dr = np.concatenate([v[0] for v in per_seed.values()])
    da = np.concatenate([v[1] for v in per_seed.values()])
    assert RANGE_STD_M[0] < dr.std(ddof=1) < RANGE_STD_M[1], (mode.name, dr.std())
    assert AZIMUTH_STD_DEG[0] < da.std(ddof=1) < AZIMUTH_STD_DEG[1], (mode.name, da.std())
    if mode is M750D_LF:  # near the published 3.4 mm / 0.19 deg, with margin inside the windows
        assert 0.0025 < dr.std(ddof=1) < 0.0045 and 0.16 < da.std(ddof=1) < 0.25, (dr.std(), da.std())
    # a bias is a calibration error: well below the spread, and the marks refer to the top centre
    assert abs(dr.mean()) < 0.001 and abs(da.mean()) < 0.02, (mode.name, dr.mean(), da.mean())


def test_speckle_free_marks_are_too_clean_to_pass():
    """The acceptance test above can fail: without the noise model the marks are millimetre-clean."""
    dr, da, _, missed = mark_errors(0, M750D_LF, speckle=False, noise=False, pings_per_station=1)
    assert dr.size >= 25 and missed <= 2
    assert dr.std(ddof=1) < RANGE_STD_M[0] and da.std(ddof=1) < AZIMUTH_STD_DEG[0], (dr.std(), da.std())


@pytest.fixture(scope="module")
def station():
    scenario = PoolScenario.from_preset("pool-calibration", seed=0)
    _, t0, t1 = scenario.trajectory.station_intervals()[0]
    return scenario, scenario.sonar_to_world(0.5 * (t0 + t1))


def _blob_moments(echo: np.ndarray, bearings_deg: np.ndarray, bin_m: float, range_m: float, azimuth_deg: float,
                  half_m: float = 0.08, half_deg: float = 5.0) -> tuple[float, float, float]:
    """Power, power-weighted range and azimuth of the echo around (range_m, azimuth_deg)."""
    rows = (np.arange(echo.shape[1]) + 0.5) * bin_m
    in_r = np.abs(rows - range_m) < half_m
    in_b = np.abs(bearings_deg - azimuth_deg) < half_deg
    w = echo[np.ix_(in_b, in_r)].astype(np.float64)
    total = float(w.sum())
    return total, float((w.sum(axis=0) * rows[in_r]).sum() / total), float((w.sum(axis=1) * bearings_deg[in_b]).sum()
                                                                         / total)


def test_glint_moves_each_ping_but_keeps_the_top_centre_and_energy(station):
    """Averaged over pings, the glinting top echo has the steady echo's energy and centre (no bias)."""
    scenario, sonar_to_world = station
    world_to_sonar = sonar_to_world.inverse()
    origin = sonar_to_world.translation
    renderer = SonarRenderer(scenario.world, seed=3)
    rng, az, el = sonar_to_polar(world_to_sonar.apply(scenario.world.cylinder_array()[1]))
    for mode in (M750D_LF, M750D_HF):
        steady_cfg = SonarRenderConfig(mode=mode, speckle=False, noise=False)
        g = renderer.geometry(steady_cfg)
        steady = renderer._disk_echoes(g, steady_cfg, world_to_sonar, origin)
        glint_cfg = SonarRenderConfig(mode=mode)
        pings = [renderer._disk_echoes(g, glint_cfg, world_to_sonar, origin) for _ in range(300)]
        mean = np.mean(pings, axis=0)
        for i in np.flatnonzero(np.abs(np.degrees(el)) < 0.5 * mode.vertical_aperture_deg):
            e0, _, _ = _blob_moments(steady, g.bearings_deg, g.bin_m, rng[i], np.degrees(az[i]), half_m=0.05)
            e1, r1, a1 = _blob_moments(mean, g.bearings_deg, g.bin_m, rng[i], np.degrees(az[i]), half_m=0.05)
            assert e1 == pytest.approx(e0, rel=0.05), (mode.name, i)
            # the rim's mean range exceeds the centre's by ~R^2 / (4 r) = 0.3 mm (the distance is convex)
            assert abs(r1 - rng[i]) < 0.0015 and abs(a1 - np.degrees(az[i])) < 0.03, (mode.name, i, r1 - rng[i])
            # single pings wander: their centres spread by millimetres, not micrometres
            centres = np.array([_blob_moments(p, g.bearings_deg, g.bin_m, rng[i], np.degrees(az[i]), half_m=0.05)[1:]
                                for p in pings[:40]])
            assert 0.001 < centres[:, 0].std() < 0.01, (mode.name, i, centres[:, 0].std())


def test_a_weak_surface_ghost_behind_each_top(station):
    """Multipath via the water surface: a faint copy of a top at (r_direct + r_mirror) / 2.

    One cylinder at a time (each at a default spot), so no other top's echo or ghost shares the window."""
    scenario, sonar_to_world = station
    world_to_sonar = sonar_to_world.inverse()
    cfg = SonarRenderConfig(range_m=3.0, speckle=False, noise=False)
    checked = 0
    for top in scenario.world.cylinder_array()[1]:
        world = make_pool_world(0, cylinder_xy=(tuple(top[:2]),))
        renderer = SonarRenderer(world, seed=0)
        g = renderer.geometry(cfg)
        echoes = renderer._disk_echoes(g, cfg, world_to_sonar, sonar_to_world.translation)
        mirror = np.array([top[0], top[1], 2.0 * world.water_surface_z_m - top[2]])
        rng, az, el = sonar_to_polar(world_to_sonar.apply(top[None, :]))
        r_mirror = float(np.linalg.norm(world_to_sonar.apply(mirror)))
        r_ghost = 0.5 * (rng[0] + r_mirror)
        if abs(np.degrees(el[0])) > 8.0 or r_ghost > 2.9:
            continue
        direct, _, _ = _blob_moments(echoes, g.bearings_deg, g.bin_m, rng[0], np.degrees(az[0]), half_m=0.05)
        ghost, r_g, _ = _blob_moments(echoes, g.bearings_deg, g.bin_m, r_ghost, np.degrees(az[0]), half_m=0.05,
                                      half_deg=30.0)
        assert abs(r_g - r_ghost) < 0.005, (top, r_g, r_ghost)
        assert 1e-3 < ghost / direct < 0.1, (top, ghost / direct)  # -30..-10 dB: weak
        checked += 1
    assert checked >= 3
