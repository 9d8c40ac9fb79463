"""Spherical pendulum on S² (SPEC.md §3).

State ``q ∈ S²`` (unit vector), ``v = q̇ ∈ T_q S²``; input ``u ∈ R³`` whose tangential part
acts: q̈ = −|q̇|² q + P_q u (unit mass and length).  For a moving point c(t) ∈ S² with
``ω_c = c × ċ`` and ``ω̇_c = c × c̈``:

* Ψ = 1 − q·c, e_q = d₁Ψ = (q·c) q − c,
* transport T ċ = ω_c × q, e_v = q̇ − ω_c × q,
* ė_q = (q̇·c + q·ċ) q + (q·c) q̇ − ċ,
* ė_v = P_q u − |q̇|² q − ω̇_c × q − ω_c × q̇, so B = P_q and u_ff = P_q(ω̇_c × q + ω_c × q̇).
"""

from __future__ import annotations

import numpy as np

from geocbf_gym.geometry import s2
from geocbf_gym.geometry.so3 import cross
from geocbf_gym.systems.base import ErrorKinematics, ManifoldSystem, dot3, sqrt
from geocbf_gym.systems.curves import PointSample

__all__ = ["SphericalPendulum"]


_dot = np.vecdot


class SphericalPendulum(ManifoldSystem):
    manifold = "S2"
    configuration_shape = (3,)

    def dynamics(self, q, v, u):
        # −|q̇|² q is the centripetal term; using the instantaneous |q|² keeps the embedded ODE
        # consistent with the constraint |q| = 1 even at the off-manifold RK4 stages.
        # derivative_flat's arithmetic in its order (module docstring of systems/base.py).
        k = dot3(q, u) / dot3(q, q) + dot3(v, v)
        return v, u - k[..., None] * q

    def project(self, q, v):
        return self.rows_to_state(self.project_flat(self.state_rows(q, v)))

    def derivative_flat(self, x, u):
        q0, q1, q2, v0, v1, v2 = x
        k = (q0 * u[0] + q1 * u[1] + q2 * u[2]) / (q0 * q0 + q1 * q1 + q2 * q2) + (v0 * v0 + v1 * v1 + v2 * v2)
        return (v0, v1, v2, u[0] - k * q0, u[1] - k * q1, u[2] - k * q2)

    def project_flat(self, x):
        q0, q1, q2, v0, v1, v2 = x
        inv = 1.0 / sqrt(q0 * q0 + q1 * q1 + q2 * q2)
        q0, q1, q2 = q0 * inv, q1 * inv, q2 * inv
        n = q0 * v0 + q1 * v1 + q2 * v2
        return [q0, q1, q2, v0 - n * q0, v1 - n * q1, v2 - n * q2]

    def psi_flat(self, x, c):
        return 1.0 - (x[0] * c[0] + x[1] * c[1] + x[2] * c[2])

    def manifold_drift(self, q, v):
        return np.abs(np.sqrt(_dot(q, q)) - 1.0) + np.abs(_dot(q, v))

    def clf_weights(self, alpha, epsilon):
        # The paper's CLF, eq. 25: V = ½|e_v|² + ½αΨ + ε e_q·e_v.
        return (0.5 * alpha, epsilon)

    @property
    def metric(self):
        return np.eye(3)

    def psi(self, q, c):
        return 1.0 - dot3(q, c)

    def error_kinematics(self, q, v, point: PointSample) -> ErrorKinematics:
        c, c_dot, c_ddot = point
        qc = _dot(q, c)
        omega = cross(c, c_dot)
        omega_dot = cross(c, c_ddot)
        e_v = v - cross(omega, q)
        e_q_dot = (_dot(v, c) + _dot(q, c_dot))[..., None] * q + qc[..., None] * v - c_dot
        reference_accel = cross(omega_dot, q) + cross(omega, v)
        return ErrorKinematics(
            psi=1.0 - qc,
            e_q=qc[..., None] * q - c,
            e_v=e_v,
            e_q_dot=e_q_dot,
            input_matrix=s2.tangent_projection(q),
            drift=-_dot(v, v)[..., None] * q - reference_accel,
            feedforward=s2.to_tangent(q, reference_accel),
        )

    def psi_to_distance(self, psi):
        return np.arccos(np.clip(1.0 - np.asarray(psi), -1.0, 1.0))  # Ψ = 1 − cos(angle between q and c)

    def error_kinematics_flat(self, x, point):
        q0, q1, q2, v0, v1, v2 = x
        (c0, c1, c2), (d0, d1, d2), (a0, a1, a2) = point
        qc = q0 * c0 + q1 * c1 + q2 * c2
        w0, w1, w2 = c1 * d2 - c2 * d1, c2 * d0 - c0 * d2, c0 * d1 - c1 * d0  # ω_c = c × ċ
        k0, k1, k2 = c1 * a2 - c2 * a1, c2 * a0 - c0 * a2, c0 * a1 - c1 * a0  # ω̇_c = c × c̈
        e_v = (v0 - (w1 * q2 - w2 * q1), v1 - (w2 * q0 - w0 * q2), v2 - (w0 * q1 - w1 * q0))
        rate = v0 * c0 + v1 * c1 + v2 * c2 + q0 * d0 + q1 * d1 + q2 * d2
        e_q_dot = (rate * q0 + qc * v0 - d0, rate * q1 + qc * v1 - d1, rate * q2 + qc * v2 - d2)
        # a_ref = ω̇_c × q + ω_c × q̇
        r0 = k1 * q2 - k2 * q1 + w1 * v2 - w2 * v1
        r1 = k2 * q0 - k0 * q2 + w2 * v0 - w0 * v2
        r2 = k0 * q1 - k1 * q0 + w0 * v1 - w1 * v0
        vv = v0 * v0 + v1 * v1 + v2 * v2
        qr = q0 * r0 + q1 * r1 + q2 * r2
        return (
            1.0 - qc,
            (qc * q0 - c0, qc * q1 - c1, qc * q2 - c2),
            e_v,
            e_q_dot,
            (-vv * q0 - r0, -vv * q1 - r1, -vv * q2 - r2),
            (r0 - qr * q0, r1 - qr * q1, r2 - qr * q2),
        )

    def rate_bound_flat(self, x, u, duration):
        # d|q̇|²/dt = 2 q̇·q̈ = 2 q̇·P_q u ≤ 2|q̇||u| (q̇ ⊥ q), so |q̇| grows by at most |u| per second.
        v0, v1, v2 = x[3], x[4], x[5]
        return sqrt(v0 * v0 + v1 * v1 + v2 * v2) + sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2]) * duration

    def input_transpose_flat(self, x, w):
        q0, q1, q2 = x[0], x[1], x[2]
        n = q0 * w[0] + q1 * w[1] + q2 * w[2]
        return (w[0] - n * q0, w[1] - n * q1, w[2] - n * q2)  # P_q is symmetric

    def region_measure(self, b: float) -> float:
        # A cap {1 − q·c ≤ b} has area 2π(1 − cos θ) = 2π b (b ≤ 2).
        return 2.0 * np.pi * min(b, 2.0)

    def random_configuration(self, rng, scale: float = 1.0):
        return s2.normalize(rng.normal(size=3))
