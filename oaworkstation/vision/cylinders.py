"""The opto-acoustic targets in the stereo images: bright cylinder tops seen as ellipses.

A 90 mm aluminium cylinder's top face is the brightest compact thing on the
plate; seen obliquely it is an ellipse. Candidates are maximally stable bright
regions, kept when solid (a coded target's white ring is not), elliptical and
uniform inside (the plate's bright blotches are textured); each is then
refined to sub-pixel by fitting an ellipse to the iso-contour halfway between
the top face and its surroundings in an upsampled patch. The centre of the
fitted ellipse is the measurement; the small perspective offset between it
and the projection of the disk's centre is modelled where the targets are
triangulated (vision/survey.py), not here.

Left/right candidates are paired on the rectified epipolar line and checked
by the target's physical size after triangulation.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from oaworkstation.geometry.camera import CameraIntrinsics
from oaworkstation.geometry.circles import circle_points
from oaworkstation.measures.subpixel import parabola_peak_offsets, peak_offset_2d

CYLINDER_DIAMETER_M = 0.090
MATCH_MASK_SCALE = 1.25  # the correlation window of a top: its ellipse grown to take the rim in


@dataclass(frozen=True)
class Ellipse:
    """A fitted ellipse in pixels: centre, full axes (major >= minor), angle (deg)."""

    center: tuple[float, float]
    major_px: float
    minor_px: float
    angle_deg: float
    contrast: float = 0.0  # top level minus surroundings (grey levels)
    fill: float = 1.0  # blob pixels / ellipse area
    sigma_px: float = 0.3  # centre uncertainty

    @property
    def axis_ratio(self) -> float:
        return self.minor_px / max(self.major_px, 1e-9)


def _gray(image: np.ndarray) -> np.ndarray:
    import cv2

    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def _fit_ellipse_points(pts: np.ndarray) -> tuple[np.ndarray, float, float, float] | None:
    import cv2

    if len(pts) < 6:
        return None
    (ex, ey), (a1, a2), ang = cv2.fitEllipse(pts.astype(np.float32))
    if not (a1 > 0 and a2 > 0):
        return None
    if a1 >= a2:
        return np.array([ex, ey]), a1, a2, ang
    return np.array([ex, ey]), a2, a1, ang + 90.0


def _ellipse_radius(theta: np.ndarray, major: float, minor: float, angle_deg: float) -> np.ndarray:
    """Distance from the centre to an ellipse (full axes) along image directions theta."""
    phi = theta - np.radians(angle_deg)
    a, b = major / 2, minor / 2
    return a * b / np.sqrt((b * np.cos(phi)) ** 2 + (a * np.sin(phi)) ** 2)


def refine_ellipse(image: np.ndarray, center: tuple[float, float], size_px: float,
                   initial: tuple[float, float, float] | None = None, n_rays: int = 72,
                   exclude_lower_deg: float = 0.0) -> Ellipse | None:
    """Sub-pixel ellipse of the bright blob around ``center`` (about ``size_px`` across).

    Edge points are, along ``n_rays`` rays from the centre (bilinear samples
    every 0.1 px), the steepest fall of grey level that crosses the level
    halfway between the blob's core and its surroundings, searched near the
    rough ellipse (the rim is a sharp step; the plate's blotches are soft). The
    ellipse is the largest consensus of the rim points (RANSAC), refitted to its
    inliers: rays whose edge runs off into a bright neighbour are left out. ``initial`` = (major, minor,
    angle_deg) of a rough ellipse shapes the rays; None when there is no blob.
    """
    import cv2

    gray = _gray(image).astype(np.float32)
    h, w = gray.shape
    major0, minor0, ang0 = initial if initial is not None else (size_px, size_px, 0.0)
    c = np.asarray(center, dtype=float)
    if not (0 <= c[0] < w and 0 <= c[1] < h):
        return None
    theta = np.linspace(0, 2 * np.pi, n_rays, endpoint=False)
    rad0 = _ellipse_radius(theta, major0, minor0, ang0)
    t = np.arange(0.0, 1.8 * float(rad0.max()) + 0.1, 0.1)  # pixels along each ray
    frac = t[None, :] / rad0[:, None]  # the same in units of each ray's rough radius
    dirs = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    pts = c[None, None, :] + t[None, :, None] * dirs[:, None, :]
    reach = c[None, :] + 1.8 * rad0[:, None] * dirs
    if reach[:, 0].min() < 0 or reach[:, 1].min() < 0 or reach[:, 0].max() > w - 1 or reach[:, 1].max() > h - 1:
        return None
    prof = cv2.remap(gray, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
    inner = prof[frac <= 0.5]
    ring = prof[(frac >= 1.25) & (frac <= 1.6)]
    top = float(np.median(inner))
    bg = float(np.median(ring))
    if top - bg < 10:
        return None
    level = bg + 0.5 * (top - bg)
    edge_r = np.full(n_rays, np.nan)
    grad = -np.gradient(prof, axis=1)
    lo_s, hi_s = (0.7, 1.3) if initial is not None else (0.2, 1.6)
    n_t = len(t)
    # the rim is the steepest fall in the search band that crosses the half level: of each
    # ray's six steepest samples in its band, the steepest that falls through the level
    in_band = (frac >= lo_s) & (frac <= hi_s)  # one run of samples per ray (frac grows along it)
    steepest = np.zeros((n_rays, 6), np.intp)
    listed = np.zeros((n_rays, 6), bool)
    for k in range(n_rays):  # only the sort per ray (the bilinear profile has ties: keep their order)
        band = np.flatnonzero(in_band[k])
        order = band[np.argsort(-grad[k, band])[:6]]
        steepest[k, :order.size], listed[k, :order.size] = order, True
    ray = np.arange(n_rays)
    rows = ray[:, None]
    falls = (listed & (grad[rows, steepest] > 0)
             & (prof[rows, np.maximum(steepest - 8, 0)] > level) & (prof[rows, np.minimum(steepest + 8, n_t - 1)] < level))
    found = falls.any(axis=1)
    i_rim = steepest[ray, np.argmax(falls, axis=1)]
    inner_i = (i_rim > 0) & (i_rim < n_t - 1)
    ip, im = np.minimum(i_rim + 1, n_t - 1), np.maximum(i_rim - 1, 0)
    off = np.where(inner_i, parabola_peak_offsets(grad[ray, im], grad[ray, i_rim], grad[ray, ip]), 0.0)
    edge_r[found] = (t[i_rim] + off * 0.1)[found]
    usable = np.isfinite(edge_r)
    if exclude_lower_deg > 0:
        # rays towards +v meet the cylinder's side wall below the top's rim: optional to leave out
        usable &= ~(np.sin(theta) > np.cos(np.radians(exclude_lower_deg)))
    if usable.sum() < 0.6 * n_rays:
        return None
    all_pts = c + np.where(usable, edge_r, 0.0)[:, None] * dirs

    def residuals(fit) -> np.ndarray:
        ec_, major_, minor_, ang_ = fit
        d_ = all_pts - ec_
        th_ = np.arctan2(d_[:, 1], d_[:, 0])
        r_ = np.hypot(d_[:, 0], d_[:, 1]) - _ellipse_radius(th_, major_, minor_, ang_)
        return np.where(usable, r_, np.inf)

    # RANSAC over the rim points: where the plate next to the top is as bright as the top, a
    # run of rays finds the edge too far out; those rays must not bend the ellipse
    idx_usable = np.flatnonzero(usable)
    rng = np.random.default_rng(len(idx_usable))
    tol = 0.5 + 0.02 * float(rad0.max())
    best_fit, best_n, best_med = None, 0, np.inf
    for _ in range(48):
        sample = np.sort(rng.choice(idx_usable, size=6, replace=False))
        if np.ptp(theta[sample]) < np.pi:  # spread around the rim, not on one side
            continue
        fit = _fit_ellipse_points(all_pts[sample])
        if fit is None:
            continue
        r = np.abs(residuals(fit))
        n_in = int((r < tol).sum())
        if n_in < best_n:
            continue  # the median only breaks ties: not needed for a smaller consensus
        med = float(np.median(r[r < tol])) if n_in else np.inf
        if n_in > best_n or med < best_med:
            best_fit, best_n, best_med = fit, n_in, med
    if best_fit is None or best_n < 0.5 * n_rays:
        return None
    ok = np.abs(residuals(best_fit)) < tol
    for _ in range(3):
        fit = _fit_ellipse_points(all_pts[ok])
        if fit is None:
            return None
        resid = residuals(fit)
        new_ok = np.abs(resid) < tol
        if new_ok.sum() < 0.5 * n_rays:
            return None
        if np.array_equal(new_ok, ok):
            break
        ok = new_ok
    assert fit is not None  # the refinement loop ran and returned on a failed fit
    ec, major, minor, ang = fit
    if major < 2 or minor < 1:
        return None
    rms = float(np.sqrt(np.mean(resid[ok] ** 2)))
    sigma = float(np.clip(rms * np.sqrt(2.0 / ok.sum()) * 2.0, 0.03, 2.0))
    fill = float(ok.sum()) / n_rays  # share of the rim that fits the ellipse
    return Ellipse((float(ec[0]), float(ec[1])), float(major), float(minor), float(ang % 180.0),
                   contrast=top - bg, fill=fill, sigma_px=sigma)


def detect_cylinder_tops(image: np.ndarray, *, min_major_px: float = 8.0, max_major_px: float = 110.0,
                         min_contrast: float = 25.0, min_axis_ratio: float = 0.15, max_interior_std: float = 9.0,
                         min_surround_ratio: float = 0.4, max_refine: int = 16,
                         max_candidates: int = 40) -> list[Ellipse]:
    """Bright, solid, uniform ellipses (cylinder tops) in one image, largest first.

    Candidates are maximally stable bright regions (MSER): the top face is a
    plateau with a sharp rim, stable over many thresholds. A region is kept when
    it is elliptical and solid (a coded target's white ring is not), its inside
    is uniform (the plate's bright blotches are textured), and it stands out from
    its surroundings; the ``max_refine`` largest survivors are refined to
    sub-pixel ellipses (the tops are the largest solid bright blobs in view).
    """
    import cv2

    gray = _gray(image)
    max_area = int(np.pi / 4 * max_major_px ** 2)
    min_area = max(12, int(np.pi / 4 * min_major_px ** 2 * min_axis_ratio))
    mser = cv2.MSER.create(5, min_area, max_area, 0.25, 0.2)
    regions, rects = mser.detectRegions(gray)  # regions: (n, 2) int32 arrays of (x, y) at run time
    h, w = gray.shape
    g32 = gray.astype(np.float32)
    if len(regions) == 0:
        return []
    # cheap tests on the bounding boxes first (thousands of regions per image)
    boxes = np.asarray(rects, dtype=np.int64).reshape(-1, 4)
    sizes = np.fromiter((len(r) for r in regions), dtype=np.int64, count=len(regions))
    ext = boxes[:, 2:].max(axis=1)
    keep = ((sizes >= min_area) & (boxes[:, 0] > 1) & (boxes[:, 1] > 1) & (boxes[:, 0] + boxes[:, 2] < w - 2)
            & (boxes[:, 1] + boxes[:, 3] < h - 2) & (ext <= max_major_px) & (ext >= 0.7 * min_major_px))
    scored = []
    kept_idx = np.flatnonzero(keep)
    if kept_idx.size:
        # every region's grey-level spread and pixel moments at once (per-region numpy calls
        # cost ~100 ms per image over the thousands of regions)
        n_px = sizes[kept_idx]
        xy = np.concatenate([np.asarray(regions[int(k)]) for k in kept_idx]).astype(np.float64)
        owner = np.repeat(np.arange(kept_idx.size), n_px)
        vals = g32[xy[:, 1].astype(np.intp), xy[:, 0].astype(np.intp)].astype(np.float64)

        def region_mean(v: np.ndarray) -> np.ndarray:
            return np.bincount(owner, weights=v, minlength=kept_idx.size) / n_px

        mean_v = region_mean(vals)
        std_v = np.sqrt(np.maximum(region_mean((vals - mean_v[owner]) ** 2), 0.0))
        cx, cy = region_mean(xy[:, 0]), region_mean(xy[:, 1])
        dx, dy = xy[:, 0] - cx[owner], xy[:, 1] - cy[owner]
        sxx, syy, sxy = region_mean(dx * dx) + 1 / 12.0, region_mean(dy * dy) + 1 / 12.0, region_mean(dx * dy)
        half_gap = np.sqrt((0.5 * (sxx - syy)) ** 2 + sxy ** 2)
        ev_hi, ev_lo = 0.5 * (sxx + syy) + half_gap, np.maximum(0.5 * (sxx + syy) - half_gap, 0.0)
        major_all, minor_all = 4 * np.sqrt(ev_hi), 4 * np.sqrt(ev_lo)
        ang_all = np.degrees(0.5 * np.arctan2(2 * sxy, sxx - syy))  # the major axis (mod 180)
        with np.errstate(divide="ignore", invalid="ignore"):
            fill_all = n_px / (np.pi * major_all * minor_all / 4)  # a ring's moments make it look bigger
            good = ((std_v <= max_interior_std)  # the plate's bright blotches are textured
                    & (minor_all / major_all >= min_axis_ratio) & (major_all >= min_major_px)
                    & (major_all <= max_major_px) & (fill_all > 0.8) & (fill_all < 1.2))
        for j in np.flatnonzero(good):
            scored.append((int(n_px[j]), np.array([cx[j], cy[j]]), float(major_all[j]), float(minor_all[j]),
                           float(ang_all[j])))
    # nested MSERs of one top: keep the largest (the whole face)
    scored.sort(key=lambda t: -t[0])
    kept: list[tuple] = []
    kept_c = np.zeros((0, 2))
    kept_r = np.zeros(0)
    for item in scored:
        if len(kept) and np.any(np.hypot(*(kept_c - item[1]).T) < kept_r):
            continue
        kept.append(item)
        kept_c = np.vstack([kept_c, item[1]])
        kept_r = np.append(kept_r, 0.4 * item[2])
    out: list[Ellipse] = []
    for _, centre, major, minor, ang in kept[:max_refine]:
        rough = Ellipse((float(centre[0]), float(centre[1])), float(major), float(minor), ang)
        # the targets stand on the plate: mid-grey around them, while a coded target's
        # white dot or ring sits on a black disk (surroundings far darker than the top)
        core = float(np.median(g32[max(int(centre[1]) - 1, 0):int(centre[1]) + 2,
                                   max(int(centre[0]) - 1, 0):int(centre[0]) + 2]))
        if _surround(g32, rough) < min_surround_ratio * core:
            continue
        ell = refine_ellipse(gray, (float(centre[0]), float(centre[1])), major, initial=(major, minor, ang))
        if ell is None or ell.contrast < min_contrast or ell.fill < 0.55 or ell.axis_ratio < min_axis_ratio:
            continue
        if abs(ell.major_px / major - 1) > 0.35:
            continue
        if any(np.hypot(ell.center[0] - o.center[0], ell.center[1] - o.center[1]) < 0.5 * o.major_px for o in out):
            continue
        out.append(ell)
    out.sort(key=lambda e: -e.major_px)
    return out[:max_candidates]


def _surround(gray: np.ndarray, ell: Ellipse) -> float:
    """Median grey level in a ring 1.25 to 1.6 times the ellipse around it."""
    import cv2

    theta = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    r = _ellipse_radius(theta, ell.major_px, ell.minor_px, ell.angle_deg)
    s = np.array([1.25, 1.4, 1.6])
    px = ell.center[0] + r[:, None] * s[None] * np.cos(theta)[:, None]
    py = ell.center[1] + r[:, None] * s[None] * np.sin(theta)[:, None]
    vals = cv2.remap(np.asarray(gray, np.float32), px.astype(np.float32), py.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
    return float(np.median(vals))


@dataclass(frozen=True)
class StereoCandidate:
    """A cylinder top seen in both images, triangulated in the left camera frame."""

    left: Ellipse
    right: Ellipse
    xyz_camera: np.ndarray  # (3,) metres, left camera (OpenCV)
    diameter_m: float  # estimated from the major axis and depth
    row_error_px: float  # rectified row difference


def match_stereo(left: list[Ellipse], right: list[Ellipse], calibration, *,
                 diameter_m: float = CYLINDER_DIAMETER_M, max_row_error_px: float = 2.5,
                 size_tolerance: float = 0.3, min_depth_m: float = 0.15,
                 max_depth_m: float = 4.0) -> list[StereoCandidate]:
    """Pair left/right ellipses on the epipolar line; keep those of the target's size.

    ``calibration`` is a sensors.zed.calibration.StereoCalibration (x_right = R x_left + T).
    """
    from scipy.optimize import linear_sum_assignment

    from oaworkstation.geometry.triangulation import triangulate_stereo

    if not left or not right:
        return []
    pl = np.array([e.center for e in left])
    pr = np.array([e.center for e in right])
    rl = calibration.rectify_points(pl, "left")
    rr = calibration.rectify_points(pr, "right")
    intr_l: CameraIntrinsics = calibration.left
    cost = np.full((len(left), len(right)), 1e6)
    cands: dict[tuple[int, int], StereoCandidate] = {}
    for i in range(len(left)):
        for j in range(len(right)):
            dy = abs(rl[i, 1] - rr[j, 1])
            disp = rl[i, 0] - rr[j, 0]
            if dy > max_row_error_px or disp <= 0:
                continue
            xyz = triangulate_stereo(pl[i:i + 1], pr[j:j + 1], calibration.left, calibration.right,
                                     calibration.rotation, calibration.translation_m)[0]
            z = float(xyz[2])
            if not (min_depth_m <= z <= max_depth_m):
                continue
            dist = float(np.linalg.norm(xyz))
            d_est = left[i].major_px * dist / intr_l.fx
            if abs(d_est / diameter_m - 1) > size_tolerance:
                continue
            ratio = left[i].axis_ratio / max(right[j].axis_ratio, 1e-6)
            if not 0.6 < ratio < 1.66:
                continue
            cost[i, j] = dy + 5 * abs(np.log(d_est / diameter_m))
            cands[(i, j)] = StereoCandidate(left[i], right[j], xyz, float(d_est), float(dy))
    rows, cols = linear_sum_assignment(cost)
    return [cands[(i, j)] for i, j in zip(rows, cols) if (i, j) in cands]


def projected_disk_center(center_world: np.ndarray, normal_world: np.ndarray, radius_m: float,
                          world_to_camera, intrinsics: CameraIntrinsics, n: int = 72) -> np.ndarray:
    """Centre (u, v) of the ellipse a 3D disk projects to (through the lens distortion).

    Not the projection of the disk's centre: perspective shifts the ellipse
    centre towards the disk's far side. The detector measures this ellipse
    centre, so the survey compares like with like.
    """
    import cv2

    from oaworkstation.geometry.camera import project

    nrm = np.asarray(normal_world, float)
    rim_world = circle_points(np.asarray(center_world, float), nrm / np.linalg.norm(nrm), radius_m, n)
    px = project(world_to_camera.apply(rim_world), intrinsics)
    if not np.all(np.isfinite(px)):
        return np.full(2, np.nan)
    (ex, ey), _, _ = cv2.fitEllipse(px.astype(np.float32))
    return np.array([ex, ey], dtype=float)


def stereo_mark_refinement(image: np.ndarray, pixel: tuple[float, float], search_px: float = 40.0) -> Ellipse | None:
    """Refine a click in one image to the centre of the cylinder top under it.

    The tops found within ``search_px`` of the click are candidates (the one
    containing the click, else the nearest); without one, a blob is traced
    from the click itself.
    """
    import cv2

    gray = _gray(image)
    h, w = gray.shape
    u, v = pixel
    half = int(search_px * 2)
    u0, v0 = max(int(u) - half, 0), max(int(v) - half, 0)
    u1, v1 = min(int(u) + half + 1, w), min(int(v) + half + 1, h)
    patch = gray[v0:v1, u0:u1]
    cands = detect_cylinder_tops(patch, max_major_px=min(110.0, 2 * search_px)) if patch.size else []
    best, best_d = None, np.inf
    for e in cands:
        c = (e.center[0] + u0, e.center[1] + v0)
        d = np.hypot(c[0] - u, c[1] - v)
        inside = d <= 0.5 * e.major_px
        if (inside and d < best_d) or (best is None and d < search_px and d < best_d):
            best, best_d = Ellipse(c, e.major_px, e.minor_px, e.angle_deg, e.contrast, e.fill, e.sigma_px), d
    if best is not None:
        return best
    return refine_ellipse(cv2.GaussianBlur(gray, (0, 0), 0.5), (float(u), float(v)), search_px / 2)


def _tops_in_epipolar_band(right_image: np.ndarray, left: Ellipse, calibration, min_depth_m: float = 0.3,
                           ) -> list[Ellipse]:
    """Cylinder tops of the right image near the left top's epipolar line, in full-image pixels.

    The search window spans the rows the top can occupy (the ZED2 rows agree to a
    few pixels before rectification) and the disparities of depths beyond
    ``min_depth_m``: a click then costs a small patch, not a whole-image search
    (~100 ms at VGA), which would stall the UI thread.
    """
    h, w = right_image.shape[:2]
    u, v = left.center
    half_rows = max(40.0, 1.2 * left.major_px)
    max_disparity = calibration.left.fx * calibration.baseline_m / min_depth_m
    u0, u1 = int(max(u - max_disparity - left.major_px, 0)), int(min(u + 2 * left.major_px + 10, w))
    v0, v1 = int(max(v - half_rows, 0)), int(min(v + half_rows + 1, h))
    if u1 - u0 < 8 or v1 - v0 < 8:
        return []
    found = detect_cylinder_tops(right_image[v0:v1, u0:u1])
    return [Ellipse((e.center[0] + u0, e.center[1] + v0), e.major_px, e.minor_px, e.angle_deg, e.contrast, e.fill,
                    e.sigma_px) for e in found]


def stereo_mark_pair(left_image: np.ndarray, right_image: np.ndarray, click_left: tuple[float, float], calibration,
                     click_right: tuple[float, float] | None = None, *, diameter_m: float = CYLINDER_DIAMETER_M):
    """A stereo mark from a click in the left image (and optionally the right one).

    Both clicks are refined to the cylinder top's ellipse centre; without a right
    click the top is looked for on the left one's epipolar line. Returns
    (left Ellipse, right Ellipse, xyz in the left camera frame) or None.
    """
    from oaworkstation.geometry.triangulation import triangulate_stereo

    left = stereo_mark_refinement(left_image, click_left)
    if left is None:
        return None
    if click_right is not None:
        right = stereo_mark_refinement(right_image, click_right)
    else:
        matches = match_stereo([left], _tops_in_epipolar_band(right_image, left, calibration), calibration,
                               diameter_m=diameter_m)
        right = matches[0].right if matches else None
    if right is None:
        return None
    matched = correlate_in_right(left_image, right_image, left, right.center, right)
    if matched is not None:
        right = replace(right, center=matched)
    xyz = triangulate_stereo(np.array([left.center]), np.array([right.center]), calibration.left, calibration.right,
                             calibration.rotation, calibration.translation_m)[0]
    return left, right, xyz


def correlate_in_right(left_image: np.ndarray, right_image: np.ndarray, left: Ellipse,
                       right_guess: tuple[float, float], right: Ellipse | None = None,
                       search_px: int = 4) -> tuple[float, float] | None:
    """Where the left top's centre lies in the right image, by correlating the whole top.

    Two independent ellipse fits each carry their own error (a far, oblique top is
    ~25 x 8 px, and one pixel of disparity is ~5 cm of depth at 1.4 m); the patch
    of the top and its rim, matched against the right image near the right fit,
    measures the disparity of the left centre itself, to about a tenth of a pixel.
    The window is the left ellipse with the larger axes of the two fits (a fit
    whose low-contrast end was cut short would leave that end out of the match),
    unless the right fit is far larger (it took in a neighbour).
    Returns None when the patch leaves either image or the peak is weak.
    """
    import cv2

    gl, gr = _gray(left_image), _gray(right_image)
    h, w = gl.shape
    major, minor = left.major_px, left.minor_px
    if right is not None:
        # a right fit much larger than the left one took in a neighbour: its centre is
        # uncertain by about half the excess, so search that much wider instead
        search_px += int(np.ceil(0.5 * abs(right.major_px - left.major_px)))
        if right.major_px <= 1.3 * left.major_px:
            major, minor = max(major, right.major_px), max(minor, right.minor_px)
    hx = int(np.clip(np.ceil(0.5 * MATCH_MASK_SCALE * major) + 3, 6, 60))
    hy = int(np.clip(np.ceil(0.5 * MATCH_MASK_SCALE * max(minor, major * abs(np.sin(np.radians(left.angle_deg)))))
                     + 3, 6, 60))
    ul, vl = left.center
    ui, vi = int(round(ul)), int(round(vl))
    ur, vr = int(round(right_guess[0])), int(round(right_guess[1]))
    if not (hx <= ui < w - hx and hy <= vi < h - hy):
        return None
    x0, x1 = ur - hx - search_px, ur + hx + search_px + 1
    y0, y1 = vr - hy - search_px, vr + hy + search_px + 1
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        return None
    templ = gl[vi - hy:vi + hy + 1, ui - hx:ui + hx + 1].astype(np.float32)
    # only the top and its rim: the plate around it lies at other depths (farther above an
    # oblique top, nearer below), and its different disparity would bias the match
    mask = np.zeros_like(templ)
    box = ((hx + ul - ui, hy + vl - vi),
           (max(major * MATCH_MASK_SCALE, 4.0), max(minor * MATCH_MASK_SCALE, 4.0)), left.angle_deg)
    cv2.ellipse(mask, box, 1.0, -1)
    res = cv2.matchTemplate(gr[y0:y1, x0:x1].astype(np.float32), templ, cv2.TM_CCOEFF_NORMED, mask=mask)
    res = np.nan_to_num(res, nan=-1.0, posinf=-1.0, neginf=-1.0)
    _, score, _, (x, y) = cv2.minMaxLoc(res)
    if score < 0.6 or not (0 < x < res.shape[1] - 1 and 0 < y < res.shape[0] - 1):
        return None
    dx, dy = peak_offset_2d(res, x, y)
    # template origin (x0 + x, y0 + y) holds the left pixel (ui - hx, vi - hy)
    return (x0 + x + dx + hx + (ul - ui), y0 + y + dy + hy + (vl - vi))
