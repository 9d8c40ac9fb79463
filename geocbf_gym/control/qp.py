"""The CBF-CLF-QP of SPEC.md §1 (eq. 20) with input bounds, and its exact solver.

Problem, over the input u ∈ R³ and the CLF slack δ:

    minimise   ½ (u − u_p)ᵀ H (u − u_p) + ½ λ δ²
    subject to ψ0·u + ψ1 + η V ≤ δ                  (CLF row, soft; optional)
               φ0_i·u + φ1_i + μ h_i³ ≥ 0           (CBF rows, hard, one per region)
               −ū ≤ u_j ≤ ū                         (input bounds, hard)

With u_p = u_ff this is exactly eq. 20; a shield puts the policy's action in u_p.

**Solver.**  With H = L Lᵀ and u = u_p + L⁻ᵀ w, δ = δ'/√λ the cost becomes ½|(w, δ')|², so the
problem is the projection of the origin onto a polyhedron {z : A z ≤ b}.  It is solved exactly
by the dual active-set method of Goldfarb and Idnani (1983) specialised to an identity Hessian:
start from z = 0, add the most violated row, step along the part of its normal orthogonal to
the active rows, drop an active row whose multiplier would turn negative, repeat.  It ends in
at most a few iterations at the exact optimum, or proves the hard rows infeasible (a violated
row whose normal lies in the span of the active ones with no multiplier to give way).  Rows are
normalised first; a zero row (φ0 = 0 at a region's centre) is satisfied or infeasible outright.
The arithmetic is on Python floats: for these sizes numpy's per-call overhead would dominate.
The shield's most common correction (H = I, no CLF row, one row active) is the method's first
iteration; it is written out on floats (``_single_row``), which halves the median solve time
(``geocbf benchmark``).
Every answer carries its KKT residual (stationarity, primal and dual feasibility,
complementarity), so it can be certified.

**Tolerances are relative.**  A unit row a·z ≤ b counts as violated beyond
``_ROW_TOL · max(1, max_i |b_i|)``: rounding in a·z − b grows with the right-hand sides, so an
absolute tolerance would call large but solvable instances infeasible.

**Infeasible hard rows** (the bounds cannot achieve every CBF condition): the documented
*least-violation rule* keeps the input bounds hard and measures the violation of CBF row i as
σ_i(u) = max(0, −(a_i·u + b_i)) / |Tᵀa_i|, its distance in the H-metric.  It is applied
*lexicographically*, which keeps it well conditioned at any scale:

1. the least total violation: σ* = σ(u*) for a u* in the box that minimises Σ σ_i(u)² (σ* is
   unique; the minimisers may not be).  This convex piecewise-quadratic problem in three
   variables is solved exactly by enumeration: its minimum lies at a point where some rows are
   violated and fitted in the least-squares sense and some inputs sit at their bounds, so the
   best of all (row set × bound pattern) candidates, each a small least-squares solve, is the
   minimum (``_least_violation_input``);
2. the closest input among those: as σ* is unique, the minimisers are the inputs of the box
   with a_i·u = a_i·u* for the rows violated at u* and the other rows satisfied; the closest
   (with the CLF slack's cost, if any) is found by the same kind of exact enumeration over
   active sets (``_closest_minimiser``).  Only the bounded numbers a_i·u* enter, never b_i.

The result is flagged ``feasible=False`` (``True`` only if step 1 finds σ* = 0 within the
tolerance); the proposed action is never passed through silently, and :func:`solve` never
raises on finite data.  Non-finite data (a NaN or inf in any row, the proposal or the bound)
raise ValueError: they come from a lost state and have no meaningful answer.

The cvxpy/Clarabel backend (``backend="cvxpy"``) solves the same problem as a parametrised,
reused cvxpy problem; it is the reference the exact solver is tested against.
"""

from __future__ import annotations

import functools
import itertools
import math
import warnings
from dataclasses import dataclass
from operator import mul

import numpy as np

__all__ = ["QPProblem", "QPResult", "quadprog_arrays", "solve", "solve_cvxpy", "solve_quadprog"]

_ROW_TOL = 1e-13  # a unit row counts as violated beyond this times max(1, max|b|) (module docstring)
_ZERO_ROW = 1e-14  # rows with a smaller normal are constant
_MAX_ITERATIONS = 60
_DEPENDENT = 1e-12  # sin² of the angle below which a row is in the span of the active rows
_REFINE_ABOVE = 1e-13  # relative KKT residual above which the final active set is refined


@dataclass(frozen=True)
class QPProblem:
    """One instance of the QP in the module docstring (physical units).

    ``cbf_a`` (k, 3) and ``cbf_b`` (k,) encode φ0_i·u + (φ1_i + μ h_i³) ≥ 0 as ``cbf_a @ u + cbf_b >= 0``;
    ``clf_a`` (3,) and ``clf_b`` encode ψ0·u + (ψ1 + η V) ≤ δ, or are None without a CLF row.
    """

    u_proposed: np.ndarray
    cbf_a: np.ndarray
    cbf_b: np.ndarray
    limit: float
    clf_a: np.ndarray | None = None
    clf_b: float = 0.0
    H: np.ndarray | None = None  # None means the identity
    slack_weight: float = 100.0
    cbf_labels: tuple[str, ...] | None = None  # names of the hard rows (default "cbf:i")


@dataclass(frozen=True)
class QPResult:
    u: np.ndarray  # the safe input (physical units)
    slack: float  # δ (0 without a CLF row)
    feasible: bool  # False: the hard rows could not all hold; u follows the least-violation rule
    active: tuple[str, ...]  # labels of the rows active at the solution: "clf", "cbf:i", "u_max:j", "u_min:j"
    # Max of the KKT violations of the problem solved, relative to its scale; for the
    # least-violation rule, the largest violation of step 2's constraints (relative to ū), NaN
    # if no candidate could be certified.
    kkt_residual: float
    iterations: int


# ----------------------------------------------------------------------------- small dense algebra
def _dot(a, b):
    return sum(map(mul, a, b))


def _dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _dot4(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]


# Written-out products for the common sizes (u alone, or u and δ): several times faster than
# sum(map(mul, ...)), and the solver's time is mostly inner products.
_DOT_BY_SIZE = {3: _dot3, 4: _dot4}


def _solve_spd(G, rhs):
    """Solve G x = rhs for a small symmetric positive definite G (Gaussian elimination)."""
    n = len(rhs)
    if n == 1:
        return [rhs[0] / G[0][0]]
    M = [[*row, r] for row, r in zip(G, rhs)]
    for col in range(n):
        pivot = max(range(col, n), key=lambda i: abs(M[i][col]))
        M[col], M[pivot] = M[pivot], M[col]
        p = M[col][col]
        for i in range(col + 1, n):
            f = M[i][col] / p
            if f:
                Mi, Mc = M[i], M[col]
                for j in range(col, n + 1):
                    Mi[j] -= f * Mc[j]
    x = [0.0] * n
    for i in range(n - 1, -1, -1):
        x[i] = (M[i][n] - sum(M[i][j] * x[j] for j in range(i + 1, n))) / M[i][i]
    return x


def _min_norm_point(A, b):
    """Goldfarb–Idnani for min ½|z|² s.t. A z ≤ b with unit-norm rows.

    Returns ``(z, multipliers {row: y}, feasible, iterations, max_violation)``; the last is
    max_i (a_i·z − b_i) at the returned point (≤ the tolerance when feasible).  ``feasible`` is
    False when a row provably cannot hold, and also when the method fails to converge in
    ``_MAX_ITERATIONS`` (then the caller's least-violation rule decides)."""
    n = len(A[0])
    dot = _DOT_BY_SIZE.get(n, _dot)
    tolerance = _ROW_TOL * max(1.0, max(abs(x) for x in b))
    z = [0.0] * n
    y: dict[int, float] = {}
    active: list[int] = []
    iterations = 0
    violations = [-bi for bi in b]  # at z = 0 no products are needed
    while True:
        p, worst = -1, tolerance
        for i, violation in enumerate(violations):
            if violation > worst and i not in y:
                p, worst = i, violation
        if p < 0:
            return z, y, True, iterations, max(violations, default=0.0)
        a_p, y_p = A[p], 0.0
        while True:
            iterations += 1
            if iterations > _MAX_ITERATIONS:  # cycling on a degenerate instance: not certified
                return z, y, False, iterations, worst
            if active:
                N = [A[i] for i in active]
                r = _solve_spd([[dot(u, w) for w in N] for u in N], [dot(u, a_p) for u in N])
                d = list(a_p)
                for rj, row in zip(r, N):
                    d = [dk - rj * x for dk, x in zip(d, row)]
            else:
                r, d = [], a_p
            # Rows are unit vectors, so dd = sin² of the angle between a_p and the span of the
            # active rows; below _DEPENDENT a_p counts as dependent (with n active rows it is).
            dd = dot(d, d)
            independent = dd > _DEPENDENT and len(active) < n
            full = (dot(a_p, z) - b[p]) / dd if independent else math.inf
            partial, drop = math.inf, -1
            for j, rj in enumerate(r):
                if rj > 1e-14 and y[active[j]] / rj < partial:
                    partial, drop = y[active[j]] / rj, j
            if full == math.inf and partial == math.inf:
                return z, y, False, iterations, worst  # row p cannot hold together with the active rows
            step = min(full, partial)
            for j, rj in enumerate(r):
                y[active[j]] -= step * rj
            y_p += step
            if independent:
                z = [zk - step * dk for zk, dk in zip(z, d)]
            if full <= partial:
                active.append(p)
                y[p] = y_p
                break
            del y[active.pop(drop)]
        violations = [dot(a, z) - bi for a, bi in zip(A, b)]


def _refine(A, b, active, z, y, steps: int = 2):
    dot = _DOT_BY_SIZE.get(len(z), _dot)
    """Iterative refinement on the final active set: the active rows hold with equality, z stays
    in their span (z = −Nᵀy).  The active-set steps solve normal equations, whose condition is
    cond(N)²; two refinement steps recover the accuracy that nearly parallel rows cost."""
    N = [A[i] for i in active]
    G = [[dot(u, w) for w in N] for u in N]
    for _ in range(steps):
        residual = [b[i] - dot(A[i], z) for i in active]
        correction = _solve_spd(G, residual)
        for c, row in zip(correction, N):
            z = [zk + c * x for zk, x in zip(z, row)]
        for c, i in zip(correction, active):
            y[i] -= c
    return z


def _kkt_residual(A, b, z, y, max_violation):
    """Max of the KKT violations of min ½|z|² s.t. A z ≤ b, each relative to its own scale:
    primal feasibility (given as ``max_violation``), complementarity (a row with a positive
    multiplier must hold with equality: its |slack|) and stationarity z + Aᵀy = 0 relative to
    max(1, |z|, max|b_i|); the dual sign (y ≥ 0) relative to max(1, max y_i).  Rows outside
    ``y`` have multiplier 0, so only the active rows enter the last three."""
    scale = max(1.0, math.sqrt(_dot(z, z)), max((abs(x) for x in b), default=0.0))
    dual_scale = max(1.0, max((abs(x) for x in y.values()), default=0.0))
    worst = max(max_violation, 0.0) / scale
    stationarity = list(z)
    for i, yi in y.items():
        a = A[i]
        worst = max(worst, -yi / dual_scale, abs(_dot(a, z) - b[i]) / scale if yi > 0.0 else 0.0)
        stationarity = [s + yi * ak for s, ak in zip(stationarity, a)]
    terms = max(1.0, math.sqrt(_dot(z, z)), sum(abs(x) for x in y.values()))
    return max(worst, max(abs(s) for s in stationarity) / terms)


# ----------------------------------------------------------------------------- the QP
def _transform(H):
    """T = L⁻ᵀ with H = L Lᵀ, so that u = u_p + T w turns ½(u−u_p)ᵀH(u−u_p) into ½|w|²."""
    L = np.linalg.cholesky(H)
    return np.linalg.inv(L).T


def _unit(row, rhs, label, A, b, labels) -> bool:
    """Append the row normalised; a constant row is only checked.  Returns False if it fails."""
    norm = math.sqrt(_dot(row, row))
    if norm < _ZERO_ROW:
        return rhs >= -_ROW_TOL * max(1.0, abs(rhs))
    inv = 1.0 / norm
    A.append([x * inv for x in row])
    b.append(rhs * inv)
    labels.append(label)
    return True


_BOX_LABELS = tuple(label for j in range(3) for label in (f"u_max:{j}", f"u_min:{j}"))


@functools.lru_cache(maxsize=16)
def _identity_box_rows(extra: int):
    return _box_rows(None, extra)


def _box_rows(T, extra: int):
    """Unit normals of the six bound rows in w, padded with zeros for the other variables
    (never mutated, so the identity case is cached)."""
    pad = [0.0] * extra
    rows, norms = [], []
    for j in range(3):
        column = [1.0 if i == j else 0.0 for i in range(3)] if T is None else T[j].tolist()
        norm = math.sqrt(_dot(column, column))
        rows += [[x / norm for x in column] + pad, [-x / norm for x in column] + pad]
        norms.append(norm)
    return rows, norms


def _rows(problem: QPProblem, T):
    """Unit rows (A, b) with labels in the scaled variables z = (w, δ'), and whether the
    constant rows hold."""
    up = problem.u_proposed.tolist()
    cbf_a, cbf_b = problem.cbf_a.tolist(), problem.cbf_b.tolist()
    k = len(cbf_b)
    use_clf = problem.clf_a is not None
    extra = 1 if use_clf else 0
    Tt = None if T is None else T.T

    def in_w(a):  # a·u = a·u_p + (Tᵀa)·w
        return a if Tt is None else (Tt @ np.asarray(a)).tolist()

    A, b, labels = [], [], []
    constant_ok = True
    if use_clf:
        # ψ0·u − δ ≤ −c  →  (Tᵀψ0)·w − δ'/√λ ≤ −c − ψ0·u_p
        a = problem.clf_a.tolist()
        tail = [-1.0 / math.sqrt(problem.slack_weight)]
        constant_ok &= _unit(in_w(a) + tail, -float(problem.clf_b) - _dot(a, up), "clf", A, b, labels)
    names = problem.cbf_labels or tuple(f"cbf:{i}" for i in range(k))
    for i, (a, bi) in enumerate(zip(cbf_a, cbf_b)):
        # a·u + b_i ≥ 0  →  −(Tᵀa)·w ≤ b_i + a·u_p
        row, rhs = [-x for x in in_w(a)], bi + _dot(a, up)
        constant_ok &= _unit(row + [0.0] * extra, rhs, names[i], A, b, labels)
    box, norms = _identity_box_rows(extra) if T is None else _box_rows(T, extra)
    limit = problem.limit
    A += box
    for j in range(3):
        b += [(limit - up[j]) / norms[j], (limit + up[j]) / norms[j]]
    labels += _BOX_LABELS
    return A, b, labels, constant_ok


def _recover(problem: QPProblem, T, z):
    w = np.array(z[:3])
    # Rows hold to _ROW_TOL; clipping makes the physical bounds exact at no cost to the rest.
    u = np.clip(problem.u_proposed + (w if T is None else T @ w), -problem.limit, problem.limit)
    slack = z[3] / math.sqrt(problem.slack_weight) if problem.clf_a is not None else 0.0
    return u, slack


def _proposal_is_optimal(problem: QPProblem) -> bool:
    """Whether u = u_p, δ = 0 satisfies every row: then it is the optimum (the cost is zero)."""
    up = problem.u_proposed.tolist()
    limit = problem.limit
    if not (-limit <= up[0] <= limit and -limit <= up[1] <= limit and -limit <= up[2] <= limit):
        return False
    if problem.clf_a is not None and _dot(problem.clf_a.tolist(), up) + problem.clf_b > 0.0:
        return False
    return all(_dot(a, up) + bi >= 0.0 for a, bi in zip(problem.cbf_a.tolist(), problem.cbf_b.tolist()))


def _single_row(problem: QPProblem) -> QPResult | None:
    """The shield's common correction (H = I, no CLF row, one row active), written out on floats.

    It is the dual active-set method's first iteration: in z = u − u_p the rows are the CBF rows
    −â_i·z ≤ (b_i + a_i·u_p)/|a_i| and the bounds ±z_j ≤ ū ∓ u_p,j (normalised as ``_rows``
    does); project onto the most violated row alone, z = r_p n_p, and return that point if every
    row holds there.  Then it is the optimum (its one multiplier −r_p is positive), and the KKT
    residual is the primal violation alone.  None when the general method is needed (z = 0
    feasible within the tolerance, a second row violated, or a zero row)."""
    up0, up1, up2 = problem.u_proposed.tolist()
    limit = problem.limit
    rows = []
    for (a0, a1, a2), bi in zip(problem.cbf_a.tolist(), problem.cbf_b.tolist()):
        norm = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        if norm < _ZERO_ROW:
            return None
        inv = 1.0 / norm
        rows.append((-a0 * inv, -a1 * inv, -a2 * inv, (bi + (a0 * up0 + a1 * up1 + a2 * up2)) * inv))
    box = (limit - up0, limit + up0, limit - up1, limit + up1, limit - up2, limit + up2)
    scale = max(1.0, max(abs(row[3]) for row in rows), max(abs(r) for r in box))
    tolerance = _ROW_TOL * scale
    p, worst = -1, -tolerance
    for i, row in enumerate(rows):
        if row[3] < worst:
            p, worst = i, row[3]
    for j, r in enumerate(box):
        if r < worst:
            p, worst = len(rows) + j, r
    if p < 0:
        return None
    if p < len(rows):
        n0, n1, n2, r = rows[p]
        z0, z1, z2 = r * n0, r * n1, r * n2
        label = problem.cbf_labels[p] if problem.cbf_labels else f"cbf:{p}"
    else:
        j = p - len(rows)
        z = [0.0, 0.0, 0.0]
        z[j // 2] = worst if j % 2 == 0 else -worst  # u_max: z_j ≤ r; u_min: −z_j ≤ r
        z0, z1, z2 = z
        label = _BOX_LABELS[j]
    gap = max(z0 - box[0], -z0 - box[1], z1 - box[2], -z1 - box[3], z2 - box[4], -z2 - box[5])
    for n0, n1, n2, r in rows:
        gap = max(gap, n0 * z0 + n1 * z1 + n2 * z2 - r)
    if gap > tolerance:
        return None
    # Rows hold to the tolerance; clipping makes the physical bounds exact (as _recover does).
    u = [min(max(x, -limit), limit) for x in (up0 + z0, up1 + z1, up2 + z2)]
    return QPResult(np.array(u), 0.0, True, (label,), max(gap, 0.0) / scale, 1)


def _require_finite(problem: QPProblem) -> None:
    """ValueError naming the non-finite data of ``problem`` (one sum finds any NaN or inf)."""
    # On floats: a few numpy reductions would cost more than the shield's usual solve.
    total = sum(problem.u_proposed.tolist()) + sum(problem.cbf_a.ravel().tolist()) + sum(problem.cbf_b.tolist())
    total += problem.limit
    if problem.clf_a is not None:
        total += sum(problem.clf_a.tolist()) + problem.clf_b
    if math.isfinite(total) and problem.limit > 0:
        return
    parts = {"u_proposed": problem.u_proposed, "cbf_a": problem.cbf_a, "cbf_b": problem.cbf_b, "limit": problem.limit}
    if problem.clf_a is not None:
        parts |= {"clf_a": problem.clf_a, "clf_b": problem.clf_b}
    bad = [name for name, value in parts.items() if not np.all(np.isfinite(value))]
    if bad:
        raise ValueError(f"QP data must be finite; non-finite entries in {bad} (a lost state has no safe input)")
    raise ValueError(f"the input bound must be positive, got limit={problem.limit!r}")


def solve(problem: QPProblem) -> QPResult:
    """Exact solution of ``problem`` by the dual active-set method, or the least-violation rule
    where the hard rows cannot all hold (module docstring).  Never raises on finite data."""
    _require_finite(problem)
    if _proposal_is_optimal(problem):
        # The common case of a shield: nothing to correct (z = 0 satisfies the KKT conditions exactly).
        return QPResult(problem.u_proposed.copy(), 0.0, True, (), 0.0, 0)
    if problem.H is None and problem.clf_a is None:
        single = _single_row(problem)
        if single is not None:
            return single
    T = None if problem.H is None else _transform(problem.H)
    result = _solve_hard(problem, T)
    return result if result is not None else _least_violation(problem, T)


def _solve_hard(problem: QPProblem, T) -> QPResult | None:
    """The QP with hard CBF rows by the dual active-set method; None if they cannot all hold."""
    A, b, labels, constant_ok = _rows(problem, T)
    z, y, feasible, iterations, max_violation = _min_norm_point(A, b)
    if not (feasible and constant_ok):
        return None
    residual = _kkt_residual(A, b, z, y, max_violation)
    if residual > _REFINE_ABOVE and y:
        z = _refine(A, b, list(y), z, y)
        max_violation = max(_dot(a, z) - bi for a, bi in zip(A, b))
        residual = _kkt_residual(A, b, z, y, max_violation)
    u, slack = _recover(problem, T, z)
    active = tuple(labels[i] for i, yi in y.items() if yi > 0.0)
    return QPResult(u, slack, True, active, residual, iterations)


@functools.lru_cache(maxsize=8)
def _pieces(k: int) -> tuple[np.ndarray, np.ndarray]:
    """Every candidate piece of the least-violation problem with k rows: a row subset (fitted in
    the least-squares sense) and a bound pattern (−1, +1: input j at its bound; 0: free), as
    arrays (P, k) bool and (P, 3)."""
    subsets = list(itertools.product((False, True), repeat=k))
    patterns = list(itertools.product((-1.0, 0.0, 1.0), repeat=3))
    rows = np.zeros((len(subsets) * len(patterns), k), dtype=bool)
    for index, subset in enumerate(subsets):
        rows[index * len(patterns) : (index + 1) * len(patterns)] = subset
    bounds = np.array([pattern for _ in subsets for pattern in patterns])
    return rows, bounds


def _least_violation_input(N: np.ndarray, c: np.ndarray, limit: float) -> np.ndarray:
    """A minimiser u* over the box |u_j| ≤ limit of Σ_i max(0, −(N_i·u + c_i))² (step 1 of the
    least-violation rule).  The minimum is attained at a vertex of the set of minimisers, where
    the rows violated or tight there (set P) and the inputs at their bounds determine u
    uniquely as the least-squares fit of N_P u = −c_P in the free inputs; so the best of all
    candidates (clipped into the box, so each is a feasible point) is a minimiser."""
    rows, bounds = _pieces(len(c))
    free = bounds == 0.0
    fixed = bounds * limit
    matrices = N[None, :, :] * rows[:, :, None] * free[:, None, :]
    targets = (-c[None, :] - fixed @ N.T) * rows
    u = fixed + (np.linalg.pinv(matrices) @ targets[:, :, None])[:, :, 0] * free
    u = np.clip(u, -limit, limit)
    violation = np.maximum(0.0, -(u @ N.T + c[None, :]))
    return u[np.argmin(np.sum(violation * violation, axis=1))]


def _least_violation(problem: QPProblem, T) -> QPResult:
    """The least-violation rule of the module docstring (hard rows infeasible)."""
    a, b, limit = problem.cbf_a, problem.cbf_b, problem.limit
    labels = problem.cbf_labels or tuple(f"cbf:{i}" for i in range(len(b)))
    norms = np.linalg.norm(a if T is None else a @ T, axis=1)  # |Tᵀa_i|: the rows in the H-metric
    live = norms >= _ZERO_ROW  # a zero row's violation max(0, −b_i) does not depend on u
    N, c = a[live] / norms[live, None], b[live] / norms[live]
    u_star = _least_violation_input(N, c, limit) if live.any() else np.clip(problem.u_proposed, -limit, limit)
    sigma = np.maximum(0.0, -(N @ u_star + c))
    scale = max(1.0, float(np.max(np.abs(c), initial=0.0)), limit)
    constant_ok = bool(np.all(b[~live] >= -_ROW_TOL * np.maximum(1.0, np.abs(b[~live]))))
    feasible = constant_ok and float(np.max(sigma, initial=0.0)) <= _ROW_TOL * scale
    u, slack, tight, residual = _closest_minimiser(problem, N, c, sigma > 0.0, u_star)
    active = tuple(label for label, on in zip((label for label, x in zip(labels, live) if x), tight) if on)
    active += tuple(label for label, on in zip(_BOX_LABELS, tight[len(c) :]) if on)
    return QPResult(u, slack, feasible, active, residual, 0)


def _closest_minimiser(problem: QPProblem, N, c, violated, u_star):
    """Step 2 of the least-violation rule: the minimiser of ½(u − u_p)ᵀH(u − u_p) + ½λ δ² (δ the
    CLF slack, if any) over the minimisers of step 1, which are the inputs of the box with
    N_i·u = N_i·u* for the rows violated at u* (σ* is unique, so these hold with equality) and
    N_j·u + c_j ≥ 0 for the others.

    Solved exactly by enumeration, as step 1: the optimum solves the equality-constrained
    problem of its active set (the violated rows, some other rows, some bounds, the CLF row on or
    off), so the best feasible candidate of all such sets is the optimum; each candidate is one
    small KKT solve (pseudo-inverse, so dependent active rows cost nothing).  This stays exact
    where the set is a single point or a sliver, where an active-set method's rows are
    dependent.  Returns ``(u, δ, tight rows (CBF rows, then the six bounds), residual)``."""
    k = len(c)
    H = np.eye(3) if problem.H is None else problem.H
    use_clf = problem.clf_a is not None
    others = np.flatnonzero(~violated)
    rows, bounds = _pieces(len(others))
    clf_states = (False, True) if use_clf else (False,)
    count = len(rows) * len(clf_states)
    size = 3 + k + 3  # u, a multiplier per CBF row, one per input bound
    kkt = np.zeros((count, size, size))
    rhs = np.zeros((count, size))
    for index, clf_on in enumerate(clf_states):
        block = slice(index * len(rows), (index + 1) * len(rows))
        Q = H + (problem.slack_weight * np.outer(problem.clf_a, problem.clf_a) if clf_on else 0.0)
        g = H @ problem.u_proposed - (problem.slack_weight * problem.clf_b * problem.clf_a if clf_on else 0.0)
        kkt[block, :3, :3] = Q
        rhs[block, :3] = g
    rows, bounds = np.tile(rows, (len(clf_states), 1)), np.tile(bounds, (len(clf_states), 1))
    # CBF rows: the violated ones always, the others where the candidate makes them tight.
    on = np.zeros((count, k), dtype=bool)
    on[:, violated] = True
    on[:, others] = rows
    targets = np.where(violated, N @ u_star, -c)
    E = N[None] * on[:, :, None]
    kkt[:, 3 : 3 + k, :3], kkt[:, :3, 3 : 3 + k] = E, np.swapaxes(E, 1, 2)
    rhs[:, 3 : 3 + k] = targets * on
    fixed = bounds != 0.0
    unit = np.eye(3)[None] * fixed[:, :, None]
    kkt[:, 3 + k :, :3], kkt[:, :3, 3 + k :] = unit, np.swapaxes(unit, 1, 2)
    rhs[:, 3 + k :] = bounds * problem.limit
    # Multipliers of rows a candidate leaves out: an identity block, so they come out 0.
    unused = np.concatenate((~on, ~fixed), axis=1)
    diagonal = np.arange(3, size)
    kkt[:, diagonal, diagonal] = unused
    u = (np.linalg.pinv(kkt) @ rhs[:, :, None])[:, :3, 0]
    # Feasibility of each candidate in the set of step 1, relative to the row and bound scales.
    tolerance = 1e-9 * max(1.0, problem.limit)
    values = u @ N.T + c
    gap = np.where(violated, np.abs(u @ N[violated].T - N[violated] @ u_star).max(axis=1, initial=0.0)[:, None], 0.0)
    worst = np.maximum(
        np.max(np.where(violated, gap, -values), axis=1, initial=0.0), np.max(np.abs(u), axis=1) - problem.limit
    )
    d = u - problem.u_proposed
    objective = 0.5 * np.einsum("pi,ij,pj->p", d, H, d)
    slack = np.maximum(0.0, u @ problem.clf_a + problem.clf_b) if use_clf else np.zeros(count)
    objective += 0.5 * problem.slack_weight * slack**2
    objective[worst > tolerance] = np.inf
    best = int(np.argmin(objective))
    if not np.isfinite(objective[best]):  # no candidate certified (not seen in tests): u* is a minimiser of step 1
        best_u = np.clip(u_star, -problem.limit, problem.limit)
        best_slack = max(0.0, float(best_u @ problem.clf_a + problem.clf_b)) if use_clf else 0.0
        tight = np.concatenate((violated, np.zeros(6, dtype=bool)))
        return best_u, best_slack, tight, math.nan
    best_u = np.clip(u[best], -problem.limit, problem.limit)
    box_tight = np.abs(np.abs(best_u) - problem.limit) <= tolerance
    signs = np.sign(best_u)
    bound_flags = np.ravel([[box_tight[j] and signs[j] > 0, box_tight[j] and signs[j] < 0] for j in range(3)])
    tight = np.concatenate((on[best] & (np.abs(values[best]) <= tolerance) | violated, bound_flags))
    return best_u, float(slack[best]), tight, float(max(worst[best], 0.0)) / max(1.0, problem.limit)


# ----------------------------------------------------------------------------- cvxpy reference
_CVXPY_CACHE: dict = {}


def solve_cvxpy(problem: QPProblem, **solver_options) -> tuple[QPResult | None, str]:
    """The same QP through cvxpy + Clarabel (parametrised, built once per shape and reused).

    Returns ``(result, status)``; the result is None unless Clarabel reports it solved.  The
    hard rows are normalised (Clarabel's accuracy needs it) and the tolerances are tightened.
    """
    import cvxpy as cp

    k = len(problem.cbf_b)
    use_clf = problem.clf_a is not None
    H = np.eye(3) if problem.H is None else problem.H
    key = (k, use_clf, H.tobytes(), problem.slack_weight)
    if key not in _CVXPY_CACHE:
        u, delta = cp.Variable(3), cp.Variable()
        params = {"H_u_p": cp.Parameter(3), "limit": cp.Parameter(nonneg=True)}
        # ½(u − u_p)ᵀH(u − u_p) up to a constant, written so that the problem is DPP (reusable).
        objective = 0.5 * cp.quad_form(u, H, assume_PSD=True) - params["H_u_p"] @ u
        objective += 0.5 * problem.slack_weight * cp.square(delta)
        constraints = [u <= params["limit"], -u <= params["limit"]]
        if k:
            params["cbf_a"], params["cbf_b"] = cp.Parameter((k, 3)), cp.Parameter(k)
            constraints.append(params["cbf_a"] @ u + params["cbf_b"] >= 0)
        if use_clf:
            params["clf_a"], params["clf_b"] = cp.Parameter(3), cp.Parameter()
            constraints.append(params["clf_a"] @ u + params["clf_b"] <= delta)
        else:
            constraints.append(delta == 0)
        _CVXPY_CACHE[key] = (cp.Problem(cp.Minimize(objective), constraints), u, delta, params)
    prob, u, delta, params = _CVXPY_CACHE[key]
    params["H_u_p"].value = H @ problem.u_proposed
    params["limit"].value = problem.limit
    if k:
        norms = np.linalg.norm(problem.cbf_a, axis=1)
        norms = np.where(norms > _ZERO_ROW, norms, 1.0)  # a zero row stays a constant row
        params["cbf_a"].value = problem.cbf_a / norms[:, None]
        params["cbf_b"].value = problem.cbf_b / norms
    if use_clf:
        # The soft CLF row is left as it is: scaling it would rescale δ and change the cost.
        params["clf_a"].value = problem.clf_a
        params["clf_b"].value = problem.clf_b
    # Clarabel's defaults (1e-8 gaps, 1e-6 KKT ratio) leave errors near 1e-5 on these problems.
    options = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12, "tol_ktratio": 1e-10, "max_iter": 200}
    options |= solver_options
    try:
        with warnings.catch_warnings():
            # "Solution may be inaccurate" comes with status optimal_inaccurate, reported below.
            warnings.filterwarnings("ignore", message="Solution may be inaccurate")
            prob.solve(solver="CLARABEL", **options)
    except Exception as exc:  # cvxpy raises SolverError when Clarabel stalls numerically
        return None, f"error: {type(exc).__name__}"
    status = prob.status
    if status not in ("optimal",):
        return None, status
    return QPResult(np.array(u.value), float(delta.value), True, (), float("nan"), 0), status


# ----------------------------------------------------------------------------- quadprog reference
def _without_parallel_duplicates(columns, rhs, meq):
    """quadprog can cycle on positively parallel rows: keep the tightest of each such group."""
    kept_c, kept_r = list(columns[:meq]), list(rhs[:meq])
    for c, r in zip(columns[meq:], rhs[meq:]):
        c = np.asarray(c, dtype=float)
        n = np.linalg.norm(c)
        for i in range(meq, len(kept_c)):
            m = np.linalg.norm(kept_c[i])
            if abs(c @ kept_c[i] - n * m) < 1e-12 * n * m:
                kept_r[i] = max(kept_r[i], r * m / n)  # c·x ≥ r ⇔ ĉ·x ≥ r/|c|: keep the tighter
                break
        else:
            kept_c.append(c)
            kept_r.append(r)
    return kept_c, kept_r


def quadprog_arrays(problem: QPProblem):
    """``(G, a, C, b, meq)`` of the problem in quadprog's form (min ½xᵀGx − aᵀx, Cᵀx ≥ b, the
    first meq rows equalities; x = (u, δ)), or None when a zero row is inconsistent."""

    H = np.eye(3) if problem.H is None else problem.H
    n = 4
    G = np.eye(n)
    G[:3, :3] = H
    G[3, 3] = problem.slack_weight
    linear = np.zeros(n)
    linear[:3] = H @ problem.u_proposed
    columns, rhs, meq = [], [], 0
    if problem.clf_a is None:
        columns.append(np.eye(n)[3])
        rhs.append(0.0)
        meq = 1
    else:
        columns.append(np.r_[-problem.clf_a, 1.0])  # δ − ψ0·u ≥ c
        rhs.append(problem.clf_b)
    for a, b in zip(problem.cbf_a, problem.cbf_b):
        if np.linalg.norm(a) > 1e-14:
            columns.append(np.r_[a, 0.0])
            rhs.append(-b)
        elif b < 0:
            return None  # 0 ≥ −b with b < 0: inconsistent
    for j in range(3):
        e = np.eye(n)[j]
        columns += [-e, e]
        rhs += [-problem.limit, -problem.limit]
    columns, rhs = _without_parallel_duplicates(columns, rhs, meq)
    return G, linear, np.array(columns).T, np.array(rhs), meq


def solve_quadprog(problem: QPProblem):
    """The same QP through quadprog (Goldfarb–Idnani in Fortran; variables u and δ): ``(u, δ)``,
    or None when quadprog finds the constraints inconsistent.  An independent reference for the
    tests and ``geocbf benchmark``; quadprog is an optional dependency (the ``dev`` extra)."""
    import quadprog

    arrays = quadprog_arrays(problem)
    if arrays is None:
        return None
    try:
        x = quadprog.solve_qp(*arrays)[0]
    except ValueError:
        return None
    return x[:3], x[3]
