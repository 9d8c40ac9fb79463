"""Point mass on R³ (SPEC.md §2).

State ``q, v = q̇ ∈ R³``, input force ``u``: q̈ = u / m with m = 2.5.  For a moving point c:
``Ψ = |q − c|²``, ``e_q = d₁Ψ = 2(q − c)`` (the paper drops the 2, SPEC.md §7.1), the transport
is the identity, so ``e_v = q̇ − ċ``, and ė_v = u/m − c̈.
"""

from __future__ import annotations

import numpy as np

from geocbf_gym.systems.base import ErrorKinematics, ManifoldSystem, dot3
from geocbf_gym.systems.curves import PointSample

__all__ = ["PointMass"]


class PointMass(ManifoldSystem):
    manifold = "R3"
    configuration_shape = (3,)

    def __init__(self, mass: float = 2.5) -> None:
        if not (np.isfinite(mass) and mass > 0):
            raise ValueError(f"mass must be positive and finite, got {mass}")
        self.mass = float(mass)
        self._metric = self.mass * np.eye(3)

    def dynamics(self, q, v, u):
        return v, u / self.mass

    def project(self, q, v):
        return q, v

    def derivative_flat(self, x, u):
        inv_m = 1.0 / self.mass
        return (x[3], x[4], x[5], u[0] * inv_m, u[1] * inv_m, u[2] * inv_m)

    def step_flat(self, x, u, dt):
        # The closed form of step(), on floats.
        s = dt / self.mass
        half = 0.5 * dt * s
        return [
            x[0] + dt * x[3] + half * u[0],
            x[1] + dt * x[4] + half * u[1],
            x[2] + dt * x[5] + half * u[2],
            x[3] + s * u[0],
            x[4] + s * u[1],
            x[5] + s * u[2],
        ]

    def step_rows(self, x, u, dt):
        return np.array(self.step_flat(x, u, dt))  # the closed form is already one operation per row

    def project_flat(self, x):
        return x

    def rate_bound_flat(self, x, u, duration):
        return 0.0  # step_flat is exact at any speed

    def psi_flat(self, x, c):
        r0, r1, r2 = x[0] - c[0], x[1] - c[1], x[2] - c[2]
        return r0 * r0 + r1 * r1 + r2 * r2

    def manifold_drift(self, q, v):
        return np.zeros(np.shape(q)[:-1])

    def clf_weights(self, alpha, epsilon):
        # The paper's CLF, eq. 21: V = ½m|ė|² + ½α|e|² + ε e·ė with Ψ = |e|², d₁Ψ = 2e.
        return (0.5 * alpha, 0.5 * epsilon)

    @property
    def metric(self):
        return self._metric

    def psi(self, q, c):
        r = q - c
        return dot3(r, r)

    def error_kinematics(self, q, v, point: PointSample) -> ErrorKinematics:
        c, c_dot, c_ddot = point
        r = q - c
        e_v = v - c_dot
        shape = np.broadcast_shapes(np.shape(q), np.shape(c))
        return ErrorKinematics(
            psi=np.vecdot(r, r),
            e_q=2.0 * r,
            e_v=e_v,
            e_q_dot=2.0 * e_v,
            input_matrix=np.broadcast_to(np.eye(3) / self.mass, (*shape[:-1], 3, 3)),
            drift=-np.broadcast_to(c_ddot, shape),
            feedforward=self.mass * np.broadcast_to(c_ddot, shape),
        )

    def psi_to_distance(self, psi):
        return np.sqrt(np.maximum(psi, 0.0))  # Ψ = |q − c|²

    def error_kinematics_flat(self, x, point):
        (c0, c1, c2), (d0, d1, d2), (a0, a1, a2) = point
        r0, r1, r2 = x[0] - c0, x[1] - c1, x[2] - c2
        e0, e1, e2 = x[3] - d0, x[4] - d1, x[5] - d2
        m = self.mass
        return (
            r0 * r0 + r1 * r1 + r2 * r2,
            (2.0 * r0, 2.0 * r1, 2.0 * r2),
            (e0, e1, e2),
            (2.0 * e0, 2.0 * e1, 2.0 * e2),
            (-a0, -a1, -a2),
            (m * a0, m * a1, m * a2),
        )

    def input_transpose_flat(self, x, w):
        inv_m = 1.0 / self.mass
        return (w[0] * inv_m, w[1] * inv_m, w[2] * inv_m)

    def region_measure(self, b: float) -> float:
        return 4.0 / 3.0 * np.pi * b**1.5

    def random_configuration(self, rng, scale: float = 1.0):
        # Uniform in the ball of radius `scale`.
        x = rng.normal(size=3)
        return scale * rng.uniform() ** (1.0 / 3.0) * x / np.linalg.norm(x)
