"""Moving data: values stay on their manifold and the analytic derivatives match finite differences."""

import numpy as np
import pytest

from geocbf_gym.geometry import so3
from geocbf_gym.systems import HarmonicPoint, RotationCurve, ScalarCurve, SphericalCurve

from . import oracles
from .helpers import moving_points

H = 1e-3


def _fd(f, t):
    """First and second derivatives by Richardson-extrapolated central differences (error ~H⁴)."""

    def first(h):
        return (f(t + h) - f(t - h)) / (2 * h)

    def second(h):
        return (f(t + h) - 2 * f(t) + f(t - h)) / h**2

    return (4 * first(H / 2) - first(H)) / 3, (4 * second(H / 2) - second(H)) / 3


def _rel(a, b):
    return np.linalg.norm(np.ravel(a - b)) / max(np.linalg.norm(np.ravel(b)), 1e-3)


@pytest.mark.parametrize("manifold", ["R3", "S2"])
def test_point_curves_rates_match_finite_differences(manifold):
    for curve in moving_points(manifold):
        for t in (0.0, 0.7, 3.1, 11.0):
            value, rate, accel = curve.sample(t)
            fd_rate, fd_accel = _fd(lambda s, c=curve: c.sample(s).value, t)
            assert _rel(fd_rate, rate) < 1e-6
            assert _rel(fd_accel, accel) < 1e-6
            if manifold == "S2":
                assert abs(np.linalg.norm(value) - 1) < 1e-15
                assert abs(value @ rate) < 1e-14  # ċ is tangent


def test_rotation_curves_body_rates_match_finite_differences():
    for curve in moving_points("SO3"):
        for t in (0.0, 0.7, 3.1, 11.0):
            R, omega, omega_dot = curve.sample(t)
            assert so3.orthogonality_error(R) < 1e-14
            R_dot, _ = _fd(lambda s, c=curve: c.sample(s).value, t)
            assert _rel(so3.vee(R.T @ R_dot), omega) < 1e-6
            fd_omega_dot, _ = _fd(lambda s, c=curve: c.sample(s).rate, t)
            assert _rel(fd_omega_dot, omega_dot) < 1e-6


def test_rotation_curve_is_the_papers_exponential():
    w = np.array([0.5, 0.0, np.sqrt(3) / 2])
    curve = RotationCurve(angle=ScalarCurve(slope=1.0), axis=w)
    for t in (0.0, 1.0, 4.5):
        np.testing.assert_allclose(curve.sample(t).value, so3.exp(t * w), atol=1e-15)
        np.testing.assert_allclose(curve.sample(t).rate, w)


def test_scalar_curve_derivatives_and_bounds():
    curve = ScalarCurve(offset=0.8, slope=0.1, amplitude=0.4, frequency=2.0, phase=0.3)
    for t in (0.0, 1.3, 7.0):
        _value, rate, accel = curve.sample(t)
        fd_rate, fd_accel = _fd(lambda s: np.array(curve.sample(s).value), t)
        assert abs(fd_rate - rate) < 1e-9 and abs(fd_accel - accel) < 1e-7
    low, high = curve.bounds(10.0)
    values = [curve.sample(t).value for t in np.linspace(0, 10, 2001)]
    assert low <= min(values) and max(values) <= high


def test_the_compiled_curves_agree_with_the_numpy_oracle():
    # The kernel evaluates a curve from its parameter row; the oracle from its fields, in matrix form.
    for manifold in ("R3", "S2", "SO3"):
        for curve in moving_points(manifold):
            for t in (0.0, 2.3, 17.9):
                sample, expected = curve.sample(t), oracles.curve_sample(curve, t)
                for part, reference in zip(sample, expected):
                    np.testing.assert_allclose(part, reference, rtol=1e-13, atol=1e-14)


def test_constant_curves_do_not_move():
    point = SphericalCurve.constant([0.3, -0.4, 0.5])
    np.testing.assert_allclose(point.sample(5.0).value, np.array([0.3, -0.4, 0.5]) / np.linalg.norm([0.3, -0.4, 0.5]))
    np.testing.assert_array_equal(point.sample(5.0).rate, 0.0)
    assert HarmonicPoint.constant([1, 2, 3]).sample(9.0).value.tolist() == [1, 2, 3]


def test_invalid_curve_parameters_are_rejected():
    with pytest.raises(ValueError, match="finite"):
        ScalarCurve(offset=float("nan"))
    with pytest.raises(ValueError, match="shape"):
        HarmonicPoint(offset=[1.0, 2.0])
    with pytest.raises(ValueError, match="unit vector"):
        RotationCurve(angle=ScalarCurve(), axis=[1.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="rotation matrix"):
        SphericalCurve(polar=ScalarCurve(), frame=2 * np.eye(3))
