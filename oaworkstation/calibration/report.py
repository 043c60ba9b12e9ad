"""The calibration report: report.html (self-contained, images embedded) and report.pdf.

What a surveyor needs to trust the result: the parameters laid out as the
paper's Table 4 (cm and degrees, value and std, the paper's values beside),
the global test, the 7 x 7 correlation heat map, residual / w-test /
elevation plots, every sonar view with its marks and the targets re-projected
through the estimate, every rejection and every warning. Plots are made with
matplotlib's Agg (PNG for the HTML) and PDF backends: no Qt, no display.
"""

from __future__ import annotations

import base64
import html
import io
import math
import os
import textwrap
from datetime import datetime, timezone
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.backends.backend_pdf import PdfPages
from matplotlib.figure import Figure

from oaworkstation.calibration.adjustment import PARAMETER_NAMES, CalibrationResult
from oaworkstation.calibration.observations import CONVENTION_TEXT, SonarView
from oaworkstation.geometry.rotations import opk_to_matrix
from oaworkstation.geometry.sonar import sonar_to_polar

# Figures are built with matplotlib.figure.Figure, never pyplot: no global backend, no display,
# safe to call from a GUI worker thread.

# The paper's Table 4 (photogrammetric camera frame): value, std in reported units (m, deg, -).
PAPER_TABLE4_PHOTOGRAMMETRIC = {
    "tx_m": (0.043, 0.008), "ty_m": (0.164, 0.030), "tz_m": (0.307, 0.011),
    "omega_deg": (-89.70, 0.02), "phi_deg": (0.01, 0.01), "kappa_deg": (-0.02, 0.01), "scale": (1.00, 0.01),
}
TABLE4_ROWS = (  # (key, label, unit, factor from reported unit)
    ("tx_m", "X_OS", "cm", 100.0), ("ty_m", "Y_OS", "cm", 100.0), ("tz_m", "Z_OS", "cm", 100.0),
    ("omega_deg", "omega", "deg", 1.0), ("phi_deg", "phi", "deg", 1.0), ("kappa_deg", "kappa", "deg", 1.0),
    ("scale", "lambda", "", 1.0),
)
LABELS = ("X_OS", "Y_OS", "Z_OS", "omega", "phi", "kappa", "lambda")


def paper_table4(convention: str) -> dict[str, tuple[float, float]]:
    """The paper's values in the given camera convention (OpenCV: y, z and omega + 180 deg flip)."""
    if convention == "photogrammetric":
        return dict(PAPER_TABLE4_PHOTOGRAMMETRIC)
    p = PAPER_TABLE4_PHOTOGRAMMETRIC
    out = dict(p)
    out["ty_m"] = (-p["ty_m"][0], p["ty_m"][1])
    out["tz_m"] = (-p["tz_m"][0], p["tz_m"][1])
    om = p["omega_deg"][0] + 180.0
    out["omega_deg"] = ((om + 180.0) % 360.0 - 180.0, p["omega_deg"][1])
    return out


def _fmt(v: float, digits: int) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def table4_rows(result: CalibrationResult) -> list[tuple[str, str, str, str, str, str]]:
    """(label, unit, value, std, paper value, paper std) for display."""
    paper = paper_table4(result.convention)
    rows = []
    for key, label, unit, f in TABLE4_ROWS:
        k = PARAMETER_NAMES.index(key)
        digits = 1 if unit == "cm" else (2 if unit == "deg" else 3)
        std = result.stds[k] * f
        std_s = "fixed" if (key == "scale" and result.options.fix_scale) else _fmt(std, digits + 1)
        rows.append((label, unit, _fmt(result.parameters[k] * f, digits), std_s,
                     _fmt(paper[key][0] * f, digits), _fmt(paper[key][1] * f, digits)))
    return rows


# --------------------------------------------------------------------------- figures
def _fig_correlation(result: CalibrationResult):
    fig = Figure(figsize=(6.4, 5.4))
    ax = fig.subplots()
    c = result.correlation
    im = ax.imshow(c, cmap="RdBu_r", vmin=-1, vmax=1)
    ax.set_xticks(range(7), LABELS, rotation=45, ha="right")
    ax.set_yticks(range(7), LABELS)
    for i in range(7):
        for j in range(7):
            ax.text(j, i, f"{c[i, j]:+.2f}", ha="center", va="center", fontsize=8,
                    color="white" if abs(c[i, j]) > 0.6 else "black")
    fig.colorbar(im, ax=ax, shrink=0.85, label="correlation")
    ax.set_title("Correlation of the parameters")
    fig.tight_layout()
    return fig


def _fig_residuals(result: CalibrationResult):
    obs = result.observations
    idx = np.arange(len(obs))
    rej = np.array([o.rejected for o in obs])
    frames = [o.frame for o in obs]
    uniq = {f: i for i, f in enumerate(dict.fromkeys(frames))}
    colours = matplotlib.colormaps["tab10"](np.array([uniq[f] % 10 for f in frames]))
    fig = Figure(figsize=(8.0, 9.6))
    axes = fig.subplots(4, 1, sharex=True)
    rr = np.array([o.residual_range_m * 1000 for o in obs])
    ra = np.array([o.residual_azimuth_deg for o in obs])
    w = np.array([o.w_test for o in obs])
    el = np.array([o.elevation_deg for o in obs])
    el_std = np.array([o.elevation_std_deg for o in obs])
    for ax, y, label in ((axes[0], rr, "range residual [mm]"), (axes[1], ra, "azimuth residual [deg]"),
                         (axes[2], w, "w-test (largest |w|)")):
        ax.bar(idx[~rej], y[~rej], color=colours[~rej])
        if rej.any():
            ax.bar(idx[rej], y[rej], color="none", edgecolor="red", hatch="//", label="rejected")
            ax.legend(loc="upper right", fontsize=8)
        ax.axhline(0, color="k", lw=0.6)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    crit = result.options.critical_w
    axes[2].axhline(crit, color="red", ls="--", lw=0.8)
    axes[2].axhline(-crit, color="red", ls="--", lw=0.8)
    half = result.options.vertical_aperture_deg / 2
    ok = ~rej & np.isfinite(el_std)
    axes[3].errorbar(idx[ok], el[ok], yerr=np.where(np.isfinite(el_std[ok]), el_std[ok], 0), fmt="o", ms=3,
                     color="k", ecolor="grey", capsize=2)
    if rej.any():
        axes[3].plot(idx[rej], el[rej], "x", color="red", label="rejected (from the estimate)")
        axes[3].legend(loc="upper right", fontsize=8)
    axes[3].axhspan(-half, half, color="tab:green", alpha=0.08)
    axes[3].axhline(half, color="tab:green", ls="--", lw=0.8)
    axes[3].axhline(-half, color="tab:green", ls="--", lw=0.8)
    axes[3].set_ylabel("elevation [deg]")
    axes[3].set_xlabel("observation (colour = frame)")
    axes[3].grid(alpha=0.3)
    axes[0].set_title("Residuals (adjusted - observed), w-tests and estimated elevations")
    fig.tight_layout()
    return fig


def _reprojected(result: CalibrationResult) -> tuple[np.ndarray, np.ndarray]:
    """Each target's (range, azimuth deg) predicted from its camera coordinates and the estimate."""
    p = result.parameters
    r = opk_to_matrix(p[3], p[4], p[5], degrees=True)
    xyz = np.array([o.xyz_m for o in result.observations], dtype=float).reshape(-1, 3)
    p_s = (xyz - p[:3]) @ r / p[6]
    rng, az, _ = sonar_to_polar(p_s)
    return rng, np.degrees(az)


def _draw_fan(ax, view: SonarView | None, obs_idx: list[int], result: CalibrationResult,
              rng_hat: np.ndarray, az_hat: np.ndarray, frame) -> None:
    max_r = max([result.observations[i].range_m for i in obs_idx] + [float(rng_hat[obs_idx].max())]) * 1.15
    if view is not None and view.intensity is not None and np.size(view.intensity):
        img = np.asarray(view.intensity, dtype=float)
        n_r, n_b = img.shape
        b = np.radians(np.asarray(view.bearings_deg, dtype=float))
        edges_b = np.concatenate([[b[0] - (b[1] - b[0]) / 2], (b[:-1] + b[1:]) / 2, [b[-1] + (b[-1] - b[-2]) / 2]]) \
            if b.size > 1 else np.array([b[0] - 0.01, b[0] + 0.01])
        edges_r = np.arange(n_r + 1) * view.range_resolution_m
        step = max(1, n_r // 400)
        bb, rr = np.meshgrid(edges_b, edges_r[::step] if (n_r % step == 0) else edges_r)
        data = img[::step] if (n_r % step == 0) else img
        ax.pcolormesh(rr * np.sin(bb), rr * np.cos(bb), data, cmap="copper", shading="flat",
                      vmin=0, vmax=max(float(np.percentile(data, 99.5)), 1e-9), rasterized=True)
        max_r = edges_r[-1]
        half_ap = np.degrees(max(abs(b[0]), abs(b[-1])))
    else:
        half_ap = 65.0
    a = np.radians(np.linspace(-half_ap, half_ap, 100))
    ax.plot(max_r * np.sin(a), max_r * np.cos(a), color="0.5", lw=0.6)
    for s in (-1, 1):
        ax.plot([0, max_r * np.sin(s * np.radians(half_ap))], [0, max_r * np.cos(np.radians(half_ap))],
                color="0.5", lw=0.6)
    for i in obs_idx:
        o = result.observations[i]
        mr, ma = o.range_m, np.radians(o.azimuth_deg)
        ax.plot(mr * np.sin(ma), mr * np.cos(ma), "o", mfc="none", mec="red" if o.rejected else "cyan", ms=9)
        pr, pa = rng_hat[i], np.radians(az_hat[i])
        ax.plot(pr * np.sin(pa), pr * np.cos(pa), "+", color="yellow" if view is not None else "blue", ms=9)
        ax.annotate(str(o.target), (mr * np.sin(ma), mr * np.cos(ma)), xytext=(6, 4), textcoords="offset points",
                    fontsize=8, color="red" if o.rejected else ("white" if view is not None else "black"))
    ax.set_aspect("equal")
    ax.set_xlabel("x = range sin(azimuth) [m]")
    ax.set_ylabel("y = range cos(azimuth) [m]")
    title = (view.title if view is not None and view.title else f"frame {frame}")
    ax.set_title(title + "\no mark (measured), + re-projected target", fontsize=9)


MAX_VIEW_FRAMES = 24


def _moving_frames(result: CalibrationResult) -> set:
    return result.observation_set.moving_frames if result.observation_set is not None else set()


def _drawn_frames(result: CalibrationResult, frames: list) -> list:
    """The frames drawn as sonar views: the still ones, at most MAX_VIEW_FRAMES (a moving segment
    gives hundreds of pings; their residuals are in the tables and the residual plots)."""
    moving = _moving_frames(result)
    return [f for f in frames if f not in moving][:MAX_VIEW_FRAMES]


def views_note(result: CalibrationResult) -> str:
    frames = list(dict.fromkeys(o.frame for o in result.observations))
    drawn = _drawn_frames(result, frames)
    moving = len(_moving_frames(result))
    if len(drawn) == len(frames):
        return ""
    return (f"{len(drawn)} of {len(frames)} frames drawn"
            + (f" ({moving} moving frames of the clock-offset estimate are not drawn)" if moving else "")
            + (f"; at most {MAX_VIEW_FRAMES} still frames" if len(frames) - moving > MAX_VIEW_FRAMES else ""))


def _fig_views(result: CalibrationResult, sonar_views: list[SonarView] | None) -> list:
    """One figure per up to four frames."""
    rng_hat, az_hat = _reprojected(result)
    by_frame: dict = {}
    for i, o in enumerate(result.observations):
        by_frame.setdefault(o.frame, []).append(i)
    views = {v.frame: v for v in (sonar_views or [])}
    frames = _drawn_frames(result, list(by_frame))
    figs = []
    for start in range(0, len(frames), 4):
        chunk = frames[start:start + 4]
        cols = 2 if len(chunk) > 1 else 1
        rows = math.ceil(len(chunk) / cols)
        fig = Figure(figsize=(5.0 * cols, 3.4 * rows))
        axes = fig.subplots(rows, cols, squeeze=False)
        for ax, f in zip(axes.flat, chunk):
            _draw_fan(ax, views.get(f), by_frame[f], result, rng_hat, az_hat, f)
        for ax in list(axes.flat)[len(chunk):]:
            ax.axis("off")
        fig.tight_layout()
        figs.append(fig)
    return figs


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return base64.b64encode(buf.getvalue()).decode("ascii")


# --------------------------------------------------------------------------- text
def summary_lines(result: CalibrationResult) -> list[str]:
    lo, hi = result.chi2_bounds
    return [
        f"camera frame: {CONVENTION_TEXT[result.convention]}",
        f"observations: {len(result.observations)} ({result.n_used} used, {len(result.rejections)} rejected), "
        f"frames: {len({o.frame for o in result.observations})}, "
        f"targets: {len({o.target for o in result.observations})}",
        f"a-priori sigmas: range {result.options.sigma_range_m * 1000:g} mm, azimuth "
        f"{result.options.sigma_azimuth_deg:g} deg, target {result.options.sigma_xyz_m * 1000:g} mm; "
        f"vertical aperture {result.options.vertical_aperture_deg:g} deg"
        + ("; scale fixed to 1" if result.options.fix_scale else ""),
        f"sigma0 = {result.sigma0:.3f} (s0^2 = {result.variance_factor:.3f}), degrees of freedom {result.dof}",
        f"chi-square test (two-sided, alpha {result.options.chi2_alpha:g}): v'Pv = {result.chi2:.2f} in "
        f"[{lo:.2f}, {hi:.2f}]: {'passed' if result.chi2_test_passed else 'FAILED'}",
        "max |correlation| of a rotation angle with an elevation: "
        + ", ".join(f"{k} {v:.2f}" for k, v in result.elevation_correlation.items()),
        f"covariance = {result.covariance_factor:.3f} (J'PJ)^-1: "
        + ("max(s0^2, 1), a fit better than the a-priori sigmas does not shrink the stds"
           if result.options.covariance_factor == "conservative" else "s0^2 (a posteriori)"),
        f"converged: {result.converged} ({result.iterations} iterations)",
    ] + extension_lines(result)


_VC_LABEL = {"range": "range", "azimuth": "azimuth", "target": "target xyz", "plate": "plate onset"}


def _vc_value(v: float, unit: str) -> str:
    if not np.isfinite(v):
        return "-"
    return f"{v * 1000:.2f} mm" if unit == "m" else f"{v:.3f} deg"


def variance_component_rows(result: CalibrationResult) -> list[tuple[str, str, str, str, str]]:
    """(group, a-priori sigma, estimated sigma, its std, redundancy) per variance group."""
    return [(_VC_LABEL.get(v.group, v.group), _vc_value(v.a_priori, v.unit),
             _vc_value(v.estimated, v.unit) if v.estimable else "not estimable",
             _vc_value(v.std, v.unit) if v.estimable else "-", f"{v.redundancy:.1f}")
            for v in result.variance_components]


def extension_lines(result: CalibrationResult) -> list[str]:
    """Variance components, the clock offset and the plate-echo rows, as text lines."""
    out = []
    if result.variance_components:
        out.append("variance components (group: a-priori sigma -> estimated +- std, redundancy):")
        out += [f"  {g:>11}: {a} -> {e} +- {s}, r = {r}" for g, a, e, s, r in variance_component_rows(result)]
        out.append(f"  {result.variance_components_note}")
    if result.clock_offset_s is not None:
        std = result.clock_offset_std_s if result.clock_offset_std_s is not None else float("nan")
        out.append(f"sonar-camera clock offset: {result.clock_offset_s * 1000:+.1f} +- {std * 1000:.1f} ms "
                   f"(sonar stamp minus camera stamp) from {result.moving_observations} moving observations")
    if result.plate is not None:
        pl = result.plate
        out.append(f"plate echo onsets: {pl.used} used ({pl.rejected} rejected) in {pl.frames} views; beam-edge "
                   f"elevation {pl.onset_elevation_deg:+.2f} +- {pl.onset_elevation_std_deg:.2f} deg; "
                   f"rms residual {pl.rms_residual_m * 1000:.1f} mm; neighbouring onsets correlated "
                   f"{pl.residual_correlation:.2f} and views' apparent plate tilt scattered {pl.view_tilt_deg:.2f} deg "
                   f"(a tilt of {pl.shared_tilt_deg:.2f} deg that all views share is assumed: the residuals "
                   f"cannot show it), which widen the rotation stds x {pl.std_inflation:.2f}")
    return out


def _vc_table(result: CalibrationResult) -> str:
    if not result.variance_components:
        return ""
    e = html.escape
    rows = "".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in row) + "</tr>"
                   for row in variance_component_rows(result))
    return ("<h2>Variance components</h2><table><tr><th>group</th><th>a-priori sigma</th><th>estimated sigma</th>"
            f"<th>std</th><th>redundancy</th></tr>{rows}</table><p><small>{e(result.variance_components_note)}"
            "</small></p>")


def _html(result: CalibrationResult, images: dict[str, str], view_images: list[str]) -> str:
    e = html.escape
    paper_note = ("the paper's values are given in its photogrammetric camera frame; here converted to "
                  "OpenCV's (y, z and omega + 180 deg)" if result.convention == "opencv"
                  else "the paper's values as published (photogrammetric camera frame)")
    rows = "".join(f"<tr><td>{e(lab)}</td><td>{e(u)}</td><td>{v}</td><td>{s}</td><td>{pv}</td><td>{ps}</td></tr>"
                   for lab, u, v, s, pv, ps in table4_rows(result))
    obs_rows = []
    for o in result.observations:
        cls = ' class="rej"' if o.rejected else ""
        rx = "" if o.rejected else " ".join(f"{v * 1000:+.1f}" for v in o.residual_xyz_m)
        red = "" if o.rejected else " ".join(f"{v:.2f}" for v in o.redundancy)
        obs_rows.append(
            f"<tr{cls}><td>{e(str(o.frame))}</td><td>{e(str(o.target))}</td><td>{o.range_m:.3f}</td>"
            f"<td>{o.azimuth_deg:+.2f}</td><td>{o.elevation_deg:+.2f}</td><td>{_fmt(o.elevation_std_deg, 2)}</td>"
            f"<td>{'yes' if o.inside_aperture else 'NO'}{' (edge)' if o.at_bound else ''}</td>"
            f"<td>{o.residual_range_m * 1000:+.1f}</td><td>{o.residual_azimuth_deg:+.3f}</td><td>{rx}</td>"
            f"<td>{red}</td><td>{o.w_test:+.2f} ({o.w_component})</td>"
            f"<td>{'round %d' % o.rejection_round if o.rejected and o.rejection_round is not None else ''}</td></tr>")
    warn = "".join(f"<li>{e(w)}</li>" for w in result.warnings) or "<li>none</li>"
    rej = "".join(f"<li>{e(r.text())}</li>" for r in result.rejections) or "<li>none</li>"
    notes = "".join(f"<li>{e(n)}</li>" for n in result.notes)
    src = result.observation_set.source if result.observation_set is not None else ""
    corr_rows = "".join("<tr><th>%s</th>%s</tr>" % (LABELS[i], "".join(f"<td>{c:+.2f}</td>" for c in row))
                        for i, row in enumerate(result.correlation))
    views_html = "".join(f'<img alt="sonar views" src="data:image/png;base64,{v}">' for v in view_images)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>Opto-acoustic calibration report</title>
<style>
body{{font-family:sans-serif;max-width:1100px;margin:1em auto;padding:0 1em;color:#222}}
table{{border-collapse:collapse;margin:0.5em 0}} td,th{{border:1px solid #bbb;padding:2px 6px;text-align:right}}
th{{background:#eee}} tr.rej td{{color:#b00;background:#fee}} img{{max-width:100%}}
.warn li{{color:#8a4b00}} small{{color:#666}}
</style></head><body>
<h1>Opto-acoustic calibration: sonar to camera</h1>
<p><small>{e(datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC'))} &middot; source: {e(src)}</small></p>
<h2>Parameters (the paper's Table 4)</h2>
<table><tr><th>parameter</th><th>unit</th><th>value</th><th>std</th><th>paper value</th><th>paper std</th></tr>
{rows}</table>
<p><small>{e(paper_note)}. X_C = lambda R(omega, phi, kappa) P_S(rho, alpha, delta) + T,
R = Rx(omega) Ry(phi) Rz(kappa); stds = sqrt(diag(f (J^T P J)^-1)), f as below. The aperture bound on the
elevations is not used to shrink the stds.</small></p>
<h2>Adjustment</h2><ul>{''.join(f'<li>{e(s)}</li>' for s in summary_lines(result))}</ul>
{_vc_table(result)}
<h2>Warnings</h2><ul class="warn">{warn}</ul>
<h2>Rejections (w-test, critical value {result.options.critical_w:g})</h2><ul>{rej}</ul>
{f'<h2>Notes</h2><ul>{notes}</ul>' if notes else ''}
<h2>Correlation</h2>
<img alt="correlation heat map" src="data:image/png;base64,{images['correlation']}">
<table><tr><th></th>{''.join(f'<th>{x}</th>' for x in LABELS)}</tr>{corr_rows}</table>
<h2>Residuals</h2>
<img alt="residual plots" src="data:image/png;base64,{images['residuals']}">
<h2>Sonar views</h2>{f'<p><small>{e(views_note(result))}</small></p>' if views_note(result) else ''}{views_html}
<h2>Observations</h2>
<table><tr><th>frame</th><th>target</th><th>range m</th><th>azimuth deg</th><th>elevation deg</th><th>std deg</th>
<th>inside aperture</th><th>v range mm</th><th>v azimuth deg</th><th>v xyz mm</th>
<th>redundancy r, a, x, y, z</th><th>w-test</th><th>rejected</th></tr>
{''.join(obs_rows)}</table>
</body></html>
"""


def _text_pages(pdf: PdfPages, title: str, lines: list[str]) -> None:
    wrapped: list[str] = []
    for ln in lines:
        wrapped += textwrap.wrap(ln, 100, subsequent_indent="    ") or [""]
    per_page = 58
    for start in range(0, max(len(wrapped), 1), per_page):
        fig = Figure(figsize=(8.27, 11.69))
        fig.text(0.06, 0.96, title, fontsize=13, weight="bold", va="top")
        fig.text(0.06, 0.93, "\n".join(wrapped[start:start + per_page]), fontsize=8, va="top", family="monospace")
        pdf.savefig(fig)


def _pdf(result: CalibrationResult, path: Path, figures: list) -> None:
    with PdfPages(path) as pdf:
        fig = Figure(figsize=(8.27, 11.69))
        fig.text(0.06, 0.96, "Opto-acoustic calibration: sonar to camera", fontsize=14, weight="bold", va="top")
        ax = fig.add_axes((0.06, 0.62, 0.88, 0.3))
        ax.axis("off")
        tab = ax.table(cellText=[list(r) for r in table4_rows(result)],
                       colLabels=["parameter", "unit", "value", "std", "paper value", "paper std"], loc="upper center")
        tab.auto_set_font_size(False)
        tab.set_fontsize(9)
        tab.scale(1, 1.5)
        fig.text(0.06, 0.58, "\n".join(textwrap.fill(s, 105) for s in summary_lines(result)), fontsize=8, va="top")
        pdf.savefig(fig)
        for f in figures:
            pdf.savefig(f)
        lines = ["Rejections:"] + ([r.text() for r in result.rejections] or ["none"]) + ["", "Warnings:"] \
            + ([f"- {w}" for w in result.warnings] or ["none"])
        if result.notes:
            lines += ["", "Notes:"] + [f"- {n}" for n in result.notes]
        lines += ["", "Observations (frame, target, range m, azimuth deg, elevation deg, v range mm, "
                      "v azimuth deg, w, rejected):"]
        for o in result.observations:
            lines.append(f"{str(o.frame):>6} {str(o.target):>6} {o.range_m:8.3f} {o.azimuth_deg:+8.2f} "
                         f"{o.elevation_deg:+7.2f} {o.residual_range_m * 1000:+7.1f} {o.residual_azimuth_deg:+7.3f} "
                         f"{o.w_test:+6.2f} {'REJECTED' if o.rejected else ''}")
        _text_pages(pdf, "Rejections, warnings and observations", lines)
        d = pdf.infodict()
        d["Title"] = "Opto-acoustic calibration report"
        d["Creator"] = "oaworkstation"


def write_report(result: CalibrationResult, out_dir: str | Path,
                 sonar_views: list[SonarView] | None = None) -> tuple[Path, Path]:
    """Write out_dir/report.html and out_dir/report.pdf atomically; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if sonar_views is None and result.observation_set is not None:
        sonar_views = result.observation_set.sonar_views
    fig_c = _fig_correlation(result)
    fig_r = _fig_residuals(result)
    fig_v = _fig_views(result, sonar_views)
    html_path, pdf_path = out / "report.html", out / "report.pdf"
    parts = [html_path.with_name("report.html.part"), pdf_path.with_name("report.pdf.part")]
    try:
        images = {"correlation": _png(fig_c), "residuals": _png(fig_r)}
        view_images = [_png(f) for f in fig_v]
        parts[0].write_text(_html(result, images, view_images), encoding="utf-8")
        with open(parts[1], "wb") as fh:
            _pdf(result, fh, [fig_c, fig_r, *fig_v])  # type: ignore[arg-type]
        os.replace(parts[0], html_path)
        os.replace(parts[1], pdf_path)
    finally:
        for p in parts:
            if p.exists():
                p.unlink()
    return html_path, pdf_path
