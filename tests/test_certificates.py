"""The generic CBF and CLF against the closed forms of docs/theory/errors.md and finite differences."""

import numpy as np
import pytest

from geocbf_gym.control import barrier_rows, lyapunov_rows
from geocbf_gym.control.certificates import energy_rows
from geocbf_gym.systems import SafetyRegion, ScalarCurve

from . import oracles
from .helpers import SYSTEMS, derivatives, moving_points, random_state, rel_err

GAMMA, ALPHA, EPSILON = 2.5, 3.0, 0.7
BREATHING = ScalarCurve(offset=0.6, amplitude=0.2, frequency=1.3, phase=0.4)


def _region(manifold, index, keep_out):
    return SafetyRegion(moving_points(manifold)[index], BREATHING, keep_out=keep_out)


CASES = [(m, i, ko) for m in SYSTEMS for i in (0, 1, 2) for ko in (False, True)]
IDS = [f"{m}-{['static', 'moving', 'moving-frame'][i]}-{'out' if ko else 'in'}" for m, i, ko in CASES]


@pytest.mark.parametrize(("manifold", "index", "keep_out"), CASES, ids=IDS)
def test_h_dot_is_affine_in_the_input_as_finite_differences_show(manifold, index, keep_out):
    system = SYSTEMS[manifold]
    region = _region(manifold, index, keep_out)
    rng = np.random.default_rng(index + 10 * keep_out)
    for _ in range(5):
        q, v = random_state(system, rng)
        u = rng.normal(size=3) * 2
        t = float(rng.uniform(0, 5))

        def h_along(dt, q=q, v=v, u=u, t=t):
            q1, v1 = system.step(q, v, u, dt)
            rows = barrier_rows(system, q1, v1, t + dt, [region], GAMMA)
            return [rows.h[0], rows.g[0]]

        rows = barrier_rows(system, q, v, t, [region], GAMMA)
        h_dot, g_dot = derivatives(h_along)
        assert rel_err(g_dot, rows.g_dot[0]) < 1e-6
        assert rel_err(h_dot, rows.phi0[0] @ u + rows.phi1[0]) < 1e-6


@pytest.mark.parametrize("index", [0, 1, 2], ids=["static", "moving", "moving-frame"])
def test_v_dot_is_affine_in_the_input_as_finite_differences_show(system, index):
    reference = moving_points(system.manifold)[index]
    rng = np.random.default_rng(index)
    for _ in range(5):
        q, v = random_state(system, rng)
        u = rng.normal(size=3) * 2
        t = float(rng.uniform(0, 5))

        def v_along(dt, q=q, v=v, u=u, t=t):
            q1, v1 = system.step(q, v, u, dt)
            return [lyapunov_rows(system, q1, v1, t + dt, reference, ALPHA, EPSILON).V]

        row = lyapunov_rows(system, q, v, t, reference, ALPHA, EPSILON)
        (v_dot,) = derivatives(v_along)
        assert rel_err(v_dot, row.psi0 @ u + row.psi1) < 1e-6


# ----------------------------------------------------------------------------- closed forms (docs/theory/errors.md)
def _state_and_point(manifold, seed=3):
    system = SYSTEMS[manifold]
    rng = np.random.default_rng(seed)
    q, v = random_state(system, rng)
    return system, q, v, moving_points(manifold)[2].sample(1.9)


@pytest.mark.parametrize("keep_out", [False, True])
def test_point_mass_closed_forms(keep_out):
    system, q, v, (c, c_dot, c_ddot) = _state_and_point("R3")
    s, m = (-1.0 if keep_out else 1.0), system.mass
    region = SafetyRegion(moving_points("R3")[2], BREATHING, keep_out=keep_out)
    rows = barrier_rows(system, q, v, 1.9, [region], GAMMA)
    _b, b_dot, b_ddot = BREATHING.sample(1.9)
    r, r_dot = q - c, v - c_dot
    g_dot = s * (b_dot - 2 * r @ r_dot)
    np.testing.assert_allclose(rows.g_dot[0], g_dot, rtol=1e-12)
    np.testing.assert_allclose(rows.phi0[0], -(2 * s / m) * r, rtol=1e-12)
    np.testing.assert_allclose(
        rows.phi1[0], GAMMA * g_dot + s * (b_ddot - 2 * r_dot @ r_dot + 2 * r @ c_ddot), rtol=1e-12
    )
    row = lyapunov_rows(system, q, v, 1.9, moving_points("R3")[2], ALPHA, EPSILON)
    e, e_dot = q - c, v - c_dot
    np.testing.assert_allclose(row.V, 0.5 * m * e_dot @ e_dot + 0.5 * ALPHA * e @ e + EPSILON * e @ e_dot, rtol=1e-12)
    np.testing.assert_allclose(row.psi0, e_dot + EPSILON / m * e, rtol=1e-12)
    u_ff = m * c_ddot
    np.testing.assert_allclose(row.psi0 @ u_ff + row.psi1, ALPHA * e @ e_dot + EPSILON * e_dot @ e_dot, rtol=1e-12)


@pytest.mark.parametrize("keep_out", [False, True])
def test_spherical_pendulum_closed_forms(keep_out):
    system, q, v, (c, c_dot, c_ddot) = _state_and_point("S2")
    s = -1.0 if keep_out else 1.0
    region = SafetyRegion(moving_points("S2")[2], BREATHING, keep_out=keep_out)
    rows = barrier_rows(system, q, v, 1.9, [region], GAMMA)
    _b, b_dot, b_ddot = BREATHING.sample(1.9)
    g_dot = s * (b_dot + v @ c + q @ c_dot)
    np.testing.assert_allclose(rows.g_dot[0], g_dot, rtol=1e-12)
    np.testing.assert_allclose(
        rows.phi0[0], s * (c - (q @ c) * q), atol=1e-15
    )  # projected (docs/theory/paper.md, item 3)
    phi1 = GAMMA * g_dot + s * (b_ddot - (v @ v) * (q @ c) + 2 * v @ c_dot + q @ c_ddot)
    np.testing.assert_allclose(rows.phi1[0], phi1, rtol=1e-12)
    row = lyapunov_rows(system, q, v, 1.9, moving_points("S2")[2], ALPHA, EPSILON)
    kin = system.error_kinematics(q, v, (c, c_dot, c_ddot))
    np.testing.assert_allclose(
        row.V, 0.5 * kin.e_v @ kin.e_v + 0.5 * ALPHA * kin.psi + EPSILON * kin.e_q @ kin.e_v, rtol=1e-12
    )
    np.testing.assert_allclose(row.psi0, kin.e_v + EPSILON * kin.e_q, atol=1e-15)
    expected = 0.5 * ALPHA * kin.e_q @ kin.e_v + EPSILON * kin.e_q_dot @ kin.e_v
    np.testing.assert_allclose(row.psi0 @ kin.feedforward + row.psi1, expected, rtol=1e-10)


@pytest.mark.parametrize("keep_out", [False, True])
def test_rigid_body_closed_forms(keep_out):
    system, R, omega, point = _state_and_point("SO3")
    Rc, omega_c, omega_c_dot = point
    s = -1.0 if keep_out else 1.0
    J, J_inv = system.metric, np.linalg.inv(system.metric)
    region = SafetyRegion(moving_points("SO3")[2], BREATHING, keep_out=keep_out)
    rows = barrier_rows(system, R, omega, 1.9, [region], GAMMA)
    _b, b_dot, b_ddot = BREATHING.sample(1.9)
    kin = system.error_kinematics(R, omega, point)
    Rt = Rc.T @ R
    C = 0.5 * (np.trace(Rt) * np.eye(3) - Rt.T)
    g_dot = s * (b_dot - kin.e_q @ kin.e_v)
    np.testing.assert_allclose(rows.phi0[0], -s * J_inv @ kin.e_q, atol=1e-15)
    bracket = J_inv @ np.cross(J @ omega, omega) + np.cross(omega, Rt.T @ omega_c) - Rt.T @ omega_c_dot
    phi1 = GAMMA * g_dot + s * (b_ddot - kin.e_v @ C @ kin.e_v - kin.e_q @ bracket)
    np.testing.assert_allclose(rows.phi1[0], phi1, rtol=1e-12)
    row = lyapunov_rows(system, R, omega, 1.9, moving_points("SO3")[2], ALPHA, EPSILON)
    np.testing.assert_allclose(row.V, 0.5 * kin.e_v @ J @ kin.e_v + ALPHA * kin.psi + EPSILON * kin.e_q @ kin.e_v)
    np.testing.assert_allclose(row.psi0, kin.e_v + EPSILON * J_inv @ kin.e_q, atol=1e-15)
    expected = ALPHA * kin.e_q @ kin.e_v + EPSILON * kin.e_v @ C @ kin.e_v
    np.testing.assert_allclose(row.psi0 @ kin.feedforward + row.psi1, expected, rtol=1e-10)


def test_several_regions_in_one_call_match_separate_calls(system):
    regions = [_region(system.manifold, i, ko) for i, ko in ((0, False), (1, True), (2, True))]
    q, v = random_state(system, np.random.default_rng(0))
    together = barrier_rows(system, q, v, 0.8, regions, GAMMA)
    for i, region in enumerate(regions):
        alone = barrier_rows(system, q, v, 0.8, [region], GAMMA)
        for name in ("g", "g_dot", "h", "phi0", "phi1"):
            np.testing.assert_allclose(getattr(together, name)[i], getattr(alone, name)[0], atol=1e-15)


def test_margin_tightens_g_by_exactly_m(system):
    region = _region(system.manifold, 1, True)
    q, v = random_state(system, np.random.default_rng(1))
    plain = barrier_rows(system, q, v, 0.3, [region], GAMMA)
    tight = barrier_rows(system, q, v, 0.3, [region], GAMMA, margin=0.05)
    np.testing.assert_allclose(tight.g, plain.g - 0.05)
    np.testing.assert_allclose(tight.h, plain.h - GAMMA * 0.05)
    np.testing.assert_allclose(tight.phi0, plain.phi0)


def test_the_compiled_rows_equal_the_numpy_oracle(system):
    regions = [_region(system.manifold, i, ko) for i, ko in ((0, False), (1, True), (2, True))]
    reference = moving_points(system.manifold)[1]
    rng = np.random.default_rng(4)
    for _ in range(10):
        q, v = random_state(system, rng)
        t = float(rng.uniform(0, 10))
        rows = barrier_rows(system, q, v, t, regions, GAMMA, margin=0.01)
        for k, region in enumerate(regions):
            expected = oracles.barrier_row(system, q, v, t, region, GAMMA, margin=0.01)
            for name, value in zip(("g", "g_dot", "h", "phi0", "phi1"), expected):
                np.testing.assert_allclose(getattr(rows, name)[k], value, rtol=1e-12, atol=1e-13)
        row = lyapunov_rows(system, q, v, t, reference, ALPHA, EPSILON)
        V, psi0, psi1, u_ff = oracles.lyapunov_row(system, q, v, t, reference, ALPHA, EPSILON)
        np.testing.assert_allclose([row.V, row.psi1], [V, psi1], rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(row.psi0, psi0, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(row.feedforward, u_ff, rtol=1e-12, atol=1e-13)
        # Energy: E = ½vᵀMv and Ė = a·u + b against finite differences along the motion.
        E, a, b = energy_rows(system, q, v)
        assert E == pytest.approx(system.kinetic_energy(q, v), rel=1e-12)
        u = rng.normal(size=3)

        def energy_along(dt, q=q, v=v, u=u):
            return [system.kinetic_energy(*system.step(q, v, u, dt))]

        (E_dot,) = derivatives(energy_along)
        assert rel_err(E_dot, np.dot(a, u) + b) < 1e-6
