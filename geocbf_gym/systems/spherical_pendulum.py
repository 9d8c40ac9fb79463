"""Spherical pendulum on S² (docs: the three systems).

State ``q ∈ S²`` (unit vector), ``v = q̇ ∈ T_q S²``; input ``u ∈ R³`` whose tangential part
acts: q̈ = −|q̇|² q + P_q u (unit mass and length).  For a moving point c(t) ∈ S² with
``ω_c = c × ċ`` and ``ω̇_c = c × c̈``:

* Ψ = 1 − q·c, e_q = d₁Ψ = (q·c) q − c,
* transport T ċ = ω_c × q, e_v = q̇ − ω_c × q,
* ė_q = (q̇·c + q·ċ) q + (q·c) q̇ − ċ,
* ė_v = P_q u − |q̇|² q − ω̇_c × q − ω_c × q̇, so B = P_q and u_ff = P_q(ω̇_c × q + ω_c × q̇).

The kernels (``systems/kernels.py``) take an empty parameter array.
"""

from __future__ import annotations

import math

import numpy as np
from typing_extensions import override

from geocbf_gym.geometry import s2
from geocbf_gym.systems.base import ManifoldSystem, SystemKernels
from geocbf_gym.systems.compilation import jit

__all__ = ["SphericalPendulum"]


@jit(borrows=True)
def _derivative(x, u, p, out):
    # −|q̇|² q is the centripetal term; dividing q·u by the instantaneous |q|² keeps the embedded
    # ODE consistent with |q| = 1 even at the off-manifold RK4 stages.
    q0, q1, q2, v0, v1, v2 = x[0], x[1], x[2], x[3], x[4], x[5]
    k = (q0 * u[0] + q1 * u[1] + q2 * u[2]) / (q0 * q0 + q1 * q1 + q2 * q2) + (v0 * v0 + v1 * v1 + v2 * v2)
    out[0], out[1], out[2] = v0, v1, v2
    out[3], out[4], out[5] = u[0] - k * q0, u[1] - k * q1, u[2] - k * q2


@jit(borrows=True)
def _project(x, p):
    # q ← q/|q|, then v ← v − (q·v) q onto the tangent plane.
    inv = 1.0 / math.sqrt(x[0] * x[0] + x[1] * x[1] + x[2] * x[2])
    x[0], x[1], x[2] = x[0] * inv, x[1] * inv, x[2] * inv
    n = x[0] * x[3] + x[1] * x[4] + x[2] * x[5]
    x[3], x[4], x[5] = x[3] - n * x[0], x[4] - n * x[1], x[5] - n * x[2]


@jit(borrows=True)
def _rate_bound(x, u, duration, p):
    # d|q̇|²/dt = 2 q̇·q̈ = 2 q̇·P_q u ≤ 2|q̇||u| (q̇ ⊥ q), so |q̇| grows by at most |u| per second.
    speed = math.sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5])
    return speed + math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2]) * duration


@jit(borrows=True)
def _psi(x, c, p):
    return 1.0 - (x[0] * c[0] + x[1] * c[1] + x[2] * c[2])


@jit(borrows=True)
def _errors(x, c, c_rate, c_accel, p, out):
    q0, q1, q2, v0, v1, v2 = x[0], x[1], x[2], x[3], x[4], x[5]
    c0, c1, c2 = c[0], c[1], c[2]
    d0, d1, d2 = c_rate[0], c_rate[1], c_rate[2]
    a0, a1, a2 = c_accel[0], c_accel[1], c_accel[2]
    qc = q0 * c0 + q1 * c1 + q2 * c2
    w0, w1, w2 = c1 * d2 - c2 * d1, c2 * d0 - c0 * d2, c0 * d1 - c1 * d0  # ω_c = c × ċ
    k0, k1, k2 = c1 * a2 - c2 * a1, c2 * a0 - c0 * a2, c0 * a1 - c1 * a0  # ω̇_c = c × c̈
    rate = v0 * c0 + v1 * c1 + v2 * c2 + q0 * d0 + q1 * d1 + q2 * d2
    # a_ref = ω̇_c × q + ω_c × q̇
    r0 = k1 * q2 - k2 * q1 + w1 * v2 - w2 * v1
    r1 = k2 * q0 - k0 * q2 + w2 * v0 - w0 * v2
    r2 = k0 * q1 - k1 * q0 + w0 * v1 - w1 * v0
    vv = v0 * v0 + v1 * v1 + v2 * v2
    qr = q0 * r0 + q1 * r1 + q2 * r2
    out[0] = 1.0 - qc
    out[1], out[2], out[3] = qc * q0 - c0, qc * q1 - c1, qc * q2 - c2  # e_q
    out[4], out[5], out[6] = v0 - (w1 * q2 - w2 * q1), v1 - (w2 * q0 - w0 * q2), v2 - (w0 * q1 - w1 * q0)  # e_v
    out[7], out[8], out[9] = rate * q0 + qc * v0 - d0, rate * q1 + qc * v1 - d1, rate * q2 + qc * v2 - d2  # ė_q
    out[10], out[11], out[12] = -vv * q0 - r0, -vv * q1 - r1, -vv * q2 - r2  # drift
    out[13], out[14], out[15] = r0 - qr * q0, r1 - qr * q1, r2 - qr * q2  # u_ff = P_q a_ref


@jit(borrows=True)
def _input_transpose(x, w, p, out):
    # P_q = I − q qᵀ is symmetric.
    n = x[0] * w[0] + x[1] * w[1] + x[2] * w[2]
    out[0], out[1], out[2] = w[0] - n * x[0], w[1] - n * x[1], w[2] - n * x[2]


KERNELS = SystemKernels(_derivative, _project, _rate_bound, _psi, _errors, _input_transpose)


class SphericalPendulum(ManifoldSystem):
    """The unit spherical pendulum on S² of the module docstring."""

    manifold = "S2"
    configuration_shape = (3,)
    kernels = KERNELS
    configuration_bound = 1.0
    shield_margin = 0.01
    shield_energy_limit = 2.0  # |q̇| of 2 rad/s

    def __init__(self) -> None:
        self.parameters = np.zeros(0)

    @override
    def manifold_drift(self, q, v):
        return np.abs(np.sqrt(np.vecdot(q, q)) - 1.0) + np.abs(np.vecdot(q, v))

    @override
    def clf_weights(self, alpha, epsilon):
        # The paper's CLF, eq. 25: V = ½|e_v|² + ½αΨ + ε e_q·e_v.
        return (0.5 * alpha, epsilon)

    @property
    @override
    def metric(self):
        return np.eye(3)

    @override
    def psi_to_distance(self, psi):
        return np.arccos(np.clip(1.0 - np.asarray(psi), -1.0, 1.0))  # Ψ = 1 − cos(angle between q and c)

    @override
    def region_measure(self, b: float) -> float:
        # A cap {1 − q·c ≤ b} has area 2π(1 − cos θ) = 2π b (b ≤ 2).
        return 2.0 * np.pi * min(b, 2.0)

    @override
    def random_configuration(self, rng, scale: float = 1.0):
        return s2.normalize(rng.normal(size=3))
