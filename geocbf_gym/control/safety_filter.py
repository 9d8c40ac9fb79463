"""The safety filter: CBF and CLF rows for the current state, assembled into the QP and solved.

:class:`SafetyFilter` is what the shield and the baseline policies share.  Given the state, the
time, the regions and the reference it builds the rows of :mod:`~geocbf_gym.control.certificates`
(on the scalar fast path: one state at a time) and solves the QP of :mod:`~geocbf_gym.control.qp`:

* CBF row i: φ0_i·u + φ1_i + μ h_i³ + κ h_i ≥ 0 (hard), with h_i from the margin-tightened
  g_i − m; the paper's condition (eq. 15) is κ = 0.  A linear term κ > 0 (the shield's
  ``linear_rate``) is still a class-K function of h; it makes h return to the safe side at a
  rate proportional to its deficit, where h³ alone barely pushes back from small errors of the
  sampled-data hold, which then accumulate;
* CLF row (``use_clf=True``): ψ0·u + ψ1 + η V ≤ δ (soft, cost ½λδ²);
* energy row (``energy_limit`` E_max): Ė ≤ κ (E_max − E) with E = ½ vᵀ M v (hard);
* bounds |u_j| ≤ ū.

**Why an energy row.**  The CBF rows bound the speed *toward* each boundary but not along it,
and with bounded inputs a body sliding fast along a curved boundary (the S² band, the R³ ball)
needs more normal force than it has: the QP turns infeasible and safety is lost.  Capping the
kinetic energy keeps every state the policy can reach inside the part of the state space where
the bounded input can still satisfy the CBF rows.  The row is always feasible below the cap
(u = 0 gives Ė = vᵀM·drift = 0 for these systems), it is generic (E, Ė = (BᵀMv)·u + vᵀM f from
the error interface at a point held still), and it only applies to the shield; the paper's
CBF-CLF-QP has none.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from geocbf_gym.control import qp
from geocbf_gym.control.certificates import (
    BarrierRows,
    LyapunovRow,
    barrier_row_flat,
    barrier_rows_flat,
    energy_row_flat,
    lyapunov_row_flat,
)
from geocbf_gym.systems import ManifoldSystem

__all__ = ["BACKENDS", "BatchFilterResult", "FilterResult", "SafetyFilter"]

BACKENDS = ("active-set", "cvxpy")


@dataclass(frozen=True)
class FilterResult:
    qp: qp.QPResult
    barriers: BarrierRows
    lyapunov: LyapunovRow | None  # None when neither the CLF row nor u_ff was needed
    feedforward: np.ndarray | None  # u_ff of the reference at this state (None as lyapunov)
    solve_seconds: float


@dataclass(frozen=True)
class BatchFilterResult:
    """:class:`FilterResult` for N states: the batched QP result and the CBF values h (N, K)
    (+inf in unused region slots, like g)."""

    qp: qp.BatchQPResult
    h: np.ndarray
    solve_seconds: float


def _positive(name: str, value) -> float:
    if not (isinstance(value, (int, float, np.number)) and np.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return float(value)


class SafetyFilter:
    """CBF-CLF-QP for one system (see module docstring); the gains are validated here.

    ``gamma``, ``mu`` (CBF), ``alpha``, ``epsilon``, ``eta`` (CLF), ``slack_weight`` (λ), ``H``
    (3×3 symmetric positive definite cost, None for the identity), ``margin`` (m ≥ 0),
    ``use_clf`` and ``backend`` ("active-set" or "cvxpy").
    """

    def __init__(
        self,
        system: ManifoldSystem,
        *,
        gamma: float,
        mu: float,
        alpha: float,
        epsilon: float,
        eta: float = 1.0,
        slack_weight: float = 100.0,
        H=None,
        margin: float = 0.0,
        use_clf: bool = False,
        backend: str = "active-set",
        energy_limit: float | None = None,
        energy_rate: float = 5.0,
        linear_rate: float = 0.0,
    ) -> None:
        self.system = system
        self.gamma = _positive("gamma", gamma)
        self.mu = _positive("mu", mu)
        self.alpha = _positive("alpha", alpha)
        self.epsilon = _positive("epsilon", epsilon)
        self.eta = _positive("eta", eta)
        self.slack_weight = _positive("slack_weight (lambda)", slack_weight)
        if not (np.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin must be a non-negative finite number, got {margin!r}")
        self.margin = float(margin)
        if H is not None:
            H = np.array(H, dtype=float)
            if H.shape != (3, 3) or not np.all(np.isfinite(H)):
                raise ValueError(f"H must be a finite 3x3 matrix, got shape {H.shape}")
            asymmetry = float(np.max(np.abs(H - H.T)))
            if asymmetry > 1e-12 * float(np.max(np.abs(H))):  # relative, rounding only: H = M @ M.T passes
                raise ValueError(
                    f"H must be symmetric, got max |H - H^T| = {asymmetry:.3g}, expected 0 (to 1e-12 relative)"
                )
            H = 0.5 * (H + H.T)
            if np.min(np.linalg.eigvalsh(H)) <= 0:
                raise ValueError(f"H must be positive definite, got eigenvalues {np.linalg.eigvalsh(H)}")
            if np.array_equal(H, np.eye(3)):
                H = None  # the identity has the fastest path
        self.H = H
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.backend = backend
        self.use_clf = bool(use_clf)
        if energy_limit is not None and energy_limit == float("inf"):
            energy_limit = None  # an infinite cap is no cap
        self.energy_limit = None if energy_limit is None else _positive("energy_limit", energy_limit)
        self.energy_rate = _positive("energy_rate", energy_rate)
        if not (np.isfinite(linear_rate) and linear_rate >= 0):
            raise ValueError(f"linear_rate must be a non-negative finite number, got {linear_rate!r}")
        self.linear_rate = float(linear_rate)

    def solve(self, q, v, t: float, regions, reference, u_proposed: np.ndarray | None, limit: float) -> FilterResult:
        """The safe input closest to ``u_proposed`` (u_ff when None: eq. 20 exactly).

        The rows come from the scalar fast path (``certificates.*_flat``), equal to the batched
        :func:`~geocbf_gym.control.certificates.barrier_rows` and ``lyapunov_row`` to rounding."""
        return self.solve_flat(self.system.flatten_state(q, v), t, regions, reference, u_proposed, limit)

    def solve_flat(self, x, t: float, regions, reference, u_proposed, limit: float) -> FilterResult:
        """:meth:`solve` for the flat state ``x = [q (row-major), v]`` (an env's ``state_flat``)."""
        system = self.system
        g, g_dot, h, phi0, phi1 = barrier_rows_flat(system, x, t, regions, self.gamma, self.margin)
        # The reference's row is needed for the CLF row and for u_ff (no proposal); a plain
        # shield needs neither, and skipping it saves a quarter of its cost.
        needs_reference = self.use_clf or u_proposed is None
        if needs_reference:
            V, psi0, psi1, u_ff = lyapunov_row_flat(system, x, reference.flat(t), self.alpha, self.epsilon)
        mu, kappa = self.mu, self.linear_rate
        cbf_a = list(phi0)
        cbf_b = [p1 + mu * hi**3 + kappa * hi for p1, hi in zip(phi1, h)]
        labels = tuple(f"cbf:{i}" for i in range(len(regions)))
        if self.energy_limit is not None:
            # Ė ≤ κ_E(E_max − E)  ⇔  −(BᵀMv)·u + κ_E(E_max − E) − vᵀM f ≥ 0.
            E, E_dot_a, E_dot_b = energy_row_flat(system, x)
            cbf_a.append((-E_dot_a[0], -E_dot_a[1], -E_dot_a[2]))
            cbf_b.append(self.energy_rate * (self.energy_limit - E) - E_dot_b)
            labels += ("energy",)
        u_ff = np.array(u_ff) if needs_reference else None
        problem = qp.QPProblem(
            u_proposed=u_ff if u_proposed is None else np.asarray(u_proposed, dtype=float),
            cbf_a=np.array(cbf_a, dtype=float).reshape(len(cbf_b), 3),
            cbf_b=np.array(cbf_b, dtype=float),
            cbf_labels=labels,
            limit=float(limit),
            clf_a=np.array(psi0) if self.use_clf else None,
            clf_b=psi1 + self.eta * V if self.use_clf else 0.0,
            H=self.H,
            slack_weight=self.slack_weight,
        )
        start = time.perf_counter()
        if self.backend == "active-set":
            result = qp.solve(problem)
        else:
            result, _status = qp.solve_cvxpy(problem)
            if result is None:  # Clarabel gave no solution: fall back to the exact solver, flagged
                exact = qp.solve(problem)
                result = qp.QPResult(exact.u, exact.slack, False, exact.active, exact.kkt_residual, exact.iterations)
        elapsed = time.perf_counter() - start
        barriers = BarrierRows(np.array(g), np.array(g_dot), np.array(h), problem.cbf_a[: len(g)], np.array(phi1))
        lyapunov = LyapunovRow(V, np.array(psi0), psi1) if needs_reference else None
        return FilterResult(result, barriers, lyapunov, u_ff, elapsed)

    def solve_batch(self, x, centres, radii, sign, active, reference, u_proposed, limit) -> BatchFilterResult:
        """:meth:`solve` for N states at once (the vector shield), active-set backend only.

        ``x``: the states as component rows (``systems/base.py``); ``centres``: a PointSample of
        the region centres with leading axes (N, K); ``radii``: (b, ḃ, b̈), each (N, K); ``sign``
        and ``active`` (N, K) (False: the slot is unused, its row is dropped); ``reference``: a
        PointSample with leading axis N; ``u_proposed`` (N, 3) or None for u_ff; ``limit`` (N,).
        The rows come from the same float code as :meth:`solve`, run on rows of N numbers, and
        :func:`~geocbf_gym.control.qp.solve_batch` solves them with the one exact solver."""
        system = self.system
        n, k = np.shape(active)
        mu, kappa = self.mu, self.linear_rate

        def rows_of(part, slot=None):  # a PointSample part (N, [K,] ...) as component rows
            part = part if slot is None else part[:, slot]
            return part.reshape(n, -1).T

        cbf_a, cbf_b, h = [], [], []
        for slot in range(k):
            centre = tuple(rows_of(part, slot) for part in centres)
            radius = tuple(r[:, slot] for r in radii)
            _, _, h_i, phi0, phi1 = barrier_row_flat(system, x, centre, radius, sign[:, slot], self.gamma, self.margin)
            cbf_a.append(np.stack(phi0, axis=-1))
            cbf_b.append(phi1 + mu * h_i**3 + kappa * h_i)
            h.append(h_i)
        mask = np.array(active, dtype=bool)
        labels = tuple(f"cbf:{i}" for i in range(k))
        if self.energy_limit is not None:
            E, E_dot_a, E_dot_b = energy_row_flat(system, x)
            cbf_a.append(-np.stack(E_dot_a, axis=-1))
            cbf_b.append(self.energy_rate * (self.energy_limit - E) - E_dot_b)
            mask = np.concatenate((mask, np.ones((n, 1), dtype=bool)), axis=1)
            labels += ("energy",)
        if self.use_clf or u_proposed is None:  # as in solve(): only then is the reference's row needed
            V, psi0, psi1, u_ff = lyapunov_row_flat(
                system, x, tuple(rows_of(part) for part in reference), self.alpha, self.epsilon
            )
        batch = qp.QPBatch(
            u_proposed=np.stack(u_ff, axis=-1) if u_proposed is None else np.asarray(u_proposed, dtype=float),
            cbf_a=np.stack(cbf_a, axis=1),
            cbf_b=np.stack(cbf_b, axis=1),
            limit=np.broadcast_to(np.asarray(limit, dtype=float), (n,)),
            cbf_mask=mask,
            clf_a=np.stack(psi0, axis=-1) if self.use_clf else None,
            clf_b=psi1 + self.eta * V if self.use_clf else None,
            H=self.H,
            slack_weight=self.slack_weight,
            cbf_labels=labels,
        )
        start = time.perf_counter()
        result = qp.solve_batch(batch)
        elapsed = time.perf_counter() - start
        return BatchFilterResult(result, np.where(active, np.stack(h, axis=1), np.inf), elapsed)
