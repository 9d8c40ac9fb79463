"""The generic CBF (eqs. 13–17), CLF (eqs. 4, 19) and energy rows, compiled once for every system.

Nothing here knows which manifold it works on: every quantity comes from a system's ``errors``
kernel (``systems/kernels.py``; for a region, the error kernel of the region's error kind), which
gives, for the state x and a moving point c(t), Ψ,
e_q = d₁Ψ, e_v, ė_q, the drift of ė_v = B u + drift and u_ff, and from its ``input_transpose``
kernel (Bᵀw).  With them, for a region g = s(b(t) − Ψ(q, c(t))) (eq. 9):

* ġ = s(ḃ − e_q·e_v)                                       (since Ψ̇ = e_q·e_v)
* h = γ g + ġ                                              (eq. 13, β = identity)
* ḣ = γ ġ + s(b̈ − Ψ̈),  Ψ̈ = ė_q·e_v + e_q·(B u + drift),  so
  **ḣ = φ0·u + φ1** with φ0 = −s Bᵀe_q and φ1 = γ ġ + s(b̈ − ė_q·e_v − e_q·drift);
* the CBF condition (eq. 15) is ḣ + μ h³ ≥ 0.

For the reference q_d(t), the CLF of eq. 4 is V = a_Ψ Ψ + ½ e_vᵀ M e_v + a_c e_q·e_v with the
system's (diagonal) metric M and

* **V̇ = ψ0·u + ψ1**, ψ0 = Bᵀ(M e_v + a_c e_q),
  ψ1 = a_Ψ e_q·e_v + (M e_v + a_c e_q)·drift + a_c ė_q·e_v;
* the CLF condition (eq. 19) is V̇ + η V ≤ δ.

The paper writes V with gains (α, ε) and per-system constants (eqs. 21, 25, 28); each system's
``clf_weights(α, ε)`` turns them into (a_Ψ, a_c), so V here is exactly the paper's V.

The kinetic energy E = ½vᵀMv has Ė = (BᵀMv)·u + (Mv)·f, with f the drift of the error interface
at the state's own configuration held still (then e_v = v and ė_v = B u + f, the free dynamics).

A sampled-data ``margin`` m ≥ 0 tightens every region to g − m ≥ 0 (b → b − s m): the QP then
keeps the tightened set invariant, and m absorbs what the zero-order hold between control
instants can lose (see ``shields``).

:func:`barrier_row`, :func:`lyapunov_row` and :func:`energy_row` are the kernels;
:func:`barrier_rows`, :func:`lyapunov_rows` and :func:`energy_rows` give them to Python for one state.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from geocbf_gym.systems import ManifoldSystem, MovingPoint, SafetyRegion, kernels
from geocbf_gym.systems.compilation import jit
from geocbf_gym.systems.regions import region_rows

__all__ = [
    "BarrierRows",
    "LyapunovRow",
    "barrier_row",
    "barrier_rows",
    "energy_row",
    "energy_rows",
    "lyapunov_row",
    "lyapunov_rows",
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
    """CLF data for the reference: V and V̇ = ψ0·u + ψ1, with the reference's u_ff."""

    V: float
    psi0: np.ndarray  # (m,)
    psi1: float
    feedforward: np.ndarray  # (m,)


# ----------------------------------------------------------------------------- kernels
@jit(borrows=True)
def _dot(a, b, n):
    """Σ_j a[j] b[j] for j < n (the blocks of an errors output are passed as slices: a kernel
    given constant offsets would be compiled once per constant)."""
    s = 0.0
    for j in range(n):
        s += a[j] * b[j]
    return s


@jit(borrows=True)
def barrier_row(system, x, p, region, t, gamma, margin, out, work, phi0, value, rate, accel):
    """``(g, ġ, h, φ1)`` of one region row at time t, with φ0 written into ``phi0`` (m,).

    Scratch: ``out`` an errors buffer (``kernels.errors_size``), ``work`` a vector of nv, and
    ``value``, ``rate``, ``accel`` curve-sample buffers (``kernels.sample_buffers``)."""
    kernels.region_centre(region, t, value, rate, accel)
    b, b_dot, b_ddot = kernels.region_radius(region, t)
    s = region[kernels.REGION_SIGN]
    system.region_errors(int(region[kernels.REGION_KIND]), x, value, rate, accel, p, out)
    nv = work.shape[0]
    eq, ev, eqd, drift = 1, 1 + nv, 1 + 2 * nv, 1 + 3 * nv
    g = s * (b - out[0]) - margin
    g_dot = s * (b_dot - _dot(out[eq:], out[ev:], nv))
    for j in range(nv):
        work[j] = out[eq + j]
    system.input_transpose(x, work, p, phi0)
    for j in range(phi0.shape[0]):
        phi0[j] = -s * phi0[j]
    phi1 = gamma * g_dot + s * (b_ddot - _dot(out[eqd:], out[ev:], nv) - _dot(out[eq:], out[drift:], nv))
    return g, g_dot, gamma * g + g_dot, phi1


@jit(borrows=True)
def lyapunov_row(system, x, p, metric, reference, t, a_psi, a_c, out, work, psi0, feedforward, value, rate, accel):
    """``(V, ψ1)`` of the CLF for the reference curve row at time t, with ψ0 and the
    reference's u_ff written into ``psi0`` and ``feedforward`` (m,); scratch as :func:`barrier_row`."""
    kernels.sample_curve(reference, t, value, rate, accel)
    system.errors(x, value, rate, accel, p, out)
    nv = work.shape[0]
    m = psi0.shape[0]
    eq, ev, eqd, drift, uff = 1, 1 + nv, 1 + 2 * nv, 1 + 3 * nv, 1 + 4 * nv
    psi_dot = _dot(out[eq:], out[ev:], nv)
    energy = 0.0
    for j in range(nv):
        work[j] = metric[j] * out[ev + j] + a_c * out[eq + j]  # the momentum M e_v + a_c e_q
        energy += metric[j] * out[ev + j] * out[ev + j]
    V = a_psi * out[0] + 0.5 * energy + a_c * psi_dot
    psi1 = a_psi * psi_dot + _dot(work, out[drift:], nv) + a_c * _dot(out[eqd:], out[ev:], nv)
    system.input_transpose(x, work, p, psi0)
    for j in range(m):
        feedforward[j] = out[uff + j]
    return V, psi1


@jit(borrows=True)
def energy_row(system, x, p, metric, out, work, gradient, value, still):
    """``(E, b)`` of the kinetic energy E = ½vᵀMv, Ė = a·u + b, with a = BᵀMv written into
    ``gradient`` (m,).  Scratch: ``out``, ``work`` as :func:`barrier_row`, ``value`` a curve-value
    buffer and ``still`` a zero rate buffer (``kernels.sample_buffers``, the rate zeroed)."""
    nv = work.shape[0]
    nc = x.shape[0] - nv
    still[:] = 0.0
    for j in range(nc):
        value[j] = x[j]
    system.errors(x, value, still, still, p, out)
    energy = 0.0
    free = 0.0
    for j in range(nv):
        work[j] = metric[j] * x[nc + j]
        energy += work[j] * x[nc + j]
        free += work[j] * out[1 + 3 * nv + j]
    system.input_transpose(x, work, p, gradient)
    return 0.5 * energy, free


@jit
def _barrier_rows_of(system, x, p, regions, t, gamma, margin, nv, g, g_dot, h, phi0, phi1):
    out = np.empty(kernels.errors_size(nv, phi0.shape[1]))
    work = np.empty(nv)
    value, rate, accel = kernels.sample_buffers()
    for k in range(regions.shape[0]):
        g[k], g_dot[k], h[k], phi1[k] = barrier_row(
            system, x, p, regions[k], t, gamma, margin, out, work, phi0[k], value, rate, accel
        )


@jit
def _energy_row_of(system, x, p, metric, gradient):
    out = np.empty(kernels.errors_size(metric.shape[0], gradient.shape[0]))
    work = np.empty(metric.shape[0])
    value, still, _ = kernels.sample_buffers()
    return energy_row(system, x, p, metric, out, work, gradient, value, still)


@jit
def _lyapunov_row_of(system, x, p, metric, reference, t, a_psi, a_c, psi0, feedforward):
    out = np.empty(kernels.errors_size(metric.shape[0], psi0.shape[0]))
    work = np.empty(metric.shape[0])
    value, rate, accel = kernels.sample_buffers()
    return lyapunov_row(
        system, x, p, metric, reference, t, a_psi, a_c, out, work, psi0, feedforward, value, rate, accel
    )


# ----------------------------------------------------------------------------- Python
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
    x = system.flatten_state(q, v)
    rows = region_rows(regions, len(regions))
    k, m = len(regions), system.input_dim
    g, g_dot, h, phi1 = np.empty(k), np.empty(k), np.empty(k), np.empty(k)
    phi0 = np.empty((k, m))
    args = (x, system.parameters, rows, float(t), float(gamma), float(margin), system.velocity_dim)
    args += (g, g_dot, h, phi0, phi1)
    system.bound(_barrier_rows_of, *args)(*args)
    return BarrierRows(g=g, g_dot=g_dot, h=h, phi0=phi0, phi1=phi1)


def lyapunov_rows(
    system: ManifoldSystem, q: np.ndarray, v: np.ndarray, t: float, reference: MovingPoint, alpha: float, epsilon: float
) -> LyapunovRow:
    """V, the affine form of V̇ and u_ff for tracking ``reference`` at time t (module docstring)."""
    x = system.flatten_state(q, v)
    a_psi, a_c = system.clf_weights(alpha, epsilon)
    psi0, feedforward = np.empty(system.input_dim), np.empty(system.input_dim)
    args = (x, system.parameters, system.metric_diagonal, reference.row, float(t), float(a_psi), float(a_c))
    args += (psi0, feedforward)
    V, psi1 = system.bound(_lyapunov_row_of, *args)(*args)
    return LyapunovRow(V=float(V), psi0=psi0, psi1=float(psi1), feedforward=feedforward)


def energy_rows(system: ManifoldSystem, q: np.ndarray, v: np.ndarray) -> tuple[float, np.ndarray, float]:
    """``(E, a, b)``: the kinetic energy and Ė = a·u + b at the state (module docstring)."""
    x = system.flatten_state(q, v)
    gradient = np.empty(system.input_dim)
    args = (x, system.parameters, system.metric_diagonal, gradient)
    E, b = system.bound(_energy_row_of, *args)(*args)
    return float(E), gradient, float(b)
