"""3D rigid-body pendulum on SO(3) (docs: the three systems).

State ``R ∈ SO(3)`` and body angular velocity ``Ω``; input torque ``τ``:
Ṙ = R hat(Ω), J Ω̇ = JΩ × Ω + τ, with J = diag(0.1, 0.2, 0.5).  For a moving rotation R_c(t)
with body rate Ω_c and Ω̇_c, and R̃ = R_cᵀ R:

* Ψ = ½ tr(I − R̃), e_q = e_R = ½ vee(R̃ − R̃ᵀ),
* transport: e_v = e_Ω = Ω − R̃ᵀ Ω_c,
* ė_R = C e_Ω with C = ½(tr(R̃) I − R̃ᵀ),
* ė_Ω = J⁻¹τ + J⁻¹(JΩ × Ω) + Ω × R̃ᵀΩ_c − R̃ᵀΩ̇_c, so B = J⁻¹ and
  τ_ff = Ω × JΩ + J(−Ω × R̃ᵀΩ_c + R̃ᵀΩ̇_c).

The kernels (``systems/kernels.py``) take the parameter array ``p = [J₁, J₂, J₃]``; the flat
state is ``[R (row-major), Ω]``.  The formulas are those of a rigid body's attitude, compiled
once in ``rigid_body.py`` (the free flyer's attitude uses the same).
"""

from __future__ import annotations

import math

import numpy as np
from typing_extensions import override

from geocbf_gym.geometry import so3
from geocbf_gym.systems.base import ManifoldSystem, SystemKernels
from geocbf_gym.systems.compilation import jit
from geocbf_gym.systems.rigid_body import (
    attitude_derivative,
    attitude_errors,
    attitude_project,
    attitude_psi,
    attitude_rate_bound,
)

__all__ = ["RigidBodyPendulum"]


@jit(borrows=True)
def _derivative(x, u, p, out):
    attitude_derivative(x, 0, 3, 9, u[0], u[1], u[2], p[0], p[1], p[2], out)


@jit(borrows=True)
def _project(x, p):
    attitude_project(x, 0, 3)


@jit(borrows=True)
def _rate_bound(x, u, duration, p):
    torque = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    return attitude_rate_bound(x, 9, torque, duration, p[0], p[1], p[2])


@jit(borrows=True)
def _psi(x, c, p):
    return attitude_psi(x, 0, 3, c, 0, 3)


@jit(borrows=True)
def _errors(x, c, c_rate, c_accel, p, out):
    out[0] = attitude_errors(x, 0, 3, 9, c, 0, 3, c_rate, c_accel, 0, p[0], p[1], p[2], out, 3, 0)


@jit(borrows=True)
def _input_transpose(x, w, p, out):
    out[0], out[1], out[2] = w[0] / p[0], w[1] / p[1], w[2] / p[2]  # B = J⁻¹ is diagonal


KERNELS = SystemKernels(_derivative, _project, _rate_bound, _psi, _errors, _input_transpose)


class RigidBodyPendulum(ManifoldSystem):
    """The rigid-body pendulum on SO(3) of the module docstring (J = diag(0.1, 0.2, 0.5))."""

    manifold = "SO3"
    configuration_shape = (3, 3)
    kernels = KERNELS
    configuration_bound = 1.0
    shield_margin = 0.01
    shield_energy_limit = 0.5  # |Ω| of 1.4–3.2 rad/s, by axis

    def __init__(self, inertia=(0.1, 0.2, 0.5)) -> None:
        inertia = np.array(inertia, dtype=float)
        if inertia.shape != (3,) or not np.all(np.isfinite(inertia)) or np.any(inertia <= 0):
            raise ValueError(f"inertia must be 3 positive principal moments, got {inertia}")
        self.inertia = inertia
        self.parameters = inertia.copy()
        self._metric = np.diag(inertia)

    @override
    def manifold_drift(self, q, v):
        return so3.orthogonality_error(q)

    @override
    def clf_weights(self, alpha, epsilon):
        # The paper's CLF, eq. 28: V = ½e_ΩᵀJe_Ω + αΨ + ε e_R·e_Ω.
        return (alpha, epsilon)

    @property
    @override
    def metric(self):
        return self._metric

    @override
    def psi_to_distance(self, psi):
        # Ψ = 1 − cos(rotation angle of R_cᵀR); the clip as minimum/maximum (np.clip's wrapper costs more)
        return np.arccos(np.minimum(np.maximum(1.0 - np.asarray(psi), -1.0), 1.0))

    @override
    def region_measure(self, b: float) -> float:
        # Ψ = 1 − cos θ (θ the angle of R̃); the Haar measure of {angle ≤ θ} is (θ − sin θ)/π.
        theta = np.arccos(np.minimum(np.maximum(1.0 - b, -1.0), 1.0))
        return float((theta - np.sin(theta)) / np.pi)

    @override
    def random_configuration(self, rng, scale: float = 1.0):
        # A uniform unit quaternion gives a Haar-uniform rotation.
        x = rng.normal(size=4)
        return so3.from_unit_quaternion(x / np.linalg.norm(x))
