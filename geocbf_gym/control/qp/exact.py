"""The exact solver of the CBF-CLF-QP (``problem.py``), compiled with numba: one algorithm for one
instance and for a batch.

**Solver.**  With H = L Lᵀ and u = u_p + T w, T = L⁻ᵀ, δ = δ'/√λ, the cost becomes ½|(w, δ')|², so
the problem is the projection of the origin onto a polyhedron {z : A z ≤ b}.  It is solved
exactly by the dual active-set method of Goldfarb and Idnani (1983) specialised to an identity
Hessian: start from z = 0, add the most violated row, step along the part of its normal
orthogonal to the active rows, drop an active row whose multiplier would turn negative, repeat.
It ends in a few iterations at the exact optimum, or proves the hard rows infeasible (a violated
row whose normal lies in the span of the active ones with no multiplier to give way).  Rows are
normalised first; a zero row (φ0 = 0 at a region's centre) is satisfied or infeasible outright.
Every answer carries its KKT residual (stationarity, primal and dual feasibility,
complementarity), so it can be certified; where it exceeds 1e-13 (nearly dependent active rows:
the normal equations square their condition number) two steps of iterative refinement on the
final active set recover the accuracy.

**Tolerances are relative.**  A unit row a·z ≤ b counts as violated beyond
``ROW_TOL · max(1, max_i |b_i|)``: rounding in a·z − b grows with the right-hand sides, so an
absolute tolerance would call large but solvable instances infeasible.

**Infeasible hard rows** (the bounds cannot achieve every CBF condition): the *least-violation
rule* keeps the input bounds hard and measures the violation of CBF row i as
σ_i(u) = max(0, −(a_i·u + b_i)) / |Tᵀa_i|, its distance in the H-metric, and applies it
lexicographically, which keeps it well conditioned at any scale:

1. the least total violation: σ* = σ(u*) for a u* in the box that minimises Σ σ_i(u)² (σ* is
   unique; the minimisers may not be).  Its minimum lies where some rows are violated and fitted
   in the least-squares sense and some inputs sit at their bounds, so the best of all
   (row subset × bound pattern) candidates, each a small least-squares solve, is the minimum;
2. the closest input among those: the minimisers are the inputs of the box with a_i·u = a_i·u*
   for the rows violated at u* and the other rows satisfied; the closest (with the CLF slack's
   cost, if any) is found by the same exact enumeration over active sets, each candidate one
   KKT solve by pseudo-inverse (dependent active rows cost nothing).  Only the bounded numbers
   a_i·u* enter, never b_i.

The result is flagged ``feasible=False`` (True only if step 1 finds σ* = 0 within the
tolerance); the proposed action is never passed through silently, and :func:`solve` never
raises on finite data.  Non-finite data raise ValueError: they come from a lost state and have
no meaningful answer.

**One kernel.**  :func:`solve_instance` is the whole solver for one instance, on arrays; the
batch kernel calls it for every instance, so :func:`solve` and :func:`solve_batch` give the same
bits.  Nothing in it assumes three inputs.  ``solve`` also reports each problem to the hooks in
:data:`problem_hooks` (the benchmark records the shield's instances that way).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import numpy as np

from geocbf_gym.control.qp.problem import (
    BatchQPResult,
    QPBatch,
    QPProblem,
    QPResult,
    batch_input_bounds,
    box_labels,
    input_bounds,
)
from geocbf_gym.systems.compilation import jit
from geocbf_gym.systems.kernels import copy_into

__all__ = [
    "ROW_TOL",
    "STATUS_BAD_LIMIT",
    "STATUS_NONFINITE",
    "batch_arrays",
    "metric_arrays",
    "problem_hooks",
    "solve",
    "solve_batch",
    "solve_instance",
    "solve_many",
]

ROW_TOL = 1e-13  # a unit row counts as violated beyond this times max(1, max|b|) (module docstring)
ZERO_ROW = 1e-14  # rows with a smaller normal are constant
_MAX_ITERATIONS = 60
_DEPENDENT = 1e-12  # sin² of the angle below which a row is in the span of the active rows
_REFINE_ABOVE = 1e-13  # relative KKT residual above which the final active set is refined
_CANDIDATE_TOL = 1e-9  # feasibility of a least-violation candidate, relative to max(1, max_j ū_j)
PINV_RCOND = 1e-15  # eigenvalues below this times the largest are dropped (np.linalg.pinv's rcond)
_JACOBI_SWEEPS = 30  # cyclic Jacobi converges quadratically; a dozen sweeps reach rounding
_JACOBI_TOL = 1e-17  # stop when the off-diagonal part is this small relative to the whole

#: Status codes of :func:`solve_instance` beyond feasible/infeasible.
STATUS_NONFINITE = -1
STATUS_BAD_LIMIT = -2

#: Called as ``hook(problem, result)`` after every :func:`solve` (e.g. to record instances).
problem_hooks: list[Callable[[QPProblem, QPResult], None]] = []


# ----------------------------------------------------------------------------- small dense algebra
@jit
def _symmetric_pinv_solve(S, rhs, n, out):
    """Write S⁺ rhs into ``out`` for the symmetric n×n matrix S (overwritten): the minimum-norm
    least-squares solution.  The pseudo-inverse of S = V diag(λ) Vᵀ inverts the eigenvalues with
    |λ| > PINV_RCOND·max|λ| and drops the rest, as ``np.linalg.pinv`` drops singular values.

    The eigenvectors come from the cyclic Jacobi method, accurate to rounding for symmetric
    matrices and cheap at these sizes (n ≤ 2m + k), so the kernels need neither LAPACK (scipy)
    nor numba's linear-algebra code."""
    V = np.zeros((n, n))
    for i in range(n):
        V[i, i] = 1.0
    for _sweep in range(_JACOBI_SWEEPS):
        off = 0.0
        scale = 0.0
        for i in range(n):
            scale += S[i, i] * S[i, i]
            for j in range(i + 1, n):
                off += S[i, j] * S[i, j]
        if off <= _JACOBI_TOL * _JACOBI_TOL * (scale + 2.0 * off):
            break
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = S[p, q]
                if apq == 0.0:
                    continue
                # The rotation that zeroes S[p, q] (Golub & Van Loan, Algorithm 8.4.1).
                tau = (S[q, q] - S[p, p]) / (2.0 * apq)
                t = (1.0 if tau >= 0.0 else -1.0) / (abs(tau) + math.sqrt(1.0 + tau * tau))
                c = 1.0 / math.sqrt(1.0 + t * t)
                s = t * c
                for k in range(n):
                    skp, skq = S[k, p], S[k, q]
                    S[k, p] = c * skp - s * skq
                    S[k, q] = s * skp + c * skq
                for k in range(n):
                    spk, sqk = S[p, k], S[q, k]
                    S[p, k] = c * spk - s * sqk
                    S[q, k] = s * spk + c * sqk
                for k in range(n):
                    vkp, vkq = V[k, p], V[k, q]
                    V[k, p] = c * vkp - s * vkq
                    V[k, q] = s * vkp + c * vkq
    largest = 0.0
    for i in range(n):
        largest = max(largest, abs(S[i, i]))
    for i in range(n):
        out[i] = 0.0
    for e in range(n):
        if abs(S[e, e]) <= PINV_RCOND * largest or largest == 0.0:
            continue
        projection = 0.0
        for i in range(n):
            projection += V[i, e] * rhs[i]
        projection /= S[e, e]
        for i in range(n):
            out[i] += projection * V[i, e]


@jit
def _least_squares_min_norm(A, b, rows, cols, out):
    """Write A⁺ b into ``out`` for the rows × cols matrix A: the lower block of M⁺ [b; 0] with
    the symmetric M = [[0, A], [Aᵀ, 0]], whose pseudo-inverse is [[0, (Aᵀ)⁺], [A⁺, 0]]."""
    size = rows + cols
    M = np.zeros((size, size))
    rhs = np.zeros(size)
    for i in range(rows):
        rhs[i] = b[i]
        for j in range(cols):
            M[i, rows + j] = A[i, j]
            M[rows + j, i] = A[i, j]
    solution = np.empty(size)
    _symmetric_pinv_solve(M, rhs, size, solution)
    for j in range(cols):
        out[j] = solution[rows + j]


@jit
def _solve_small(G, rhs, n, x):
    """x[:n] = G[:n, :n]⁻¹ rhs[:n] by Gaussian elimination with partial pivoting (G is copied)."""
    M = np.empty((n, n + 1))
    for i in range(n):
        for j in range(n):
            M[i, j] = G[i, j]
        M[i, n] = rhs[i]
    for col in range(n):
        pivot = col
        for i in range(col + 1, n):
            if abs(M[i, col]) > abs(M[pivot, col]):
                pivot = i
        if pivot != col:
            for j in range(n + 1):
                M[col, j], M[pivot, j] = M[pivot, j], M[col, j]
        p = M[col, col]
        for i in range(col + 1, n):
            f = M[i, col] / p
            if f != 0.0:
                for j in range(col, n + 1):
                    M[i, j] -= f * M[col, j]
    for i in range(n - 1, -1, -1):
        s = M[i, n]
        for j in range(i + 1, n):
            s -= M[i, j] * x[j]
        x[i] = s / M[i, i]


@jit
def _dot(a, b, n):
    s = 0.0
    for i in range(n):
        s += a[i] * b[i]
    return s


# ----------------------------------------------------------------------------- dual active set
@jit
def _min_norm_point(A, b, R, nz, z, y, in_set, active):
    """Goldfarb–Idnani for min ½|z|² s.t. A[:R] z ≤ b[:R] (unit rows), in place on z, y (the
    multipliers), in_set and active (the active rows in the order they were added).

    Returns ``(n_active, feasible, iterations, max_violation)``: max_i (a_i·z − b_i) at the
    returned point; ``feasible`` is False when a row provably cannot hold, or when the method
    fails to converge in ``_MAX_ITERATIONS`` (then the least-violation rule decides)."""
    largest = 1.0
    for i in range(R):
        largest = max(largest, abs(b[i]))
    tolerance = ROW_TOL * largest
    for i in range(nz):
        z[i] = 0.0
    for i in range(R):
        y[i] = 0.0
        in_set[i] = False
    n_active = 0
    iterations = 0
    violations = np.empty(R)
    for i in range(R):
        violations[i] = -b[i]  # at z = 0
    G = np.empty((nz, nz))
    rhs = np.empty(nz)
    r = np.empty(nz)
    d = np.empty(nz)
    while True:
        p, worst = -1, tolerance
        for i in range(R):
            if violations[i] > worst and not in_set[i]:
                p, worst = i, violations[i]
        if p < 0:
            top = violations[0]
            for i in range(1, R):
                top = max(top, violations[i])
            return n_active, True, iterations, top
        y_p = 0.0
        while True:
            iterations += 1
            if iterations > _MAX_ITERATIONS:  # cycling on a degenerate instance: not certified
                return n_active, False, iterations, worst
            for k in range(nz):
                d[k] = A[p, k]
            if n_active > 0:
                for i in range(n_active):
                    rhs[i] = _dot(A[active[i]], A[p], nz)
                    for j in range(n_active):
                        G[i, j] = _dot(A[active[i]], A[active[j]], nz)
                _solve_small(G, rhs, n_active, r)
                for i in range(n_active):
                    for k in range(nz):
                        d[k] -= r[i] * A[active[i], k]
            # Rows are unit vectors, so dd = sin² of the angle between a_p and the span of the
            # active rows; below _DEPENDENT a_p counts as dependent (with nz active rows it is).
            dd = _dot(d, d, nz)
            independent = dd > _DEPENDENT and n_active < nz
            full = (_dot(A[p], z, nz) - b[p]) / dd if independent else math.inf
            partial, drop = math.inf, -1
            for j in range(n_active):
                if r[j] > 1e-14 and y[active[j]] / r[j] < partial:
                    partial, drop = y[active[j]] / r[j], j
            if full == math.inf and partial == math.inf:
                return n_active, False, iterations, worst  # row p cannot hold with the active rows
            step = min(full, partial)
            for j in range(n_active):
                y[active[j]] -= step * r[j]
            y_p += step
            if independent:
                for k in range(nz):
                    z[k] -= step * d[k]
            if full <= partial:
                active[n_active] = p
                n_active += 1
                in_set[p] = True
                y[p] = y_p
                break
            gone = active[drop]
            y[gone] = 0.0
            in_set[gone] = False
            for j in range(drop, n_active - 1):
                active[j] = active[j + 1]
            n_active -= 1
        for i in range(R):
            violations[i] = _dot(A[i], z, nz) - b[i]


@jit
def _refine(A, b, nz, active, n_active, z, y):
    """Two steps of iterative refinement on the final active set: the active rows hold with
    equality and z stays in their span (z = −Nᵀy); recovers what nearly parallel rows cost the
    normal equations (their condition is cond(N)²)."""
    G = np.empty((n_active, n_active))
    for i in range(n_active):
        for j in range(n_active):
            G[i, j] = _dot(A[active[i]], A[active[j]], nz)
    residual = np.empty(n_active)
    correction = np.empty(n_active)
    for _ in range(2):
        for i in range(n_active):
            residual[i] = b[active[i]] - _dot(A[active[i]], z, nz)
        _solve_small(G, residual, n_active, correction)
        for i in range(n_active):
            for k in range(nz):
                z[k] += correction[i] * A[active[i], k]
            y[active[i]] -= correction[i]


@jit
def _kkt_residual(A, b, R, nz, z, y, active, n_active, max_violation):
    """Max of the KKT violations of min ½|z|² s.t. A z ≤ b, each relative to its own scale:
    primal feasibility (``max_violation``), complementarity (an active row with a positive
    multiplier must hold with equality), the dual sign (y ≥ 0, relative to max(1, max y)) and
    stationarity z + Aᵀy = 0 relative to max(1, |z|, Σ|y|)."""
    z_norm = math.sqrt(_dot(z, z, nz))
    scale = max(1.0, z_norm)
    for i in range(R):
        scale = max(scale, abs(b[i]))
    dual_scale = 1.0
    total_y = 0.0
    for j in range(n_active):
        dual_scale = max(dual_scale, abs(y[active[j]]))
        total_y += abs(y[active[j]])
    worst = max(max_violation, 0.0) / scale
    stationarity = z[:nz].copy()
    for j in range(n_active):
        i = active[j]
        yi = y[i]
        worst = max(worst, -yi / dual_scale)
        if yi > 0.0:
            worst = max(worst, abs(_dot(A[i], z, nz) - b[i]) / scale)
        for k in range(nz):
            stationarity[k] += yi * A[i, k]
    terms = max(1.0, max(z_norm, total_y))
    top = 0.0
    for k in range(nz):
        top = max(top, abs(stationarity[k]))
    return max(worst, top / terms)


# ----------------------------------------------------------------------------- least violation
@jit
def _patterns(m):
    """Every bound pattern of m inputs (−1, +1: input j at its bound; 0: free), as rows (3ᵐ, m),
    in lexicographic order of (−1, 0, +1)."""
    count = 3**m
    out = np.empty((count, m))
    for index in range(count):
        rest = index
        for j in range(m - 1, -1, -1):
            out[index, j] = float(rest % 3) - 1.0
            rest //= 3
    return out


@jit
def _bound_scale(limit, m):
    """max(1, max_j ū_j): the scale the least-violation rule's tolerances are relative to."""
    scale = 1.0
    for j in range(m):
        scale = max(scale, limit[j])
    return scale


@jit
def _least_violation_input(N, c, limit, m):
    """A minimiser u* over the box |u_j| ≤ limit_j of Σ_i max(0, −(N_i·u + c_i))² (step 1 of the
    rule): the best of the (row subset × bound pattern) least-squares candidates, each clipped
    into the box (so each is a feasible point)."""
    L = N.shape[0]
    patterns = _patterns(m)
    best = np.zeros(m)
    best_score = math.inf
    matrix = np.zeros((L, m))
    target = np.zeros(L)
    fit = np.zeros(m)
    u = np.zeros(m)
    for subset in range(2**L):
        for pi in range(patterns.shape[0]):
            for i in range(L):
                on = (subset >> (L - 1 - i)) & 1  # row 0 is the most significant (itertools order)
                t = -c[i]
                for j in range(m):
                    free = patterns[pi, j] == 0.0
                    matrix[i, j] = N[i, j] if (on and free) else 0.0
                    if not free:
                        t -= N[i, j] * patterns[pi, j] * limit[j]
                target[i] = t if on else 0.0
            _least_squares_min_norm(matrix, target, L, m, fit)
            for j in range(m):
                value = patterns[pi, j] * limit[j] if patterns[pi, j] != 0.0 else fit[j]
                u[j] = min(max(value, -limit[j]), limit[j])
            score = 0.0
            for i in range(L):
                v = max(0.0, -(_dot(N[i], u, m) + c[i]))
                score += v * v
            if score < best_score:
                best_score = score
                copy_into(u, best)
    return best


@jit
def _closest_minimiser(u_p, H, use_clf, clf_a, clf_b, slack_weight, limit, N, c, violated, u_star, m, tight):
    """Step 2 of the rule: the minimiser of ½(u − u_p)ᵀH(u − u_p) + ½λδ² over the minimisers of
    step 1 (the box, N_i·u = N_i·u* for the rows violated at u*, N_j·u + c_j ≥ 0 for the others),
    by enumeration of (other rows tight × bound pattern × CLF row on/off) KKT candidates: the
    optimum solves the equality-constrained problem of its active set, so the best feasible
    candidate is the optimum.  Returns ``(u, slack, residual)`` and writes the tight rows (the L
    rows, then the 2m bounds) into ``tight``."""
    L = N.shape[0]
    others = np.empty(L, dtype=np.int64)
    n_others = 0
    for i in range(L):
        if not violated[i]:
            others[n_others] = i
            n_others += 1
    patterns = _patterns(m)
    size = m + L + m
    kkt = np.zeros((size, size))
    rhs = np.zeros(size)
    solution = np.zeros(size)
    on = np.zeros(L, dtype=np.bool_)
    targets = np.empty(L)
    for i in range(L):
        targets[i] = _dot(N[i], u_star, m) if violated[i] else -c[i]
    scale = _bound_scale(limit, m)
    tolerance = _CANDIDATE_TOL * scale
    best_u = np.zeros(m)
    best_on = np.zeros(L, dtype=np.bool_)
    best_objective = math.inf
    best_slack = 0.0
    best_worst = 0.0
    u = np.zeros(m)
    d = np.zeros(m)
    for clf_on in range(2 if use_clf else 1):
        for subset in range(2**n_others):
            for i in range(L):
                on[i] = violated[i]
            for s in range(n_others):
                if (subset >> (n_others - 1 - s)) & 1:
                    on[others[s]] = True
            for pi in range(patterns.shape[0]):
                kkt[:, :] = 0.0
                rhs[:] = 0.0
                for a in range(m):
                    g = 0.0
                    for bb in range(m):
                        kkt[a, bb] = H[a, bb] + (slack_weight * clf_a[a] * clf_a[bb] if clf_on else 0.0)
                        g += H[a, bb] * u_p[bb]
                    rhs[a] = g - (slack_weight * clf_b * clf_a[a] if clf_on else 0.0)
                for i in range(L):
                    row = m + i
                    if on[i]:
                        for j in range(m):
                            kkt[row, j] = N[i, j]
                            kkt[j, row] = N[i, j]
                        rhs[row] = targets[i]
                    else:
                        kkt[row, row] = 1.0  # an unused multiplier comes out 0
                for j in range(m):
                    row = m + L + j
                    if patterns[pi, j] != 0.0:
                        kkt[row, j] = 1.0
                        kkt[j, row] = 1.0
                        rhs[row] = patterns[pi, j] * limit[j]
                    else:
                        kkt[row, row] = 1.0
                _symmetric_pinv_solve(kkt, rhs, size, solution)
                for j in range(m):
                    u[j] = solution[j]
                # Feasibility in the set of step 1, relative to the row and bound scales.
                worst = 0.0
                for i in range(L):
                    if violated[i]:
                        worst = max(worst, abs(_dot(N[i], u, m) - targets[i]))
                    else:
                        worst = max(worst, -(_dot(N[i], u, m) + c[i]))
                for j in range(m):
                    worst = max(worst, abs(u[j]) - limit[j])
                if worst > tolerance:
                    continue
                for j in range(m):
                    d[j] = u[j] - u_p[j]
                objective = 0.0
                for a in range(m):
                    for bb in range(m):
                        objective += 0.5 * d[a] * H[a, bb] * d[bb]
                slack = max(0.0, _dot(u, clf_a, m) + clf_b) if use_clf else 0.0
                objective += 0.5 * slack_weight * slack * slack
                if objective < best_objective:
                    best_objective = objective
                    copy_into(u, best_u)
                    copy_into(on, best_on)
                    best_slack = slack
                    best_worst = worst
    tight[:] = False
    if best_objective == math.inf:  # no candidate certified (not seen in tests): u* minimises step 1
        for j in range(m):
            best_u[j] = min(max(u_star[j], -limit[j]), limit[j])
        for i in range(L):
            tight[i] = violated[i]
        slack = max(0.0, _dot(best_u, clf_a, m) + clf_b) if use_clf else 0.0
        return best_u, slack, math.nan
    for j in range(m):
        best_u[j] = min(max(best_u[j], -limit[j]), limit[j])
    for i in range(L):
        tight[i] = (best_on[i] and abs(_dot(N[i], best_u, m) + c[i]) <= tolerance) or violated[i]
    for j in range(m):
        at_bound = abs(abs(best_u[j]) - limit[j]) <= tolerance
        tight[L + 2 * j] = at_bound and best_u[j] > 0.0
        tight[L + 2 * j + 1] = at_bound and best_u[j] < 0.0
    return best_u, best_slack, max(best_worst, 0.0) / scale


@jit
def _least_violation(u_p, cbf_a, cbf_b, present, limit, use_clf, clf_a, clf_b, H, T, slack_weight, u_out, active):
    """The least-violation rule (module docstring); writes u and the active labels (layout of
    :func:`solve_instance`), returns ``(slack, feasible, residual)``."""
    m = u_p.shape[0]
    k = cbf_b.shape[0]
    offset = 1 if use_clf else 0
    norms = np.zeros(k)
    L = 0
    for i in range(k):
        if present[i]:
            s = 0.0
            for col in range(m):
                w = 0.0
                for j in range(m):
                    w += cbf_a[i, j] * T[j, col]  # (Tᵀa)_col: the row in the H-metric
                s += w * w
            norms[i] = math.sqrt(s)
            if norms[i] >= ZERO_ROW:
                L += 1
    N = np.empty((L, m))
    c = np.empty(L)
    rows = np.empty(L, dtype=np.int64)
    constant_ok = True
    n = 0
    for i in range(k):
        if not present[i]:
            continue
        if norms[i] >= ZERO_ROW:
            for j in range(m):
                N[n, j] = cbf_a[i, j] / norms[i]
            c[n] = cbf_b[i] / norms[i]
            rows[n] = i
            n += 1
        elif cbf_b[i] < -ROW_TOL * max(1.0, abs(cbf_b[i])):
            constant_ok = False  # a zero row's violation max(0, −b_i) does not depend on u
    if L > 0:
        u_star = _least_violation_input(N, c, limit, m)
    else:
        u_star = np.empty(m)
        for j in range(m):
            u_star[j] = min(max(u_p[j], -limit[j]), limit[j])
    violated = np.zeros(L, dtype=np.bool_)
    scale = _bound_scale(limit, m)
    top_sigma = 0.0
    for i in range(L):
        sigma = max(0.0, -(_dot(N[i], u_star, m) + c[i]))
        violated[i] = sigma > 0.0
        top_sigma = max(top_sigma, sigma)
        scale = max(scale, abs(c[i]))
    feasible = constant_ok and top_sigma <= ROW_TOL * scale
    tight = np.zeros(L + 2 * m, dtype=np.bool_)
    u, slack, residual = _closest_minimiser(
        u_p, H, use_clf, clf_a, clf_b, slack_weight, limit, N, c, violated, u_star, m, tight
    )
    copy_into(u, u_out)
    for i in range(L):
        active[offset + rows[i]] = tight[i]
    for j in range(2 * m):
        active[offset + k + j] = tight[L + j]
    return slack, feasible, residual


# ----------------------------------------------------------------------------- one instance
@jit
def solve_instance(
    u_p, cbf_a, cbf_b, present, limit, use_clf, clf_a, clf_b, H, T, identity, slack_weight, u_out, active
):
    """Solve one QP (module docstring) on arrays: u_p (m,), cbf_a (k, m), cbf_b (k,), present (k,)
    bool (the rows the instance has), the bounds ū (m,), the CLF row (``use_clf``; clf_a (m,), clf_b),
    H (m, m) with T = L⁻ᵀ (``identity``: H = T = I), λ.

    Writes the safe input into ``u_out`` (m,) and the active rows into ``active``
    (use_clf + k + 2m: "clf", the CBF rows, then u_max:j, u_min:j per input) and returns
    ``(status, slack, kkt_residual, iterations)``: status 1 feasible, 0 infeasible (the
    least-violation rule answered), ``STATUS_NONFINITE`` or ``STATUS_BAD_LIMIT`` for data with
    no answer."""
    m = u_p.shape[0]
    k = cbf_b.shape[0]
    offset = 1 if use_clf else 0
    active[:] = False
    # One sum finds any NaN or inf in the data.
    total = clf_b + _dot(clf_a, clf_a, m) if use_clf else 0.0
    for j in range(m):
        total += u_p[j] + limit[j]
    for i in range(k):
        if present[i]:
            total += cbf_b[i]
            for j in range(m):
                total += cbf_a[i, j]
    if not math.isfinite(total):
        return STATUS_NONFINITE, 0.0, 0.0, 0
    for j in range(m):
        if not limit[j] > 0.0:
            return STATUS_BAD_LIMIT, 0.0, 0.0, 0
    # The common case of a shield: the proposal satisfies every row, so it is the optimum.
    optimal = True
    for j in range(m):
        if not (-limit[j] <= u_p[j] <= limit[j]):
            optimal = False
    if optimal and use_clf and _dot(clf_a, u_p, m) + clf_b > 0.0:
        optimal = False
    if optimal:
        for i in range(k):
            if present[i] and _dot(cbf_a[i], u_p, m) + cbf_b[i] < 0.0:
                optimal = False
                break
    if optimal:
        copy_into(u_p, u_out)
        return 1, 0.0, 0.0, 0
    # Unit rows in the scaled variables z = (w, δ'): min ½|z|² s.t. A z ≤ b.
    nz = m + offset
    A = np.zeros((offset + k + 2 * m, nz))
    b = np.empty(offset + k + 2 * m)
    label = np.empty(offset + k + 2 * m, dtype=np.int64)
    R = 0
    constant_ok = True
    w = np.empty(nz)
    if use_clf:
        # ψ0·u − δ ≤ −c  →  (Tᵀψ0)·w − δ'/√λ ≤ −c − ψ0·u_p
        for col in range(m):
            w[col] = clf_a[col] if identity else _column_dot(T, clf_a, col, m)
        w[m] = -1.0 / math.sqrt(slack_weight)
        R, constant_ok = _append_unit(A, b, label, R, w, nz, -clf_b - _dot(clf_a, u_p, m), 0, constant_ok)
    for i in range(k):
        if not present[i]:
            continue
        # a·u + b_i ≥ 0  →  −(Tᵀa)·w ≤ b_i + a·u_p
        for col in range(m):
            w[col] = -(cbf_a[i, col] if identity else _column_dot(T, cbf_a[i], col, m))
        if use_clf:
            w[m] = 0.0
        R, constant_ok = _append_unit(A, b, label, R, w, nz, cbf_b[i] + _dot(cbf_a[i], u_p, m), offset + i, constant_ok)
    for j in range(m):
        # u_j = u_p,j + (T w)_j: row j of T, normalised, for u_j ≤ ū_j and −u_j ≤ ū_j.
        norm = 0.0
        for col in range(m):
            norm += T[j, col] * T[j, col]
        norm = math.sqrt(norm)
        for sign in range(2):
            s = 1.0 if sign == 0 else -1.0
            for col in range(m):
                A[R, col] = s * T[j, col] / norm
            b[R] = (limit[j] - s * u_p[j]) / norm
            label[R] = offset + k + 2 * j + sign
            R += 1
    z = np.zeros(nz)
    y = np.zeros(R)
    in_set = np.zeros(R, dtype=np.bool_)
    order = np.zeros(nz, dtype=np.int64)
    n_active, feasible, iterations, max_violation = _min_norm_point(A, b, R, nz, z, y, in_set, order)
    if not (feasible and constant_ok):
        slack, lv_feasible, residual = _least_violation(
            u_p, cbf_a, cbf_b, present, limit, use_clf, clf_a, clf_b, H, T, slack_weight, u_out, active
        )
        return (1 if lv_feasible else 0), slack, residual, 0
    residual = _kkt_residual(A, b, R, nz, z, y, order, n_active, max_violation)
    if residual > _REFINE_ABOVE and n_active > 0:
        _refine(A, b, nz, order, n_active, z, y)
        max_violation = _dot(A[0], z, nz) - b[0]
        for i in range(1, R):
            max_violation = max(max_violation, _dot(A[i], z, nz) - b[i])
        residual = _kkt_residual(A, b, R, nz, z, y, order, n_active, max_violation)
    # Rows hold to ROW_TOL; clipping makes the physical bounds exact at no cost to the rest.
    for j in range(m):
        value = u_p[j] + (z[j] if identity else _dot(T[j], z, m))  # (T w)_j
        u_out[j] = min(max(value, -limit[j]), limit[j])
    for i in range(n_active):
        if y[order[i]] > 0.0:
            active[label[order[i]]] = True
    slack = z[m] / math.sqrt(slack_weight) if use_clf else 0.0
    return 1, slack, residual, iterations


@jit
def _column_dot(T, a, col, m):
    """(Tᵀa)_col."""
    s = 0.0
    for j in range(m):
        s += T[j, col] * a[j]
    return s


@jit
def _append_unit(A, b, label, R, row, nz, rhs, name, constant_ok):
    """Append ``row · z ≤ rhs`` normalised (a constant row is only checked); returns the new row
    count and whether every constant row holds."""
    norm = math.sqrt(_dot(row, row, nz))
    if norm < ZERO_ROW:
        return R, constant_ok and rhs >= -ROW_TOL * max(1.0, abs(rhs))
    for k in range(nz):
        A[R, k] = row[k] / norm
    b[R] = rhs / norm
    label[R] = name
    return R + 1, constant_ok


@jit
def solve_many(u_p, cbf_a, cbf_b, present, limit, use_clf, clf_a, clf_b, H, T, identity, slack_weight, u, active):
    """:func:`solve_instance` for every instance of a batch (leading axis N on every array but H,
    T); returns status, slack, residual and iterations per instance."""
    n = u_p.shape[0]
    status = np.empty(n, dtype=np.int64)
    slack = np.empty(n)
    residual = np.empty(n)
    iterations = np.empty(n, dtype=np.int64)
    for i in range(n):
        status[i], slack[i], residual[i], iterations[i] = solve_instance(
            u_p[i],
            cbf_a[i],
            cbf_b[i],
            present[i],
            limit[i],
            use_clf,
            clf_a[i],
            clf_b[i],
            H,
            T,
            identity,
            slack_weight,
            u[i],
            active[i],
        )
    return status, slack, residual, iterations


# ----------------------------------------------------------------------------- Python entry points
_TRANSFORMS: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}


@functools.lru_cache(maxsize=16)
def _identity(m: int) -> tuple[np.ndarray, np.ndarray, bool]:
    eye = np.eye(m)
    eye.setflags(write=False)
    return eye, eye, True


@functools.lru_cache(maxsize=16)
def _no_clf_row(m: int) -> np.ndarray:
    zeros = np.zeros(m)  # read by the kernel only when use_clf is set
    zeros.setflags(write=False)
    return zeros


@functools.lru_cache(maxsize=64)
def _all_present(k: int) -> np.ndarray:
    present = np.ones(k, dtype=np.bool_)
    present.setflags(write=False)
    return present


@functools.lru_cache(maxsize=256)
def _labels(k: int, m: int, use_clf: bool, cbf_labels: tuple[str, ...] | None) -> tuple[str, ...]:
    cbf = cbf_labels or tuple(f"cbf:{i}" for i in range(k))
    return (("clf",) if use_clf else ()) + tuple(cbf) + box_labels(m)


def metric_arrays(H: np.ndarray | None, m: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """``(H, T, identity)`` for the kernel: T = L⁻ᵀ with H = L Lᵀ (cached per H)."""
    if H is None:
        return _identity(m)
    H = np.ascontiguousarray(H, dtype=float)
    key = H.tobytes()
    pair = _TRANSFORMS.get(key)
    if pair is None:
        T = np.ascontiguousarray(np.linalg.inv(np.linalg.cholesky(H)).T)
        if len(_TRANSFORMS) > 64:
            _TRANSFORMS.clear()
        pair = _TRANSFORMS[key] = (H, T)
    return pair[0], pair[1], False


def _raise_for(status: int, where: str, parts: dict) -> None:
    if status == STATUS_NONFINITE:
        bad = [name for name, value in parts.items() if value is not None and not np.all(np.isfinite(value))]
        raise ValueError(f"QP data must be finite{where}; non-finite entries in {bad} (a lost state has no safe input)")
    raise ValueError(f"the input bound must be positive{where}, got limit={parts['limit']!r}")


def solve(problem: QPProblem) -> QPResult:
    """Exact solution of ``problem`` (module docstring).  Never raises on finite data."""
    u_p = np.ascontiguousarray(problem.u_proposed, dtype=float)
    m = u_p.shape[0]
    cbf_a = np.ascontiguousarray(problem.cbf_a, dtype=float).reshape(-1, m)
    cbf_b = np.ascontiguousarray(problem.cbf_b, dtype=float)
    use_clf = problem.clf_a is not None
    clf_a = np.ascontiguousarray(problem.clf_a, dtype=float) if use_clf else _no_clf_row(m)
    H, T, identity = metric_arrays(problem.H, m)
    u = np.empty(m)
    labels = _labels(len(cbf_b), m, use_clf, problem.cbf_labels)
    active = np.empty(len(labels), dtype=np.bool_)
    status, slack, residual, iterations = solve_instance(
        u_p,
        cbf_a,
        cbf_b,
        _all_present(len(cbf_b)),
        input_bounds(problem.limit, m),
        use_clf,
        clf_a,
        float(problem.clf_b),
        H,
        T,
        identity,
        float(problem.slack_weight),
        u,
        active,
    )
    if status < 0:
        parts = {"u_proposed": u_p, "cbf_a": cbf_a, "cbf_b": cbf_b, "limit": problem.limit}
        _raise_for(status, "", parts | ({"clf_a": clf_a, "clf_b": problem.clf_b} if use_clf else {}))
    result = QPResult(
        u, slack, status == 1, tuple(label for label, on in zip(labels, active) if on), residual, iterations
    )
    for hook in problem_hooks:
        hook(problem, result)
    return result


def batch_arrays(batch: QPBatch) -> tuple:
    """The arguments of :func:`solve_many` for ``batch``, without the output arrays (also what a
    benchmark times the kernel on)."""
    u_p = np.ascontiguousarray(batch.u_proposed, dtype=float)
    n, m = u_p.shape
    cbf_a = np.ascontiguousarray(batch.cbf_a, dtype=float).reshape(n, -1, m)
    k = cbf_a.shape[1]
    cbf_b = np.ascontiguousarray(batch.cbf_b, dtype=float).reshape(n, k)
    mask = batch.cbf_mask
    present = np.ones((n, k), dtype=np.bool_) if mask is None else np.ascontiguousarray(mask, dtype=np.bool_)
    limit = batch_input_bounds(batch.limit, n, m)
    use_clf = batch.clf_a is not None
    clf_a = np.ascontiguousarray(batch.clf_a, dtype=float) if use_clf else np.zeros((n, m))
    clf_b = np.ascontiguousarray(batch.clf_b, dtype=float) if use_clf else np.zeros(n)
    H, T, identity = metric_arrays(batch.H, m)
    return u_p, cbf_a, cbf_b, present, limit, use_clf, clf_a, clf_b, H, T, identity, float(batch.slack_weight)


def solve_batch(batch: QPBatch) -> BatchQPResult:
    """Every instance of ``batch`` by the one exact solver (the answers of :func:`solve`)."""
    arrays = batch_arrays(batch)
    u_p, cbf_a, cbf_b, present, limit, use_clf, clf_a, clf_b = arrays[:8]
    n, m = u_p.shape
    labels = batch.labels
    u = np.empty((n, m))
    active = np.empty((n, len(labels)), dtype=np.bool_)
    status, slack, residual, iterations = solve_many(*arrays, u, active)
    if np.any(status < 0):
        bad = np.flatnonzero(status < 0)
        i = int(bad[0])
        parts = {"u_proposed": u_p[bad], "cbf_a": np.where(present[bad, :, None], cbf_a[bad], 0.0)}
        parts |= {"cbf_b": np.where(present[bad], cbf_b[bad], 0.0), "limit": limit[i]}
        if use_clf:
            parts |= {"clf_a": clf_a[bad], "clf_b": clf_b[bad]}
        _raise_for(int(status[i]), f" (instances {bad.tolist()})", parts)
    return BatchQPResult(u, slack, status == 1, active, labels, residual, iterations)
