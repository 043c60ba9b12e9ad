"""The coded-target design: unique, rotation-invariant, single-error detecting, drawn as documented."""

from __future__ import annotations

import numpy as np
import pytest

from oaworkstation.geometry.transforms import Transform
from oaworkstation.sim.coded_targets import N_SECTORS, N_TARGET_IDS, decode_target_code, draw_targets, encode_target_id
from oaworkstation.sim.rig import Rig
from oaworkstation.sim.stereo_render import StereoRenderer
from oaworkstation.sim.world import make_pool_world


def test_every_id_round_trips_from_every_start_sector():
    seen = set()
    for target_id in range(1, N_TARGET_IDS + 1):
        bits = encode_target_id(target_id)
        assert bits.shape == (N_SECTORS,) and sum(bits) in (6, 8)
        for k in range(N_SECTORS):
            assert decode_target_code(np.roll(bits, k)) == target_id
        rotations = {tuple(np.roll(bits, k)) for k in range(N_SECTORS)}
        assert len(rotations) == N_SECTORS  # aperiodic: no ambiguous start
        assert not rotations & seen  # no other id shares any rotation
        seen |= rotations


def test_a_single_misread_sector_is_detected():
    rng = np.random.default_rng(1)
    for target_id in rng.integers(1, N_TARGET_IDS + 1, 40):
        bits = encode_target_id(int(target_id))
        for j in range(N_SECTORS):
            bad = bits.copy()
            bad[j] ^= 1
            assert decode_target_code(bad) is None


@pytest.mark.parametrize("bad", [0, 361, -3])
def test_out_of_range_ids_are_refused(bad):
    with pytest.raises(ValueError, match="1..360"):
        encode_target_id(bad)


def test_bad_codes_are_refused():
    with pytest.raises(TypeError):
        encode_target_id(True)
    with pytest.raises(ValueError, match="14 sectors"):
        decode_target_code([1, 0, 1])
    with pytest.raises(ValueError, match="0 or 1"):
        decode_target_code([2] * N_SECTORS)


def _read_ring(sample, n_sectors=N_SECTORS):
    """Bits at the sector centres, counterclockwise from +x, via ``sample(angle)``."""
    angles = (np.arange(n_sectors) + 0.5) * 2 * np.pi / n_sectors
    return np.array([1 if sample(a) > 128 else 0 for a in angles])


def test_drawn_target_decodes_and_its_dot_is_centred():
    px_per_m = 1000.0
    tex = np.full((80, 80, 3), 150, np.uint8)
    centre = np.array([0.0403, 0.0391])  # off the texel grid on purpose
    t = make_pool_world().coded_targets[0]
    draw_targets(tex, px_per_m, centre[None], [237], t.dot_radius_m, t.ring_inner_radius_m,
                 t.ring_outer_radius_m, t.disk_radius_m)
    grey = tex[..., 1].astype(float)
    r_mid = (t.ring_inner_radius_m + t.ring_outer_radius_m) / 2

    def sample(a):
        x, y = centre + r_mid * np.array([np.cos(a), np.sin(a)])
        return grey[int(y * px_per_m), int(x * px_per_m)]  # row = y, col = x

    assert decode_target_code(_read_ring(sample)) == 237
    # intensity centroid of the white dot (inside the black gap) is the centre
    rows, cols = np.mgrid[0:80, 0:80]
    xc, yc = (cols + 0.5) / px_per_m, (rows + 0.5) / px_per_m
    inside = np.hypot(xc - centre[0], yc - centre[1]) < (t.dot_radius_m + t.ring_inner_radius_m) / 2
    wgt = np.clip(grey - 22, 0, None) * inside
    est = np.array([(wgt * xc).sum(), (wgt * yc).sum()]) / wgt.sum()
    assert np.linalg.norm(est - centre) * px_per_m < 0.02  # texels


def test_rendered_target_reads_counterclockwise_as_displayed():
    """A camera looking straight down: image angle atan2(-(v - v0), u - u0) is the ring's angle."""
    world = make_pool_world(seed=2)
    rig = Rig()
    r = StereoRenderer(world, rig, "HD", noise=False, backscatter=False)
    target = world.coded_targets[100]
    # camera x = world x, camera y = world -y, camera z = world -z (looking down), 0.35 m above
    rot = np.diag([1.0, -1.0, -1.0])
    c2w = Transform(rot, target.center_world + np.array([0.0, 0.0, 0.35]))
    left, _ = r.render(c2w)
    grey = left.astype(float).mean(axis=2)
    u0, v0 = r.project(target.center_world, c2w)[0]
    # pixel radius of the ring's middle from the projection of a point on it
    r_mid = (target.ring_inner_radius_m + target.ring_outer_radius_m) / 2
    p = r.project(target.center_world + np.array([r_mid, 0.0, 0.0]), c2w)[0]
    rad = np.hypot(*(p - (u0, v0)))

    def sample(a):
        u, v = u0 + rad * np.cos(a), v0 - rad * np.sin(a)
        return grey[int(round(v)), int(round(u))]

    k = int(rad * 1.3)
    window = grey[int(v0) - k:int(v0) + k + 1, int(u0) - k:int(u0) + k + 1]
    thr = (np.percentile(window, 5) + np.percentile(window, 95)) / 2
    bits = _read_ring(lambda a: 255 if sample(a) > thr else 0)
    assert decode_target_code(bits) == target.id
