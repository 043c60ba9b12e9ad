"""The seven-parameter adjustment: model, optimum, statistics, starts, snooping, bounds, warnings."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from oaworkstation.calibration.adjustment import PARAMETER_NAMES, CalibrationOptions, solve
from oaworkstation.calibration.observations import Observation, ObservationSet
from oaworkstation.calibration.replica import make_replica
from oaworkstation.geometry.rotations import matrix_to_opk, opk_to_matrix
from oaworkstation.geometry.sonar import polar_to_sonar, sonar_to_polar
from oaworkstation.sim.rig import Rig

DEG = np.array([1, 1, 1, 180 / math.pi, 180 / math.pi, 180 / math.pi, 1.0])


def _model(z: np.ndarray, n: int) -> np.ndarray:
    """Independent statement of the model: [rho_i, alpha_i, lam R P_S(u_i) + T] for z = [g, u]."""
    g, u = z[:7], z[7:].reshape(n, 3)
    r = opk_to_matrix(g[3], g[4], g[5])
    x = g[6] * polar_to_sonar(u[:, 0], u[:, 1], u[:, 2]) @ r.T + g[:3]
    return np.concatenate([u[:, :2], x], axis=1).reshape(-1)


def _dense(result, obs: ObservationSet, opt: CalibrationOptions):
    """Finite-difference Jacobian, weights and the solution vector of a result."""
    n = len(obs)
    arr = obs.arrays(opt.sigma_range_m, opt.sigma_azimuth_deg, opt.sigma_xyz_m)
    l_obs = np.concatenate([arr["range_m"][:, None], arr["azimuth_rad"][:, None], arr["xyz_m"]], axis=1).reshape(-1)
    sig = np.concatenate([arr["sigma_range_m"][:, None], arr["sigma_azimuth_rad"][:, None],
                          np.sqrt(np.einsum("nii->ni", arr["cov_xyz_m2"]))], axis=1).reshape(-1)
    g = result.parameters / DEG
    u = np.array([[o.range_m + o.residual_range_m, math.radians(o.azimuth_deg + o.residual_azimuth_deg),
                   math.radians(o.elevation_deg)] for o in result.observations])
    z = np.concatenate([g, u.reshape(-1)])
    jac = np.empty((5 * n, z.size))
    for k in range(z.size):
        h = 1e-7 * max(1.0, abs(z[k]))
        zp, zm = z.copy(), z.copy()
        zp[k] += h
        zm[k] -= h
        jac[:, k] = (_model(zp, n) - _model(zm, n)) / (2 * h)
    return z, jac, l_obs, sig


def test_noise_free_replica_recovers_the_truth_exactly():
    rep = make_replica(5, 4, sigma_range_m=0.0, sigma_azimuth_deg=0.0, sigma_xyz_m=0.0)
    res = solve(rep.observations)
    assert res.converged
    assert np.allclose(res.parameters[:3], rep.truth[:3], atol=1e-7)
    assert np.allclose(res.parameters[3:6], rep.truth[3:6], atol=1e-5)
    assert res.parameters[6] == pytest.approx(1.0, abs=1e-8)
    assert res.chi2 < 1e-6 and res.dof == 33 and not res.rejections
    # the elevations are the true ones
    s2c = Rig().sonar_to_camera
    for o, c2w in zip(res.observations, [p for p in rep.camera_to_world for _ in range(5)]):
        p_s = s2c.inverse().apply(np.asarray(o.xyz_m))
        assert o.elevation_deg == pytest.approx(math.degrees(sonar_to_polar(p_s)[2]), abs=1e-5)


def test_optimum_and_statistics_match_a_dense_independent_computation():
    rep = make_replica(11, 4)
    opt = CalibrationOptions(bound_elevations=False, reject_outliers=False, covariance_factor="aposteriori",
                             variance_components=False)
    res = solve(rep.observations, opt)
    z, jac, l_obs, sig = _dense(res, rep.observations, opt)
    n = len(rep.observations)
    v = _model(z, n) - l_obs
    v[1::5] = (v[1::5] + np.pi) % (2 * np.pi) - np.pi
    p = 1.0 / sig ** 2
    # the optimum: gradient of v'Pv vanishes, and scipy's least_squares from the truth agrees
    grad = jac.T @ (p * v)
    assert np.max(np.abs(grad)) < 1e-4 * np.max(np.abs(jac.T * p).sum(axis=1))
    z0 = np.concatenate([rep.truth / DEG, np.stack([l_obs[0::5], l_obs[1::5], np.zeros(n)], 1).reshape(-1)])
    ref = least_squares(lambda zz: (_model(zz, n) - l_obs) / sig, z0, method="lm", xtol=1e-14, ftol=1e-14)
    assert np.allclose(ref.x[:3], z[:3], atol=1e-6)
    assert np.allclose(ref.x[3:7], z[3:7], atol=1e-5)
    assert 2 * ref.cost == pytest.approx(res.chi2, rel=1e-8)
    # covariance, redundancy numbers and w-tests from the dense normal equations
    nmat = jac.T @ (p[:, None] * jac)
    q = np.linalg.inv(nmat)
    s02 = (v * p) @ v / (5 * n - z.size)
    assert res.dof == 5 * n - z.size == 2 * n - 7
    assert res.variance_factor == pytest.approx(s02, rel=1e-6)
    cov = s02 * q[:7, :7] * np.outer(DEG, DEG)
    assert np.allclose(res.covariance, cov, rtol=1e-4, atol=1e-12)
    assert np.allclose(res.stds, np.sqrt(np.diag(cov)), rtol=1e-4)
    corr = cov / np.outer(np.sqrt(np.diag(cov)), np.sqrt(np.diag(cov)))
    assert np.allclose(res.correlation, corr, atol=1e-4)
    qvv = np.diag(1 / p) - jac @ q @ jac.T
    r = np.diag(qvv) * p
    red = np.array([o.redundancy for o in res.observations]).reshape(-1)
    assert np.allclose(red, r, atol=1e-5)
    assert red.sum() == pytest.approx(res.dof, abs=1e-6)
    w = v / np.sqrt(np.diag(qvv))
    ws = np.array([o.w_tests for o in res.observations]).reshape(-1)
    assert np.allclose(ws[r > 1e-3], w[r > 1e-3], rtol=1e-3, atol=1e-3)
    el_std = np.sqrt(s02 * np.diag(q)[7 + 2::3])
    assert np.allclose([o.elevation_std_deg for o in res.observations], np.degrees(el_std), rtol=1e-3)


def test_photogrammetric_frame_gives_omega_near_minus_90_and_the_same_transform():
    rep_cv = make_replica(4, 4, convention="opencv")
    rep_ph = make_replica(4, 4, convention="photogrammetric")
    cv, ph = solve(rep_cv.observations), solve(rep_ph.observations)
    assert cv.value("omega_deg") == pytest.approx(90.3, abs=4 * cv.std("omega_deg"))
    assert ph.value("omega_deg") == pytest.approx(-89.7, abs=4 * ph.std("omega_deg"))
    assert rep_ph.truth[3] == pytest.approx(-89.7) and rep_ph.truth[1] == pytest.approx(0.164)
    a, b = cv.sonar_to_camera, ph.sonar_to_camera_opencv()
    assert np.allclose(a.rotation, b.rotation, atol=1e-7) and np.allclose(a.translation, b.translation, atol=1e-8)
    assert np.allclose(cv.stds, ph.stds, rtol=1e-4)
    assert "photogrammetric" in ph.to_json()["convention"]


def test_fix_scale():
    rep = make_replica(6, 4)
    res = solve(rep.observations, CalibrationOptions(fix_scale=True))
    assert res.value("scale") == 1.0 and res.std("scale") == 0.0 and res.dof == 2 * 20 - 6
    assert np.all(res.correlation[6, :6] == 0) and res.correlation[6, 6] == 1
    free = solve(rep.observations)
    assert res.std("tz_m") < free.std("tz_m")  # tz and scale are correlated: fixing one helps the other


def test_converges_from_100_random_initial_rotations():
    rep = make_replica(1, 4)
    ref = solve(rep.observations)
    rng = np.random.default_rng(7)
    bad = []
    for k in range(100):
        r = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        init = [*rng.uniform(-1, 1, 3), *np.degrees(matrix_to_opk(r)), rng.uniform(0.5, 2.0)]
        # multi_start=False: only the given start, no closed-form help
        res = solve(rep.observations, CalibrationOptions(initial=init, multi_start=False))
        d = np.abs(res.parameters - ref.parameters)
        if not (res.chi2 == pytest.approx(ref.chi2, rel=1e-7) and np.all(d[:3] < 1e-5) and np.all(d[3:6] < 1e-3)):
            bad.append((k, init, d))
    assert not bad, bad[:3]


def test_gross_error_is_found_and_rejected_small_monte_carlo():
    """30 seeds (the slow test runs 200): a 10-sigma range or azimuth error is the rejected row."""
    found = 0
    n = 30
    for seed in range(n):
        comp = "range" if seed % 2 else "azimuth"
        rep = make_replica(100 + seed, 4, gross_error_sigmas=10.0, gross_error_component=comp)
        res = solve(rep.observations)
        bad = rep.observations.observations[rep.gross_error_index]
        hit = [o for o in res.observations if o.rejected and (o.frame, o.target) == (bad.frame, bad.target)]
        found += bool(hit)
        if hit:
            assert abs(hit[0].w_test) > 3.29 and hit[0].rejection_round == 1
            js = res.to_json()["observations"][rep.gross_error_index]
            assert js["rejected"] is True
    assert found >= 28  # >= 93 % at this sample size (the slow test demands >= 95 % of 200)


def test_truth_within_three_sigma_small_monte_carlo():
    """30 seeds: each parameter's truth inside +-3 sigma in >= 28 of 30 (slow test: >= 98 % of 200)."""
    inside = np.zeros(7)
    n = 30
    for seed in range(n):
        rep = make_replica(1000 + seed, 4)
        res = solve(rep.observations)
        inside += np.abs(res.parameters - rep.truth) <= 3 * res.stds
    assert np.all(inside >= 28), dict(zip(PARAMETER_NAMES, inside))


def test_spread_views_tighten_the_stds():
    stds_paper = np.median([solve(make_replica(s, 4, "paper").observations).stds for s in range(6)], axis=0)
    stds_spread = np.median([solve(make_replica(s, 10, "spread").observations).stds for s in range(6)], axis=0)
    assert np.all(stds_spread[:3] <= 0.0105)  # translation <= 1 cm (1.05: six seeds)
    assert stds_spread[5] <= 0.3  # kappa
    # omega and phi are only observable through tan(elevation) * sin/cos(azimuth) shifts in azimuth
    # (see the report); they improve by a large factor but not to 0.3 deg with five clustered targets
    assert stds_spread[3] < 0.5 * stds_paper[3] and stds_spread[4] < 0.6 * stds_paper[4]


def test_elevations_are_bounded_and_checked():
    rep = make_replica(2, 4)
    rows = list(rep.observations.observations)
    s2c = Rig().sonar_to_camera
    # move target 3 of frame 2 to 16 deg elevation on its own (range, azimuth) arc: outside the aperture
    k = 7
    o = rows[k]
    p_s = polar_to_sonar(o.range_m, math.radians(o.azimuth_deg), math.radians(16.0))
    rows[k] = Observation(o.frame, o.target, o.range_m, o.azimuth_deg, tuple(s2c.apply(p_s)))
    obs = ObservationSet(rows)
    res = solve(obs, CalibrationOptions(reject_outliers=False))
    half = res.options.vertical_aperture_deg / 2
    assert all(abs(x.elevation_deg) <= half + 1e-9 for x in res.observations)
    assert res.observations[k].at_bound and res.observations[k].elevation_deg == pytest.approx(half)
    assert any("aperture edge" in w and f"frame {o.frame}, target {o.target}" in w for w in res.warnings)
    free = solve(obs, CalibrationOptions(reject_outliers=False, bound_elevations=False))
    assert not free.observations[k].inside_aperture


def test_weak_geometry_warnings_name_the_views():
    res = solve(make_replica(1, 4, "paper").observations)
    text = " ".join(res.warnings)
    assert "omega is strongly correlated with the unknown elevations" in text
    assert "tilt" in text and "height" in text
    assert res.elevation_correlation["omega"] > 0.9
    js = res.to_json()
    # the keys other tools read stay; variance components, clock offset and plate onsets were added
    assert set(js) == {"parameters", "sigma0", "dof", "chi2_test_passed", "correlation", "observations",
                       "warnings", "convention", "variance_components", "variance_components_used",
                       "variance_components_note", "clock_offset", "plate_onsets"}
    assert list(js["parameters"]) == list(PARAMETER_NAMES)
    assert set(js["observations"][0]) == {"frame", "target", "elevation_deg", "residual_range_m",
                                          "residual_azimuth_deg", "w_test", "rejected"}
    assert js["warnings"] == res.warnings and len(js["correlation"]) == 7


def test_chi_square_test_detects_wrong_sigmas():
    rep = make_replica(3, 10, "spread")
    assert solve(rep.observations).chi2_test_passed
    tight = solve(rep.observations, CalibrationOptions(sigma_range_m=0.001, sigma_azimuth_deg=0.05,
                                                       sigma_xyz_m=0.0008, reject_outliers=False))
    assert not tight.chi2_test_passed and tight.variance_factor > 3
    assert any("variance factor test failed" in w for w in tight.warnings)


def test_conservative_covariance_factor():
    rep = make_replica(12, 4, sigma_range_m=0.001, sigma_azimuth_deg=0.075, sigma_xyz_m=0.00075)
    # the a-priori weights alone (variance components would re-weight to s0^2 = 1)
    cons = solve(rep.observations, CalibrationOptions(variance_components=False))  # 4x too pessimistic: s0^2 ~ 1/16
    post = solve(rep.observations, CalibrationOptions(covariance_factor="aposteriori", variance_components=False))
    assert cons.variance_factor < 0.2 and cons.covariance_factor == 1.0
    assert post.covariance_factor == pytest.approx(post.variance_factor)
    assert np.allclose(post.stds, cons.stds * math.sqrt(post.variance_factor), rtol=1e-6)
    assert np.allclose(post.parameters, cons.parameters)
