"""Point mass on R³ (docs: the three systems).

State ``q, v = q̇ ∈ R³``, input force ``u``: q̈ = u / m with m = 2.5.  For a moving point c:
``Ψ = |q − c|²``, ``e_q = d₁Ψ = 2(q − c)`` (the paper drops the 2), the transport is the
identity, so ``e_v = q̇ − ċ``, and ė_v = u/m − c̈: B = I/m and u_ff = m c̈.

The kernels (``systems/kernels.py``) take the parameter array ``p = [m]``.
"""

from __future__ import annotations

import numpy as np
from typing_extensions import override

from geocbf_gym.systems.base import ManifoldSystem, SystemKernels
from geocbf_gym.systems.compilation import jit

__all__ = ["PointMass"]


@jit(borrows=True)
def _derivative(x, u, p, out):
    inv_m = 1.0 / p[0]
    for k in range(3):
        out[k] = x[3 + k]
        out[3 + k] = u[k] * inv_m


@jit(borrows=True)
def _project(x, p):
    pass  # R³ is flat: nothing to project


@jit(borrows=True)
def _rate_bound(x, u, duration, p):
    return 0.0  # nothing turns: RK4 is exact for the held input (q is quadratic in t)


@jit(borrows=True)
def _psi(x, c, p):
    r0, r1, r2 = x[0] - c[0], x[1] - c[1], x[2] - c[2]
    return r0 * r0 + r1 * r1 + r2 * r2


@jit(borrows=True)
def _errors(x, c, c_rate, c_accel, p, out):
    m = p[0]
    psi = 0.0
    for k in range(3):
        r = x[k] - c[k]
        e = x[3 + k] - c_rate[k]
        psi += r * r
        out[1 + k] = 2.0 * r  # e_q
        out[4 + k] = e  # e_v
        out[7 + k] = 2.0 * e  # ė_q
        out[10 + k] = -c_accel[k]  # drift
        out[13 + k] = m * c_accel[k]  # u_ff
    out[0] = psi


@jit(borrows=True)
def _input_transpose(x, w, p, out):
    inv_m = 1.0 / p[0]
    for k in range(3):
        out[k] = w[k] * inv_m


KERNELS = SystemKernels(_derivative, _project, _rate_bound, _psi, _errors, _input_transpose)


class PointMass(ManifoldSystem):
    """The point mass on R³ of the module docstring (m = 2.5 kg)."""

    manifold = "R3"
    configuration_shape = (3,)
    kernels = KERNELS
    shield_margin = 0.02
    shield_energy_limit = 12.0  # about 3 m/s for the 2.5 kg mass

    def __init__(self, mass: float = 2.5) -> None:
        if not (np.isfinite(mass) and mass > 0):
            raise ValueError(f"mass must be positive and finite, got {mass}")
        self.mass = float(mass)
        self.parameters = np.array([self.mass])
        self._metric = self.mass * np.eye(3)

    @override
    def manifold_drift(self, q, v):
        return np.zeros(np.shape(q)[:-1])

    @override
    def clf_weights(self, alpha, epsilon):
        # The paper's CLF, eq. 21: V = ½m|ė|² + ½α|e|² + ε e·ė with Ψ = |e|², d₁Ψ = 2e.
        return (0.5 * alpha, 0.5 * epsilon)

    @property
    @override
    def metric(self):
        return self._metric

    @override
    def psi_to_distance(self, psi):
        return np.sqrt(np.maximum(psi, 0.0))  # Ψ = |q − c|²

    @override
    def region_measure(self, b: float) -> float:
        return 4.0 / 3.0 * np.pi * b**1.5

    @override
    def random_configuration(self, rng, scale: float = 1.0):
        # Uniform in the ball of radius `scale`.
        x = rng.normal(size=3)
        return scale * rng.uniform() ** (1.0 / 3.0) * x / np.linalg.norm(x)
