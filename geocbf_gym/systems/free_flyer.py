"""Free-flying rigid body on SE(3) (docs/theory/systems.md: the free flyer).

Configuration the pose ``q = [[R, p], [0, 1]]`` (a 4×4 matrix: attitude R ∈ SO(3), position
p ∈ R³), velocity ``(v, Ω)`` with v = ṗ inertial and Ω the body rate, input ``u = (f, τ)`` with
**f the force in the body frame** (body-fixed thrusters) and τ the body torque:

    ṗ = v,   m v̇ = R f,   Ṙ = R hat(Ω),   J Ω̇ = JΩ × Ω + τ,

m = 2.5, J = diag(0.1, 0.2, 0.5).  Every position row of the QP depends on the attitude through
R f: the coupling the product adds.  The velocity and input coordinates are ordered (position,
attitude), so B = blockdiag(R/m, J⁻¹) and Bᵀw = (Rᵀw_p/m, J⁻¹w_R).

Three configuration errors (error kinds, ``ManifoldSystem.error_kind``), each with the
interface of ``systems/kernels.py`` in these coordinates:

* **kind 0, pose** (the reference is tracked with it; centre a pose [[R_c, c], [0, 1]] with
  rate (ċ, Ω_c)): Ψ = |p − c|² + κ·½ tr(I − R_cᵀR), e_q = (2(p − c), κ e_R), e_v = (v − ċ, e_Ω).
  The attitude weight κ = 0.4 makes the one CLF of the generic construction, with the point
  mass's weights (½α, ½ε), exactly the sum of the R³ CLF with (α, ε) and the SO(3) CLF with
  (½κα, ½κε) = (2, 0.2) at α = 10, ε = 1 (docs/theory/systems.md: the free flyer);
* **kind 1, position** (centre a point c of R³): Ψ = |p − c|², e_q = (2(p − c), 0);
* **kind 2, attitude** (centre a rotation R_c): Ψ = ½ tr(I − R_cᵀR), e_q = (0, e_R).

The attitude formulas are the rigid body's of ``rigid_body.py``, shared with the pendulum on
SO(3).  The kernels take ``p = [m, J₀, J₁, J₂, κ]``; the flat state is
``[q (4×4, row-major), v, Ω]`` (22 numbers: R at indices 0–2, 4–6, 8–10, p at 3, 7, 11).
"""

from __future__ import annotations

import math

import numpy as np
from typing_extensions import override

from geocbf_gym.geometry import so3
from geocbf_gym.systems.base import ErrorKind, ManifoldSystem, SystemKernels
from geocbf_gym.systems.compilation import jit
from geocbf_gym.systems.rigid_body import (
    attitude_derivative,
    attitude_errors,
    attitude_project,
    attitude_psi,
    attitude_rate_bound,
)

__all__ = ["ATTITUDE", "POSE", "POSITION", "FreeFlyer"]

#: The error kinds of the free flyer's regions (module docstring).
POSE, POSITION, ATTITUDE = 0, 1, 2

_V, _W = 16, 19  # where v and Ω start in the flat state
_P = (3, 7, 11)  # where p's components sit in the 4×4 pose


@jit(borrows=True)
def _derivative(x, u, p, out):
    inv_m = 1.0 / p[0]
    for k in range(3):
        out[_P[k]] = x[_V + k]
        # v̇ = R f / m: row k of R is x[4k : 4k + 3].
        out[_V + k] = (x[4 * k] * u[0] + x[4 * k + 1] * u[1] + x[4 * k + 2] * u[2]) * inv_m
        out[12 + k] = 0.0
    out[15] = 0.0
    attitude_derivative(x, 0, 4, _W, u[3], u[4], u[5], p[1], p[2], p[3], out)


@jit(borrows=True)
def _project(x, p):
    attitude_project(x, 0, 4)


@jit(borrows=True)
def _rate_bound(x, u, duration, p):
    # Only the attitude turns; the translation is integrated to RK4's accuracy at any speed.
    torque = math.sqrt(u[3] * u[3] + u[4] * u[4] + u[5] * u[5])
    return attitude_rate_bound(x, _W, torque, duration, p[1], p[2], p[3])


@jit(borrows=True)
def _position_part(x, c0, c1, c2, c_rate, c_accel, p, out):
    # e = p − c, e_v = v − ċ, ė_q = 2 e_v, drift = −c̈ (ė_v = R f/m − c̈), f_ff = m Rᵀ c̈.
    e0, e1, e2 = x[3] - c0, x[7] - c1, x[11] - c2
    m = p[0]
    a0, a1, a2 = c_accel[0], c_accel[1], c_accel[2]
    out[1], out[2], out[3] = 2.0 * e0, 2.0 * e1, 2.0 * e2
    for k in range(3):
        ev = x[_V + k] - c_rate[k]
        out[7 + k] = ev
        out[13 + k] = 2.0 * ev
        out[19 + k] = -c_accel[k]
    for j in range(3):  # (Rᵀc̈)_j = Σ_k R_kj c̈_k
        out[25 + j] = m * (x[j] * a0 + x[4 + j] * a1 + x[8 + j] * a2)
    return e0 * e0 + e1 * e1 + e2 * e2


@jit(borrows=True)
def _still_attitude(x, p, out):
    # No attitude error: e_R = ė_R = 0, e_Ω = Ω, the free drift J⁻¹(JΩ × Ω) and the torque
    # Ω × JΩ that cancels it.
    J0, J1, J2 = p[1], p[2], p[3]
    W0, W1, W2 = x[_W], x[_W + 1], x[_W + 2]
    j0, j1, j2 = J0 * W0, J1 * W1, J2 * W2
    d0, d1, d2 = (j1 * W2 - j2 * W1) / J0, (j2 * W0 - j0 * W2) / J1, (j0 * W1 - j1 * W0) / J2
    for k in range(3):
        out[4 + k] = 0.0
        out[16 + k] = 0.0
    out[10], out[11], out[12] = W0, W1, W2
    out[22], out[23], out[24] = d0, d1, d2
    out[28], out[29], out[30] = -J0 * d0, -J1 * d1, -J2 * d2


@jit(borrows=True)
def _still_position(x, out):
    # No position error: e = ė_q = drift = f_ff = 0, e_v = v.
    for k in range(3):
        out[1 + k] = 0.0
        out[7 + k] = x[_V + k]
        out[13 + k] = 0.0
        out[19 + k] = 0.0
        out[25 + k] = 0.0


@jit(borrows=True)
def _psi(x, c, p):
    r0, r1, r2 = x[3] - c[3], x[7] - c[7], x[11] - c[11]
    return r0 * r0 + r1 * r1 + r2 * r2 + p[4] * attitude_psi(x, 0, 4, c, 0, 4)


@jit(borrows=True)
def _errors(x, c, c_rate, c_accel, p, out):
    # Kind 0: the position part of the pose and κ times the attitude part.
    kappa = p[4]
    psi_p = _position_part(x, c[3], c[7], c[11], c_rate, c_accel, p, out)
    psi_r = attitude_errors(x, 0, 4, _W, c, 0, 4, c_rate, c_accel, 3, p[1], p[2], p[3], out, 6, 3)
    for k in range(3):
        out[4 + k] *= kappa  # κ e_R
        out[16 + k] *= kappa  # κ ė_R
    out[0] = psi_p + kappa * psi_r


@jit(borrows=True)
def _position_psi(x, c, p):
    r0, r1, r2 = x[3] - c[0], x[7] - c[1], x[11] - c[2]
    return r0 * r0 + r1 * r1 + r2 * r2


@jit(borrows=True)
def _position_errors(x, c, c_rate, c_accel, p, out):
    out[0] = _position_part(x, c[0], c[1], c[2], c_rate, c_accel, p, out)
    _still_attitude(x, p, out)


@jit(borrows=True)
def _attitude_psi(x, c, p):
    return attitude_psi(x, 0, 4, c, 0, 3)


@jit(borrows=True)
def _attitude_errors(x, c, c_rate, c_accel, p, out):
    out[0] = attitude_errors(x, 0, 4, _W, c, 0, 3, c_rate, c_accel, 0, p[1], p[2], p[3], out, 6, 3)
    _still_position(x, out)


@jit(borrows=True)
def _input_transpose(x, w, p, out):
    # Bᵀw = (Rᵀ w_p / m, J⁻¹ w_R).
    inv_m = 1.0 / p[0]
    for j in range(3):
        out[j] = (x[j] * w[0] + x[4 + j] * w[1] + x[8 + j] * w[2]) * inv_m
    out[3], out[4], out[5] = w[3] / p[1], w[4] / p[2], w[5] / p[3]


KERNELS = SystemKernels(
    _derivative,
    _project,
    _rate_bound,
    _psi,
    _errors,
    _input_transpose,
    region_errors=((_position_psi, _position_errors), (_attitude_psi, _attitude_errors)),
)


def _ball_volume(b):
    return 4.0 / 3.0 * np.pi * np.maximum(b, 0.0) ** 1.5


def _attitude_angle(psi):
    return np.arccos(np.clip(1.0 - np.asarray(psi), -1.0, 1.0))  # Ψ = 1 − cos(rotation angle)


def _attitude_measure(b):
    # The Haar measure of {angle ≤ θ} is (θ − sin θ)/π.
    theta = _attitude_angle(b)
    return float((theta - np.sin(theta)) / np.pi)


def _embed_position(points) -> np.ndarray:
    points = np.asarray(points, dtype=float)
    poses = np.broadcast_to(np.eye(4), (*points.shape[:-1], 4, 4)).copy()
    poses[..., :3, 3] = points
    return poses


def _embed_attitude(rotations) -> np.ndarray:
    rotations = np.asarray(rotations, dtype=float)
    poses = np.broadcast_to(np.eye(4), (*rotations.shape[:-2], 4, 4)).copy()
    poses[..., :3, :3] = rotations
    return poses


class FreeFlyer(ManifoldSystem):
    """The free-flying rigid body of the module docstring."""

    manifold = "SE3"
    configuration_shape = (4, 4)
    velocity_dim = 6
    input_dim = 6
    kernels = KERNELS
    region_error_kinds = (
        ErrorKind("position", (3,), lambda psi: np.sqrt(np.maximum(psi, 0.0)), _ball_volume, embed=_embed_position),
        ErrorKind("attitude", (3, 3), _attitude_angle, _attitude_measure, whole=2.0, embed=_embed_attitude),
    )
    shield_margin = 0.01
    #: The energy row caps ½vᵀWv ≤ 1 with W = M / (E_p, E_R) per block: a translational energy of
    #: E_p = 12 J (3.1 m/s, the point mass's cap) and a rotational one of E_R = 0.5 J (1.4–3.2
    #: rad/s by axis, the SO(3) pendulum's), which one cap on ½vᵀMv could not hold apart.
    shield_energy_limit = 1.0
    energy_caps = (12.0, 0.5)

    def __init__(self, mass: float = 2.5, inertia=(0.1, 0.2, 0.5), attitude_weight: float = 0.4) -> None:
        inertia = np.array(inertia, dtype=float)
        if not (np.isfinite(mass) and mass > 0):
            raise ValueError(f"mass must be positive and finite, got {mass!r}")
        if inertia.shape != (3,) or not np.all(np.isfinite(inertia)) or np.any(inertia <= 0):
            raise ValueError(f"inertia must be 3 positive principal moments, got {inertia}")
        if not (np.isfinite(attitude_weight) and attitude_weight > 0):
            raise ValueError(f"attitude_weight must be positive and finite, got {attitude_weight!r}")
        self.mass, self.inertia, self.attitude_weight = float(mass), inertia, float(attitude_weight)
        self.parameters = np.array([mass, *inertia, attitude_weight])
        self._metric = np.diag([mass, mass, mass, *inertia])

    @staticmethod
    def pose(R, p) -> np.ndarray:
        """The configuration [[R, p], [0, 1]] of attitude R and position p."""
        q = np.eye(4)
        q[:3, :3], q[:3, 3] = R, p
        return q

    @property
    @override
    def energy_metric_diagonal(self):
        weights = self.metric_diagonal / np.repeat(self.energy_caps, 3)
        weights.setflags(write=False)
        return weights

    @override
    def manifold_drift(self, q, v):
        q = np.asarray(q, dtype=float)
        bottom = np.max(np.abs(q[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])), axis=-1)
        return np.maximum(so3.orthogonality_error(q[..., :3, :3]), bottom)

    @override
    def clf_weights(self, alpha, epsilon):
        # The point mass's (½α, ½ε) on the pose error: with κ the attitude gets (½κα, ½κε).
        return (0.5 * alpha, 0.5 * epsilon)

    @property
    @override
    def metric(self):
        return self._metric

    @override
    def psi_to_distance(self, psi):
        # Ψ = |p − c|² + κ Ψ_R: its square root, a distance on R³ × SO(3) (pose balls are not drawn
        # by the random scenarios, which use the position and attitude kinds).
        return np.sqrt(np.maximum(psi, 0.0))

    @override
    def region_measure(self, b: float) -> float:
        # {|p − c|² + κΨ_R ≤ b} = ∪ over attitudes of position balls: ∫ volume(b − κΨ_R) dHaar,
        # with the Haar density of the angle θ, (1 − cos θ)/π on [0, π], and Ψ_R = 1 − cos θ.
        theta = np.linspace(0.0, np.pi, 2001)
        density = (1.0 - np.cos(theta)) / np.pi
        integrand = _ball_volume(b - self.attitude_weight * (1.0 - np.cos(theta))) * density
        return float(np.sum((integrand[1:] + integrand[:-1]) * np.diff(theta)) / 2.0)

    @override
    def random_configuration(self, rng, scale: float = 1.0):
        x = rng.normal(size=3)
        position = scale * rng.uniform() ** (1.0 / 3.0) * x / np.linalg.norm(x)
        w = rng.normal(size=4)
        w /= np.linalg.norm(w)
        return self.pose(so3.from_unit_quaternion(w), position)

    def force_input(self, q, w):
        """The input (f, τ) that applies the generalised force ``w`` = (w_p, w_R) of the velocity
        coordinates: the body-frame force Rᵀw_p and the torque w_R (the PD baseline's map)."""
        q, w = np.asarray(q, dtype=float), np.asarray(w, dtype=float)
        R = q[..., :3, :3]
        return np.concatenate((np.einsum("...ji,...j->...i", R, w[..., :3]), w[..., 3:]), axis=-1)
