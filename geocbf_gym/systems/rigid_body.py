"""The attitude of a rigid body, compiled once: kinematics, Euler's equation, the projection
onto SO(3) and the configuration errors on SO(3) (docs: the configuration-error interface).

A rotation R and a body rate Ω with principal moments J = diag(J₀, J₁, J₂) and body torque τ:
Ṙ = R hat(Ω), J Ω̇ = JΩ × Ω + τ.  For a moving rotation R_c(t) with body rate Ω_c and Ω̇_c,
and R̃ = R_cᵀ R:

* Ψ = ½ tr(I − R̃), e_R = ½ vee(R̃ − R̃ᵀ),
* e_Ω = Ω − R̃ᵀ Ω_c, ė_R = C e_Ω with C = ½(tr(R̃) I − R̃ᵀ),
* ė_Ω = J⁻¹τ + drift, drift = J⁻¹(JΩ × Ω) + Ω × R̃ᵀΩ_c − R̃ᵀΩ̇_c, and τ_ff = −J drift.

The pendulum on SO(3) (``pendulum3d.py``) is this alone; the free flyer on SE(3)
(``free_flyer.py``) is this and a point mass.  So that both call the same code, every helper
reads R from the flat state at ``x[r + stride·i + j]`` (row i, column j: stride 3 for a
rotation stored alone, 4 inside a 4×4 pose) and Ω from ``x[w:w + 3]``, a centre R_c likewise
from ``c[c_r + c_stride·i + j]`` and its rates from ``c_rate[rate_at:]``, ``c_accel[rate_at:]``,
and the error helper writes its parts of an ``errors`` output (``systems/kernels.py``) from the
offset ``at`` of each block of ``nv`` entries.
"""

from __future__ import annotations

import math

from geocbf_gym.systems.compilation import jit

__all__ = [
    "attitude_derivative",
    "attitude_errors",
    "attitude_project",
    "attitude_psi",
    "attitude_rate_bound",
]

# Newton–Schulz projection: below this drift one step reaches rounding level (¾ε² < 1e-16).
_ONE_STEP_DRIFT = 1e-8
_MAX_PROJECTION_STEPS = 4


@jit(borrows=True)
def attitude_derivative(x, r, stride, w, torque0, torque1, torque2, J0, J1, J2, out):
    """Ṙ = R hat(Ω) and Ω̇ = (JΩ × Ω + τ)/J into ``out`` at the state's own indices."""
    # Row i of Ṙ is (row i of R) × Ω; Ω̇ divides by J, as J⁻¹ is applied everywhere else.
    w0, w1, w2 = x[w], x[w + 1], x[w + 2]
    for i in range(3):
        at = r + stride * i
        r0, r1, r2 = x[at], x[at + 1], x[at + 2]
        out[at] = r1 * w2 - r2 * w1
        out[at + 1] = r2 * w0 - r0 * w2
        out[at + 2] = r0 * w1 - r1 * w0
    j0, j1, j2 = J0 * w0, J1 * w1, J2 * w2
    out[w] = (j1 * w2 - j2 * w1 + torque0) / J0
    out[w + 1] = (j2 * w0 - j0 * w2 + torque1) / J1
    out[w + 2] = (j0 * w1 - j1 * w0 + torque2) / J2


@jit(borrows=True)
def attitude_project(x, r, stride):
    """R moved onto SO(3) in place by Newton–Schulz steps R ← R(3I − RᵀR)/2."""
    # Convergence toward the polar factor is quadratic (error ε → about ¾ε²), so one step takes
    # an RK4 drift of ε ≤ 1e-8 to rounding; a second is taken only after a fast, coarse step
    # left a larger drift.  M = RᵀR is symmetric.
    s = stride
    a, b, c = x[r], x[r + 1], x[r + 2]
    d, e, f = x[r + s], x[r + s + 1], x[r + s + 2]
    g, h, i = x[r + 2 * s], x[r + 2 * s + 1], x[r + 2 * s + 2]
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
    x[r], x[r + 1], x[r + 2] = a, b, c
    x[r + s], x[r + s + 1], x[r + s + 2] = d, e, f
    x[r + 2 * s], x[r + 2 * s + 1], x[r + 2 * s + 2] = g, h, i


@jit(borrows=True)
def attitude_rate_bound(x, w, torque_norm, duration, J0, J1, J2):
    """A bound on |Ω| within ``duration`` under a held torque of norm ``torque_norm``."""
    # With E = ½ΩᵀJΩ: Ė = Ω·τ (the gyroscopic term does no work) and |Ω|² ≤ 2E/J_min, so
    # d√E/dt ≤ |τ|/√(2 J_min) and |Ω(t)| ≤ √(2E₀/J_min) + |τ| t / J_min.
    w0, w1, w2 = x[w], x[w + 1], x[w + 2]
    j_min = min(J0, min(J1, J2))
    energy_term = math.sqrt((J0 * w0 * w0 + J1 * w1 * w1 + J2 * w2 * w2) / j_min)
    return energy_term + torque_norm * (duration / j_min)


@jit(borrows=True)
def attitude_psi(x, r, stride, c, c_r, c_stride):
    """½ tr(I − R_cᵀR) = (3 − Σ_ij (R_c)_ij R_ij) / 2."""
    total = 0.0
    for i in range(3):
        for j in range(3):
            total += x[r + stride * i + j] * c[c_r + c_stride * i + j]
    return 0.5 * (3.0 - total)


@jit(borrows=True)
def attitude_errors(x, r, stride, w, c, c_r, c_stride, c_rate, c_accel, rate_at, J0, J1, J2, out, nv, at):
    """The errors w.r.t. the moving rotation (R_c, Ω_c, Ω̇_c) (module docstring): e_R, e_Ω, ė_R,
    the drift and τ_ff written at ``at`` of their blocks of ``out``; returns Ψ."""
    s = stride
    # R_c's entries, row-major.
    c00, c01, c02 = c[c_r], c[c_r + 1], c[c_r + 2]
    c10, c11, c12 = c[c_r + c_stride], c[c_r + c_stride + 1], c[c_r + c_stride + 2]
    c20, c21, c22 = c[c_r + 2 * c_stride], c[c_r + 2 * c_stride + 1], c[c_r + 2 * c_stride + 2]
    # R̃ = R_cᵀR, entries tij = Σ_k (R_c)_ki R_kj (scalars: no allocation on this hot path).
    t00 = c00 * x[r] + c10 * x[r + s] + c20 * x[r + 2 * s]
    t01 = c00 * x[r + 1] + c10 * x[r + s + 1] + c20 * x[r + 2 * s + 1]
    t02 = c00 * x[r + 2] + c10 * x[r + s + 2] + c20 * x[r + 2 * s + 2]
    t10 = c01 * x[r] + c11 * x[r + s] + c21 * x[r + 2 * s]
    t11 = c01 * x[r + 1] + c11 * x[r + s + 1] + c21 * x[r + 2 * s + 1]
    t12 = c01 * x[r + 2] + c11 * x[r + s + 2] + c21 * x[r + 2 * s + 2]
    t20 = c02 * x[r] + c12 * x[r + s] + c22 * x[r + 2 * s]
    t21 = c02 * x[r + 1] + c12 * x[r + s + 1] + c22 * x[r + 2 * s + 1]
    t22 = c02 * x[r + 2] + c12 * x[r + s + 2] + c22 * x[r + 2 * s + 2]
    trace = t00 + t11 + t22
    W0, W1, W2 = x[w], x[w + 1], x[w + 2]
    # R̃ᵀΩ_c and R̃ᵀΩ̇_c: (R̃ᵀy)_i = Σ_j tji y_j.
    w0, w1, w2 = c_rate[rate_at], c_rate[rate_at + 1], c_rate[rate_at + 2]
    a0, a1, a2 = c_accel[rate_at], c_accel[rate_at + 1], c_accel[rate_at + 2]
    p0, p1, p2 = t00 * w0 + t10 * w1 + t20 * w2, t01 * w0 + t11 * w1 + t21 * w2, t02 * w0 + t12 * w1 + t22 * w2
    s0, s1, s2 = t00 * a0 + t10 * a1 + t20 * a2, t01 * a0 + t11 * a1 + t21 * a2, t02 * a0 + t12 * a1 + t22 * a2
    e0, e1, e2 = W0 - p0, W1 - p1, W2 - p2
    eq, ev, eqd, drift, ff = 1 + at, 1 + nv + at, 1 + 2 * nv + at, 1 + 3 * nv + at, 1 + 4 * nv + at
    out[eq], out[eq + 1], out[eq + 2] = 0.5 * (t21 - t12), 0.5 * (t02 - t20), 0.5 * (t10 - t01)  # e_R
    out[ev], out[ev + 1], out[ev + 2] = e0, e1, e2  # e_Ω
    # ė_R = C e_Ω with C = ½(tr(R̃) I − R̃ᵀ).
    out[eqd] = 0.5 * (trace * e0 - (t00 * e0 + t10 * e1 + t20 * e2))
    out[eqd + 1] = 0.5 * (trace * e1 - (t01 * e0 + t11 * e1 + t21 * e2))
    out[eqd + 2] = 0.5 * (trace * e2 - (t02 * e0 + t12 * e1 + t22 * e2))
    j0, j1, j2 = J0 * W0, J1 * W1, J2 * W2
    d0 = (j1 * W2 - j2 * W1) / J0 + (W1 * p2 - W2 * p1) - s0
    d1 = (j2 * W0 - j0 * W2) / J1 + (W2 * p0 - W0 * p2) - s1
    d2 = (j0 * W1 - j1 * W0) / J2 + (W0 * p1 - W1 * p0) - s2
    out[drift], out[drift + 1], out[drift + 2] = d0, d1, d2
    out[ff], out[ff + 1], out[ff + 2] = -J0 * d0, -J1 * d1, -J2 * d2
    return 0.5 * (3.0 - trace)
