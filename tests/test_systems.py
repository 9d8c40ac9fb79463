"""Dynamics and integrator of the three systems: manifold drift, conservation, convergence order,
and the agreement of the batched numpy path with the scalar fast path."""

import numpy as np
import pytest

from geocbf_gym.geometry import so3

from .conftest import SYSTEMS, moving_points, random_state


def _simulate(system, q, v, u, dt, steps):
    for _ in range(steps):
        q, v = system.step(q, v, u, dt)
    return q, v


def test_flat_path_matches_numpy_path(system):
    rng = np.random.default_rng(0)
    for _ in range(20):
        q, v = random_state(system, rng, speed=2.0)
        u = rng.normal(size=3) * 3
        x = system.flatten_state(q, v)
        q1, v1 = system.step(q, v, u, 0.01)
        qf, vf = system.unflatten_state(system.step_flat(x, tuple(u), 0.01))
        np.testing.assert_allclose(qf, q1, atol=1e-14)
        np.testing.assert_allclose(vf, v1, atol=1e-13)
        qd, vd = system.dynamics(q, v, u)
        np.testing.assert_allclose(system.derivative_flat(x, tuple(u)), np.concatenate([np.ravel(qd), vd]), atol=1e-13)
        for curve in moving_points(system.manifold):
            value = curve.flat(0.7)[0]
            point = curve.sample(0.7)
            np.testing.assert_allclose(system.psi_flat(x, value), system.psi(q, point.value), atol=1e-14)


def test_batched_dynamics_match_single_states(system):
    rng = np.random.default_rng(1)
    states = [random_state(system, rng) for _ in range(6)]
    q = np.stack([s[0] for s in states])
    v = np.stack([s[1] for s in states])
    u = rng.normal(size=(6, 3))
    qb, vb = system.step(q, v, u, 0.01)
    for i in range(6):
        qi, vi = system.step(q[i], v[i], u[i], 0.01)
        np.testing.assert_allclose(qb[i], qi, atol=1e-15)
        np.testing.assert_allclose(vb[i], vi, atol=1e-15)


@pytest.mark.parametrize("manifold", ["S2", "SO3"])
def test_manifold_drift_stays_at_rounding_level(manifold):
    # 10⁴ steps of fast motion under a strong input that flips sign every second (so the speed
    # stays bounded); ``geocbf benchmark`` runs 10⁶.
    system = SYSTEMS[manifold]
    rng = np.random.default_rng(2)
    q, v = random_state(system, rng, speed=3.0)
    x = system.flatten_state(q, v)
    worst = 0.0
    for i in range(10_000):
        sign = 1.0 if (i // 100) % 2 == 0 else -1.0
        x = system.step_flat(x, (2.0 * sign, -1.0 * sign, 0.5 * sign), 0.01)
        if i % 100 == 0:
            worst = max(worst, float(system.manifold_drift(*system.unflatten_state(x))))
    assert worst <= 1e-12
    q, v = system.unflatten_state(x)
    assert system.manifold_drift(q, v) <= 1e-12


def test_unprojected_rk4_does_drift():
    # The projection is what keeps the drift at rounding level: without it RK4 leaves SO(3).
    system = SYSTEMS["SO3"]
    x = system.flatten_state(np.eye(3), np.array([3.0, -2.0, 1.0]))
    zero = (0.0, 0.0, 0.0)
    for _ in range(10_000):
        k1 = system.derivative_flat(x, zero)
        k2 = system.derivative_flat([a + 0.005 * b for a, b in zip(x, k1)], zero)
        k3 = system.derivative_flat([a + 0.005 * b for a, b in zip(x, k2)], zero)
        k4 = system.derivative_flat([a + 0.01 * b for a, b in zip(x, k3)], zero)
        x = [a + 0.01 / 6 * (b + 2 * (c + d) + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)]
    assert so3.orthogonality_error(system.unflatten_state(x)[0]) > 1e-10


def _worst_relative_drift(system, x, invariants, dt, seconds=50.0):
    """Largest relative change of each invariant over ``seconds`` of unforced motion."""
    initial = invariants(*system.unflatten_state(x))
    worst = np.zeros(len(initial))
    for _ in range(round(seconds / dt)):
        x = system.step_flat(x, (0.0, 0.0, 0.0), dt)
        now = invariants(*system.unflatten_state(x))
        worst = np.maximum(worst, [np.linalg.norm(a - b) / np.linalg.norm(b) for a, b in zip(now, initial)])
    return worst


# The invariants are kept to the integrator's accuracy: small at the env's substep (0.01 s) and
# shrinking like dt⁴ (≥ 10× per halving), which a modelling error would not do.
def test_s2_speed_is_conserved_without_input():
    system = SYSTEMS["S2"]
    q = np.array([0.0, 0.6, 0.8])
    v = np.array([1.5, 0.48, -0.36])
    x = system.flatten_state(q, v - (v @ q) * q)
    coarse = _worst_relative_drift(system, x, lambda q, v: [np.linalg.norm(v)], 0.01)
    fine = _worst_relative_drift(system, x, lambda q, v: [np.linalg.norm(v)], 0.005)
    assert coarse[0] < 1e-8
    assert fine[0] < coarse[0] / 10


def test_so3_energy_and_spatial_momentum_are_conserved_without_input():
    system = SYSTEMS["SO3"]
    J = system.metric

    def invariants(R, omega):
        return [0.5 * omega @ J @ omega, R @ J @ omega]

    x = system.flatten_state(so3.exp(np.array([0.2, 0.4, -0.3])), np.array([1.0, 2.0, 0.5]))
    coarse = _worst_relative_drift(system, x, invariants, 0.01)
    fine = _worst_relative_drift(system, x, invariants, 0.005)
    assert np.all(coarse < 1e-8), coarse
    assert np.all(fine < coarse / 10), (fine, coarse)


@pytest.mark.parametrize("manifold", ["S2", "SO3"])
def test_integrator_is_fourth_order(manifold):
    system = SYSTEMS[manifold]
    rng = np.random.default_rng(4)
    q0, v0 = random_state(system, rng, speed=2.0)
    u = rng.normal(size=3)
    T = 1.0
    q_ref, v_ref = _simulate(system, q0, v0, u, T / 4096, 4096)
    errors = []
    for n in (16, 32, 64):
        q, v = _simulate(system, q0, v0, u, T / n, n)
        errors.append(np.linalg.norm(np.ravel(q - q_ref)) + np.linalg.norm(v - v_ref))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all((orders > 3.7) & (orders < 4.5)), orders


def test_point_mass_step_is_exact_for_constant_force():
    system = SYSTEMS["R3"]
    q, v, u = np.array([1.0, 2.0, 3.0]), np.array([0.5, -1.0, 0.0]), np.array([2.5, 5.0, -7.5])
    q1, v1 = system.step(q, v, u, 0.3)
    a = u / system.mass
    np.testing.assert_allclose(q1, q + 0.3 * v + 0.5 * 0.09 * a, atol=1e-15)
    np.testing.assert_allclose(v1, v + 0.3 * a, atol=1e-15)


def test_invalid_parameters_and_states_are_rejected():
    from geocbf_gym.systems import PointMass, RigidBodyPendulum

    with pytest.raises(ValueError, match="mass"):
        PointMass(mass=-1.0)
    with pytest.raises(ValueError, match="inertia"):
        RigidBodyPendulum(inertia=(0.1, 0.0, 0.5))
    with pytest.raises(ValueError, match="off the manifold"):
        SYSTEMS["S2"].validate_state(np.array([0.0, 0.0, 2.0]), np.zeros(3))
    with pytest.raises(ValueError, match="shape"):
        SYSTEMS["SO3"].validate_state(np.eye(3), np.zeros(4))
    with pytest.raises(ValueError, match="finite"):
        SYSTEMS["R3"].validate_state(np.array([np.nan, 0, 0]), np.zeros(3))


def test_batched_step_is_the_flat_step_bit_for_bit(system):
    """The batched step runs the flat code on component rows (systems/base.py), so each state of
    a batch, with its own step length, comes out with exactly the bits of the float path; the
    fast spins make the SO(3) projection take different numbers of Newton–Schulz steps per state."""
    rng = np.random.default_rng(7)
    states = [random_state(system, rng, speed=speed) for speed in (0.0, 0.5, 3.0, 20.0, 60.0)]
    q = np.stack([s[0] for s in states])
    v = np.stack([s[1] for s in states])
    u = rng.normal(size=(5, 3)) * 5
    dt = np.array([0.001, 0.005, 0.01, 0.02, 0.04])
    qb, vb = system.step(q, v, u, dt)
    for i in range(5):
        x = system.step_flat(system.flatten_state(q[i], v[i]), tuple(u[i].tolist()), float(dt[i]))
        qi, vi = system.unflatten_state(x)
        np.testing.assert_array_equal(qb[i], qi)
        np.testing.assert_array_equal(vb[i], vi)
    # Ψ of every pair, broadcast over two batch axes, is psi_flat's sum to the bit.
    psi = system.psi(q[:, None], q[None])
    n = system.state_size - 3
    for i in range(5):
        for j in range(5):
            assert psi[i, j] == system.psi_flat(system.flatten_state(q[i], v[i]), np.ravel(q[j]).tolist()[:n])
