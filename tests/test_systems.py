"""Dynamics and integrator of the three systems: manifold drift, conservation, convergence order,
the compiled kernels against the numpy oracle, and batches against single states."""

import numpy as np
import pytest

from geocbf_gym.geometry import so3

from . import oracles
from .helpers import SYSTEMS, moving_points, random_state


def _simulate(system, q, v, u, dt, steps):
    for _ in range(steps):
        q, v = system.step(q, v, u, dt)
    return q, v


def _oracle_project(system, q, v):
    """The nearest point of the manifold (S²: q/|q|, v tangent; SO(3): the polar factor by SVD)."""
    if system.manifold == "S2":
        q = q / np.linalg.norm(q)
        return q, v - (q @ v) * q
    if system.manifold == "SO3":
        U, _, Vt = np.linalg.svd(q)
        return U @ Vt, v
    return q, v


def _oracle_step(system, q, v, u, dt):
    """RK4 on the oracle dynamics, then the oracle projection."""

    def f(state):
        q_dot, v_dot = oracles.dynamics(system, *state, u)
        return q_dot, v_dot

    def plus(state, k, h):
        return state[0] + h * k[0], state[1] + h * k[1]

    k1 = f((q, v))
    k2 = f(plus((q, v), k1, dt / 2))
    k3 = f(plus((q, v), k2, dt / 2))
    k4 = f(plus((q, v), k3, dt))
    q1 = q + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
    v1 = v + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return _oracle_project(system, q1, v1)


def test_kernels_match_the_numpy_oracle(system):
    rng = np.random.default_rng(0)
    for _ in range(20):
        q, v = random_state(system, rng, speed=2.0)
        u = rng.normal(size=3) * 3
        q_dot, v_dot = system.dynamics(q, v, u)
        expected = oracles.dynamics(system, q, v, u)
        np.testing.assert_allclose(q_dot, expected[0], atol=1e-13)
        np.testing.assert_allclose(v_dot, expected[1], atol=1e-13)
        q1, v1 = system.step(q, v, u, 0.01)
        q2, v2 = _oracle_step(system, q, v, u, 0.01)
        np.testing.assert_allclose(q1, q2, atol=1e-13)
        np.testing.assert_allclose(v1, v2, atol=1e-12)
        for curve in moving_points(system.manifold):
            point = curve.sample(0.7)
            np.testing.assert_allclose(
                system.psi(q, point.value), oracles.error_kinematics(system, q, v, point).psi, atol=1e-14
            )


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
    worst = 0.0
    for i in range(10_000):
        sign = 1.0 if (i // 100) % 2 == 0 else -1.0
        q, v = system.step(q, v, np.array([2.0, -1.0, 0.5]) * sign, 0.01)
        if i % 100 == 0:
            worst = max(worst, float(system.manifold_drift(q, v)))
    assert worst <= 1e-12
    assert system.manifold_drift(q, v) <= 1e-12


def test_unprojected_rk4_does_drift():
    # The projection is what keeps the drift at rounding level: without it RK4 leaves SO(3).
    system = SYSTEMS["SO3"]
    x = system.flatten_state(np.eye(3), np.array([3.0, -2.0, 1.0]))
    zero = np.zeros(3)

    def f(x):
        q_dot, v_dot = system.dynamics(*system.unflatten_state(x), zero)
        return system.flatten_state(q_dot, v_dot)

    for _ in range(10_000):
        k1 = f(x)
        k2 = f(x + 0.005 * k1)
        k3 = f(x + 0.005 * k2)
        k4 = f(x + 0.01 * k3)
        x = x + 0.01 / 6 * (k1 + 2 * (k2 + k3) + k4)
    assert so3.orthogonality_error(system.unflatten_state(x)[0]) > 1e-10


def _worst_relative_drift(system, x, invariants, dt, seconds=50.0):
    """Largest relative change of each invariant over ``seconds`` of unforced motion."""
    q, v = system.unflatten_state(x)
    initial = invariants(q, v)
    worst = np.zeros(len(initial))
    for _ in range(round(seconds / dt)):
        q, v = system.step(q, v, np.zeros(3), dt)
        now = invariants(q, v)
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


def test_a_batch_steps_each_state_as_alone_bit_for_bit(system):
    """Each state of a batch, with its own step length, comes out with exactly the bits of the
    same state stepped alone; the fast spins make the SO(3) projection take different numbers of
    Newton–Schulz steps per state."""
    rng = np.random.default_rng(7)
    states = [random_state(system, rng, speed=speed) for speed in (0.0, 0.5, 3.0, 20.0, 60.0)]
    q = np.stack([s[0] for s in states])
    v = np.stack([s[1] for s in states])
    u = rng.normal(size=(5, 3)) * 5
    dt = np.array([0.001, 0.005, 0.01, 0.02, 0.04])
    qb, vb = system.step(q, v, u, dt)
    for i in range(5):
        qi, vi = system.step(q[i], v[i], u[i], float(dt[i]))
        np.testing.assert_array_equal(qb[i], qi)
        np.testing.assert_array_equal(vb[i], vi)
    # Ψ of every pair, broadcast over two batch axes, is each pair's Ψ to the bit.
    psi = system.psi(q[:, None], q[None])
    for i in range(5):
        for j in range(5):
            assert psi[i, j] == system.psi(q[i], q[j])
