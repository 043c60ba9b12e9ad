"""The adjustment's additions: plate-onset rows, the clock offset, variance components, predicted covariance."""

from __future__ import annotations

import numpy as np
import pytest

from oaworkstation.calibration.adjustment import CalibrationOptions, predicted_covariance, solve
from oaworkstation.calibration.replica import make_replica
from oaworkstation.sim.rig import Rig


@pytest.mark.parametrize("seed", [0, 1])
def test_plate_onsets_pin_omega_and_phi(seed: int) -> None:
    with_plate = make_replica(seed, 10, "spread", onset_beams=40, onset_elevation_deg=-9.4)
    plain = solve(make_replica(seed, 10, "spread").observations)
    res = solve(with_plate.observations)
    assert res.plate is not None and res.plate.used >= 300 and res.plate.frames == 10
    # the edge elevation is an unknown: found where the replica put it
    assert abs(res.plate.onset_elevation_deg + 9.4) <= 3 * res.plate.onset_elevation_std_deg
    assert res.stds[3] <= 0.3 and res.stds[4] <= 0.3  # omega, phi
    assert res.stds[3] < plain.stds[3] / 5 and res.stds[4] < plain.stds[4] / 3
    assert np.all(np.abs(res.parameters - with_plate.truth) <= 3.5 * res.stds)
    js = res.to_json()
    assert js["plate_onsets"]["used"] == res.plate.used
    assert js["plate_onsets"]["onset_elevation_deg"]["value"] == pytest.approx(res.plate.onset_elevation_deg)


def test_plate_onsets_agree_in_both_conventions() -> None:
    a = solve(make_replica(3, 8, "spread", onset_beams=30).observations)
    b = solve(make_replica(3, 8, "spread", onset_beams=30, convention="photogrammetric").observations)
    # the same noise draws: the same sonar in the other camera frame (omega differs by 180 deg)
    assert a.plate is not None and b.plate is not None
    assert b.plate.onset_elevation_deg == pytest.approx(a.plate.onset_elevation_deg, abs=1e-6)
    assert np.allclose(a.stds, b.stds, rtol=1e-4, atol=1e-9)


def test_a_gross_onset_is_rejected() -> None:
    rep = make_replica(4, 8, "spread", onset_beams=30)
    rows = list(rep.observations.plate_onsets)
    from dataclasses import replace
    rows[17] = replace(rows[17], range_m=rows[17].range_m + 0.2)
    obs = replace(rep.observations, plate_onsets=rows)
    res = solve(obs)
    assert res.plate is not None and res.plate.rejected >= 1
    assert res.plate.used == len(rows) - res.plate.rejected


def test_clock_offset_is_recovered_from_moving_rows() -> None:
    errs = []
    for seed in range(4):
        rep = make_replica(seed, 8, "spread", moving=True, clock_offset_s=0.08)
        res = solve(rep.observations, CalibrationOptions(estimate_clock_offset=True))
        assert res.clock_offset_s is not None and res.clock_offset_std_s is not None
        assert res.moving_observations == 40
        assert abs(res.clock_offset_s - 0.08) <= 3.5 * res.clock_offset_std_s
        assert np.all(np.abs(res.parameters - rep.truth) <= 3.5 * res.stds)
        errs.append(res.clock_offset_s - 0.08)
    assert np.sqrt(np.mean(np.square(errs))) < 0.02
    # not asked for, or no velocities: no eighth parameter
    rep = make_replica(0, 8, "spread", moving=True, clock_offset_s=0.0)
    assert solve(rep.observations).clock_offset_s is None
    still = solve(make_replica(0, 8, "spread").observations, CalibrationOptions(estimate_clock_offset=True))
    assert still.clock_offset_s is None and any("clock offset not estimated" in n for n in still.notes)
    js = still.to_json()["clock_offset"]
    assert js == {"estimated": False, "value_s": None, "std_s": None, "moving_observations": 0}


def test_variance_components_find_the_true_sigmas() -> None:
    true = {"range": 0.002, "azimuth": 0.15, "target": 0.0015}
    ratios: dict[str, list[float]] = {k: [] for k in true}
    for seed in range(3):
        rep = make_replica(seed, 12, "spread", sigma_range_m=true["range"], sigma_azimuth_deg=true["azimuth"],
                           sigma_xyz_m=true["target"])
        res = solve(rep.observations)  # a-priori 4 mm, 0.3 deg, 3 mm: twice too pessimistic
        assert not res.chi2_test_passed  # the a-priori test sees it
        assert res.variance_components_used
        comps = {v.group: v for v in res.variance_components}
        for k, s in true.items():
            assert comps[k].estimable and comps[k].a_priori == pytest.approx(2 * s)
            assert abs(comps[k].estimated - s) <= 3 * comps[k].std
            ratios[k].append(comps[k].estimated / s)
        # the stds follow the data, not the a-priori sigmas
        apriori = solve(rep.observations, CalibrationOptions(variance_components=False))
        assert np.all(res.stds[:6] < apriori.stds[:6])
    for k, r in ratios.items():
        assert 0.7 < np.mean(r) < 1.3, (k, r)


def test_variance_components_need_redundancy() -> None:
    res = solve(make_replica(2, 2, "paper").observations, CalibrationOptions(vce_min_redundancy=50))
    assert not res.variance_components_used and "too little redundancy" in res.variance_components_note
    assert res.to_json()["variance_components_used"] is False


def test_predicted_covariance_is_the_solve_covariance_of_exact_data() -> None:
    rep = make_replica(3, 6, "spread", sigma_range_m=1e-7, sigma_azimuth_deg=1e-6, sigma_xyz_m=1e-7,
                       onset_beams=20, sigma_onset_m=1e-7)
    opts = CalibrationOptions(variance_components=False, covariance_factor="aposteriori")
    res = solve(rep.observations, CalibrationOptions(variance_components=False))  # factor max(s0^2, 1) = 1
    cov = predicted_covariance(rep.observations, opts, rep.truth)
    assert np.allclose(np.sqrt(np.diag(cov)), res.stds, rtol=1e-3)


def _jittered_edge_replica(seed: int, jitter_deg: float):
    """10 spread views whose onsets each refer to their own edge elevation, -10 + N(0, jitter) deg."""
    from dataclasses import replace

    base = make_replica(seed, 10, "spread")
    rng = np.random.default_rng(seed)
    rows = []
    for j in range(10):
        r = make_replica(seed, 10, "spread", onset_beams=40, onset_elevation_deg=-10 + rng.normal(0, jitter_deg))
        rows += [o for o in r.observations.plate_onsets if o.frame == j + 1]
    return base, replace(base.observations, plate_onsets=rows)


def test_one_edge_elevation_per_view_absorbs_its_spread() -> None:
    shared_inside = []
    for seed in (20_000, 20_001):
        base, obs = _jittered_edge_replica(seed, 0.5)
        res = solve(obs)  # per view (the default)
        assert res.plate is not None and len(res.plate.per_view_elevation_deg) == 10
        assert np.all(np.abs(res.parameters - base.truth) <= 3 * res.stds), (res.parameters - base.truth) / res.stds
        assert res.stds[3] <= 0.3 and res.stds[4] <= 0.3
        shared = solve(obs, CalibrationOptions(onset_elevation_per_view=False))
        shared_inside.append(bool(np.all(np.abs(shared.parameters - base.truth) <= 3 * shared.stds)))
    assert not all(shared_inside)  # one shared elevation turns the spread into a bias


def test_report_shows_the_new_keys_and_skips_moving_views(tmp_path) -> None:
    from oaworkstation.calibration.report import write_report

    rep = make_replica(5, 6, "spread", moving=True, clock_offset_s=0.08, onset_beams=20)
    res = solve(rep.observations, CalibrationOptions(estimate_clock_offset=True))
    write_report(res, tmp_path)
    html = (tmp_path / "report.html").read_text()
    assert "Variance components" in html and "sonar-camera clock offset" in html
    assert "plate echo onsets" in html
    assert "0 of 6 frames drawn (6 moving frames of the clock-offset estimate are not drawn)" in html


def _onsets_with_correlated_errors(rep, rho: float, sigma_m: float, rng: np.random.Generator):
    """The replica's exact onset rows plus errors that neighbouring beams of a view share
    (first order autoregressive in bearing order, like the plate's texture under the beam edge)."""
    from dataclasses import replace

    rows = list(rep.observations.plate_onsets)
    out = []
    for frame in sorted({r.frame for r in rows}):
        view = sorted((r for r in rows if r.frame == frame), key=lambda r: r.bearing_deg)
        err = np.empty(len(view))
        err[0] = rng.normal(0.0, sigma_m)
        for k in range(1, len(view)):
            err[k] = rho * err[k - 1] + np.sqrt(1.0 - rho ** 2) * rng.normal(0.0, sigma_m)
        out += [replace(r, range_m=r.range_m + float(e)) for r, e in zip(view, err)]
    return replace(rep.observations, plate_onsets=out)


def _onsets_on_tilted_planes(rep, tilt_deg: float, rng: np.random.Generator, shared_deg: float = 0.0):
    """The replica's onset rows, each view's plate plane given tilted by its own random small rotation
    (about the plate point under the sonar): the whole view's onsets err as one, the way a fan-wide
    patch of the plate's texture makes them. ``shared_deg``: a tilt every view shares on top (the
    same plate under every view's beam edge)."""
    from dataclasses import replace

    from oaworkstation.geometry.rotations import opk_to_matrix

    sonar_in_camera = np.asarray(Rig().sonar_to_camera.translation, float)
    shared = opk_to_matrix(*np.radians(rng.normal(0.0, shared_deg, 3)))
    out = []
    for frame in sorted({r.frame for r in rep.observations.plate_onsets}):
        tilt = shared @ opk_to_matrix(*np.radians(rng.normal(0.0, tilt_deg, 3)))
        for r in (r for r in rep.observations.plate_onsets if r.frame == frame):
            n = np.asarray(r.plane_normal, float)
            foot = sonar_in_camera - (n @ sonar_in_camera - r.plane_offset_m) * n  # on the plane
            n_t = tilt @ n
            out.append(replace(r, plane_normal=tuple(float(x) for x in n_t), plane_offset_m=float(n_t @ foot)))
    return replace(rep.observations, plate_onsets=out)


def test_views_tilted_plates_widen_the_rotation_stds_to_the_true_spread() -> None:
    # each view's plane 0.2 deg off about each axis, onsets with 10 mm noise: taken as independent
    # rows, the omega and phi errors are 2.4 and 3.3 x their stds (measured on these 20 seeds)
    z, tilt = [], []
    for seed in range(20):
        rep = make_replica(700 + seed, 10, "spread", onset_beams=40, sigma_onset_m=0.01)
        res = solve(_onsets_on_tilted_planes(rep, 0.2, np.random.default_rng(seed)),
                    CalibrationOptions(sigma_onset_m=0.01, onset_elevation_per_view=True))
        assert res.plate is not None
        z.append((res.parameters - rep.truth) / res.stds)
        tilt.append(res.plate.view_tilt_deg)
    z_sd = np.array(z).std(axis=0)
    assert 0.12 <= np.median(tilt) <= 0.28, tilt
    assert z_sd[3] <= 1.4 and z_sd[4] <= 1.4, z_sd  # omega, phi: the spread the stds claim
    assert res.to_json()["plate_onsets"]["view_tilt_deg"] == pytest.approx(res.plate.view_tilt_deg)
    # untilted planes: no tilt found worth the name
    rep = make_replica(800, 10, "spread", onset_beams=40, sigma_onset_m=0.01)
    res = solve(_onsets_on_tilted_planes(rep, 0.0, np.random.default_rng(0)),
                CalibrationOptions(sigma_onset_m=0.01, onset_elevation_per_view=True))
    assert res.plate is not None and res.plate.view_tilt_deg <= 0.05


def test_a_tilt_all_views_share_is_in_the_rotation_stds(monkeypatch) -> None:
    # every view's plane off by its own 0.2 deg and by 0.2 deg more that all views share: the shared
    # part leaves no trace in the residuals, so only the assumed share keeps phi's std honest
    # (20 seeds, phi error / std spread: 0.93 with it, 1.48 without it)
    import oaworkstation.calibration.adjustment as adjustment

    def z_spread() -> tuple[np.ndarray, dict]:
        """The error / std spread over 20 seeds, and the first seed's plate_onsets JSON."""
        z, first = [], None
        for seed in range(20):
            rep = make_replica(700 + seed, 10, "spread", onset_beams=40, sigma_onset_m=0.01)
            obs = _onsets_on_tilted_planes(rep, 0.2, np.random.default_rng(seed), shared_deg=0.2)
            res = solve(obs, CalibrationOptions(sigma_onset_m=0.01, onset_elevation_per_view=True))
            z.append((res.parameters - rep.truth) / res.stds)
            first = first or res.to_json()["plate_onsets"]
        return np.array(z).std(axis=0), first

    with_share, summary = z_spread()
    assert with_share[3] <= 1.25 and with_share[4] <= 1.25, with_share
    assert summary["shared_tilt_deg"] == pytest.approx(summary["view_tilt_deg"]) and summary["shared_tilt_deg"] > 0
    monkeypatch.setattr(adjustment, "SHARED_TILT_SHARE", 0.0)
    assert z_spread()[0][4] >= 1.3  # without the shared tilt phi's std claims too much


def test_correlated_onset_errors_widen_the_stds_to_the_true_spread() -> None:
    # 40 onsets per view whose errors are correlated 0.7 beam to beam: taken as independent, the
    # stds of omega and phi would be about 1.6 x too small (truth outside 3 sigma far too often)
    z, inflation = [], []
    for seed in range(20):
        rep = make_replica(500 + seed, 10, "spread", onset_beams=40, sigma_onset_m=1e-9)
        res = solve(_onsets_with_correlated_errors(rep, 0.7, 0.01, np.random.default_rng(seed)))
        assert res.plate is not None
        z.append((res.parameters - rep.truth) / res.stds)
        inflation.append(res.plate.std_inflation)
        # measured after each view's tilt patterns are taken out of the residuals, which removes the
        # smoothest part of an autoregressive error (and that part is counted as the views' tilts)
        assert 0.35 <= res.plate.residual_correlation <= 0.8
    z_sd = np.array(z).std(axis=0)
    assert np.median(inflation) >= 1.3
    assert z_sd[3] <= 1.4 and z_sd[4] <= 1.4, z_sd  # omega, phi: the spread the stds claim
    # independent onset errors: no correlation to correct, and where no tilt is found nothing widens;
    # a tilt at the noise's level (seed 2: 0.023 deg) is taken as shared too and widens the rotation
    # stds a little (x 1.22 measured; it was x 1.07 before the shared tilt)
    for seed in range(3):
        rep = make_replica(600 + seed, 10, "spread", onset_beams=40, sigma_onset_m=1e-9)
        res = solve(_onsets_with_correlated_errors(rep, 0.0, 0.01, np.random.default_rng(seed)))
        assert res.plate is not None and res.plate.residual_correlation <= 0.1 and res.plate.view_tilt_deg <= 0.05
        assert res.plate.std_inflation <= (1.0 + 1e-6 if res.plate.view_tilt_deg == 0 else 1.3)
    assert res.to_json()["plate_onsets"]["std_inflation"] == pytest.approx(res.plate.std_inflation)
