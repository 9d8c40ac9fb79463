"""N instances of the CBF-CLF-QP of ``control/qp.py`` solved at once, with the same answers.

The problems are those of :class:`~geocbf_gym.control.qp.QPProblem` stacked on a leading axis
(:class:`QPBatch`); every instance has the same row layout (optional CLF row, k CBF rows, the
six bounds), and ``cbf_mask`` drops the CBF rows an instance does not have (a vector env whose
sub-envs have 1–3 regions).  Each instance is transformed exactly as the single solver does it
(z = (w, δ'), unit rows: min ½|z|² s.t. A z ≤ b), and then solved in three passes, each
certified by the **KKT conditions**: for a set S of rows, the point z_S = −A_Sᵀy with
A_S z_S = b_S (y = −G_S⁻¹ b_S, G_S = A_S A_Sᵀ) is *the* optimum iff y ≥ 0 and A z_S ≤ b (a
strictly convex QP has one optimum, and these are its optimality conditions).

1. *Proposal*: an instance whose proposal satisfies every row keeps it (most instances of a
   shield), as ``qp.solve`` does.
2. *Greedy growth*, for all remaining instances at once: add the row most violated at the
   current point, project onto the rows taken so far, stop where the point is certified.  This
   is the dual active-set method without its drop step; shield instances end after one or two
   rows, with O(m) work each.
3. *Enumeration*, for the few instances whose set would need a row dropped: every set of
   s = 1, 2, … rows (no two opposite bounds of one input; at least one row violated at z = 0,
   since y ≥ 0 and |z_S|² = −yᵀb_S > 0 need some b_i < 0), the first certified one taken,
   all candidates of one size evaluated in a few numpy calls from the Gram matrix.

Instances none of this settles are solved one by one by :func:`~geocbf_gym.control.qp.solve`
(so the two solvers cannot disagree on them): infeasible hard rows (the least-violation rule),
a constant row that fails, nearly dependent active rows (KKT residual above 1e-13 after the
direct solve, where the single solver refines).  ``BatchQPResult.fallback`` marks them.  Tests
hold the two solvers equal to 1e-9 on random, degenerate and recorded shield instances; the
cost per instance falls with N (``geocbf benchmark``).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from dataclasses import dataclass

import numpy as np

from geocbf_gym.control import qp

__all__ = ["BatchQPResult", "QPBatch", "solve_batch"]

_ROW_TOL = 1e-12  # absolute, in units of z: a row beyond it is violated (the single solver is relative; where
# the two disagree on a borderline row the instance is left uncertified and goes to the single solver)
_ZERO_ROW = qp._ZERO_ROW
_REFINE_ABOVE = qp._REFINE_ABOVE
_SINGULAR = 1e-12  # |det G_S| (rows of unit norm) below which a candidate set counts as dependent
_DUAL_TOL = 1e-12


@dataclass(frozen=True)
class QPBatch:
    """N instances of :class:`~geocbf_gym.control.qp.QPProblem` (physical units).

    ``u_proposed`` (N, 3); ``cbf_a`` (N, k, 3) and ``cbf_b`` (N, k) with ``cbf_a @ u + cbf_b >= 0``;
    ``cbf_mask`` (N, k) bool, the rows each instance has (None: all); ``limit`` (N,);
    ``clf_a`` (N, 3) and ``clf_b`` (N,), or None without a CLF row; ``H`` and ``slack_weight`` are
    shared by all instances."""

    u_proposed: np.ndarray
    cbf_a: np.ndarray
    cbf_b: np.ndarray
    limit: np.ndarray
    cbf_mask: np.ndarray | None = None
    clf_a: np.ndarray | None = None
    clf_b: np.ndarray | None = None
    H: np.ndarray | None = None
    slack_weight: float = 100.0
    cbf_labels: tuple[str, ...] | None = None

    def problem(self, i: int) -> qp.QPProblem:
        """Instance i as a single :class:`~geocbf_gym.control.qp.QPProblem` (its present rows)."""
        k = self.cbf_b.shape[1]
        rows = np.ones(k, dtype=bool) if self.cbf_mask is None else self.cbf_mask[i]
        labels = self.labels[1 if self.clf_a is not None else 0 :][:k]
        return qp.QPProblem(
            u_proposed=self.u_proposed[i],
            cbf_a=self.cbf_a[i][rows],
            cbf_b=self.cbf_b[i][rows],
            limit=float(self.limit[i]),
            clf_a=None if self.clf_a is None else self.clf_a[i],
            clf_b=0.0 if self.clf_b is None else float(self.clf_b[i]),
            H=self.H,
            slack_weight=self.slack_weight,
            cbf_labels=tuple(label for label, present in zip(labels, rows) if present),
        )

    @property
    def labels(self) -> tuple[str, ...]:
        """Names of all rows in order: "clf" (with a CLF row), the CBF rows, the six bounds."""
        k = self.cbf_b.shape[1]
        cbf = self.cbf_labels or tuple(f"cbf:{i}" for i in range(k))
        return (("clf",) if self.clf_a is not None else ()) + tuple(cbf) + qp._BOX_LABELS


@dataclass(frozen=True)
class BatchQPResult:
    """Per instance: ``u`` (N, 3), ``slack`` (N,), ``feasible`` (N,), ``active`` (N, rows) over
    ``labels``, ``kkt_residual`` (N,), and ``fallback`` (N,): solved by the single solver."""

    u: np.ndarray
    slack: np.ndarray
    feasible: np.ndarray
    active: np.ndarray
    labels: tuple[str, ...]
    kkt_residual: np.ndarray
    fallback: np.ndarray

    def active_labels(self, i: int) -> tuple[str, ...]:
        """Labels of the rows active in instance i (as ``QPResult.active``)."""
        return tuple(label for label, on in zip(self.labels, self.active[i]) if on)


def _unit_rows(batch: QPBatch, T):
    """A (N, m, n), b (N, m) with unit rows in z, whether each row is present, and which
    instances have a constant row that fails (those go to the single solver).  Absent rows (masked
    off, or constant) are A = 0, b = +inf: never violated, never chosen."""
    up = batch.u_proposed
    n_inst, k = batch.cbf_b.shape
    use_clf = batch.clf_a is not None
    nz, first = 3 + use_clf, int(use_clf)
    m = first + k + 6
    A = np.zeros((n_inst, m, nz))
    b = np.empty((n_inst, m))
    cbf_a = batch.cbf_a
    if use_clf:
        # ψ0·u − δ ≤ −c  →  (Tᵀψ0)·w − δ'/√λ ≤ −c − ψ0·u_p (as qp._rows)
        A[:, 0, :3] = batch.clf_a if T is None else batch.clf_a @ T
        A[:, 0, 3] = -1.0 / math.sqrt(batch.slack_weight)
        b[:, 0] = -batch.clf_b - np.vecdot(batch.clf_a, up)
    # a·u + b_i ≥ 0  →  −(Tᵀa)·w ≤ b_i + a·u_p
    A[:, first : first + k, :3] = -cbf_a if T is None else -(cbf_a @ T)
    b[:, first : first + k] = batch.cbf_b + np.vecdot(cbf_a, up[:, None])
    rows = A[:, : first + k]
    norm = np.sqrt(np.vecdot(rows, rows))
    present = np.ones((n_inst, m), dtype=bool)
    if batch.cbf_mask is not None:
        present[:, first : first + k] = batch.cbf_mask
    head = present[:, : first + k]
    constant = head & (norm < _ZERO_ROW)
    failed = np.any(constant & (b[:, : first + k] < -_ROW_TOL), axis=1)
    head &= ~constant
    rows *= np.where(head, 1.0 / np.where(head, norm, 1.0), 0.0)[..., None]
    b[:, : first + k] = np.where(head, b[:, : first + k] / np.where(head, norm, 1.0), np.inf)
    box, norms = qp._box_rows(T, nz - 3)
    norms = np.array(norms)
    A[:, first + k :] = np.array(box)
    limit = batch.limit[:, None]
    b[:, first + k :] = np.stack(((limit - up) / norms, (limit + up) / norms), axis=2).reshape(n_inst, 6)
    return A, b, present, failed


@functools.lru_cache(maxsize=64)
def _candidates(m: int, size: int) -> np.ndarray:
    """Index sets of ``size`` rows out of m, without two opposite bounds of one input (the last
    six rows are u_max:0, u_min:0, u_max:1, ...)."""
    first_box = m - 6
    sets = [
        s
        for s in itertools.combinations(range(m), size)
        if len({(i - first_box) // 2 for i in s if i >= first_box}) == sum(i >= first_box for i in s)
    ]
    return np.array(sets, dtype=np.intp).reshape(-1, size)


def _solve_small(G: np.ndarray, rhs: np.ndarray):
    """x with G x = rhs for stacks of s×s Gram matrices of unit rows (..., s, s), and whether G is
    non-singular; written out for s ≤ 3 (LAPACK's per-matrix overhead dominates such sizes)."""
    size = G.shape[-1]
    if size == 1:
        det = G[..., 0, 0]
        ok = det > _SINGULAR
        return rhs / np.where(ok, det, 1.0)[..., None], ok
    if size == 2:
        a, c, d = G[..., 0, 0], G[..., 0, 1], G[..., 1, 1]
        det = a * d - c * c
        ok = det > _SINGULAR
        inv = 1.0 / np.where(ok, det, 1.0)
        r0, r1 = rhs[..., 0], rhs[..., 1]
        return np.stack(((d * r0 - c * r1) * inv, (a * r1 - c * r0) * inv), axis=-1), ok
    if size == 3:
        # Cramer's rule through the adjugate of the symmetric G.
        a, b, c = G[..., 0, 0], G[..., 0, 1], G[..., 0, 2]
        d, e, f = G[..., 1, 1], G[..., 1, 2], G[..., 2, 2]
        A00, A01, A02 = d * f - e * e, c * e - b * f, b * e - c * d
        A11, A12, A22 = a * f - c * c, b * c - a * e, a * d - b * b
        det = a * A00 + b * A01 + c * A02
        ok = det > _SINGULAR
        inv = 1.0 / np.where(ok, det, 1.0)
        r0, r1, r2 = rhs[..., 0], rhs[..., 1], rhs[..., 2]
        x = np.stack(
            (
                (A00 * r0 + A01 * r1 + A02 * r2) * inv,
                (A01 * r0 + A11 * r1 + A12 * r2) * inv,
                (A02 * r0 + A12 * r1 + A22 * r2) * inv,
            ),
            axis=-1,
        )
        return x, ok
    ok = np.abs(np.linalg.det(G)) > _SINGULAR
    safe = np.where(ok[..., None, None], G, np.eye(size))
    return np.linalg.solve(safe, rhs[..., None])[..., 0], ok


def _certify(G, b, violated, present, sets):
    """For every instance (axis 0) and candidate set: the multipliers y and whether the set
    certifies the optimum (module docstring)."""
    G_S = G[:, sets[:, :, None], sets[:, None, :]]  # (P, C, s, s)
    usable = np.all(present[:, sets], axis=2) & np.any(violated[:, sets], axis=2)
    b_S = np.where(usable[..., None], b[:, sets], 0.0)  # (P, C, s); absent rows have b = inf
    y, independent = _solve_small(G_S, -b_S)
    usable &= independent
    y = np.where(usable[..., None], y, 0.0)
    # A z_S = −Σ_j y_j G[:, S_j]: the Gram matrix gives every row's value without forming z.
    Az = -np.einsum("pcs,pcsm->pcm", y, G[:, sets])
    feasible = np.all((Az <= b[:, None, :] + _ROW_TOL) | ~present[:, None, :], axis=2)
    return y, usable & np.all(y > -_DUAL_TOL, axis=2) & feasible


def _kkt_residual(b, present, Az, y, z):
    """qp._kkt_residual for every instance, each violation relative to its scale: primal
    feasibility, complementarity (|a·z − b| of rows with y > 0) and the dual sign.  Stationarity
    z + Aᵀy = 0 holds by construction here (z is formed as −Aᵀy), so it is not re-measured."""
    b_known = np.where(present, b, 0.0)
    scale = np.maximum(np.maximum(1.0, np.sqrt(np.vecdot(z, z))), np.max(np.abs(b_known), axis=1))
    gap = np.where(present, Az - b_known, -np.inf)
    worst = np.maximum(np.max(gap, axis=1), 0.0)
    worst = np.maximum(worst, np.max(np.where(y > 0.0, np.abs(gap), 0.0), axis=1))
    dual = np.maximum(0.0, -np.min(y, axis=1)) / np.maximum(1.0, np.max(np.abs(y), axis=1))
    return np.maximum(worst / scale, dual)


def _proposal_is_optimal(batch: QPBatch) -> np.ndarray:
    """qp._proposal_is_optimal for every instance: u = u_p, δ = 0 satisfies every row."""
    up = batch.u_proposed
    ok = np.all(np.abs(up) <= batch.limit[:, None], axis=1)
    cbf_ok = np.vecdot(batch.cbf_a, up[:, None]) + batch.cbf_b >= 0.0
    if batch.cbf_mask is not None:
        cbf_ok |= ~batch.cbf_mask
    ok &= np.all(cbf_ok, axis=1)
    if batch.clf_a is not None:
        ok &= np.vecdot(batch.clf_a, up) + batch.clf_b <= 0.0
    return ok


def _subset(batch: QPBatch, index: np.ndarray) -> QPBatch:
    def take(x):
        return None if x is None else x[index]

    return dataclasses.replace(
        batch,
        u_proposed=batch.u_proposed[index],
        cbf_a=batch.cbf_a[index],
        cbf_b=batch.cbf_b[index],
        limit=batch.limit[index],
        cbf_mask=take(batch.cbf_mask),
        clf_a=take(batch.clf_a),
        clf_b=take(batch.clf_b),
    )


def _greedy(A, b, present, open_, y_full, residual):
    """Active sets grown as the dual active-set method grows them, for all open instances at
    once: add the row most violated at the current point, project onto the rows taken so far,
    and stop where that point is certified (y ≥ 0 and A z ≤ b).  Instances whose set would need
    a row dropped (some y < 0) or turns dependent are returned for the full enumeration.
    Typical shield instances end after one or two rows, with O(m) work each.

    Absent rows have A = 0 and b = +inf (``_unit_rows``), so A z − b is −inf there and no mask
    is needed; the gaps at the end of a round are the next round's starting gaps."""
    nz = A.shape[2]
    A, b = A[open_], b[open_]
    scale_b = np.max(np.abs(np.where(present[open_], b, 0.0)), axis=1)  # qp._kkt_residual's max |b_i|
    gap = -b  # A z − b at z = 0
    z = np.zeros((len(open_), nz))
    chosen = np.zeros((len(open_), 0), dtype=np.intp)
    leftover = []
    for size in range(1, nz + 1):  # at most dim z rows can be active
        if len(open_) == 0:
            break
        chosen = np.concatenate((chosen, np.argmax(gap, axis=1)[:, None]), axis=1)
        A_S = np.take_along_axis(A, chosen[..., None], axis=1)  # (P, s, nz)
        b_S = np.take_along_axis(b, chosen, axis=1)
        if size == 1:  # one unit row: z = b_i a_i exactly, y_i = −b_i
            y, independent = -b_S, np.ones(len(open_), dtype=bool)
            z = b_S * A_S[:, 0]
        else:
            G_S = np.einsum("psn,ptn->pst", A_S, A_S)
            y, independent = _solve_small(G_S, -b_S)
            z = -np.einsum("ps,psn->pn", y, A_S)
            # One step of iterative refinement (as qp._refine): the normal equations square the
            # condition of nearly parallel rows, and one step recovers the lost digits.
            correction, _ = _solve_small(G_S, b_S - np.einsum("psn,pn->ps", A_S, z))
            z = z + np.einsum("ps,psn->pn", correction, A_S)
            y = y - correction
        gap = np.einsum("pmn,pn->pm", A, z) - b
        max_gap = np.max(gap, axis=1)
        dual_ok = np.all(y > -_DUAL_TOL, axis=1) & independent
        done = dual_ok & (max_gap <= _ROW_TOL)
        solved = open_[done]
        rows = np.zeros((len(solved), A.shape[1]))
        np.put_along_axis(rows, chosen[done], y[done], axis=1)
        y_full[solved] = rows
        # qp._kkt_residual: the chosen rows hold with equality by construction, so primal
        # feasibility and the dual sign remain.
        y_done = y[done]
        scale = np.maximum(np.maximum(1.0, np.sqrt(np.vecdot(z[done], z[done]))), scale_b[done])
        dual = np.maximum(0.0, -np.min(y_done, axis=1)) / np.maximum(1.0, np.max(np.abs(y_done), axis=1))
        residual[solved] = np.maximum(np.maximum(max_gap[done], 0.0) / scale, dual)
        leftover.append(open_[~dual_ok])
        keep = dual_ok & ~done
        open_, z, chosen, gap = open_[keep], z[keep], chosen[keep], gap[keep]
        A, b, scale_b = A[keep], b[keep], scale_b[keep]
    leftover.append(open_)
    return np.concatenate(leftover)


def _enumerate(A, b, present, violated, open_, y_full, residual):
    """Every active set, in order of size, for the instances the greedy growth left open
    (module docstring); returns the instances still open (for the single solver)."""
    m = A.shape[1]
    G = A[open_] @ np.swapaxes(A[open_], 1, 2)  # Gram matrix: every candidate set's data
    index = np.arange(len(open_))
    for size in range(1, A.shape[2] + 1):
        if len(index) == 0:
            break
        sets = _candidates(m, size)
        rows = open_[index]
        y, certified = _certify(G[index], b[rows], violated[rows], present[rows], sets)
        found = np.any(certified, axis=1)
        choice = np.argmax(certified, axis=1)[found]
        solved, solved_index = rows[found], index[found]
        y_rows = np.zeros((len(solved), m))
        np.put_along_axis(y_rows, sets[choice], y[found, choice], axis=1)
        y_full[solved] = y_rows
        z = -np.einsum("pm,pmn->pn", y_rows, A[solved])
        Az = -np.einsum("pmk,pk->pm", G[solved_index], y_rows)
        residual[solved] = _kkt_residual(b[solved], present[solved], Az, y_rows, z)
        index = index[~found]
    return open_[index]


def _solve_corrected(batch: QPBatch, T):
    """The QP for instances whose proposal is not optimal: u, slack, active (P, rows), KKT
    residual and whether the single solver must take over."""
    up = batch.u_proposed
    n_inst = up.shape[0]
    A, b, present, failed = _unit_rows(batch, T)
    violated = present & (b < -_ROW_TOL)
    y_full = np.zeros((n_inst, A.shape[1]))
    residual = np.zeros(n_inst)
    open_ = np.flatnonzero(np.any(violated, axis=1) & ~failed)
    open_ = _greedy(A, b, present, open_, y_full, residual)
    unsolved = _enumerate(A, b, present, violated, open_, y_full, residual) if len(open_) else open_
    z = -np.einsum("pm,pmn->pn", y_full, A)
    fallback = failed | (residual > _REFINE_ABOVE)
    fallback[unsolved] = True
    w = z[:, :3] if T is None else z[:, :3] @ T.T
    u = np.clip(up + w, -batch.limit[:, None], batch.limit[:, None])
    slack = z[:, 3] / math.sqrt(batch.slack_weight) if batch.clf_a is not None else np.zeros(n_inst)
    return u, slack, y_full > 0.0, residual, fallback


def solve_batch(batch: QPBatch) -> BatchQPResult:
    """Solve every instance of ``batch`` (module docstring); answers equal ``qp.solve``'s."""
    up = np.asarray(batch.u_proposed, dtype=float)
    n_inst = up.shape[0]
    # Non-finite data have no safe input (as qp.solve): an error naming the instances.
    total = up.sum(axis=1) + batch.cbf_a.sum(axis=(1, 2)) + batch.cbf_b.sum(axis=1) + batch.limit
    if batch.clf_a is not None:
        total = total + batch.clf_a.sum(axis=1) + batch.clf_b
    if not np.all(np.isfinite(total)):
        bad = np.flatnonzero(~np.isfinite(total)).tolist()
        raise ValueError(f"QP data must be finite; non-finite entries in instances {bad}")
    labels = batch.labels
    # The common case of a shield first: the proposal is returned unchanged (as qp.solve does).
    u, slack = up.copy(), np.zeros(n_inst)
    active = np.zeros((n_inst, len(labels)), dtype=bool)
    residual = np.zeros(n_inst)
    fallback = np.zeros(n_inst, dtype=bool)
    feasible = np.ones(n_inst, dtype=bool)
    corrected = np.flatnonzero(~_proposal_is_optimal(batch))
    if len(corrected):
        T = None if batch.H is None else qp._transform(batch.H)
        parts = _solve_corrected(_subset(batch, corrected), T)
        for whole, part in zip((u, slack, active, residual, fallback), parts):
            whole[corrected] = part
    for i in np.flatnonzero(fallback):
        result = qp.solve(batch.problem(i))
        u[i], slack[i], feasible[i], residual[i] = result.u, result.slack, result.feasible, result.kkt_residual
        active[i] = [label in result.active for label in labels]
    return BatchQPResult(u, slack, feasible, active, labels, residual, fallback)
