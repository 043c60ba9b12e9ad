"""Benchmark: the plate's echo onset per beam (sonar/plate_onset.py) against the simulator's truth.

Run: nice -n 19 .venv/bin/python benchmarks/bench_plate_onset.py [--pings N] [--seeds S] [--no-texture]

Renders pings with sim/sonar_render.SonarRenderer at random sonar poses over the plate
(height 0.3-1.15 m, tilt down 10-45 deg, roll -10..10 deg, heading along the tank with
+-15 deg, LF and HF, several renderer seeds); the expected plane is the truth off by
--hint-deg (1.5) rms in pitch and roll and 1 cm in distance, the plate's end per beam
comes from its outline. Prints, per mode (all pings, then those whose edge is on the plate):
- the onset range error against the truth (the delta = -aperture/2 ray meeting z = 0 at
  the known pose): bias, std, robust std, error / sigma, the correlation of errors
  between beams k apart, why beams were refused;
- the effective edge elevation per ping (the true plane; weighted LS and the beams'
  median) and its trend with the grazing angle at the edge, height, tilt, roll; the
  beams' edge elevation by bearing and by range;
- the per-ping tilt (pitch, roll of the sonar over the plane) from the onsets alone
  (delta_e global: degenerate), with the distance known (as from the camera), with every
  16th / 32nd beam and the sigma inflation each needs, with a per-ping delta_e free;
- how much a pitch error of the expected plane leaks into the onsets.
--no-texture renders a uniform plate and floor: how much of the error is the texture's.
Figures of the last run are in sonar/plate_onset.py's docstring. Exits 0.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass

import numpy as np

from oaworkstation.geometry.rotations import rot_x, rot_y, rot_z
from oaworkstation.geometry.sonar import polar_to_sonar
from oaworkstation.geometry.transforms import Transform
from oaworkstation.sim.sonar_render import SonarRenderConfig, SonarRenderer
from oaworkstation.sim.world import make_pool_world
from oaworkstation.sonar.plate_onset import (
    PlateOnsets,
    extract_plate_onsets,
    fit_onset_plane,
    normal_from_tilt,
    onset_ranges,
    plane_from_coefficients,
    plate_end_ranges,
)
from oaworkstation.specs import M750D_HF, M750D_LF, SonarMode

# sonar frame when level and looking along world +x: X_S = -y_W, Y_S = +x_W, Z_S = +z_W
LEVEL_ALONG_X = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def sonar_pose(x: float, y: float, height_m: float, tilt_down_deg: float, roll_deg: float,
               heading_deg: float = 0.0) -> Transform:
    """sonar_to_world of a sonar at (x, y, height) looking along +x (turned by heading), tilted and rolled."""
    rot = (rot_z(math.radians(heading_deg)) @ LEVEL_ALONG_X @ rot_x(-math.radians(tilt_down_deg))
           @ rot_y(math.radians(roll_deg)))
    return Transform(rot, np.array([x, y, height_m]))


def plane_in_sonar(sonar_to_world: Transform) -> tuple[np.ndarray, float]:
    """The plane z = 0 in the sonar frame: (unit normal towards the sonar, distance)."""
    return sonar_to_world.rotation.T @ np.array([0.0, 0.0, 1.0]), float(sonar_to_world.translation[2])


def pitch_roll_deg(normal_sonar: np.ndarray) -> tuple[float, float]:
    """The sonar's tilt down (about X) and roll (about Y) over the plane, from its normal in S."""
    n = np.asarray(normal_sonar, dtype=float)
    return math.degrees(math.atan2(-n[1], n[2])), math.degrees(math.asin(np.clip(-n[0], -1.0, 1.0)))


@dataclass
class PingResult:
    mode: str
    height_m: float
    tilt_deg: float
    roll_deg: float
    onsets: PlateOnsets
    truth_m: np.ndarray
    normal_true: np.ndarray
    grazing_deg: float          # median grazing angle of the edge ray at the onset
    seconds: float
    on_plate: bool = True       # the central beam's onset falls on the plate (not the floor beyond)
    hint_gain: float = float("nan")  # onset shift per degree of expected-plane pitch error / the truth's own


def run_pings(n_pings: int, seeds: int, modes: tuple[SonarMode, ...] = (M750D_LF, M750D_HF),
              rng_seed: int = 7, bits: int = 8, hint_deg: float = 1.5, texture: bool = True) -> list[PingResult]:
    """Random poses over the plate, per mode and renderer seed; the extraction on each ping."""
    world = make_pool_world(0)
    rng = np.random.default_rng(rng_seed)
    out: list[PingResult] = []
    renderers = {s: SonarRenderer(world, seed=s) for s in range(seeds)}
    if not texture:  # diagnostic: a uniform plate and floor (the renderer has no switch for it)
        for r in renderers.values():
            r._plate_tex.values[:] = 1.0
            r._floor_tex.values[:] = 1.0
    for k in range(n_pings):
        h = rng.uniform(0.3, 1.15)
        tilt = rng.uniform(10.0, 45.0)
        roll = rng.uniform(-10.0, 10.0)
        heading = rng.uniform(-15.0, 15.0)
        pose = sonar_pose(rng.uniform(0.1, 0.4), rng.uniform(0.55, 0.95), h, tilt, roll, heading)
        n_true, dist = plane_in_sonar(pose)
        # the expected plane as the camera's plate and the a-priori calibration would give it
        hint = (normal_from_tilt(tilt + rng.normal(0.0, hint_deg), roll + rng.normal(0.0, hint_deg)),
                dist + rng.normal(0.0, 0.01))
        for mode in modes:
            seed = k % seeds
            probe = np.linspace(-mode.horizontal_aperture_deg / 2, mode.horizontal_aperture_deg / 2, 65)
            far = np.nanmax(onset_ranges(probe, n_true, dist, 0.0))
            range_m = float(np.clip(1.15 * far + 0.1, 1.0, 3.8)) if np.isfinite(far) else 3.8
            cfg = SonarRenderConfig(mode=mode, range_m=range_m)
            img = renderers[seed].render(pose, cfg)
            t0 = time.process_time()
            ends = plate_end_ranges(pose, img.bearings_deg, world.plate_size_m, mode.vertical_aperture_deg)
            ons = extract_plate_onsets(img.samples(bits), img.bearings_deg, img.range_resolution_m,
                                       mode.vertical_aperture_deg, min_range_m=0.1,
                                       expected_plane=hint, plate_end_m=ends)
            sec = time.process_time() - t0
            gain = float("nan")
            if k % 4 == 0:  # how much a tilt error of the expected plane leaks into the onsets
                tilted = (normal_from_tilt(*np.add(pitch_roll_deg(hint[0]), (1.0, 0.0))), hint[1])
                ons2 = extract_plate_onsets(img.samples(bits), img.bearings_deg, img.range_resolution_m,
                                            mode.vertical_aperture_deg, min_range_m=0.1, expected_plane=tilted,
                                            plate_end_m=ends)
                own = (onset_ranges(img.bearings_deg, normal_from_tilt(*np.add(pitch_roll_deg(n_true), (1.0, 0.0))),
                                    dist, -mode.vertical_aperture_deg / 2)
                       - onset_ranges(img.bearings_deg, n_true, dist, -mode.vertical_aperture_deg / 2))
                both = ons.valid & ons2.valid
                if np.count_nonzero(both) > 10:
                    gain = float(np.median((ons2.range_m - ons.range_m)[both]) / np.median(own[both]))
            truth = onset_ranges(img.bearings_deg, n_true, dist, -mode.vertical_aperture_deg / 2)
            g = dist / truth
            centre = int(np.argmin(np.abs(img.bearings_deg)))
            hit = pose.apply(polar_to_sonar(truth[centre], math.radians(img.bearings_deg[centre]),
                                            math.radians(-mode.vertical_aperture_deg / 2)))
            on_plate = bool(0.05 < hit[0] < world.plate_size_m[0] - 0.05 and 0.05 < hit[1] < world.plate_size_m[1] - 0.05)
            out.append(PingResult(mode.name, h, tilt, roll, ons, truth, n_true,
                                  float(np.degrees(np.arcsin(np.nanmedian(np.clip(g, 0, 1))))), sec, on_plate,
                                  gain))
    return out


def fit_edge_elevation(p: PingResult) -> float:
    """delta_e (deg) that makes the true plane best explain this ping's valid onsets (weighted)."""
    v = p.onsets.valid
    if np.count_nonzero(v) < 6:
        return float("nan")
    b, r, s = p.onsets.bearing_deg[v], p.onsets.range_m[v], p.onsets.sigma_m[v]
    grid = p.onsets.edge_elevation_deg + np.linspace(-3.0, 3.0, 241)
    cost = [np.nansum(((r - onset_ranges(b, p.normal_true, p.height_m, d)) / s) ** 2) for d in grid]
    j = int(np.argmin(cost))
    if 0 < j < grid.size - 1:
        f0, f1, f2 = cost[j - 1], cost[j], cost[j + 1]
        den = f0 - 2 * f1 + f2
        return float(grid[j] + (0.5 * (f0 - f2) / den * (grid[1] - grid[0]) if den > 0 else 0.0))
    return float(grid[j])


def beam_edge_elevations(p: PingResult) -> np.ndarray:
    """Per valid beam, the elevation (deg) of the ray that meets the true plane at the measured onset."""
    v = p.onsets.valid
    theta = np.radians(p.onsets.bearing_deg[v])
    n = p.normal_true
    c = -(n[0] * np.sin(theta) + n[1] * np.cos(theta))
    s = -n[2] * np.ones_like(theta)
    rho, phi = np.hypot(c, s), np.arctan2(s, c)
    g = p.height_m / p.onsets.range_m[v]
    return np.degrees(phi + np.arccos(np.clip(g / rho, -1.0, 1.0)))


def tilt_from_onsets(p: PingResult, edge_deg: float) -> tuple[float, float, float, float]:
    """(pitch error, roll error, pitch std, roll std) in degrees from the onsets alone, delta_e given."""
    v = p.onsets.valid
    fit = fit_onset_plane(p.onsets.bearing_deg[v], p.onsets.range_m[v], p.onsets.sigma_m[v], edge_deg)
    pt, rt = pitch_roll_deg(p.normal_true)
    pf, rf = pitch_roll_deg(fit.normal_sonar)
    # propagate the coefficients' covariance to (pitch, roll) numerically
    jac = np.zeros((2, 3))
    for i in range(3):
        dc = np.zeros(3)
        dc[i] = 1e-6 * max(abs(fit.coefficients[i]), 1e-3)
        n1, _ = plane_from_coefficients(fit.coefficients + dc, edge_deg)
        n0, _ = plane_from_coefficients(fit.coefficients - dc, edge_deg)
        jac[:, i] = (np.array(pitch_roll_deg(n1)) - np.array(pitch_roll_deg(n0))) / (2 * dc[i])
    cov = jac @ fit.covariance @ jac.T
    return pf - pt, rf - rt, math.sqrt(cov[0, 0]), math.sqrt(cov[1, 1])


def tilt_with_distance(p: PingResult, edge_deg: float, every: int = 1,
                       free_edge: bool = False) -> tuple[float, float, float, float]:
    """(pitch error, roll error, pitch std, roll std) in degrees from the onsets with the distance known.

    The camera's survey gives the plate's distance; then the onsets fix the tilt alone.
    """
    from scipy.optimize import least_squares

    v = p.onsets.valid & (np.arange(p.onsets.valid.size) % every == 0)
    b, r, s = p.onsets.bearing_deg[v], p.onsets.range_m[v], p.onsets.sigma_m[v]
    pt, rt = pitch_roll_deg(p.normal_true)

    def res(x: np.ndarray) -> np.ndarray:
        pred = onset_ranges(b, normal_from_tilt(x[0], x[1]), p.height_m, edge_deg + (x[2] if free_edge else 0.0))
        return np.where(np.isfinite(pred), (r - pred) / s, 100.0)

    sol = least_squares(res, np.array([pt + 2.0, rt - 2.0, 0.0]))
    if not free_edge:
        sol.jac = sol.jac[:, :2]
    dof = max(b.size - sol.jac.shape[1], 1)
    vf = max(float(np.sum(sol.fun ** 2) / dof), 1.0)
    cov = np.linalg.inv(sol.jac.T @ sol.jac) * vf
    return float(sol.x[0] - pt), float(sol.x[1] - rt), math.sqrt(cov[0, 0]), math.sqrt(cov[1, 1])


def neighbour_correlation(pings: list[PingResult], lags=(1, 2, 4, 8, 16)) -> dict[int, float]:
    """Correlation of onset errors between beams `lag` apart (after removing each ping's mean)."""
    out = {}
    for lag in lags:
        a, b = [], []
        for p in pings:
            e = p.onsets.range_m - p.truth_m
            e = e - np.nanmean(e)
            ok = np.isfinite(e[:-lag]) & np.isfinite(e[lag:])
            a.append(e[:-lag][ok])
            b.append(e[lag:][ok])
        x, y = np.concatenate(a), np.concatenate(b)
        out[lag] = float(np.corrcoef(x, y)[0, 1]) if x.size > 10 else float("nan")
    return out


def trend(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Slope of y on x and its std (ordinary least squares)."""
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    if x.size < 3:
        return float("nan"), float("nan")
    a = np.column_stack([x - x.mean(), np.ones_like(x)])
    coef, res, *_ = np.linalg.lstsq(a, y, rcond=None)
    s2 = float(np.sum((y - a @ coef) ** 2) / max(x.size - 2, 1))
    return float(coef[0]), math.sqrt(s2 / float(np.sum((x - x.mean()) ** 2)))


def report(pings: list[PingResult]) -> None:
    groups = []
    for mode in sorted({p.mode for p in pings}):
        groups.append((f"{mode}, all pings", [p for p in pings if p.mode == mode]))
        groups.append((f"{mode}, edge on the plate", [p for p in pings if p.mode == mode and p.on_plate]))
    for mode, ps in groups:
        ps = [p for p in ps if p.onsets.n_valid >= 6] or ps
        if len(ps) < 3:
            continue
        err = np.concatenate([p.onsets.range_m - p.truth_m for p in ps])
        sig = np.concatenate([p.onsets.sigma_m for p in ps])
        ok = np.isfinite(err)
        e, s = err[ok], sig[ok]
        mad = 1.4826 * np.median(np.abs(e - np.median(e)))
        frac = np.mean([p.onsets.n_valid / p.onsets.valid.size for p in ps])
        print(f"--- mode {mode}: {len(ps)} pings, valid beams {100 * frac:.0f} %, "
              f"extraction CPU {np.median([p.seconds for p in ps]) * 1e3:.0f} ms/ping (median)")
        print(f"onset error: bias {1e3 * np.mean(e):+.2f} mm, median {1e3 * np.median(e):+.2f} mm, "
              f"std {1e3 * np.std(e):.2f} mm, robust std {1e3 * mad:.2f} mm, "
              f"|err| > 5 cm: {100 * np.mean(np.abs(e) > 0.05):.2f} %")
        rel = e / np.concatenate([p.truth_m for p in ps])[ok]
        print(f"relative onset error: std {100 * np.std(rel):.2f} %, robust {100 * 1.4826 * np.median(np.abs(rel - np.median(rel))):.2f} %; "
              f"median sigma {1e3 * np.median(s):.2f} mm; error/sigma: std {np.std(e / s):.2f}, "
              f"robust {1.4826 * np.median(np.abs(e / s - np.median(e / s))):.2f}")
        corr = neighbour_correlation(ps)
        print("error correlation with the beam k apart: " + ", ".join(f"k={k}: {c:.2f}" for k, c in corr.items()))
        de = np.array([fit_edge_elevation(p) for p in ps])
        nominal = ps[0].onsets.edge_elevation_deg
        dd = de - nominal
        ok2 = np.isfinite(dd)
        print(f"edge elevation per ping (true plane, weighted LS): delta_e - (-ap/2) mean {np.nanmean(dd):+.3f} deg, "
              f"std {np.nanstd(dd):.3f} deg, median {np.nanmedian(dd):+.3f} deg ({np.count_nonzero(ok2)} pings)")
        dm = np.array([np.median(beam_edge_elevations(p)) - nominal for p in ps])
        print(f"edge elevation per ping (true plane, median of the beams'): mean {np.mean(dm):+.3f} deg, "
              f"std {np.std(dm):.3f} deg, median {np.median(dm):+.3f} deg")
        for name, x in (("grazing at edge", np.array([p.grazing_deg for p in ps])),
                        ("height", np.array([p.height_m for p in ps])),
                        ("tilt", np.array([p.tilt_deg for p in ps])),
                        ("|roll|", np.abs([p.roll_deg for p in ps]))):
            sl, ss = trend(x, dm)
            span = float(np.nanmax(x) - np.nanmin(x))
            print(f"  trend of delta_e (beams' median) on {name}: {sl:+.4f} +- {ss:.4f} per unit, over the span {span:.2f}: "
                  f"{sl * span:+.3f} deg")
        # per beam: the edge elevation against bearing and range (pooled over the pings)
        dk = np.concatenate([beam_edge_elevations(p) - nominal for p in ps])
        bk = np.abs(np.concatenate([p.onsets.bearing_deg[p.onsets.valid] for p in ps]))
        rk = np.concatenate([p.truth_m[p.onsets.valid] for p in ps])
        half_ap = float(np.max(bk))
        cells = []
        for lo, hi in ((0.0, 0.2), (0.2, 0.4), (0.4, 0.6), (0.6, 0.8), (0.8, 1.01)):
            m = (bk >= lo * half_ap) & (bk < hi * half_ap)
            if np.count_nonzero(m) > 20:
                cells.append(f"|bearing| {lo * half_ap:.0f}-{hi * half_ap:.0f}: {np.median(dk[m]):+.2f}")
        print("  per-beam edge elevation (median, deg) by " + "; ".join(cells))
        cells = []
        for lo, hi in ((0.0, 0.7), (0.7, 1.0), (1.0, 1.5), (1.5, 2.2), (2.2, 4.0)):
            m = (rk >= lo) & (rk < hi)
            if np.count_nonzero(m) > 20:
                cells.append(f"range {lo:.1f}-{hi:.1f} m: {np.median(dk[m]):+.2f}")
        print("  per-beam edge elevation (median, deg) by " + "; ".join(cells))
        edge = nominal + float(np.nanmedian(dd))  # the weighted fit's, as the adjustment would find it
        tl = [tilt_from_onsets(p, edge) for p in ps if p.onsets.n_valid >= 6]
        t = np.array(tl)
        print(f"per-ping tilt from onsets alone (delta_e = {edge:.3f} deg global): "
              f"pitch err mean {np.mean(t[:, 0]):+.3f} std {np.std(t[:, 0]):.3f} deg "
              f"(predicted {np.median(t[:, 2]):.3f}), roll err mean {np.mean(t[:, 1]):+.3f} std {np.std(t[:, 1]):.3f} deg "
              f"(predicted {np.median(t[:, 3]):.3f}); |z| < 3: pitch {100 * np.mean(np.abs(t[:, 0] / t[:, 2]) < 3):.0f} %, "
              f"roll {100 * np.mean(np.abs(t[:, 1] / t[:, 3]) < 3):.0f} %")
        tk = np.array([tilt_with_distance(p, edge) for p in ps if p.onsets.n_valid >= 6])
        print(f"per-ping tilt from the onsets with the distance known (as from the camera): "
              f"pitch err mean {np.mean(tk[:, 0]):+.3f} std {np.std(tk[:, 0]):.3f} deg (predicted {np.median(tk[:, 2]):.3f}), "
              f"roll err mean {np.mean(tk[:, 1]):+.3f} std {np.std(tk[:, 1]):.3f} deg (predicted {np.median(tk[:, 3]):.3f}); "
              f"|z| < 3: pitch {100 * np.mean(np.abs(tk[:, 0] / tk[:, 2]) < 3):.0f} %, "
              f"roll {100 * np.mean(np.abs(tk[:, 1] / tk[:, 3]) < 3):.0f} %")
        kept = [p for p in ps if p.onsets.n_valid >= 6]
        sp, ssp = trend(np.array([p.tilt_deg for p in kept]), tk[:, 0])
        sr, ssr = trend(np.array([p.roll_deg for p in kept]), tk[:, 1])
        print(f"  pitch error on pitch: {sp:+.4f} +- {ssp:.4f} per deg; roll error on roll: {sr:+.4f} +- {ssr:.4f} per deg")
        tf = np.array([tilt_with_distance(p, edge, 16, free_edge=True) for p in ps if p.onsets.n_valid >= 96])
        print(f"  every 16th beam, a per-ping edge elevation free: pitch std {np.std(tf[:, 0]):.3f} "
              f"(predicted {np.median(tf[:, 2]):.3f}), roll std {np.std(tf[:, 1]):.3f} (predicted {np.median(tf[:, 3]):.3f}) deg")
        for every in (16, 32):
            td = np.array([tilt_with_distance(p, edge, every) for p in ps if p.onsets.n_valid >= 6 * every])
            zp, zr = td[:, 0] / td[:, 2], td[:, 1] / td[:, 3]
            print(f"  every {every}th beam: pitch std {np.std(td[:, 0]):.3f} (predicted {np.median(td[:, 2]):.3f}), "
                  f"roll std {np.std(td[:, 1]):.3f} (predicted {np.median(td[:, 3]):.3f}) deg; z spread pitch "
                  f"{1.4826 * np.median(np.abs(zp)):.1f}, roll {1.4826 * np.median(np.abs(zr)):.1f} "
                  f"(the sigma inflation this decimation needs)")
        gains = np.array([p.hint_gain for p in ps])
        if np.any(np.isfinite(gains)):
            print(f"expected-plane pitch error leaking into the onsets: {np.nanmedian(gains):+.3f} of the truth's own "
                  f"change per degree (median over {np.count_nonzero(np.isfinite(gains))} pings, "
                  f"range {np.nanmin(gains):+.2f}..{np.nanmax(gains):+.2f})")
        reasons: dict[str, int] = {}
        for p in ps:
            for rsn in p.onsets.reason:
                if rsn:
                    reasons[str(rsn)] = reasons.get(str(rsn), 0) + 1
        n_all = sum(p.onsets.valid.size for p in ps)
        print("invalid beams: " + ", ".join(f"{k} {100 * v / n_all:.1f} %" for k, v in sorted(reasons.items())))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pings", type=int, default=40, help="poses (each rendered in LF and HF)")
    ap.add_argument("--seeds", type=int, default=4, help="renderer seeds (speckle) cycled over the poses")
    ap.add_argument("--bits", type=int, default=8, choices=(8, 16))
    ap.add_argument("--hint-deg", type=float, default=1.5,
                    help="std of the expected plane's tilt error (deg), as the a-priori calibration gives it")
    ap.add_argument("--no-texture", action="store_true",
                    help="diagnostic: uniform plate and floor backscatter (how much of the error is the texture's)")
    a = ap.parse_args()
    t0 = time.perf_counter()
    pings = run_pings(a.pings, a.seeds, bits=a.bits, hint_deg=a.hint_deg, texture=not a.no_texture)
    report(pings)
    print(f"({len(pings)} pings in {time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
