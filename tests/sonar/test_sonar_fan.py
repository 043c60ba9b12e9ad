"""Fan image: exact pixel <-> polar maps, bearing-table use, cached maps, overlays, colour maps."""

from __future__ import annotations

import numpy as np
import pytest

from oaworkstation.geometry.sonar import oculus_like_bearings
from oaworkstation.sonar.colormaps import COLORMAPS, apply_colormap, colormap
from oaworkstation.sonar.fan import FanMapper


@pytest.fixture(scope="module")
def fan():
    return FanMapper(oculus_like_bearings(512, 130.0), 500, 0.004, (800, 600))


def test_pixel_polar_round_trip(fan):
    rng = np.random.default_rng(0)
    r = rng.uniform(0.01, 2.0, 1000)
    a = rng.uniform(-65, 65, 1000)
    u, v = fan.polar_to_pixel(r, a)
    r2, a2 = fan.pixel_to_polar(u, v)
    assert np.allclose(r2, r, atol=1e-12) and np.allclose(a2, a, atol=1e-9)
    uu, vv = rng.uniform(0, 799, 500), rng.uniform(0, 599, 500)
    assert np.allclose(fan.polar_to_pixel(*fan.pixel_to_polar(uu, vv)), (uu, vv), atol=1e-9)
    # geometry: boresight is straight up from the origin, positive azimuth to the right
    u0, v0 = fan.polar_to_pixel(0.0, 0.0)
    u1, v1 = fan.polar_to_pixel(1.0, 0.0)
    assert u1 == pytest.approx(u0) and v1 < v0
    assert fan.polar_to_pixel(1.0, 30.0)[0] > u0
    # the whole fan fits the image
    lo, hi = fan.azimuth_limits_deg
    uu, vv = fan.polar_to_pixel(2.0, np.linspace(lo, hi, 50))
    assert uu.min() >= 0 and uu.max() <= 799 and vv.min() >= 0 and fan.v0 <= 599


def test_uses_the_bearing_table_not_even_spacing():
    # a single bright beam must appear at its table bearing, even with strongly uneven spacing
    bearings = np.degrees(np.arcsin(np.linspace(-np.sin(np.radians(65)), np.sin(np.radians(65)), 256)))
    fan = FanMapper(bearings, 400, 0.005, (1000, 1000))
    img = np.zeros((400, 256), np.uint8)
    k = 230  # near the edge, where asin spacing differs most from even spacing
    img[:, k] = 255
    out = fan.render(img, None)
    r = 1.5
    u, v = fan.polar_to_pixel(r, bearings[k])
    assert out[int(round(v)), int(round(u))] > 200
    even = np.linspace(-65, 65, 256)[k]
    u2, v2 = fan.polar_to_pixel(r, even)
    assert abs(even - bearings[k]) > 2.0 and out[int(round(v2)), int(round(u2))] == 0


def test_range_bin_centres_and_outside(fan):
    img = np.zeros((500, 512), np.uint8)
    img[250, :] = 255  # bin 250: centre at 250.5 * 4 mm = 1.002 m
    out = fan.render(img, None)
    u, v = fan.polar_to_pixel(1.002, 0.0)
    assert out[int(round(v)), int(round(u))] > 200
    u, v = fan.polar_to_pixel(1.030, 0.0)
    assert out[int(round(v)), int(round(u))] == 0
    assert out[0, 0] == 0 and not fan.mask[0, 0]
    rb, cb = fan.pixel_to_bin(*fan.polar_to_pixel(1.002, fan.bearings_deg[100]))
    assert rb == pytest.approx(250.0) and cb == pytest.approx(100.0)
    assert np.isnan(fan.pixel_to_bin(0.0, 0.0)[0])


def test_maps_cached_until_geometry_changes():
    b = oculus_like_bearings(256, 130.0)
    f = FanMapper(b, 300, 0.004, (200, 200))
    assert f.rebuilds == 1
    assert not f.set_geometry(b.copy(), 300, 0.004)
    assert f.rebuilds == 1
    assert f.set_geometry(b, 301, 0.004) and f.rebuilds == 2
    assert f.set_geometry(b, 301, 0.004, size=(300, 200)) and f.rebuilds == 3
    with pytest.raises(ValueError, match="shape"):
        f.render(np.zeros((300, 256), np.uint8))


def test_sample_depths_render():
    b = oculus_like_bearings(64, 70.0)
    f = FanMapper(b, 50, 0.01, (100, 100))
    for dtype, full in ((np.uint8, 255), (np.uint16, 65535), (np.uint32, 2**32 - 1)):
        img = np.full((50, 64), full, dtype)
        out = f.render(img, "gray")
        assert out.shape == (100, 100, 3) and out[f.mask].min() == 255


def test_overlays(fan):
    rings = fan.range_rings()
    assert [p.value for p in rings] == [0.5, 1.0, 1.5, 2.0] and rings[1].label == "1 m"
    for p in rings:
        r, _ = fan.pixel_to_polar(p.points[:, 0], p.points[:, 1])
        assert np.allclose(r, p.value)
    lines = fan.bearing_lines(30.0)
    assert [p.value for p in lines] == [-60.0, -30.0, 0.0, 30.0, 60.0]
    _, a = fan.pixel_to_polar(lines[0].points[1, 0], lines[0].points[1, 1])
    assert a == pytest.approx(-60.0)
    assert fan.outline().points.shape[1] == 2


def test_colormaps():
    g = np.arange(256, dtype=np.uint8).reshape(16, 16)
    for name in COLORMAPS:
        lut = colormap(name)
        assert lut.shape == (256, 3) and lut.dtype == np.uint8
        rgb = apply_colormap(g, name)
        assert np.array_equal(rgb.reshape(256, 3), lut)
    assert np.array_equal(colormap("gray")[:, 0], np.arange(256))
    assert tuple(colormap("oculus")[0]) == (0, 0, 0)
    with pytest.raises(ValueError, match="unknown colour map"):
        colormap("nope")


def test_background_and_vmax():
    b = oculus_like_bearings(64, 130.0)
    f = FanMapper(b, 50, 0.01, (120, 90), background=10)
    img = np.full((50, 64), 1000, np.uint16)
    gray = f.render(img, None, vmax=1000)
    assert gray[0, 0] == 10 and gray[f.mask].min() == 255
    rgb = f.render(img, "oculus", vmax=2000)
    assert tuple(rgb[0, 0]) == tuple(colormap("oculus")[10])
    assert np.all(rgb[f.mask] == colormap("oculus")[128])
