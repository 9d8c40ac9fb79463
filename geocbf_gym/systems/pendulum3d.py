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
state is ``[R (row-major), Ω]``.
"""

from __future__ import annotations

import math

import numpy as np
from typing_extensions import override

from geocbf_gym.geometry import so3
from geocbf_gym.systems.base import ManifoldSystem, SystemKernels
from geocbf_gym.systems.kernels import inline

__all__ = ["RigidBodyPendulum"]

# Newton–Schulz projection: below this drift one step reaches rounding level (¾ε² < 1e-16).
_ONE_STEP_DRIFT = 1e-8
_MAX_PROJECTION_STEPS = 4


@inline
def _derivative(x, u, p, out):
    # Ṙ = R hat(Ω): row i of Ṙ is (row i of R) × Ω; Ω̇ = (JΩ × Ω + τ)/J (a division, as J⁻¹ is
    # applied everywhere else).
    w0, w1, w2 = x[9], x[10], x[11]
    for i in range(3):
        r0, r1, r2 = x[3 * i], x[3 * i + 1], x[3 * i + 2]
        out[3 * i] = r1 * w2 - r2 * w1
        out[3 * i + 1] = r2 * w0 - r0 * w2
        out[3 * i + 2] = r0 * w1 - r1 * w0
    J0, J1, J2 = p[0], p[1], p[2]
    j0, j1, j2 = J0 * w0, J1 * w1, J2 * w2
    out[9] = (j1 * w2 - j2 * w1 + u[0]) / J0
    out[10] = (j2 * w0 - j0 * w2 + u[1]) / J1
    out[11] = (j0 * w1 - j1 * w0 + u[2]) / J2


@inline
def _project(x, p):
    # Newton–Schulz steps R ← R(3I − RᵀR)/2 toward the polar factor.  Convergence is quadratic
    # (error ε → about ¾ε²), so one step takes an RK4 drift of ε ≤ 1e-8 to rounding; a second is
    # taken only after a fast, coarse step left a larger drift.  M = RᵀR is symmetric.
    a, b, c, d, e, f, g, h, i = x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], x[8]
    for _ in range(_MAX_PROJECTION_STEPS):
        m00 = a * a + d * d + g * g
        m11 = b * b + e * e + h * h
        m22 = c * c + f * f + i * i
        m01 = a * b + d * e + g * h
        m02 = a * c + d * f + g * i
        m12 = b * c + e * f + h * i
        n00, n11, n22 = 1.5 - 0.5 * m00, 1.5 - 0.5 * m11, 1.5 - 0.5 * m22
        n01, n02, n12 = -0.5 * m01, -0.5 * m02, -0.5 * m12
        a, b, c, d, e, f, g, h, i = (
            a * n00 + b * n01 + c * n02,
            a * n01 + b * n11 + c * n12,
            a * n02 + b * n12 + c * n22,
            d * n00 + e * n01 + f * n02,
            d * n01 + e * n11 + f * n12,
            d * n02 + e * n12 + f * n22,
            g * n00 + h * n01 + i * n02,
            g * n01 + h * n11 + i * n12,
            g * n02 + h * n12 + i * n22,
        )
        if max(abs(m00 - 1.0), abs(m11 - 1.0), abs(m22 - 1.0), abs(m01), abs(m02), abs(m12)) < _ONE_STEP_DRIFT:
            break
    x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], x[8] = a, b, c, d, e, f, g, h, i


@inline
def _rate_bound(x, u, duration, p):
    # With E = ½ΩᵀJΩ: Ė = Ω·τ (the gyroscopic term does no work) and |Ω|² ≤ 2E/J_min, so
    # d√E/dt ≤ |τ|/√(2 J_min) and |Ω(t)| ≤ √(2E₀/J_min) + |τ| t / J_min.
    J0, J1, J2 = p[0], p[1], p[2]
    w0, w1, w2 = x[9], x[10], x[11]
    j_min = min(J0, min(J1, J2))
    energy_term = math.sqrt((J0 * w0 * w0 + J1 * w1 * w1 + J2 * w2 * w2) / j_min)
    return energy_term + math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2]) * (duration / j_min)


@inline
def _psi(x, c, p):
    # ½ tr(I − R_cᵀR) = (3 − Σ_ij (R_c)_ij R_ij) / 2.
    total = 0.0
    for k in range(9):
        total += x[k] * c[k]
    return 0.5 * (3.0 - total)


@inline
def _errors(x, c, c_rate, c_accel, p, out):
    # R̃ = R_cᵀR, entries tij = Σ_k (R_c)_ki R_kj (scalars: no allocation on this hot path).
    t00 = c[0] * x[0] + c[3] * x[3] + c[6] * x[6]
    t01 = c[0] * x[1] + c[3] * x[4] + c[6] * x[7]
    t02 = c[0] * x[2] + c[3] * x[5] + c[6] * x[8]
    t10 = c[1] * x[0] + c[4] * x[3] + c[7] * x[6]
    t11 = c[1] * x[1] + c[4] * x[4] + c[7] * x[7]
    t12 = c[1] * x[2] + c[4] * x[5] + c[7] * x[8]
    t20 = c[2] * x[0] + c[5] * x[3] + c[8] * x[6]
    t21 = c[2] * x[1] + c[5] * x[4] + c[8] * x[7]
    t22 = c[2] * x[2] + c[5] * x[5] + c[8] * x[8]
    trace = t00 + t11 + t22
    W0, W1, W2 = x[9], x[10], x[11]
    # R̃ᵀΩ_c and R̃ᵀΩ̇_c: (R̃ᵀy)_i = Σ_j tji y_j.
    w0, w1, w2 = c_rate[0], c_rate[1], c_rate[2]
    a0, a1, a2 = c_accel[0], c_accel[1], c_accel[2]
    p0, p1, p2 = t00 * w0 + t10 * w1 + t20 * w2, t01 * w0 + t11 * w1 + t21 * w2, t02 * w0 + t12 * w1 + t22 * w2
    s0, s1, s2 = t00 * a0 + t10 * a1 + t20 * a2, t01 * a0 + t11 * a1 + t21 * a2, t02 * a0 + t12 * a1 + t22 * a2
    e0, e1, e2 = W0 - p0, W1 - p1, W2 - p2
    out[0] = 0.5 * (3.0 - trace)
    out[1], out[2], out[3] = 0.5 * (t21 - t12), 0.5 * (t02 - t20), 0.5 * (t10 - t01)  # e_R
    out[4], out[5], out[6] = e0, e1, e2  # e_Ω
    # ė_R = C e_Ω with C = ½(tr(R̃) I − R̃ᵀ).
    out[7] = 0.5 * (trace * e0 - (t00 * e0 + t10 * e1 + t20 * e2))
    out[8] = 0.5 * (trace * e1 - (t01 * e0 + t11 * e1 + t21 * e2))
    out[9] = 0.5 * (trace * e2 - (t02 * e0 + t12 * e1 + t22 * e2))
    J0, J1, J2 = p[0], p[1], p[2]
    j0, j1, j2 = J0 * W0, J1 * W1, J2 * W2
    # drift = J⁻¹(JΩ × Ω) + Ω × R̃ᵀΩ_c − R̃ᵀΩ̇_c, and τ_ff = −J drift.
    d0 = (j1 * W2 - j2 * W1) / J0 + (W1 * p2 - W2 * p1) - s0
    d1 = (j2 * W0 - j0 * W2) / J1 + (W2 * p0 - W0 * p2) - s1
    d2 = (j0 * W1 - j1 * W0) / J2 + (W0 * p1 - W1 * p0) - s2
    out[10], out[11], out[12] = d0, d1, d2
    out[13], out[14], out[15] = -J0 * d0, -J1 * d1, -J2 * d2


@inline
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
        return np.arccos(np.clip(1.0 - np.asarray(psi), -1.0, 1.0))  # Ψ = 1 − cos(rotation angle of R_cᵀR)

    @override
    def region_measure(self, b: float) -> float:
        # Ψ = 1 − cos θ (θ the angle of R̃); the Haar measure of {angle ≤ θ} is (θ − sin θ)/π.
        theta = np.arccos(np.clip(1.0 - b, -1.0, 1.0))
        return float((theta - np.sin(theta)) / np.pi)

    @override
    def random_configuration(self, rng, scale: float = 1.0):
        # A uniform unit quaternion gives a Haar-uniform rotation.
        x = rng.normal(size=4)
        w, a, b, c = x / np.linalg.norm(x)
        return np.array(
            [
                [1 - 2 * (b * b + c * c), 2 * (a * b - c * w), 2 * (a * c + b * w)],
                [2 * (a * b + c * w), 1 - 2 * (a * a + c * c), 2 * (b * c - a * w)],
                [2 * (a * c - b * w), 2 * (b * c + a * w), 1 - 2 * (a * a + b * b)],
            ]
        )
