"""The coded-target plate as a calibration object: find and decode its circular coded targets.

The pool's bottom plate carries 360 circular coded targets whose coordinates
are known (the paper's plate was measured photogrammetrically out of water).
Each target is a white dot in a black disk, ringed by 14 black/white sectors
that encode its id (design and decoder: sim/coded_targets.py). Seen in an
image, a dot is a small bright solid ellipse with a dark surround; the code
ring is read along the same ellipse scaled to the ring's mid radius (an affine
view of the printed circle), at the sampling phase that makes the sectors
purest, in the design's reading order (counterclockwise as displayed). Only
codes that decode to a valid id are kept, so a misread target drops out
instead of bringing a wrong point into the calibration.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from oaworkstation.vision.cylinders import Ellipse, refine_ellipse

DOT_RADIUS_M = 0.007
RING_MID_RADIUS_M = (0.012 + 0.019) / 2
N_SECTORS = 14


@dataclass(frozen=True)
class CodedTargetDetection:
    id: int
    center: tuple[float, float]  # the dot's centre (px)
    ellipse: Ellipse


def read_plate(path: str | Path) -> dict[int, np.ndarray]:
    """Target id -> plate coordinates (3,) from a world.json (coded_targets) or a CSV id,x_m,y_m[,z_m]."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ValueError(f"{p}: cannot read: {exc.strerror}") from None
    out: dict[int, np.ndarray] = {}
    if text.lstrip().startswith("{"):
        try:
            data = json.loads(text)
            for i, t in enumerate(data["coded_targets"]):
                out[int(t["id"])] = np.asarray(t["xyz"], dtype=float).reshape(3)
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"{p}: not a plate description (coded_targets with id and xyz): {exc!r}") from None
        return out
    rows = list(csv.reader(text.splitlines()))
    if not rows:
        raise ValueError(f"{p}: empty")
    header = [h.strip() for h in rows[0]]
    for col in ("id", "x_m", "y_m"):
        if col not in header:
            raise ValueError(f"{p}: missing column {col} (header: {', '.join(header)})")
    ci = {h: i for i, h in enumerate(header)}
    for n, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        try:
            z = float(row[ci["z_m"]]) if "z_m" in ci else 0.0
            out[int(row[ci["id"]])] = np.array([float(row[ci["x_m"]]), float(row[ci["y_m"]]), z])
        except (ValueError, IndexError):
            raise ValueError(f"{p} line {n}: id, x_m, y_m must be numbers") from None
    return out


def _read_code(gray: np.ndarray, ell: Ellipse, white: float, black: float, samples: int = 8) -> int | None:
    import cv2

    from oaworkstation.sim.coded_targets import decode_target_code

    k = RING_MID_RADIUS_M / DOT_RADIUS_M
    a, b = ell.major_px / 2 * k, ell.minor_px / 2 * k
    th = np.radians(ell.angle_deg)
    n = N_SECTORS * samples
    # reading order: counterclockwise as displayed (v grows downwards)
    phi = -np.arange(n) * 2 * np.pi / n
    # a point of the printed circle at angle phi maps to the ellipse point whose image angle is phi;
    # parametrise the ellipse and order the samples by their displayed angle
    t = np.linspace(0, 2 * np.pi, 4 * n, endpoint=False)
    ex = a * np.cos(t)
    ey = b * np.sin(t)
    u = ell.center[0] + ex * np.cos(th) - ey * np.sin(th)
    v = ell.center[1] + ex * np.sin(th) + ey * np.cos(th)
    disp = np.arctan2(-(v - ell.center[1]), u - ell.center[0])
    order = np.argsort(np.mod(disp, 2 * np.pi))
    pick = order[np.linspace(0, len(order), n, endpoint=False).astype(int)]
    vals = cv2.remap(gray.astype(np.float32), u[pick].astype(np.float32).reshape(1, -1),
                     v[pick].astype(np.float32).reshape(1, -1), cv2.INTER_LINEAR).reshape(-1)
    del phi
    level = 0.5 * (white + black)
    bright = (vals > level).astype(float)
    best = None
    for off in range(samples):
        s = np.roll(bright, -off).reshape(N_SECTORS, samples)
        core = s[:, 1:-1].mean(axis=1)  # leave the sector edges out
        purity = float(np.mean(np.abs(core - 0.5)))
        if best is None or purity > best[0]:
            best = (purity, (core > 0.5).astype(int))
    if best is None or best[0] < 0.42:
        return None
    w = int(best[1].sum())
    if w not in (6, 8):
        return None
    return decode_target_code(best[1])


def detect_coded_targets(image: np.ndarray, *, min_dot_px: float = 7.0, max_dot_px: float = 40.0,
                         plate: dict[int, np.ndarray] | None = None,
                         max_homography_error_px: float = 4.0) -> list[CodedTargetDetection]:
    """Decoded coded targets in one image (ids unique: an id seen twice is dropped).

    Dots under ``min_dot_px`` across are not read (their sectors are under 3 px).
    With ``plate`` (id -> plate coordinates, a flat plate), the detections must fit
    one homography from the plate to the image (RANSAC): a misread code lands
    far from where its id belongs and is dropped.
    """
    import cv2

    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    g32 = gray.astype(np.float32)
    h, w = gray.shape
    mser = cv2.MSER.create(5, max(4, int(np.pi / 4 * min_dot_px ** 2 * 0.3)), int(np.pi / 4 * max_dot_px ** 2), 0.3, 0.2)
    regions, rects = mser.detectRegions(gray)  # regions: (n, 2) int32 arrays of (x, y) at run time
    found: dict[int, list[CodedTargetDetection]] = {}
    seen: list[tuple[float, float, float]] = []
    k_ring = RING_MID_RADIUS_M / DOT_RADIUS_M
    if len(regions) == 0:
        return []
    boxes = np.asarray(rects, dtype=np.int64).reshape(-1, 4)
    ext = boxes[:, 2:].max(axis=1)
    cand = np.flatnonzero((ext >= min_dot_px) & (ext <= max_dot_px))
    for k in cand:
        reg = np.asarray(regions[int(k)])
        xy = reg.astype(np.float64)
        c = xy.mean(axis=0)
        if any(np.hypot(c[0] - sx, c[1] - sy) < sr for sx, sy, sr in seen):
            continue
        d = xy - c
        ev, evec = np.linalg.eigh(d.T @ d / len(xy) + np.eye(2) / 12.0)
        major, minor = 4 * np.sqrt(ev[1]), 4 * np.sqrt(ev[0])
        if minor / major < 0.2 or not 0.75 < len(xy) / (np.pi * major * minor / 4) < 1.3:
            continue
        reach = 1.15 * k_ring * major / 2
        if c[0] - reach < 1 or c[1] - reach < 1 or c[0] + reach > w - 2 or c[1] + reach > h - 2:
            continue
        ang = float(np.degrees(np.arctan2(evec[1, 1], evec[0, 1])))
        white = float(np.median(g32[reg[:, 1], reg[:, 0]]))
        # the black gap between the dot and the ring (1.3 to 1.6 dot radii)
        t = np.linspace(0, 2 * np.pi, 24, endpoint=False)
        gap = []
        for s in (1.35, 1.55):
            gu = c[0] + s * (major / 2 * np.cos(t) * np.cos(np.radians(ang)) - minor / 2 * np.sin(t) * np.sin(np.radians(ang)))
            gv = c[1] + s * (major / 2 * np.cos(t) * np.sin(np.radians(ang)) + minor / 2 * np.sin(t) * np.cos(np.radians(ang)))
            gap.append(cv2.remap(g32, gu.astype(np.float32).reshape(1, -1), gv.astype(np.float32).reshape(1, -1),
                                 cv2.INTER_LINEAR).reshape(-1))
        black = float(np.median(np.concatenate(gap)))
        if white - black < 40:
            continue
        rough = Ellipse((float(c[0]), float(c[1])), float(major), float(minor), ang)
        tid = _read_code(g32, rough, white, black)
        seen.append((float(c[0]), float(c[1]), 0.6 * major))
        if tid is None:
            continue
        ell = refine_ellipse(gray, rough.center, major, initial=(major, minor, ang), n_rays=36)
        if ell is None or abs(ell.major_px / major - 1) > 0.4:
            ell = rough
        found.setdefault(tid, []).append(CodedTargetDetection(tid, ell.center, ell))
    out = [v[0] for k, v in sorted(found.items()) if len(v) == 1]
    if plate is not None:
        out = [d for d in out if d.id in plate]
        if len(out) >= 6:
            src = np.array([plate[d.id][:2] for d in out], dtype=np.float64)
            dst = np.array([d.center for d in out], dtype=np.float64)
            _, inl = cv2.findHomography(src, dst, cv2.RANSAC, max_homography_error_px)
            if inl is not None:
                out = [d for d, ok in zip(out, inl.reshape(-1)) if ok]
        else:
            out = []
    return out
