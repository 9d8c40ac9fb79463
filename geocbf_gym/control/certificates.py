"""The generic CBF (eqs. 13–17) and CLF (eqs. 4, 19), built from a system's error interface.

Nothing here knows which manifold it works on: every quantity comes from
:meth:`~geocbf_gym.systems.ManifoldSystem.error_kinematics`, which returns, for the state
(q, v) and a moving point c(t), Ψ, e_q = d₁Ψ, e_v, ė_q and the affine form ė_v = B u + drift
(SPEC.md §1).  With them, for a region g = s(b(t) − Ψ(q, c(t))) (eq. 9):

* ġ = s(ḃ − e_q·e_v)                                       (since Ψ̇ = e_q·e_v)
* h = γ g + ġ                                              (eq. 13, β = identity)
* ḣ = γ ġ + s(b̈ − Ψ̈),  Ψ̈ = ė_q·e_v + e_q·(B u + drift),  so
  **ḣ = φ0·u + φ1** with φ0 = −s Bᵀe_q and φ1 = γ ġ + s(b̈ − ė_q·e_v − e_q·drift);
* the CBF condition (eq. 15) is ḣ + μ h³ ≥ 0.

For the reference q_d(t), the CLF of eq. 4 is V = a_Ψ Ψ + ½ e_vᵀ M e_v + a_c e_q·e_v with the
system's metric M and

* **V̇ = ψ0·u + ψ1**, ψ0 = Bᵀ(M e_v + a_c e_q),
  ψ1 = a_Ψ e_q·e_v + (M e_v + a_c e_q)·drift + a_c ė_q·e_v;
* the CLF condition (eq. 19) is V̇ + η V ≤ δ.

The paper writes V with gains (α, ε) and per-system constants (eqs. 21, 25, 28); each system's
``clf_weights(α, ε)`` turns them into (a_Ψ, a_c), so V here is exactly the paper's V.

A sampled-data ``margin`` m ≥ 0 tightens every region to g − m ≥ 0 (b → b − s m): the QP then
keeps the tightened set invariant, and m absorbs what the zero-order hold between control
instants can lose (see ``shields``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from geocbf_gym.systems import ManifoldSystem, PointSample, SafetyRegion

__all__ = [
    "BarrierRows",
    "LyapunovRow",
    "barrier_row_flat",
    "barrier_rows",
    "barrier_rows_flat",
    "energy_row_flat",
    "lyapunov_row",
    "lyapunov_row_flat",
    "stack_samples",
]


@dataclass(frozen=True)
class BarrierRows:
    """CBF data for k regions, each array with a leading axis of length k."""

    g: np.ndarray  # (k,) constraint values (with the margin subtracted)
    g_dot: np.ndarray  # (k,)
    h: np.ndarray  # (k,) h = γ g + ġ
    phi0: np.ndarray  # (k, m) ḣ = φ0·u + φ1
    phi1: np.ndarray  # (k,)


@dataclass(frozen=True)
class LyapunovRow:
    """CLF data for the reference: V and V̇ = ψ0·u + ψ1."""

    V: float
    psi0: np.ndarray  # (m,)
    psi1: float


def stack_samples(samples: Sequence[PointSample]) -> PointSample:
    """Stack point samples along a new leading axis, so that one call handles all of them."""
    return PointSample(*(np.stack(parts) for parts in zip(*samples)))


def barrier_rows(
    system: ManifoldSystem,
    q: np.ndarray,
    v: np.ndarray,
    t: float,
    regions: Sequence[SafetyRegion],
    gamma: float,
    margin: float = 0.0,
) -> BarrierRows:
    """g, ġ, h and the affine form of ḣ for every region at time t (module docstring)."""
    k = len(regions)
    centres = stack_samples([region.centre.sample(t) for region in regions])
    radii = np.array([region.radius.sample(t) for region in regions], dtype=float).reshape(k, 3)  # b, ḃ, b̈
    sign = np.array([region.sign for region in regions], dtype=float)
    kin = system.error_kinematics(np.broadcast_to(q, (k, *np.shape(q))), np.broadcast_to(v, (k, 3)), centres)
    return _rows_from_kinematics(kin, radii, sign, gamma, margin)


def _rows_from_kinematics(kin, radii, sign, gamma, margin) -> BarrierRows:
    b, b_dot, b_ddot = radii[:, 0], radii[:, 1], radii[:, 2]
    g = sign * (b - kin.psi) - margin
    g_dot = sign * (b_dot - kin.psi_dot)
    psi_ddot_free = np.vecdot(kin.e_q_dot, kin.e_v) + np.vecdot(kin.e_q, kin.drift)
    phi0 = -sign[:, None] * np.matvec(np.swapaxes(kin.input_matrix, -1, -2), kin.e_q)
    phi1 = gamma * g_dot + sign * (b_ddot - psi_ddot_free)
    return BarrierRows(g=g, g_dot=g_dot, h=gamma * g + g_dot, phi0=phi0, phi1=phi1)


def lyapunov_row(
    system: ManifoldSystem, q: np.ndarray, v: np.ndarray, reference: PointSample, alpha: float, epsilon: float
) -> LyapunovRow:
    """V and the affine form of V̇ for tracking ``reference`` (module docstring, eq. 4)."""
    kin = system.error_kinematics(q, v, reference)
    return _lyapunov_from_kinematics(system, kin, alpha, epsilon)


def _lyapunov_from_kinematics(system, kin, alpha, epsilon) -> LyapunovRow:
    a_psi, a_c = system.clf_weights(alpha, epsilon)
    M = system.metric
    momentum = M @ kin.e_v + a_c * kin.e_q
    psi_dot = kin.e_q @ kin.e_v
    V = a_psi * kin.psi + 0.5 * kin.e_v @ M @ kin.e_v + a_c * psi_dot
    psi0 = kin.input_matrix.T @ momentum
    psi1 = a_psi * psi_dot + momentum @ kin.drift + a_c * (kin.e_q_dot @ kin.e_v)
    return LyapunovRow(V=float(V), psi0=psi0, psi1=float(psi1))


# ----------------------------------------------------------------------------- scalar fast path
# The same construction on Python floats for one state, from the systems' error_kinematics_flat
# (numpy's per-call overhead would dominate a single shield step; tests hold the two equal).
def _dot3(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def barrier_rows_flat(system: ManifoldSystem, x, t: float, regions, gamma: float, margin: float = 0.0):
    """``(g, g_dot, h, phi0, phi1)`` as lists over the regions (phi0: 3-tuples), as
    :func:`barrier_rows`."""
    rows = [
        barrier_row_flat(system, x, region.centre.flat(t), region.radius.flat(t), region.sign, gamma, margin)
        for region in regions
    ]
    return tuple(list(column) for column in zip(*rows)) if rows else ([], [], [], [], [])


def barrier_row_flat(system: ManifoldSystem, x, centre, radius, sign, gamma: float, margin: float = 0.0):
    """``(g, g_dot, h, phi0, phi1)`` of one region with centre sample ``centre = (c, ċ, c̈)``
    (a curve's ``flat(t)``), radius sample ``(b, ḃ, b̈)`` and sign s.

    Plain arithmetic, so it also runs on component rows (``systems/base.py``): the batched
    shield calls it with x as rows of N states and the samples as rows of N regions."""
    psi, e_q, e_v, e_q_dot, drift, _ = system.error_kinematics_flat(x, centre)
    b, b_dot, b_ddot = radius
    s = sign
    g = s * (b - psi) - margin
    g_dot = s * (b_dot - _dot3(e_q, e_v))
    a = system.input_transpose_flat(x, e_q)
    phi1 = gamma * g_dot + s * (b_ddot - _dot3(e_q_dot, e_v) - _dot3(e_q, drift))
    return g, g_dot, gamma * g + g_dot, (-s * a[0], -s * a[1], -s * a[2]), phi1


def lyapunov_row_flat(system: ManifoldSystem, x, reference, alpha: float, epsilon: float):
    """``(V, psi0, psi1, u_ff)`` for ``reference = curve.flat(t)``, as :func:`lyapunov_row`
    (on floats, or on component rows like :func:`barrier_row_flat`)."""
    psi, e_q, e_v, e_q_dot, drift, feedforward = system.error_kinematics_flat(x, reference)
    a_psi, a_c = system.clf_weights(alpha, epsilon)
    m0, m1, m2 = system.metric_diagonal
    momentum = (m0 * e_v[0] + a_c * e_q[0], m1 * e_v[1] + a_c * e_q[1], m2 * e_v[2] + a_c * e_q[2])
    psi_dot = _dot3(e_q, e_v)
    V = a_psi * psi + 0.5 * (m0 * e_v[0] ** 2 + m1 * e_v[1] ** 2 + m2 * e_v[2] ** 2) + a_c * psi_dot
    psi1 = a_psi * psi_dot + _dot3(momentum, drift) + a_c * _dot3(e_q_dot, e_v)
    return V, system.input_transpose_flat(x, momentum), psi1, feedforward


def energy_row_flat(system: ManifoldSystem, x):
    """Kinetic energy E = ½vᵀMv and Ė = a·u + b, from the error kinematics at the state's own
    configuration held still (then e_v = v and ė_v = B u + f, the free dynamics); on floats or
    on component rows."""
    n = len(x) - 3
    v = x[n:]
    still = (0.0, 0.0, 0.0)
    _, _, _, _, free, _ = system.error_kinematics_flat(x, (tuple(x[:n]), still, still))
    m0, m1, m2 = system.metric_diagonal
    momentum = (m0 * v[0], m1 * v[1], m2 * v[2])
    return 0.5 * _dot3(momentum, v), system.input_transpose_flat(x, momentum), _dot3(momentum, free)
