"""Cylinder echo candidates and sonar mark refinement on rendered M750d pings.

The renderer's echoes err like a real sensor's (glint on the tops, speckle: about 4 mm in range
and 0.19 deg in azimuth per mark, tests/sim/test_sonar_mark_errors.py), so the bounds here are
about 4 sigma of that, and a glinting echo may be missed now and then (7 % of them at 750 kHz)."""

import numpy as np
import pytest

from oaworkstation.geometry.sonar import sonar_to_polar
from oaworkstation.sim.scenario import PoolScenario
from oaworkstation.sim.sonar_render import SonarRenderConfig, SonarRenderer
from oaworkstation.sonar.detect import detect_cylinder_echoes
from oaworkstation.sonar.refine import azimuth_to_beam, beam_to_azimuth_deg, refine_echo, sonar_mark_from_fan_pixel


@pytest.fixture(scope="module")
def pings():
    sc = PoolScenario.from_preset("pool-calibration", seed=1, duration_s=60)
    renderer = SonarRenderer(sc.world, seed=1)
    out = []
    for _, a, b in sc.trajectory.station_intervals()[:3]:
        s2w = sc.sonar_to_world((a + b) / 2)
        img = renderer.render(s2w, SonarRenderConfig())
        _, tops = sc.world.cylinder_array()
        rng, az, _ = sonar_to_polar(s2w.inverse().apply(tops))
        out.append((img, rng, np.degrees(az)))
    return out


def test_the_echoes_are_found_where_the_cylinders_are(pings):
    errs_r, errs_a, found = [], [], 0
    for img, rng, az in pings:
        cands = detect_cylinder_echoes(img.samples(8), img.bearings_deg, img.range_resolution_m)
        assert 4 <= len(cands) <= 7
        for r, a in zip(rng, az):
            d = [np.hypot(c.range_m - r, np.radians(c.azimuth_deg - a) * r) for c in cands]
            j = int(np.argmin(d))
            if d[j] >= 0.03:
                continue
            found += 1
            errs_r.append(cands[j].range_m - r)
            errs_a.append(cands[j].azimuth_deg - a)
        assert all(0 < c.score <= 1 and c.sigma_range_m > 0 for c in cands)
    assert found >= 13  # of 15
    assert abs(np.mean(errs_r)) < 0.003 and np.std(errs_r) < 0.007
    assert abs(np.mean(errs_a)) < 0.12 and np.std(errs_a) < 0.35


def test_refinement_moves_a_rough_click_onto_the_echo(pings):
    img, rng, az = pings[0]
    for r, a in zip(rng, az):
        ref = refine_echo(img.intensity, img.bearings_deg, img.range_resolution_m, r + 0.02, a - 1.0)
        assert abs(ref.range_m - r) < 0.016 and abs(ref.azimuth_deg - a) < 0.8
        peak = refine_echo(img.intensity, img.bearings_deg, img.range_resolution_m, r - 0.015, a + 0.8,
                           method="peak")
        # the brightest pixel may be a rim highlight: within the 9 cm top (1.7 deg at 1.5 m) of its centre
        assert abs(peak.range_m - r) < 0.05 and abs(peak.azimuth_deg - a) < 2.0
    with pytest.raises(ValueError, match="outside"):
        refine_echo(img.intensity, img.bearings_deg, img.range_resolution_m, 1.0, 80.0)
    with pytest.raises(ValueError, match="no echo"):  # the dark water column near the sonar
        refine_echo(img.intensity, img.bearings_deg, img.range_resolution_m, 0.3, 0.0)
    b = img.bearings_deg
    assert np.allclose(beam_to_azimuth_deg(azimuth_to_beam(b[10:20] + 0.01, b), b), b[10:20] + 0.01)


def test_fan_pixel_click_becomes_a_refined_sonar_mark(pings):
    from oaworkstation.measures.marks import MarksError
    from oaworkstation.sonar.fan import FanMapper

    img, rng, az = pings[1]
    mapper = FanMapper(img.bearings_deg, img.n_ranges, img.range_resolution_m, size=(800, 500))
    u, v = mapper.polar_to_pixel(rng[2] + 0.01, az[2] + 0.5)
    mark = sonar_mark_from_fan_pixel(mapper, float(u), float(v), img.samples(8), target=3, frame=7)
    assert mark.fan_pixel == (float(u), float(v)) and mark.source == "clicked" and mark.confirmed
    assert mark.position[0] == pytest.approx(rng[2] + 0.01, abs=1e-9)
    assert mark.position[1] == pytest.approx(az[2] + 0.5, abs=1e-9)
    assert abs(mark.range_m - rng[2]) < 0.016 and abs(mark.azimuth_deg - az[2]) < 0.8
    with pytest.raises(MarksError, match="outside"):
        sonar_mark_from_fan_pixel(mapper, 0.0, 0.0, img.samples(8), target=3, frame=7)
