"""The configuration-error interface against finite differences along simulated trajectories
(relative error < 1e-6) and against the closed forms of the numpy oracle (tests/oracles.py)."""

import numpy as np
import pytest

import geocbf_gym
from geocbf_gym.geometry import s2, so3

from . import oracles
from .helpers import SYSTEMS, H, derivatives, moving_points, random_state, rel_err


def _trajectory_points(system, rng, count=6):
    """States along a trajectory driven by piecewise-constant random inputs, with the input held."""
    q, v = random_state(system, rng, speed=1.5)
    t = 0.0
    for _ in range(count):
        u = rng.normal(size=3) * 2.0
        for _ in range(50):
            q, v = system.step(q, v, u, 0.01)
            t += 0.01
        yield q, v, u, t


def _errors_at(system, q, v, u, curve, t, dt):
    """Ψ, e_q, e_v at time t + dt, reached by integrating the held input u for dt (dt may be < 0)."""
    q1, v1 = system.step(q, v, u, dt)
    kin = system.error_kinematics(q1, v1, curve.sample(t + dt))
    return kin.psi, kin.e_q, kin.e_v


@pytest.mark.parametrize("curve_index", [0, 1, 2], ids=["static", "moving", "moving-frame"])
def test_time_derivatives_match_finite_differences(system, curve_index):
    curve = moving_points(system.manifold)[curve_index]
    rng = np.random.default_rng(10 + curve_index)
    for q, v, u, t in _trajectory_points(system, rng):
        kin = system.error_kinematics(q, v, curve.sample(t))
        psi_dot, eq_dot, ev_dot = derivatives(lambda dt, q=q, v=v, u=u, t=t: _errors_at(system, q, v, u, curve, t, dt))
        assert rel_err(psi_dot, kin.psi_dot) < 1e-6  # Ψ̇ = ⟨d₁Ψ, e_v⟩
        assert rel_err(eq_dot, kin.e_q_dot) < 1e-6
        assert rel_err(ev_dot, kin.input_matrix @ u + kin.drift) < 1e-6  # ė_v = B u + drift


def test_position_error_is_the_differential_of_psi(system):
    # d₁Ψ applied to a velocity is the derivative of Ψ(q(s), c) along a curve with that velocity.
    rng = np.random.default_rng(5)
    curve = moving_points(system.manifold)[1]
    c = curve.sample(0.4)
    for _ in range(10):
        q, v = random_state(system, rng)
        (fd,) = derivatives(lambda dt, q=q, v=v: [system.psi(system.step(q, v, np.zeros(3), dt)[0], c.value)])
        kin = system.error_kinematics(q, v, PointSampleZero(c))
        assert rel_err(fd, kin.e_q @ v) < 1e-6


def PointSampleZero(point):
    """The same point held still (zero rate and acceleration)."""
    return type(point)(point.value, np.zeros(3), np.zeros(3))


def _open_loop_error(system, curve, dt, feedforward=True, seconds=1.0):
    p = curve.sample(0.0)
    q, v = p.value, p.rate  # on the reference with its velocity (Ω = Ω_d on SO(3))
    for k in range(round(seconds / dt)):
        u = system.error_kinematics(q, v, curve.sample(k * dt)).feedforward if feedforward else np.zeros(3)
        q, v = system.step(q, v, u, dt)
    return float(system.error_kinematics(q, v, curve.sample(seconds)).psi)


def test_feedforward_makes_the_reference_an_exact_trajectory(system):
    # Applying u_ff open loop (held over each step) follows the reference up to the hold's
    # O(dt) error: far below the unforced drift, and halving with dt.
    curve = moving_points(system.manifold)[2]
    coarse = _open_loop_error(system, curve, 0.002)
    fine = _open_loop_error(system, curve, 0.001)
    unforced = _open_loop_error(system, curve, 0.002, feedforward=False)
    assert coarse < 1e-4 * unforced
    assert fine < coarse / 3  # Ψ ~ |error|² ~ dt²: a factor 4 per halving


def test_feedforward_cancels_the_tangential_drift(system):
    rng = np.random.default_rng(6)
    curve = moving_points(system.manifold)[1]
    for _ in range(10):
        q, v = random_state(system, rng)
        kin = system.error_kinematics(q, v, curve.sample(1.1))
        residual = kin.input_matrix @ kin.feedforward + kin.drift
        if system.manifold == "S2":
            residual = s2.to_tangent(q, residual)  # the normal part is the constraint force
        assert np.linalg.norm(residual) < 1e-12


def test_batched_error_kinematics_match_single_calls(system):
    rng = np.random.default_rng(7)
    curve = moving_points(system.manifold)[1]
    states = [random_state(system, rng) for _ in range(5)]
    q = np.stack([s[0] for s in states])
    v = np.stack([s[1] for s in states])
    p = curve.sample(0.3)
    batch = system.error_kinematics(q, v, p)
    for i in range(5):
        single = system.error_kinematics(q[i], v[i], p)
        for field in ("psi", "e_q", "e_v", "e_q_dot", "input_matrix", "drift", "feedforward"):
            np.testing.assert_allclose(getattr(batch, field)[i], getattr(single, field), atol=1e-14)


# ----------------------------------------------------------------------------- closed forms (docs/theory/errors.md)
def test_point_mass_closed_forms():
    system = SYSTEMS["R3"]
    rng = np.random.default_rng(8)
    q, v = rng.normal(size=3), rng.normal(size=3)
    c = moving_points("R3")[1].sample(0.9)
    kin = system.error_kinematics(q, v, c)
    e, e_dot = q - c.value, v - c.rate
    np.testing.assert_allclose(kin.psi, e @ e)
    np.testing.assert_allclose(kin.e_q, 2 * e)  # docs/theory/paper.md, item 1: d₁Ψ = 2(q − q_d)
    np.testing.assert_allclose(kin.e_v, e_dot)
    np.testing.assert_allclose(kin.feedforward, system.mass * c.accel)


def test_spherical_pendulum_closed_forms():
    system = SYSTEMS["S2"]
    rng = np.random.default_rng(9)
    q, v = random_state(system, rng)
    c = moving_points("S2")[2].sample(1.7)
    kin = system.error_kinematics(q, v, c)
    qd, qd_dot, qd_ddot = c
    omega, omega_dot = np.cross(qd, qd_dot), np.cross(qd, qd_ddot)
    np.testing.assert_allclose(kin.psi, 1 - q @ qd)
    np.testing.assert_allclose(kin.e_q, (q @ qd) * q - qd, atol=1e-15)
    np.testing.assert_allclose(kin.e_v, v - np.cross(omega, q), atol=1e-15)
    np.testing.assert_allclose(kin.e_q_dot, (v @ qd + q @ qd_dot) * q + (q @ qd) * v - qd_dot, atol=1e-15)
    a_ref = np.cross(omega_dot, q) + np.cross(omega, v)
    np.testing.assert_allclose(kin.feedforward, (np.eye(3) - np.outer(q, q)) @ a_ref, atol=1e-15)


def test_rigid_body_closed_forms():
    system = SYSTEMS["SO3"]
    J = system.metric
    rng = np.random.default_rng(11)
    R, omega = random_state(system, rng)
    Rd, omega_d, omega_d_dot = moving_points("SO3")[2].sample(0.6)
    kin = system.error_kinematics(R, omega, (Rd, omega_d, omega_d_dot))
    Rt = Rd.T @ R
    np.testing.assert_allclose(kin.psi, 0.5 * np.trace(np.eye(3) - Rt))
    np.testing.assert_allclose(kin.e_q, 0.5 * so3.vee(Rt - Rt.T), atol=1e-15)  # e_R = ½ vee(R̃ − R̃ᵀ)
    np.testing.assert_allclose(kin.e_v, omega - Rt.T @ omega_d, atol=1e-15)
    C = 0.5 * (np.trace(Rt) * np.eye(3) - Rt.T)
    np.testing.assert_allclose(kin.e_q_dot, C @ kin.e_v, atol=1e-15)
    tau_ff = np.cross(omega, J @ omega) + J @ (-np.cross(omega, Rt.T @ omega_d) + Rt.T @ omega_d_dot)
    np.testing.assert_allclose(kin.feedforward, tau_ff, atol=1e-14)
    # The body rate of the curve is vee(R_dᵀ Ṙ_d), checked by finite differences.
    curve = moving_points("SO3")[2]
    R_dot = (curve.sample(0.6 + H).value - curve.sample(0.6 - H).value) / (2 * H)
    assert rel_err(so3.vee(Rd.T @ R_dot), omega_d) < 1e-6


def test_the_compiled_interface_equals_the_numpy_oracle(system):
    rng = np.random.default_rng(12)
    for curve in moving_points(system.manifold):
        for _ in range(5):
            q, v = random_state(system, rng)
            t = float(rng.uniform(0, 10))
            point = curve.sample(t)
            kin = system.error_kinematics(q, v, point)
            expected = oracles.error_kinematics(system, q, v, point)
            assert float(kin.psi) == pytest.approx(float(expected.psi), abs=1e-14)
            for name in ("e_q", "e_v", "e_q_dot", "drift", "feedforward", "input_matrix"):
                np.testing.assert_allclose(getattr(kin, name), getattr(expected, name), rtol=1e-12, atol=1e-13)


def test_the_batched_interface_is_each_state_alone(system):
    rng = np.random.default_rng(13)
    curve = moving_points(system.manifold)[1]
    states = [random_state(system, rng) for _ in range(4)]
    q, v = np.stack([s[0] for s in states]), np.stack([s[1] for s in states])
    times = [0.3, 1.1, 2.9, 7.0]
    points = [curve.sample(t) for t in times]
    batch = system.error_kinematics(q, v, tuple(np.stack(parts) for parts in zip(*points)))
    for i in range(4):
        alone = system.error_kinematics(q[i], v[i], points[i])
        for name in ("psi", "e_q", "e_v", "e_q_dot", "drift", "feedforward", "input_matrix"):
            np.testing.assert_array_equal(getattr(batch, name)[i], getattr(alone, name))


@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_every_shipped_system_passes_check_system(env_id):
    # The probe a user runs on a new system (control/checks.py), on the four systems with their default scenario's
    # reference and regions: no kernel reads or writes past its arrays, and every identity holds to 1e-8.
    import gymnasium as gym

    from geocbf_gym.control import check_system

    env = gym.make(env_id).unwrapped
    worst = check_system(env.system, env.scenario.reference, env.scenario.regions)
    assert len(worst) == 8 and max(worst.values()) < 1e-8, worst
