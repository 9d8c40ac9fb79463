"""Property tests of geometry/: round trips, manifold membership, scipy agreement, θ ≈ 0 and π."""

import numpy as np
import pytest
import scipy.linalg as sl
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from geocbf_gym.geometry import s2, so3

vectors = arrays(np.float64, 3, elements=st.floats(-10, 10, allow_nan=False))
ANGLES = [0.0, 1e-12, 1e-8, 1e-5, 1e-3, 0.3, 1.0, 2.0, 3.0, np.pi - 1e-3, np.pi - 1e-6, np.pi - 1e-9, np.pi]


def _unit(x):
    n = np.linalg.norm(x)
    return None if n < 1e-6 else x / n


@given(vectors, vectors)
def test_hat_is_cross_product_and_vee_inverts_it(x, y):
    np.testing.assert_allclose(so3.hat(x) @ y, np.cross(x, y), atol=1e-12)
    np.testing.assert_array_equal(so3.vee(so3.hat(x)), x)
    np.testing.assert_allclose(so3.cross(x, y), np.cross(x, y), atol=1e-12)


@settings(max_examples=300)
@given(vectors)
def test_exp_matches_scipy_expm_and_lies_on_so3(w):
    R = so3.exp(w)
    np.testing.assert_allclose(R, sl.expm(so3.hat(w)), atol=1e-12)
    assert so3.orthogonality_error(R) < 1e-14
    assert abs(np.linalg.det(R) - 1.0) < 1e-14


@pytest.mark.parametrize("theta", ANGLES)
def test_log_inverts_exp_at_every_angle(theta):
    rng = np.random.default_rng(int(theta * 1e6) % 1000)
    for _ in range(20):
        n = _unit(rng.normal(size=3))
        w = theta * n
        R = so3.exp(w)
        w_back = so3.log(R)
        if theta < np.pi - 1e-6:
            np.testing.assert_allclose(w_back, w, atol=2e-15 + 1e-12 * theta)
        else:
            # At θ = π both ±w are logarithms; the result must still reproduce R.
            assert min(np.abs(w_back - w).max(), np.abs(w_back + w).max()) < 1e-7
        np.testing.assert_allclose(so3.exp(w_back), R, atol=1e-14)
        assert np.linalg.norm(w_back) <= np.pi + 1e-15


@pytest.mark.parametrize("theta", [0.2, 1.0, 2.5, 3.0])
def test_log_matches_scipy_logm_away_from_pi(theta):
    rng = np.random.default_rng(7)
    n = _unit(rng.normal(size=3))
    R = so3.exp(theta * n)
    np.testing.assert_allclose(so3.hat(so3.log(R)), np.real(sl.logm(R)), atol=1e-10)


def test_log_of_small_angle_keeps_relative_precision():
    w = np.array([3e-9, -1e-9, 2e-9])
    np.testing.assert_allclose(so3.log(so3.exp(w)), w, rtol=1e-7)


def test_batched_exp_log_match_single_calls():
    rng = np.random.default_rng(3)
    w = rng.normal(size=(5, 4, 3))
    w[0, 0] = 0.0
    w[1, 1] *= np.pi / np.linalg.norm(w[1, 1])
    R = so3.exp(w)
    assert R.shape == (5, 4, 3, 3)
    for idx in np.ndindex(5, 4):
        np.testing.assert_allclose(R[idx], so3.exp(w[idx]), atol=1e-15)
    np.testing.assert_allclose(so3.exp(so3.log(R)), R, atol=1e-13)


@given(arrays(np.float64, (3, 3), elements=st.floats(-3, 3, allow_nan=False)))
def test_project_returns_the_closest_rotation(A):
    with np.errstate(all="ignore"):  # a matrix of subnormal entries overflows det's and cond's arithmetic
        singular = abs(np.linalg.det(A)) < 1e-3 or np.linalg.cond(A) > 1e6
    if singular:
        return  # the polar factor is ill-defined for (nearly) singular matrices
    R = so3.project(A)
    assert so3.orthogonality_error(R) < 1e-12 and abs(np.linalg.det(R) - 1) < 1e-12
    # No random rotation is closer in the Frobenius norm.
    rng = np.random.default_rng(0)
    best = np.linalg.norm(A - R)
    for w in rng.normal(size=(50, 3)):
        assert np.linalg.norm(A - R @ so3.exp(0.05 * w)) >= best - 1e-12


def test_project_is_identity_on_rotations():
    R = so3.exp(np.array([0.3, -1.2, 2.0]))
    np.testing.assert_allclose(so3.project(R), R, atol=1e-15)


# ----------------------------------------------------------------------------- S²
@given(vectors, vectors)
def test_s2_tangent_projection_and_log_exp_round_trip(x, y):
    q, p = _unit(x), _unit(y)
    if q is None or p is None or q @ p < -0.999:
        return  # log is undefined at the antipode
    P = s2.tangent_projection(q)
    np.testing.assert_allclose(P @ q, 0.0, atol=1e-14)
    np.testing.assert_allclose(P @ P, P, atol=1e-14)
    v = s2.log(q, p)
    assert abs(v @ q) < 1e-12
    np.testing.assert_allclose(np.linalg.norm(v), s2.distance(q, p), atol=1e-12)
    np.testing.assert_allclose(s2.exp(q, v), p, atol=1e-10)
    assert abs(np.linalg.norm(s2.exp(q, v)) - 1) < 1e-14


def test_s2_distance_is_accurate_for_close_and_antipodal_points():
    q = np.array([0.0, 0.0, 1.0])
    for angle in [1e-10, 1e-6, 0.5, np.pi - 1e-7]:
        p = s2.from_spherical(angle, 0.3)
        np.testing.assert_allclose(s2.distance(q, p), angle, rtol=1e-9)


def test_s2_normalize_rejects_zero_vector():
    with pytest.raises(ValueError, match="zero vector"):
        s2.normalize(np.zeros(3))


def test_spherical_derivatives_match_finite_differences():
    def curve(t):
        return s2.from_spherical(0.5 + 0.3 * np.sin(0.7 * t), 0.8 * t + 0.1 * np.cos(t))

    t, h = 1.3, 1e-4
    polar = (0.5 + 0.3 * np.sin(0.7 * t), 0.21 * np.cos(0.7 * t), -0.147 * np.sin(0.7 * t))
    azimuth = (0.8 * t + 0.1 * np.cos(t), 0.8 - 0.1 * np.sin(t), -0.1 * np.cos(t))
    q, q_dot, q_ddot = s2.spherical_derivatives(*polar[:1], *azimuth[:1], polar[1], azimuth[1], polar[2], azimuth[2])
    np.testing.assert_allclose(q, curve(t), atol=1e-15)
    np.testing.assert_allclose(q_dot, (curve(t + h) - curve(t - h)) / (2 * h), rtol=1e-7)
    np.testing.assert_allclose(q_ddot, (curve(t + h) - 2 * curve(t) + curve(t - h)) / h**2, rtol=1e-5)
