"""Circular coded targets of the pool plate: the code design, encoder, decoder and drawing.

Design (what a detector must know)
----------------------------------
A target is printed on the plate as concentric parts around its centre
(radii in metres come from :class:`oaworkstation.sim.world.CodedTarget`):

* a black disk of radius ``disk_radius_m`` (default 22 mm) on the random plate pattern;
* a white centre dot of radius ``dot_radius_m`` (7 mm): the measured point is the
  dot's centre (its intensity centroid in an image);
* a black gap up to ``ring_inner_radius_m`` (12 mm);
* a code ring from ``ring_inner_radius_m`` to ``ring_outer_radius_m`` (19 mm) cut into
  ``N_SECTORS`` = 14 equal angular sectors, each white (bit 1) or black (bit 0);
* black again from the ring's outer edge to the disk's edge (a 3 mm black border).

Sector j covers the angles [j, j + 1) * 360/14 degrees, measured on the printed
face counterclockwise as seen from the front (for the plate: from +x towards +y of
the world, seen from above). In an image of the printed face this is
counterclockwise as displayed, i.e. increasing ``atan2(-(v - v0), u - u0)``
(image v grows downwards). Sector 0 starts at the target frame's +x axis, but a
detector need not know the start: the code is rotation invariant.

Code: read the 14 bits in the sector order above starting at any sector. The
valid codes are the binary necklaces of length 14 that

* have 6 or 8 white sectors (even weight, about half the ring white, so that any
  single misread sector turns a valid code into an invalid one: every two valid
  codes differ in at least 2 sectors at every relative rotation), and
* are aperiodic (all 14 rotations differ, so the starting sector is unambiguous).

Each code is represented by its canonical rotation: the lexicographically smallest
of its 14 rotations as a string of '0'/'1'. The canonical strings are sorted
ascending; target id k (1-based, 1..360) is the k-th string. To decode bits read
from an image: rotate to the lexicographically smallest rotation and look it up
(:func:`decode_target_code`). There are more valid codes than 360; ids beyond the
plate's targets decode to None.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

N_SECTORS = 14
N_TARGET_IDS = 360
CODE_WEIGHTS = (6, 8)


def _rotations(bits: tuple[int, ...]) -> list[tuple[int, ...]]:
    return [bits[k:] + bits[:k] for k in range(len(bits))]


def canonical_rotation(bits) -> tuple[int, ...]:
    """The lexicographically smallest rotation of a bit sequence."""
    b = tuple(int(v) for v in bits)
    return min(_rotations(b))


@lru_cache(maxsize=1)
def _code_table() -> tuple[tuple[tuple[int, ...], ...], dict[tuple[int, ...], int]]:
    # every 14-bit value at once, sector 0 as the most significant bit: a rotation of the bit
    # string is a rotation of the integer, and the lexicographically smallest string is the
    # smallest integer
    mask = (1 << N_SECTORS) - 1
    values = np.arange(1 << N_SECTORS, dtype=np.int64)
    weight = np.zeros_like(values)
    for j in range(N_SECTORS):
        weight += (values >> j) & 1
    rotations = np.stack([((values << k) & mask) | (values >> (N_SECTORS - k)) for k in range(N_SECTORS)])
    periodic = (rotations[1:] == values).any(axis=0)  # the start sector would be ambiguous
    keep = np.isin(weight, CODE_WEIGHTS) & ~periodic
    canonical = np.unique(rotations[:, keep].min(axis=0))  # sorted ascending
    if len(canonical) < N_TARGET_IDS:
        raise RuntimeError("the code design yields fewer codes than targets")
    ordered = tuple(tuple(int(v >> (N_SECTORS - 1 - j)) & 1 for j in range(N_SECTORS))
                    for v in canonical[:N_TARGET_IDS])
    return ordered, {c: i + 1 for i, c in enumerate(ordered)}


def encode_target_id(target_id: int) -> np.ndarray:
    """The 14 sector bits (uint8, sector 0 first) printed for target ``target_id`` (1..360)."""
    if isinstance(target_id, bool) or not isinstance(target_id, (int, np.integer)):
        raise TypeError(f"target id must be an integer, got {target_id!r}")
    if not 1 <= int(target_id) <= N_TARGET_IDS:
        raise ValueError(f"target id must be in 1..{N_TARGET_IDS}, got {target_id}")
    codes, _ = _code_table()
    return np.array(codes[int(target_id) - 1], dtype=np.uint8)


def decode_target_code(bits) -> int | None:
    """Target id from 14 bits read around the ring from any start sector; None if invalid.

    The bits must be in the design's reading order (counterclockwise on the printed
    face). A sequence that is not a valid code (e.g. one misread sector) gives None.
    """
    b = np.asarray(bits).reshape(-1)
    if b.size != N_SECTORS:
        raise ValueError(f"a target code has {N_SECTORS} sectors, got {b.size} bits")
    if not np.all((b == 0) | (b == 1)):
        raise ValueError("target code bits must be 0 or 1")
    _, lookup = _code_table()
    return lookup.get(canonical_rotation(b.astype(int)))


def target_pattern(dx: np.ndarray, dy: np.ndarray, texel_m: float, bits: np.ndarray,
                   dot_radius_m: float, ring_inner_radius_m: float, ring_outer_radius_m: float,
                   disk_radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Anti-aliased (coverage of the black disk, whiteness inside it) at offsets from the centre.

    ``dx``, ``dy`` are texel-centre offsets (metres) from the target centre in the
    target's own frame (x, y of the printed face), of any shape; ``bits`` has
    the 14 sector values. Coverage ramps over one texel at every edge (radial
    and between sectors) so that the printed dot's centroid is exact to a small
    fraction of a texel, which the renderer's sub-pixel tests rely on.
    """
    d = np.hypot(dx, dy) / texel_m  # texels
    r_dot, r_in, r_out, r_disk = (r / texel_m for r in (dot_radius_m, ring_inner_radius_m,
                                                         ring_outer_radius_m, disk_radius_m))
    disk = np.clip(r_disk - d + 0.5, 0.0, 1.0)
    dot = np.clip(r_dot - d + 0.5, 0.0, 1.0)
    annulus = np.clip(r_out - d + 0.5, 0.0, 1.0) - np.clip(r_in - d + 0.5, 0.0, 1.0)
    # sector bit with a one-texel ramp across sector boundaries (arc length)
    theta = np.mod(np.arctan2(dy, dx), 2 * np.pi)
    k = theta / (2 * np.pi / N_SECTORS)
    j = np.floor(k).astype(int) % N_SECTORS
    f = k - np.floor(k)
    arc = 2 * np.pi / N_SECTORS * d  # texels per sector at this radius
    near_lo = f < 0.5
    neighbour = np.where(near_lo, (j - 1) % N_SECTORS, (j + 1) % N_SECTORS)
    dist = np.where(near_lo, f, 1.0 - f) * arc
    w = np.clip(0.5 + dist, 0.0, 1.0)
    bits = np.asarray(bits, dtype=float)
    if bits.ndim == 1:
        bits = bits.reshape(N_SECTORS)
        here, there = bits[j], bits[neighbour]
    else:
        target = np.arange(bits.shape[0]).reshape((-1,) + (1,) * (j.ndim - 1))
        here, there = bits[target, j], bits[target, neighbour]
    code = w * here + (1.0 - w) * there
    white = np.clip(dot + annulus * code, 0.0, 1.0)
    return disk, white


def draw_targets(texture: np.ndarray, px_per_m: float, centers_m: np.ndarray, ids,
                 dot_radius_m: float, ring_inner_radius_m: float, ring_outer_radius_m: float,
                 disk_radius_m: float, black: tuple[int, int, int] = (22, 22, 22),
                 white: tuple[int, int, int] = (236, 236, 236)) -> None:
    """Draw coded targets in place into a BGR uint8 texture whose row index runs along +y.

    Texel (col, row) has its centre at ((col + 0.5) / px_per_m, (row + 0.5) / px_per_m)
    metres, so the texture seen from the printed side (+z for the plate) has x to the
    right and y upward when the first row is at the bottom.
    """
    centers = np.asarray(centers_m, dtype=float).reshape(-1, 2)
    ids = np.asarray(ids).reshape(-1)
    if len(ids) != len(centers):
        raise ValueError("one id per target centre is needed")
    texel = 1.0 / px_per_m
    half = int(np.ceil(disk_radius_m * px_per_m)) + 2
    offs = np.arange(-half, half + 1)
    h, w = texture.shape[:2]
    black_a = np.asarray(black, dtype=np.float32)
    white_a = np.asarray(white, dtype=np.float32)
    # all targets at once: patch grids (N, P, P)
    c_col = np.floor(centers[:, 0] * px_per_m - 0.5).astype(int)
    c_row = np.floor(centers[:, 1] * px_per_m - 0.5).astype(int)
    cols = c_col[:, None] + offs[None, :]
    rows = c_row[:, None] + offs[None, :]
    dx = (cols + 0.5) * texel - centers[:, 0:1]  # (N, P)
    dy = (rows + 0.5) * texel - centers[:, 1:2]
    inside = (rows[:, 0] >= 0) & (cols[:, 0] >= 0) & (rows[:, -1] < h) & (cols[:, -1] < w)
    if not inside.all():
        raise ValueError(f"target {ids[np.flatnonzero(~inside)[0]]} does not fit on the texture")
    bits = np.stack([encode_target_id(int(i)) for i in ids]).astype(float) if len(ids) else np.zeros((0, N_SECTORS))
    for start in range(0, len(ids), 64):  # batches: bounded temporaries at the larger texel densities
        sl = slice(start, start + 64)
        disk, wht = target_pattern(dx[sl, None, :], dy[sl, :, None], texel, bits[sl], dot_radius_m,
                                   ring_inner_radius_m, ring_outer_radius_m, disk_radius_m)
        for k, n in enumerate(range(sl.start, min(sl.stop, len(ids)))):
            r0, r1 = rows[n, 0], rows[n, -1] + 1
            c0, c1 = cols[n, 0], cols[n, -1] + 1
            patch = texture[r0:r1, c0:c1].astype(np.float32)
            ink = black_a + (white_a - black_a) * wht[k, ..., None]
            patch = patch * (1.0 - disk[k, ..., None]) + ink * disk[k, ..., None]
            texture[r0:r1, c0:c1] = np.clip(patch + 0.5, 0, 255).astype(np.uint8)
