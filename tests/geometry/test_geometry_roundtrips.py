"""Property tests of the geometry core: every forward/inverse pair round-trips."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from oaworkstation.geometry.camera import CameraIntrinsics, pixel_rays, project
from oaworkstation.geometry.rotations import (
    OPENCV_FROM_PHOTOGRAMMETRIC,
    is_rotation,
    matrix_to_opk,
    opk_to_matrix,
    rot_x,
    rot_y,
    rot_z,
)
from oaworkstation.geometry.sonar import elevation_arc, fan_xy, oculus_like_bearings, polar_to_sonar, sonar_to_polar
from oaworkstation.geometry.transforms import Transform, invert_matrix, transform_points
from oaworkstation.geometry.triangulation import triangulate_rays, triangulate_stereo

angle = st.floats(-np.pi, np.pi, allow_nan=False)
half_angle = st.floats(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3, allow_nan=False)
coord = st.floats(-10, 10, allow_nan=False)


@given(angle, half_angle, angle)
def test_opk_round_trip(omega, phi, kappa):
    r = opk_to_matrix(omega, phi, kappa)
    assert is_rotation(r)
    back = opk_to_matrix(*matrix_to_opk(r))
    np.testing.assert_allclose(back, r, atol=1e-9)


def test_opk_is_rx_ry_rz_in_that_order():
    w, p, k = 0.3, -0.7, 1.9
    np.testing.assert_allclose(opk_to_matrix(w, p, k), rot_x(w) @ rot_y(p) @ rot_z(k))
    np.testing.assert_allclose(rot_x(np.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    assert matrix_to_opk(opk_to_matrix(10, 20, 30, degrees=True), degrees=True) == pytest.approx((10, 20, 30))


def test_opk_gimbal_lock_still_reconstructs():
    r = opk_to_matrix(0.4, np.pi / 2, 0.3)
    np.testing.assert_allclose(opk_to_matrix(*matrix_to_opk(r)), r, atol=1e-9)


def test_paper_omega_sign_between_conventions():
    # Sonar looking where the camera looks: omega -90 photogrammetric, +90 OpenCV (geometry.md).
    r_ph = opk_to_matrix(-90, 0, 0, degrees=True)
    r_cv = OPENCV_FROM_PHOTOGRAMMETRIC @ r_ph
    assert matrix_to_opk(r_cv, degrees=True)[0] == pytest.approx(90.0)
    np.testing.assert_allclose(r_cv @ [0, 1, 0], [0, 0, 1], atol=1e-12)  # boresight -> camera z


@given(angle, half_angle, angle, coord, coord, coord, st.floats(0.1, 10), coord, coord, coord)
def test_transform_inverse_and_compose(w, p, k, x, y, z, s, px, py, pz):
    a = Transform.from_opk(w, p, k, [x, y, z], s)
    b = Transform.from_opk(k, -p, w, [z, x, y], 1.0)
    pt = np.array([px, py, pz])
    np.testing.assert_allclose(a.inverse().apply(a.apply(pt)), pt, atol=1e-7 * max(1, s, 1 / s) * 20)
    np.testing.assert_allclose((a @ b).apply(pt), a.apply(b.apply(pt)), atol=1e-7 * 20 * max(1, s))
    np.testing.assert_allclose(invert_matrix(a.matrix) @ a.matrix, np.eye(4), atol=1e-8 * 20 * max(1, s, 1 / s))
    np.testing.assert_allclose(transform_points(a.matrix, pt), a.apply(pt), atol=1e-9 * 100 * max(1, s))
    c = Transform.from_matrix(a.matrix)
    assert c.scale == pytest.approx(s)
    assert Transform.from_dict(a.to_dict()).matrix == pytest.approx(a.matrix, abs=1e-9)


def test_transform_rejects_bad_input():
    with pytest.raises(ValueError):
        Transform(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError):
        Transform(np.eye(3), [0, 0, 0], scale=0.0)


@given(st.floats(0.05, 120), st.floats(-1.4, 1.4), st.floats(-0.5, 0.5))
def test_sonar_eq1_round_trip(rng, az, el):
    p = polar_to_sonar(rng, az, el)
    r2, a2, e2 = sonar_to_polar(p)
    assert r2 == pytest.approx(rng, rel=1e-12)
    assert a2 == pytest.approx(az, abs=1e-12)
    assert e2 == pytest.approx(el, abs=1e-12)


def test_sonar_eq1_axes_and_fan():
    np.testing.assert_allclose(polar_to_sonar(2.0, 0, 0), [0, 2, 0], atol=1e-12)  # boresight +Y
    np.testing.assert_allclose(polar_to_sonar(2.0, np.pi / 2, 0), [2, 0, 0], atol=1e-12)  # +azimuth -> +X
    np.testing.assert_allclose(polar_to_sonar(2.0, 0, np.pi / 2), [0, 0, 2], atol=1e-12)  # +elevation up
    # eq. 1, not the seed's eq. 2 typo: the x component is rho cos(delta) sin(alpha)
    x = polar_to_sonar(1.5, 0.4, 0.2)[0]
    assert x == pytest.approx(1.5 * np.cos(0.2) * np.sin(0.4))
    fx, fy = fan_xy(2.0, 0.3)
    assert (fx, fy) == pytest.approx((2 * np.sin(0.3), 2 * np.cos(0.3)))
    arc = elevation_arc(2.0, 0.1, 20.0, n=11)
    r, a, e = sonar_to_polar(arc)
    np.testing.assert_allclose(r, 2.0)
    np.testing.assert_allclose(a, 0.1, atol=1e-12)
    assert np.degrees(e).min() == pytest.approx(-10) and np.degrees(e).max() == pytest.approx(10)


def test_bearings_are_asin_spaced():
    b = oculus_like_bearings(256, 60.0)
    assert b[0] == pytest.approx(-30) and b[-1] == pytest.approx(30)
    steps = np.diff(b)
    assert steps[0] > steps[len(steps) // 2]  # wider at the edges, like the real table
    np.testing.assert_allclose(np.diff(np.sin(np.radians(b))), np.diff(np.sin(np.radians(b)))[0], rtol=1e-9)


CAM = CameraIntrinsics(352.0, 351.0, 338.5, 186.3, 672, 376, (0.105, 0.03, 0.0003, -0.0002, 0.0))


@settings(max_examples=60)
@given(st.floats(-0.8, 0.8), st.floats(-0.45, 0.45), st.floats(0.3, 8.0))
def test_projection_and_rays_round_trip(x, y, z):
    p = np.array([[x * z, y * z, z]])
    px = project(p, CAM)
    ray = pixel_rays(px, CAM)[0]
    np.testing.assert_allclose(ray, p[0] / np.linalg.norm(p[0]), atol=1e-9)


def test_projection_matches_opencv():
    import cv2

    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-0.5, 0.5, 50), rng.uniform(1, 5, 50)])
    ours = project(pts, CAM)
    theirs, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), CAM.matrix, CAM.dist_coeffs)
    np.testing.assert_allclose(ours, theirs.reshape(-1, 2), atol=1e-9)
    assert np.isnan(project(np.array([[0, 0, -1.0]]), CAM)).all()  # behind the camera


@settings(max_examples=40)
@given(st.floats(-1.0, 1.0), st.floats(-0.5, 0.5), st.floats(0.5, 6.0))
def test_stereo_triangulation_round_trip(x, y, z):
    rot = opk_to_matrix(0.002, -0.003, 0.001)
    t = np.array([-0.12, 0.0002, -0.0004])
    right = CameraIntrinsics(353.0, 352.5, 336.9, 185.2, 672, 376, (0.098, 0.034, 0.0001, 0.0003, 0.0))
    p_left = np.array([[x, y, z]])
    p_right = p_left @ rot.T + t
    est = triangulate_stereo(project(p_left, CAM), project(p_right, right), CAM, right, rot, t)
    np.testing.assert_allclose(est[0], p_left[0], atol=1e-6 * z * z)


def test_multi_ray_triangulation():
    target = np.array([1.0, 2.0, 0.5])
    origins = np.array([[0, 0, 1.0], [2, 0, 1.0], [1, 4, 1.5], [0, 3, 0.2]])
    point, inv = triangulate_rays(origins, target - origins)
    np.testing.assert_allclose(point, target, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(inv) > 0)
