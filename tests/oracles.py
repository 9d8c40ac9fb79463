"""Independent numpy statements of the formulas the library compiles, for the tests to compare with.

The library writes every formula once, as a numba kernel (``geocbf_gym/systems/kernels.py``,
the system files, ``control/certificates.py``).  These are the same mathematics written again
in a different form — closed forms on numpy arrays with a batch axis, matrices instead of
unrolled sums, the curves from their fields instead of their parameter rows — so that a test
compares two implementations, not a function with itself.  Nothing here imports a kernel.
"""

from __future__ import annotations

import itertools
from types import SimpleNamespace

import numpy as np

from geocbf_gym.geometry import s2, so3
from geocbf_gym.geometry.so3 import cross
from geocbf_gym.systems import HarmonicPoint, PointSample, RotationCurve, ScalarCurve, SphericalCurve


# ----------------------------------------------------------------------------- curves
def scalar_curve(curve: ScalarCurve, t):
    """x, ẋ, ẍ of offset + slope t + amplitude sin(frequency t + phase), on arrays of t."""
    t = np.asarray(t, dtype=float)
    arg = curve.frequency * t + curve.phase
    value = curve.offset + curve.slope * t + curve.amplitude * np.sin(arg)
    rate = curve.slope + curve.amplitude * curve.frequency * np.cos(arg)
    return value, rate, -curve.amplitude * curve.frequency**2 * np.sin(arg)


def curve_sample(curve, t: float) -> PointSample:
    """The sample of any library curve at time t, from its fields."""
    if isinstance(curve, ScalarCurve):
        return PointSample(*scalar_curve(curve, t))
    if isinstance(curve, HarmonicPoint):
        arg = curve.frequency * t + curve.phase
        return PointSample(
            curve.offset + curve.amplitude * np.sin(arg),
            curve.amplitude * curve.frequency * np.cos(arg),
            -curve.amplitude * curve.frequency**2 * np.sin(arg),
        )
    if isinstance(curve, SphericalCurve):
        th, th_d, th_dd = scalar_curve(curve.polar, t)
        ph, ph_d, ph_dd = scalar_curve(curve.azimuth, t)
        # q(θ, φ) and its partial derivatives; q̇ = q_θ θ̇ + q_φ φ̇, q̈ by the chain rule.
        st, ct, sp, cp = np.sin(th), np.cos(th), np.sin(ph), np.cos(ph)
        q = np.array([st * cp, st * sp, ct])
        q_th = np.array([ct * cp, ct * sp, -st])
        q_ph = np.array([-st * sp, st * cp, 0.0])
        q_thth = -q
        q_phph = np.array([-st * cp, -st * sp, 0.0])
        q_thph = np.array([-ct * sp, ct * cp, 0.0])
        rate = q_th * th_d + q_ph * ph_d
        accel = q_thth * th_d**2 + 2 * q_thph * th_d * ph_d + q_phph * ph_d**2 + q_th * th_dd + q_ph * ph_dd
        F = curve.frame
        return PointSample(F @ q, F @ rate, F @ accel)
    if isinstance(curve, RotationCurve):
        th, th_d, th_dd = scalar_curve(curve.angle, t)
        return PointSample(curve.initial @ so3.exp(th * curve.axis), th_d * curve.axis, th_dd * curve.axis)
    raise TypeError(f"no oracle for {type(curve).__name__}")


# ----------------------------------------------------------------------------- systems
def error_kinematics(system, q, v, point: PointSample) -> SimpleNamespace:
    """Ψ, e_q, e_v, ė_q, B, drift and u_ff of the library's three systems (docs: the
    configuration-error interface), for one state and one point."""
    c, c_dot, c_ddot = (np.asarray(part, dtype=float) for part in point)
    q, v = np.asarray(q, dtype=float), np.asarray(v, dtype=float)
    if system.manifold == "R3":
        m = system.mass
        r = q - c
        return SimpleNamespace(
            psi=r @ r,
            e_q=2.0 * r,
            e_v=v - c_dot,
            e_q_dot=2.0 * (v - c_dot),
            input_matrix=np.eye(3) / m,
            drift=-c_ddot,
            feedforward=m * c_ddot,
        )
    if system.manifold == "S2":
        omega, omega_dot = cross(c, c_dot), cross(c, c_ddot)
        reference_accel = cross(omega_dot, q) + cross(omega, v)
        return SimpleNamespace(
            psi=1.0 - q @ c,
            e_q=(q @ c) * q - c,
            e_v=v - cross(omega, q),
            e_q_dot=(v @ c + q @ c_dot) * q + (q @ c) * v - c_dot,
            input_matrix=s2.tangent_projection(q),
            drift=-(v @ v) * q - reference_accel,
            feedforward=s2.to_tangent(q, reference_accel),
        )
    if system.manifold == "SO3":
        J = np.diag(system.inertia)
        R_err = c.T @ q
        transported = R_err.T @ c_dot
        drift = np.linalg.solve(J, cross(J @ v, v)) + cross(v, transported) - R_err.T @ c_ddot
        C = 0.5 * (np.trace(R_err) * np.eye(3) - R_err.T)
        e_omega = v - transported
        return SimpleNamespace(
            psi=0.5 * np.trace(np.eye(3) - R_err),
            e_q=0.5 * so3.vee(R_err - R_err.T),
            e_v=e_omega,
            e_q_dot=C @ e_omega,
            input_matrix=np.linalg.inv(J),
            drift=drift,
            feedforward=-J @ drift,
        )
    raise ValueError(f"no oracle for {system.manifold}")


def dynamics(system, q, v, u):
    """(q̇, v̇) of the three systems, in matrix form."""
    q, v, u = (np.asarray(a, dtype=float) for a in (q, v, u))
    if system.manifold == "R3":
        return v, u / system.mass
    if system.manifold == "S2":
        return v, u - ((q @ u) / (q @ q) + v @ v) * q
    if system.manifold == "SO3":
        J = np.diag(system.inertia)
        return q @ so3.hat(v), np.linalg.solve(J, cross(J @ v, v) + u)
    raise ValueError(f"no oracle for {system.manifold}")


# ----------------------------------------------------------------------------- certificates
def barrier_row(system, q, v, t: float, region, gamma: float, margin: float = 0.0):
    """(g, ġ, h, φ0, φ1) of one region, from the oracle kinematics (docs: the generic CBF)."""
    kin = error_kinematics(system, q, v, curve_sample(region.centre, t))
    b, b_dot, b_ddot = curve_sample(region.radius, t)
    s = region.sign
    g = s * (b - kin.psi) - margin
    g_dot = s * (b_dot - kin.e_q @ kin.e_v)
    phi0 = -s * kin.input_matrix.T @ kin.e_q
    phi1 = gamma * g_dot + s * (b_ddot - kin.e_q_dot @ kin.e_v - kin.e_q @ kin.drift)
    return g, g_dot, gamma * g + g_dot, phi0, phi1


def lyapunov_row(system, q, v, t: float, reference, alpha: float, epsilon: float):
    """(V, ψ0, ψ1, u_ff) of the CLF for ``reference`` (docs: the generic CLF)."""
    kin = error_kinematics(system, q, v, curve_sample(reference, t))
    a_psi, a_c = system.clf_weights(alpha, epsilon)
    M = system.metric
    momentum = M @ kin.e_v + a_c * kin.e_q
    V = a_psi * kin.psi + 0.5 * kin.e_v @ M @ kin.e_v + a_c * kin.e_q @ kin.e_v
    psi1 = a_psi * kin.e_q @ kin.e_v + momentum @ kin.drift + a_c * kin.e_q_dot @ kin.e_v
    return V, kin.input_matrix.T @ momentum, psi1, kin.feedforward


# ----------------------------------------------------------------------------- the least-violation rule
def least_violation(problem, tolerance: float = 1e-12):
    """The QP's least-violation rule (docs: the QP) by exhaustive enumeration, for m ≤ 4 inputs:
    ``(u, slack, sigma)``.  The library solves it by active-set methods; this is the brute force
    it replaced, kept as their oracle (3ᵐ bound patterns × 2ᴸ row subsets).

    Stage 1: a minimiser of Σσ_i² over the box lies where some inputs sit at their bounds and the
    rest fit some rows in the least-squares sense (a vertex of the minimisers' polytope), so the
    best clipped candidate of all (bound pattern × row subset) is one.  Stage 2: the minimisers
    are the box points with N_i·u = N_i·u* on the rows violated at u* and the other rows held;
    the closest to the proposal solves the equality-constrained problem of its active set (other
    rows tight × bound pattern × CLF term on or off), so the best feasible candidate is it."""
    u_p = np.asarray(problem.u_proposed, dtype=float)
    m = len(u_p)
    assert m <= 4, "the enumeration grows as 3^m 2^L"
    limit = np.broadcast_to(np.asarray(problem.limit, dtype=float), (m,))
    H = np.eye(m) if problem.H is None else np.asarray(problem.H, dtype=float)
    T = np.linalg.inv(np.linalg.cholesky(H)).T
    a, b = np.asarray(problem.cbf_a, dtype=float).reshape(-1, m), np.asarray(problem.cbf_b, dtype=float)
    norms = np.linalg.norm(a @ T, axis=1)
    live = norms >= 1e-14
    N, c = a[live] / norms[live, None], b[live] / norms[live]
    L = len(c)
    patterns = [np.array(p, dtype=float) for p in itertools.product((-1.0, 0.0, 1.0), repeat=m)]

    def total(u):
        return float(np.sum(np.maximum(0.0, -(N @ u + c)) ** 2))

    u_star, best = np.clip(u_p, -limit, limit), np.inf
    for pattern in patterns:
        free = pattern == 0.0
        base = pattern * limit
        for subset in itertools.product((False, True), repeat=L):
            on = np.array(subset, dtype=bool)
            u = base.copy()
            if on.any() and free.any():
                target = -c[on] - N[on][:, ~free] @ base[~free]
                u[free] = np.linalg.lstsq(N[on][:, free], target, rcond=None)[0]
            u = np.clip(u, -limit, limit)
            if total(u) < best:
                u_star, best = u, total(u)
    sigma = np.maximum(0.0, -(N @ u_star + c))
    violated = sigma > tolerance * max(1.0, limit.max(), np.abs(c).max(initial=0.0))

    use_clf = problem.clf_a is not None
    clf_a = np.asarray(problem.clf_a, dtype=float) if use_clf else np.zeros(m)
    clf_b, weight = float(problem.clf_b), float(problem.slack_weight)
    scale = max(1.0, limit.max())
    others = np.flatnonzero(~violated)
    best_u, best_objective = None, np.inf
    for clf_on in (False, True) if use_clf else (False,):
        Q = H + (weight * np.outer(clf_a, clf_a) if clf_on else 0.0)
        g = H @ u_p - (weight * clf_b * clf_a if clf_on else 0.0)
        for subset in itertools.product((False, True), repeat=len(others)):
            tight = np.flatnonzero(violated).tolist() + [i for i, on in zip(others, subset) if on]
            rows = [N[i] for i in tight]
            targets = [N[i] @ u_star if violated[i] else -c[i] for i in tight]
            for pattern in patterns:
                C = np.array(rows + [np.eye(m)[j] for j in range(m) if pattern[j] != 0.0]).reshape(-1, m)
                d = np.array(targets + [pattern[j] * limit[j] for j in range(m) if pattern[j] != 0.0])
                kkt = np.block([[Q, C.T], [C, np.zeros((len(d), len(d)))]])
                u = (np.linalg.pinv(kkt) @ np.concatenate([g, d]))[:m]
                worst = max(
                    np.max(np.abs(N[violated] @ u - N[violated] @ u_star), initial=0.0),
                    np.max(-(N[~violated] @ u + c[~violated]), initial=0.0),
                    np.max(np.abs(u) - limit),
                )
                if worst > tolerance * scale:
                    continue
                slack = max(0.0, clf_a @ u + clf_b) if use_clf else 0.0
                objective = 0.5 * (u - u_p) @ H @ (u - u_p) + 0.5 * weight * slack**2
                if objective < best_objective:
                    best_u, best_objective = np.clip(u, -limit, limit), objective
    assert best_u is not None, "stage 1's minimiser is a feasible point of stage 2"
    slack = max(0.0, clf_a @ best_u + clf_b) if use_clf else 0.0
    return best_u, slack, sigma
