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
``ROW_TOL · max(1, max_i |b_i|, |z|)``: rounding in a·z − b grows with the right-hand sides and
with the point, so an absolute tolerance would call large but solvable instances infeasible.

**Infeasible hard rows** (the bounds cannot achieve every CBF condition): the *least-violation
rule* keeps the input bounds hard and measures the violation of CBF row i as
σ_i(u) = max(0, −(a_i·u + b_i)) / |Tᵀa_i|, its distance in the H-metric, and applies it
lexicographically, which keeps it well conditioned at any scale:

1. the least total violation: σ* = σ(u*) for a u* in the box that minimises Σ σ_i(u)² (σ* is
   unique; the minimisers may not be).  With x = u/ū and v ≥ 0 the rows' surplus this is a
   bounded-variable least-squares problem, solved exactly by an active-set method (Stark &
   Parker's BVLS, an extension of Lawson & Hanson's NNLS): :func:`_least_violation`;
2. the closest input among those: the minimisers are the inputs of the box with a_i·u = a_i·u*
   for the rows violated at u* and the other rows satisfied, i.e. the QP's own rows with each
   violated row moved through u* (relaxed by σ_i*).  The closest (with the CLF slack's cost, if
   any) is that QP, solved by the same dual active-set method, with the violated rows and the
   inputs pinned to a bound in every minimiser stated as equalities, because the set is often
   thin (a vertex of the box).  Only the bounded numbers a_i·(u_p − u*) enter the moved rows,
   never b_i, so offsets of 1e12 cost no accuracy.

Both stages are active-set methods of a few iterations each (at most 3(m + L) + 10 for stage 1,
``_MAX_ITERATIONS`` for stage 2); an infeasible QP costs a few microseconds
(``results/benchmarks.md``), where the enumeration over (row subset × bound pattern) that the
tests keep as an oracle (``tests/oracles.py``) costs milliseconds at 3 inputs and a second at 6.

The result is flagged ``feasible=False`` (True only if step 1 finds σ* = 0 within the
tolerance); the proposed action is never passed through silently, and :func:`solve` never
raises on finite data.  Non-finite data raise ValueError: they come from a lost state and have
no meaningful answer.

**The CLF row's multiplier cap** ρ (``clf_multiplier_limit``): the slack's cost is Huber's,
½λδ² up to δ = ρ/λ and linear (ρδ) beyond.  Its optimum is found with two solves of the QP
above: the soft QP first; where its CLF multiplier λδ is at most ρ it is also the capped
problem's optimum (the two costs agree there, and both problems are convex).  Otherwise the
capped optimum's multiplier is ρ, so the row enters the cost as the constant force ρψ0·u:
completing the square, it is the QP without the CLF row for the proposal u_p − ρH⁻¹ψ0.  The
second solve is an answer of this same solver (with its own certificate and, for infeasible
hard rows, its own least-violation rule), so the cap costs one more solve only where it binds.

**One kernel.**  :func:`solve_instance` is the whole solver for one instance, on arrays; the
batch kernel :func:`solve_many` calls it for every instance, and :func:`solve` calls it through
:func:`solve_alone`, so :func:`solve` and :func:`solve_batch` give the same bits.  Nothing in it assumes three
inputs.  It is a screen inlined into its callers (the data finite, the bounds positive, and
whether the proposal satisfies every row, so that it is the answer: most of a shield's QPs),
then a call of the solver proper for the rest.  Measured on 20,480 QPs of shielded random
vector-env steps per system, batched: 0.02–0.04 µs for a screened QP against 0.55–0.84 µs for
one that is solved.  ``solve`` also reports each problem to the hooks in :data:`problem_hooks` (the
benchmark records the shield's instances that way).

**No allocation.**  Every array the solver works on is in a :class:`QPWork` that its caller
makes once (:func:`workspace`; one per batch, one per shield), so the solver allocates nothing
and its kernels borrow their arrays (``compilation.jit``).  Only :func:`solve_instance` and
stage 1 take the workspace whole; the helpers take the arrays they use, because numba passes
a tuple of arrays as all of their fields, and a workspace of 31 arrays passed down every call
cost 15 s more to compile cold (the 17 arrays now cost none measurable).  Measured with the
code before, interleaved: a vector shielded sub-env step lower on all eight env × scenario
pairs of ``geocbf benchmark`` (2.0–6.3 → 1.9–5.6 µs); one QP's own time moved less than this
machine's noise.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from geocbf_gym.control.qp.problem import (
    BatchQPResult,
    QPBatch,
    QPProblem,
    QPResult,
    active_names,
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
    "STATUS_SMALL_WORKSPACE",
    "QPWork",
    "batch_arrays",
    "metric_arrays",
    "problem_hooks",
    "solve",
    "solve_alone",
    "solve_batch",
    "solve_instance",
    "solve_many",
    "workspace",
]

ROW_TOL = 1e-13  # a unit row counts as violated beyond this times max(1, max|b|, |z|) (module docstring)
ZERO_ROW = 1e-14  # rows with a smaller normal are constant
_MAX_ITERATIONS = 60
_DEPENDENT = 1e-12  # sin² of the angle below which a row is in the span of the active rows
_REFINE_ABOVE = 1e-13  # relative KKT residual above which the final active set is refined
_LV_GRADIENT_TOL = 1e-12  # stage 1 frees a variable whose gradient exceeds this, relative to its terms

#: Status codes of :func:`solve_instance` beyond feasible/infeasible.
STATUS_NONFINITE = -1
STATUS_BAD_LIMIT = -2
STATUS_SMALL_WORKSPACE = -3

#: Called as ``hook(problem, result)`` after every :func:`solve` (e.g. to record instances).
problem_hooks: list[Callable[[QPProblem, QPResult], None]] = []


# ----------------------------------------------------------------------------- work arrays
class QPWork(NamedTuple):
    """The work arrays of :func:`solve_instance` for instances of up to k CBF rows and m inputs
    (:func:`workspace`): made once by the caller, so that the solver allocates nothing and
    compiles without reference counting (``compilation.jit``'s ``borrows``).  Sizes: R = 1 + k + 2m
    unit rows of nz = m + 1 variables (w and the CLF slack); the least-violation rule's
    n = m + k variables (x = u/ū and the rows' surplus v) and up to k rows.  Vectors of one
    length share an array, one per row (fewer arrays: each costs compile time where the
    workspace is passed and packed)."""

    A: np.ndarray  #: (R, nz) the unit rows
    row_values: np.ndarray  #: (3, R) their right-hand sides b, the multipliers y, and a·z − b
    label: np.ndarray  #: (R,) int: each row's index in the answer's ``active``
    in_set: np.ndarray  #: (R,) bool: the row is active
    point: np.ndarray  #: (6, nz) the point z, a row being built, _direction's rhs, r and d, and the proposal
    order: np.ndarray  #: (nz,) int: the active rows in the order they were added
    gram: np.ndarray  #: (nz, nz) the active rows' Gram matrix
    elimination: np.ndarray  #: (nz, nz + 1) Gaussian elimination's augmented matrix
    row_data: np.ndarray  #: (6, k) σ*, the rows moved through u*, |Tᵀa_i|, f, f − E x, a right-hand side
    row_index: np.ndarray  #: (k,) int: the CBF row of each of stage 1's rows
    pinned: np.ndarray  #: (m,) int: +1/−1 for an input at its upper/lower bound in every minimiser
    variables: np.ndarray  #: (3, n) stage 1's column norms, its point x and a least-squares solution
    variable_state: np.ndarray  #: (2, n) int: −1 at the lower bound, +1 at the upper, 0 free; the free ones
    skipped: np.ndarray  #: (n,) bool: not freed until the point moves
    E: np.ndarray  #: (k, n) stage 1's least-squares matrix [N diag(ū), −I]
    Q: np.ndarray  #: (k, n) the free columns' QR factorisation
    R: np.ndarray  #: (n, n)


@jit
def workspace(k, m):
    """A :class:`QPWork` for instances of up to k CBF rows and m inputs (from Python or a kernel)."""
    rows, nz, n = 1 + k + 2 * m, m + 1, m + k
    return QPWork(
        np.zeros((rows, nz)),
        np.zeros((3, rows)),
        np.zeros(rows, dtype=np.int64),
        np.zeros(rows, dtype=np.bool_),
        np.zeros((6, nz)),
        np.zeros(nz, dtype=np.int64),
        np.zeros((nz, nz)),
        np.zeros((nz, nz + 1)),
        np.zeros((6, k)),
        np.zeros(k, dtype=np.int64),
        np.zeros(m, dtype=np.int64),
        np.zeros((3, n)),
        np.zeros((2, n), dtype=np.int64),
        np.zeros(n, dtype=np.bool_),
        np.zeros((k, n)),
        np.zeros((k, n)),
        np.zeros((n, n)),
    )


# ----------------------------------------------------------------------------- small dense algebra
@jit(borrows=True)
def _solve_small(G, rhs, n, x, M):
    """x[:n] = G[:n, :n]⁻¹ rhs[:n] by Gaussian elimination with partial pivoting, on M (at least
    n × (n + 1)) so that G and rhs are kept."""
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


@jit(borrows=True)
def _dot(a, b, n):
    s = 0.0
    for i in range(n):
        s += a[i] * b[i]
    return s


# ----------------------------------------------------------------------------- dual active set
@jit(borrows=True)
def _direction(A, p, active, n_active, nz, G, rhs, r, d, M):
    """Write into d the part of row a_p orthogonal to the active rows, into r their coefficients
    (a_p = d + Σ_j r_j a_active[j]); returns |d|², which for unit rows is sin² of the angle
    between a_p and the active rows' span.  G, rhs and M are work arrays (:class:`QPWork`)."""
    for k in range(nz):
        d[k] = A[p, k]
    if n_active > 0:
        for i in range(n_active):
            rhs[i] = _dot(A[active[i]], A[p], nz)
            for j in range(n_active):
                G[i, j] = _dot(A[active[i]], A[active[j]], nz)
        _solve_small(G, rhs, n_active, r, M)
        for i in range(n_active):
            for k in range(nz):
                d[k] -= r[i] * A[active[i], k]
    return _dot(d, d, nz)


@jit(borrows=True, separate=True)
def _min_norm_point(A, b, R, n_equal, nz, z, y, in_set, active, G, rhs, r, d, violations, M):
    """Goldfarb–Idnani for min ½|z|² s.t. A[:n_equal] z = b[:n_equal] and A[n_equal:R] z ≤
    b[n_equal:R] (unit rows), in place on z, y (the multipliers), in_set and active (the active
    rows in the order they were added), with the work arrays G, rhs, r, d, violations and M
    (:class:`QPWork`).  The equalities are added first and never dropped; one in the span of
    those before it is skipped (the caller's equalities are consistent).

    Returns ``(n_active, feasible, iterations, max_violation)``: max_i (a_i·z − b_i) at the
    returned point; ``feasible`` is False when a row provably cannot hold, or when the method
    fails to converge in ``_MAX_ITERATIONS`` (then the least-violation rule decides)."""
    largest = 1.0
    for i in range(R):
        largest = max(largest, abs(b[i]))
    for i in range(nz):
        z[i] = 0.0
    for i in range(R):
        y[i] = 0.0
        in_set[i] = False
    n_active = 0
    iterations = 0
    for p in range(n_equal):
        iterations += 1
        dd = _direction(A, p, active, n_active, nz, G, rhs, r, d, M)
        if not (dd > _DEPENDENT and n_active < nz):
            continue
        step = (_dot(A[p], z, nz) - b[p]) / dd  # either sign: an equality's multiplier is free
        for j in range(n_active):
            y[active[j]] -= step * r[j]
        for k in range(nz):
            z[k] -= step * d[k]
        y[p] = step
        active[n_active] = p
        n_active += 1
        in_set[p] = True
    for i in range(R):
        violations[i] = _dot(A[i], z, nz) - b[i]
    while True:
        # Rounding in a·z − b grows with |b| and with |z| (the steps that reached z).
        p, worst = -1, ROW_TOL * max(largest, math.sqrt(_dot(z, z, nz)))
        for i in range(n_equal, R):
            if violations[i] > worst and not in_set[i]:
                p, worst = i, violations[i]
        if p < 0:
            top = violations[0] if R > 0 else 0.0
            for i in range(1, R):
                top = max(top, abs(violations[i]) if i < n_equal else violations[i])
            return n_active, True, iterations, top
        y_p = 0.0
        while True:
            iterations += 1
            if iterations > _MAX_ITERATIONS:  # cycling on a degenerate instance: not certified
                return n_active, False, iterations, worst
            dd = _direction(A, p, active, n_active, nz, G, rhs, r, d, M)
            # Below _DEPENDENT a_p counts as dependent on the active rows (with nz active, it is).
            independent = dd > _DEPENDENT and n_active < nz
            full = (_dot(A[p], z, nz) - b[p]) / dd if independent else math.inf
            partial, drop = math.inf, -1
            for j in range(n_active):
                if active[j] >= n_equal and r[j] > 1e-14 and y[active[j]] / r[j] < partial:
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


@jit(borrows=True)
def _refine(A, b, nz, active, n_active, z, y, G, residual, correction, M):
    """Two steps of iterative refinement on the final active set: the active rows hold with
    equality and z stays in their span (z = −Nᵀy); recovers what nearly parallel rows cost the
    normal equations (their condition is cond(N)²).  G, residual, correction and M are work
    arrays (:class:`QPWork`)."""
    for i in range(n_active):
        for j in range(n_active):
            G[i, j] = _dot(A[active[i]], A[active[j]], nz)
    for _ in range(2):
        for i in range(n_active):
            residual[i] = b[active[i]] - _dot(A[active[i]], z, nz)
        _solve_small(G, residual, n_active, correction, M)
        for i in range(n_active):
            for k in range(nz):
                z[k] += correction[i] * A[active[i], k]
            y[active[i]] -= correction[i]


@jit(borrows=True)
def _kkt_residual(A, b, R, n_equal, nz, z, y, active, n_active, max_violation, stationarity):
    """Max of the KKT violations of :func:`_min_norm_point`'s problem, each relative to its own
    scale: primal feasibility (``max_violation``), complementarity (an equality, or an active
    row with a positive multiplier, must hold with equality), the dual sign of the inequalities
    (y ≥ 0, relative to max(1, max y)) and stationarity z + Aᵀy = 0 relative to
    max(1, |z|, Σ|y|); ``stationarity`` (nz,) is a work array."""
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
    for k in range(nz):
        stationarity[k] = z[k]
    for j in range(n_active):
        i = active[j]
        yi = y[i]
        if i >= n_equal:
            worst = max(worst, -yi / dual_scale)
        if yi > 0.0 or i < n_equal:
            worst = max(worst, abs(_dot(A[i], z, nz) - b[i]) / scale)
        for k in range(nz):
            stationarity[k] += yi * A[i, k]
    terms = max(1.0, max(z_norm, total_y))
    top = 0.0
    for k in range(nz):
        top = max(top, abs(stationarity[k]))
    return max(worst, top / terms)


# ----------------------------------------------------------------------------- least violation
@jit(borrows=True)
def _bound_scale(limit, m):
    """max(1, max_j ū_j): the scale the least-violation rule's tolerances are relative to."""
    scale = 1.0
    for j in range(m):
        scale = max(scale, limit[j])
    return scale


@jit(borrows=True)
def _free_least_squares(E, rhs, free, n_free, rows, Q, R, z):
    """z[:n_free] = argmin |E[:, free[:n_free]] z − rhs[:rows]| by a QR factorisation (modified
    Gram–Schmidt, each column orthogonalised twice), so the columns' condition is not squared.
    Returns False, leaving z unset, when a column is in the span of the ones before it (its
    sin² against them ≤ ``_DEPENDENT``)."""
    for j in range(n_free):
        column = free[j]
        original = 0.0
        for i in range(rows):
            Q[i, j] = E[i, column]
            original += Q[i, j] * Q[i, j]
        for p in range(n_free):
            R[p, j] = 0.0
        for _pass in range(2):
            for p in range(j):
                s = 0.0
                for i in range(rows):
                    s += Q[i, p] * Q[i, j]
                R[p, j] += s
                for i in range(rows):
                    Q[i, j] -= s * Q[i, p]
        remaining = 0.0
        for i in range(rows):
            remaining += Q[i, j] * Q[i, j]
        if not remaining > _DEPENDENT * original:
            return False
        R[j, j] = math.sqrt(remaining)
        for i in range(rows):
            Q[i, j] /= R[j, j]
    for j in range(n_free - 1, -1, -1):
        s = 0.0
        for i in range(rows):
            s += Q[i, j] * rhs[i]
        for p in range(j + 1, n_free):
            s -= R[j, p] * z[p]
        z[j] = s / R[j, j]
    return True


@jit(borrows=True, separate=True)
def _least_violation(u_p, cbf_a, cbf_b, present, limit, T, identity, work, u_star):
    """Stage 1 of the least-violation rule (module docstring): writes σ* into ``work.row_data[0]`` (k,;
    0 for absent and constant rows, and for violations within ``ROW_TOL`` of the scale
    max(1, max_j ū_j, max_i |c_i|)), and for each violated row N_i·(u_p − u*) into
    ``work.row_data[1]`` (k,: the row through u* in the QP's variables, from bounded numbers only,
    never c_i), a minimiser into ``u_star`` (m,) and into ``work.pinned`` (m,) +1 or −1 for an
    input that sits at its upper or lower bound in every minimiser, else 0; returns
    ``(iterations, converged)``.

    As bounded-variable least squares (the active-set method of Stark & Parker, 1995, which
    extends Lawson & Hanson's NNLS): with N_i = a_i/|Tᵀa_i|, c_i = b_i/|Tᵀa_i| for the L rows
    that depend on u, x = u/ū ∈ [−1, 1]ᵐ and v ∈ [0, ∞)ᴸ the rows' surplus,
    Σ_i σ_i(u)² = min_v |N diag(ū) x − v + c|², so stage 1 is min |E x − f|² over the bounds with
    E = [N diag(ū), −I] and f = −c.  Every variable starts at a bound; each iteration frees the
    bound variable whose gradient points inward the most, solves the least-squares problem of
    the free variables exactly (QR), and steps back to the first bound crossed on the way,
    fixing that variable there, until the free solution lies inside its bounds.

    Exact arithmetic gives what the iteration count rests on: a freed column is independent of
    the free ones (its gradient is nonzero while the residual is orthogonal to their span), so
    every least-squares problem has one solution; each iteration lowers Σσ², so no free set
    recurs; and at the end every bound variable's gradient points outward, the KKT conditions of
    stage 1.  In floating point a variable whose freeing does not lower Σσ² (rounding) is
    skipped until the point moves.  The loop stops after ``3(m + L) + 10`` iterations (not
    reached in the tests, where the most is reported by ``iterations``); ``converged`` says
    whether it stopped at the KKT point.  Either way ``u_star`` is in the box and σ = σ(u_star)
    holds exactly, so stage 2's relaxed rows always admit ``u_star``.

    Pinned inputs: Σσ² is differentiable with the gradient −Σ_i σ_i N_i, the same at every
    minimiser (σ is), and it is orthogonal to the segment between two minimisers; so an input
    at a bound with a gradient strictly outward there is at that bound in every minimiser."""
    m = limit.shape[0]
    k = cbf_b.shape[0]
    data, variables, variable_state = work.row_data, work.variables, work.variable_state
    sigma, level, norms, f, residual, rhs = data[0], data[1], data[2], data[3], data[4], data[5]
    column_norm, x, z = variables[0], variables[1], variables[2]
    state, free = variable_state[0], variable_state[1]
    E, Q, R, rows, pinned, skipped = work.E, work.Q, work.R, work.row_index, work.pinned, work.skipped
    L = 0
    for i in range(k):
        sigma[i] = 0.0
        level[i] = 0.0
        if present[i]:
            s = 0.0
            for col in range(m):
                w = cbf_a[i, col] if identity else _column_dot(T, cbf_a[i], col, m)
                s += w * w  # (Tᵀa)_col: the row in the H-metric
            norms[i] = math.sqrt(s)
            if norms[i] >= ZERO_ROW:
                L += 1
    n = m + L
    for r in range(L):
        for j in range(n):
            E[r, j] = 0.0
    r = 0
    for i in range(k):
        if present[i] and norms[i] >= ZERO_ROW:
            for j in range(m):
                E[r, j] = cbf_a[i, j] / norms[i] * limit[j]
            E[r, m + r] = -1.0
            f[r] = -cbf_b[i] / norms[i]
            rows[r] = i
            r += 1
    # Gradient tolerance: rounding in a residual grows with the terms it sums.
    residual_scale = 1.0
    for r in range(L):
        terms = abs(f[r])
        for j in range(m):
            terms += abs(E[r, j])
        residual_scale = max(residual_scale, terms)
    for j in range(n):
        s = 0.0
        for r in range(L):
            s += E[r, j] * E[r, j]
        column_norm[j] = math.sqrt(s)
    # state: −1 at the lower bound, +1 at the upper (u only; v has none), 0 free.
    for j in range(n):
        x[j] = 0.0
        skipped[j] = False
    for j in range(m):  # each input starts at the bound its gradient at u = 0 points to
        g = 0.0
        for r in range(L):
            g += E[r, j] * f[r]
        state[j] = 1 if g > 0.0 else -1
        x[j] = float(state[j])
    for j in range(m, n):
        state[j] = -1
    n_free = 0
    iterations = 0
    converged = False
    limit_iterations = 3 * n + 10
    while iterations < limit_iterations:
        iterations += 1
        for r in range(L):
            residual[r] = f[r] - _dot(E[r], x, n)
        entering, best = -1, 0.0
        for j in range(n):
            if state[j] == 0 or skipped[j] or column_norm[j] == 0.0:
                continue
            w = 0.0  # the negative gradient −∂/∂x_j ½|E x − f|²
            for r in range(L):
                w += E[r, j] * residual[r]
            inward = (w if state[j] < 0 else -w) / column_norm[j]
            if inward > _LV_GRADIENT_TOL * residual_scale and inward > best:
                entering, best = j, inward
        if entering < 0:
            converged = True
            break
        from_state = state[entering]
        state[entering] = 0
        free[n_free] = entering
        n_free += 1
        first = True
        while True:
            for r in range(L):
                rhs[r] = f[r]
                for j in range(n):
                    if state[j] != 0:
                        rhs[r] -= E[r, j] * x[j]
            solved = _free_least_squares(E, rhs, free, n_free, L, Q, R, z)
            if first and (not solved or (z[n_free - 1] - x[entering]) * from_state >= 0.0):
                # Rounding: freeing it does not move it inward.  Back to its bound, skipped.
                n_free -= 1
                state[entering] = from_state
                skipped[entering] = True
                break
            first = False
            step, leaving = 1.0, -1
            for p in range(n_free):
                j = free[p]
                lower = -1.0 if j < m else 0.0
                if z[p] <= lower:
                    bound = lower
                elif j < m and z[p] >= 1.0:
                    bound = 1.0
                else:
                    continue
                t = (bound - x[j]) / (z[p] - x[j])
                if t < step:
                    step, leaving = t, p
            for j in range(n):
                skipped[j] = False
            if leaving < 0:
                for p in range(n_free):
                    x[free[p]] = z[p]
                break
            for p in range(n_free):
                j = free[p]
                x[j] += step * (z[p] - x[j])
            # Fix the variable that reached its bound (and any other there), keep the rest free.
            kept = 0
            for p in range(n_free):
                j = free[p]
                if j < m and (p == leaving or abs(x[j]) >= 1.0):
                    x[j] = 1.0 if x[j] > 0.0 else -1.0
                    state[j] = 1 if x[j] > 0.0 else -1
                elif j >= m and (p == leaving or x[j] <= 0.0):
                    x[j] = 0.0
                    state[j] = -1
                else:
                    free[kept] = j
                    kept += 1
            n_free = kept
    for r in range(L):
        residual[r] = f[r] - _dot(E[r], x, n)
    for j in range(m):
        u_star[j] = x[j] * limit[j]
        pinned[j] = 0
        if state[j] != 0 and column_norm[j] > 0.0:
            w = 0.0
            for r in range(L):
                w += E[r, j] * residual[r]
            if -state[j] * w / column_norm[j] < -_LV_GRADIENT_TOL * residual_scale:
                pinned[j] = state[j]
    # A violation at rounding level counts as none, as a row within ROW_TOL holds in the QP.
    scale = _bound_scale(limit, m)
    for r in range(L):
        scale = max(scale, abs(f[r]))
    for r in range(L):
        violation = f[r]
        shift = 0.0
        for j in range(m):
            violation -= E[r, j] * x[j]  # −(N_i·u* + c_i)
            shift += E[r, j] * (u_p[j] / limit[j] - x[j])
        sigma[rows[r]] = violation if violation > ROW_TOL * scale else 0.0
        level[rows[r]] = shift
    return iterations, converged


# ----------------------------------------------------------------------------- one instance
# What :func:`_screen` finds beside the status codes: the proposal breaks a row, so the QP is solved.
_TO_SOLVE = 0


@jit(always_inline=True, borrows=True)
def _screen(u_p, cbf_a, cbf_b, present, limit, use_clf, clf_a, clf_b):
    """What the data of one QP need before any solve: ``STATUS_NONFINITE`` (a NaN or inf in them),
    ``STATUS_BAD_LIMIT`` (a bound not positive), 1 where the proposal satisfies every row and
    bound, so it is the optimum (the shield's common case), else ``_TO_SOLVE``."""
    m = u_p.shape[0]
    k = cbf_b.shape[0]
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
        return STATUS_NONFINITE
    for j in range(m):
        if not limit[j] > 0.0:
            return STATUS_BAD_LIMIT
    for j in range(m):
        if not (-limit[j] <= u_p[j] <= limit[j]):
            return _TO_SOLVE
    if use_clf and _dot(clf_a, u_p, m) + clf_b > 0.0:
        return _TO_SOLVE
    for i in range(k):
        if present[i] and _dot(cbf_a[i], u_p, m) + cbf_b[i] < 0.0:
            return _TO_SOLVE
    return 1


@jit(always_inline=True, borrows=True, reads=(0, 1, 2, 3, 4, 6, 8))
def solve_instance(
    u_p, cbf_a, cbf_b, present, limit, use_clf, clf_a, clf_b, T, identity, slack_weight, clf_limit, u_out, active, work
):
    """Solve one QP (module docstring) on arrays: u_p (m,), cbf_a (k, m), cbf_b (k,), present (k,)
    bool (the rows the instance has), the bounds ū (m,), the CLF row (``use_clf``; clf_a (m,), clf_b),
    T = L⁻ᵀ (m, m) for the cost H = L Lᵀ (``identity``: H = T = I), λ, the CLF row's multiplier
    cap ρ (``clf_limit``, inf for none), and a :class:`QPWork` for at least k rows and m inputs
    (:func:`workspace`).

    Writes the safe input into ``u_out`` (m,) and the active rows into ``active``
    (use_clf + k + 2m: "clf", the CBF rows, then u_max:j, u_min:j per input) and returns
    ``(status, slack, kkt_residual, iterations)``: status 1 feasible, 0 infeasible (the
    least-violation rule answered), ``STATUS_NONFINITE`` or ``STATUS_BAD_LIMIT`` for data with
    no answer, ``STATUS_SMALL_WORKSPACE`` for a workspace made for fewer rows or inputs.

    With a cap (module docstring, "The CLF row's multiplier cap"): where the answer's CLF
    multiplier λδ exceeds ρ, the answer is that of the QP without the CLF row for the proposal
    u_p − ρH⁻¹ψ0, and the slack is the CLF row's violation there; "clf" is then not active (the
    row pushes with the constant force ρ, and no longer constrains)."""
    if work.E.shape[0] < cbf_b.shape[0] or work.pinned.shape[0] < u_p.shape[0]:  # numba does not check indices
        return STATUS_SMALL_WORKSPACE, 0.0, 0.0, 0
    # The screen, inlined into every caller (the shield's loop over states, the batch's over
    # instances): most of a shield's QPs end here, without the call of the solver, whose
    # arguments (a workspace of 17 arrays among them) cost more than the check.
    status = _screen(u_p, cbf_a, cbf_b, present, limit, use_clf, clf_a, clf_b)
    if status != _TO_SOLVE:
        for i in range(active.shape[0]):
            active[i] = False
        if status == 1:
            copy_into(u_p, u_out)
        return status, 0.0, 0.0, 0
    return _solve_instance(
        u_p,
        cbf_a,
        cbf_b,
        present,
        limit,
        use_clf,
        clf_a,
        clf_b,
        T,
        identity,
        slack_weight,
        clf_limit,
        u_out,
        active,
        work,
    )


@jit(borrows=True, separate=True, reads=(0, 1, 2, 3, 4, 6, 8))
def _solve_instance(
    u_p, cbf_a, cbf_b, present, limit, use_clf, clf_a, clf_b, T, identity, slack_weight, clf_limit, u_out, active, work
):
    """:func:`solve_instance` for data that passed the screen with a proposal that breaks a row."""
    m = u_p.shape[0]
    # Both solves read the proposal from the workspace: one argument type, so the body compiles once.
    proposal = work.point[5, :m]
    copy_into(u_p, proposal)
    offset = 1 if use_clf else 0
    status, slack, residual, iterations = _solve_rows(
        proposal,
        cbf_a,
        cbf_b,
        present,
        limit,
        use_clf,
        offset,
        clf_a,
        clf_b,
        T,
        identity,
        slack_weight,
        u_out,
        active,
        work,
    )
    if use_clf and status >= 0 and slack_weight * slack > clf_limit:
        # The CLF row at its cap adds ρ ψ0·u to the cost: completing the square moves the
        # proposal by −ρH⁻¹ψ0 = −ρ T Tᵀψ0 (H⁻¹ = T Tᵀ), and the row leaves the QP.
        w = work.point[4]
        for col in range(m):
            w[col] = clf_a[col] if identity else _column_dot(T, clf_a, col, m)
        for j in range(m):
            proposal[j] = u_p[j] - clf_limit * (w[j] if identity else _dot(T[j], w, m))
        status, _, residual, more = _solve_rows(
            proposal,
            cbf_a,
            cbf_b,
            present,
            limit,
            False,
            1,
            clf_a,
            clf_b,
            T,
            identity,
            slack_weight,
            u_out,
            active,
            work,
        )
        iterations += more
        slack = max(0.0, _dot(clf_a, u_out, m) + clf_b)
    return status, slack, residual, iterations


# Separate: solve_instance calls it twice, and LLVM inlined it at both calls (a fresh process's
# QP compile 12.0 s against 10.4 s separate, for about 0.04 µs more per QP).
@jit(borrows=True, separate=True, reads=(0, 1, 2, 3, 4, 7, 9))
def _solve_rows(
    u_p, cbf_a, cbf_b, present, limit, use_clf, offset, clf_a, clf_b, T, identity, slack_weight, u_out, active, work
):
    """:func:`solve_instance`'s QP with the soft CLF row (``use_clf``) or without it, its rows'
    names in ``active`` from ``offset`` on (1 where the instance has a CLF row, in or out of
    this QP); returns ``(status, slack, kkt_residual, iterations)``."""
    m = u_p.shape[0]
    k = cbf_b.shape[0]
    for i in range(active.shape[0]):
        active[i] = False
    # The second solve of a capped CLF row comes here with a moved proposal, which may hold.
    status = _screen(u_p, cbf_a, cbf_b, present, limit, use_clf, clf_a, clf_b)
    if status != _TO_SOLVE:
        if status == 1:
            copy_into(u_p, u_out)
        return status, 0.0, 0.0, 0
    # Unit rows in the scaled variables z = (w, δ'): min ½|z|² s.t. A z ≤ b.
    nz = m + 1 if use_clf else m
    # The work arrays (QPWork): the unit rows, the point and multipliers, and the method's own.
    A, label, in_set, order, G, M = work.A, work.label, work.in_set, work.order, work.gram, work.elimination
    b, y, violations = work.row_values[0], work.row_values[1], work.row_values[2]
    z, w, rhs, r, d = work.point[0], work.point[1], work.point[2], work.point[3], work.point[4]
    R = 0
    constant_ok = True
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
            if use_clf:
                A[R, m] = 0.0  # the slack is unbounded
            b[R] = (limit[j] - s * u_p[j]) / norm
            label[R] = offset + k + 2 * j + sign
            R += 1
    n_active, feasible, iterations, max_violation = _min_norm_point(
        A, b, R, 0, nz, z, y, in_set, order, G, rhs, r, d, violations, M
    )
    status = 1
    n_equal = 0
    least_violation = not (feasible and constant_ok)
    if least_violation:
        # The least-violation rule: stage 1 gives σ*; stage 2 is this QP with each violated row
        # relaxed by its σ* (moved through u*), whose feasible set is exactly stage 1's minimisers (a point of the
        # relaxed set violates no row by more than σ*, so by exactly σ*).  That set is often
        # thin (a vertex of the box, say), so what holds with equality on all of it is stated
        # as equalities: the violated rows and the pinned inputs' bounds.
        sigma, level, pinned = work.row_data[0], work.row_data[1], work.pinned
        stage_one, converged = _least_violation(u_p, cbf_a, cbf_b, present, limit, T, identity, work, u_out)
        status = 1 if constant_ok else 0
        for i in range(k):
            if sigma[i] > 0.0:
                status = 0
        for i in range(R):
            row = label[i] - offset
            if 0 <= row < k:
                equal = sigma[row] > 0.0
                if equal:
                    b[i] = level[row]  # = b_i + σ_i: unit rows in the H-metric move by σ
            else:
                bound = label[i] - offset - k  # 2j (u_j ≤ ū_j) or 2j + 1 (−u_j ≤ ū_j)
                equal = bound >= 0 and pinned[bound // 2] == (1 if bound % 2 == 0 else -1)
            if equal:
                _swap_rows(A, b, label, i, n_equal, nz)
                n_equal += 1
        n_active, solved, stage_two, max_violation = _min_norm_point(
            A, b, R, n_equal, nz, z, y, in_set, order, G, rhs, r, d, violations, M
        )
        iterations += stage_one + stage_two
        if not (solved and converged):  # not seen in the tests: stage 1's point, uncertified
            for i in range(k):
                active[offset + i] = sigma[i] > 0.0
            slack = max(0.0, _dot(u_out, clf_a, m) + clf_b) if use_clf else 0.0
            return status, slack, math.nan, iterations
    residual = _kkt_residual(A, b, R, n_equal, nz, z, y, order, n_active, max_violation, d)
    if residual > _REFINE_ABOVE and n_active > 0:
        _refine(A, b, nz, order, n_active, z, y, G, rhs, r, M)  # G, rhs, r are free once the method ended
        max_violation = 0.0
        for i in range(R):
            violation = _dot(A[i], z, nz) - b[i]
            max_violation = max(max_violation, abs(violation) if i < n_equal else violation)
        residual = _kkt_residual(A, b, R, n_equal, nz, z, y, order, n_active, max_violation, d)
    # Rows hold to ROW_TOL; clipping makes the physical bounds exact at no cost to the rest.
    for j in range(m):
        value = u_p[j] + (z[j] if identity else _dot(T[j], z, m))  # (T w)_j
        u_out[j] = min(max(value, -limit[j]), limit[j])
    if least_violation:  # the rows that hold with equality: the violated ones, relaxed, do
        largest = 1.0
        for i in range(R):
            largest = max(largest, abs(b[i]))
        tolerance = ROW_TOL * max(largest, math.sqrt(_dot(z, z, nz)))
        for i in range(R):
            if i < n_equal or abs(_dot(A[i], z, nz) - b[i]) <= tolerance:
                active[label[i]] = True
    else:
        for i in range(n_active):
            if y[order[i]] > 0.0:
                active[label[order[i]]] = True
    slack = z[m] / math.sqrt(slack_weight) if use_clf else 0.0
    return status, slack, residual, iterations


@jit(borrows=True)
def _column_dot(T, a, col, m):
    """(Tᵀa)_col."""
    s = 0.0
    for j in range(m):
        s += T[j, col] * a[j]
    return s


@jit(borrows=True)
def _swap_rows(A, b, label, i, j, nz):
    """Exchange rows i and j of the unit-row system (A, b) and their labels."""
    for col in range(nz):
        A[i, col], A[j, col] = A[j, col], A[i, col]
    b[i], b[j] = b[j], b[i]
    label[i], label[j] = label[j], label[i]


@jit(borrows=True)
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
def solve_many(
    u_p, cbf_a, cbf_b, present, limit, use_clf, clf_a, clf_b, T, identity, slack_weight, clf_limit, u, active
):
    """:func:`solve_instance` for every instance of a batch (leading axis N on every array but
    T), with one :class:`QPWork` for all; returns status, slack, residual and iterations per
    instance."""
    n, m = u_p.shape
    status = np.empty(n, dtype=np.int64)
    slack = np.empty(n)
    residual = np.empty(n)
    iterations = np.empty(n, dtype=np.int64)
    work = workspace(cbf_b.shape[1], m)
    _solve_each(
        u_p,
        cbf_a,
        cbf_b,
        present,
        limit,
        use_clf,
        clf_a,
        clf_b,
        T,
        identity,
        slack_weight,
        clf_limit,
        u,
        active,
        work,
        status,
        slack,
        residual,
        iterations,
    )
    return status, slack, residual, iterations


@jit(borrows=True)
def _solve_each(
    u_p,
    cbf_a,
    cbf_b,
    present,
    limit,
    use_clf,
    clf_a,
    clf_b,
    T,
    identity,
    slack_weight,
    clf_limit,
    u,
    active,
    work,
    status,
    slack,
    residual,
    iterations,
):
    """:func:`solve_many`'s loop, on the arrays it made: borrowing them (``compilation.jit``), it
    passes each instance's rows to the solver without numba counting a reference to each (nine
    atomic increments and decrements per instance: 0.12 against 0.02 µs for a QP whose proposal
    is its answer)."""
    for i in range(u_p.shape[0]):
        status[i], slack[i], residual[i], iterations[i] = solve_instance(
            u_p[i],
            cbf_a[i],
            cbf_b[i],
            present[i],
            limit[i],
            use_clf,
            clf_a[i],
            clf_b[i],
            T,
            identity,
            slack_weight,
            clf_limit,
            u[i],
            active[i],
            work,
        )


@jit
def solve_alone(
    u_p, cbf_a, cbf_b, present, limit, use_clf, clf_a, clf_b, T, identity, slack_weight, clf_limit, u_out, active
):
    """:func:`solve_instance` with a workspace of its own: :func:`solve`'s kernel, for one
    instance from Python (its scalar results come back without boxing new arrays)."""
    work = workspace(cbf_b.shape[0], u_p.shape[0])
    return solve_instance(
        u_p,
        cbf_a,
        cbf_b,
        present,
        limit,
        use_clf,
        clf_a,
        clf_b,
        T,
        identity,
        slack_weight,
        clf_limit,
        u_out,
        active,
        work,
    )


# ----------------------------------------------------------------------------- Python entry points
_TRANSFORMS: dict[bytes, np.ndarray] = {}


@functools.lru_cache(maxsize=16)
def _identity(m: int) -> tuple[np.ndarray, bool]:
    eye = np.eye(m)
    eye.setflags(write=False)
    return eye, True


class _Layout(NamedTuple):
    """What :func:`solve` passes for every problem of one shape: the row names, every row
    present, and the CLF row's zeros where there is none (read-only, shared)."""

    labels: tuple[str, ...]
    present: np.ndarray
    no_clf_row: np.ndarray


@functools.lru_cache(maxsize=256)
def _layout(k: int, m: int, use_clf: bool, cbf_labels: tuple[str, ...] | None) -> _Layout:
    """The :class:`_Layout` of k CBF rows, m inputs, with or without the CLF row (one cached
    look-up per call of :func:`solve`, where three cost 0.3 µs more)."""
    cbf = cbf_labels or tuple(f"cbf:{i}" for i in range(k))
    present, zeros = np.ones(k, dtype=np.bool_), np.zeros(m)  # zeros: read only when use_clf is set
    present.setflags(write=False)
    zeros.setflags(write=False)
    return _Layout((("clf",) if use_clf else ()) + tuple(cbf) + box_labels(m), present, zeros)


def metric_arrays(H: np.ndarray | None, m: int) -> tuple[np.ndarray, bool]:
    """``(T, identity)`` for the kernel: T = L⁻ᵀ with H = L Lᵀ (cached per H)."""
    if H is None:
        return _identity(m)
    H = np.ascontiguousarray(H, dtype=float)
    key = H.tobytes()
    T = _TRANSFORMS.get(key)
    if T is None:
        T = np.ascontiguousarray(np.linalg.inv(np.linalg.cholesky(H)).T)
        if len(_TRANSFORMS) > 64:
            _TRANSFORMS.clear()
        _TRANSFORMS[key] = T
    return T, False


def _check_cap(cap) -> None:
    if not cap > 0:  # also NaN
        raise ValueError(f"clf_multiplier_limit must be positive (inf for no cap), got {cap!r}")


def _raise_for(status: int, where: str, parts: dict) -> None:
    if status == STATUS_NONFINITE:
        bad = [name for name, value in parts.items() if value is not None and not np.all(np.isfinite(value))]
        raise ValueError(f"QP data must be finite{where}; non-finite entries in {bad} (a lost state has no safe input)")
    raise ValueError(f"the input bound must be positive{where}, got limit={parts['limit']!r}")


def solve(problem: QPProblem) -> QPResult:
    """Exact solution of ``problem`` (module docstring).  Never raises on finite data (and a
    positive ``clf_multiplier_limit``)."""
    _check_cap(problem.clf_multiplier_limit)
    u_p = np.ascontiguousarray(problem.u_proposed, dtype=float)
    m = u_p.shape[0]
    cbf_a = np.ascontiguousarray(problem.cbf_a, dtype=float).reshape(-1, m)
    cbf_b = np.ascontiguousarray(problem.cbf_b, dtype=float)
    use_clf = problem.clf_a is not None
    layout = _layout(len(cbf_b), m, use_clf, problem.cbf_labels)
    clf_a = np.ascontiguousarray(problem.clf_a, dtype=float) if use_clf else layout.no_clf_row
    T, identity = metric_arrays(problem.H, m)
    u = np.empty(m)
    labels = layout.labels
    active = np.empty(len(labels), dtype=np.bool_)
    status, slack, residual, iterations = solve_alone(
        u_p,
        cbf_a,
        cbf_b,
        layout.present,
        input_bounds(problem.limit, m),
        use_clf,
        clf_a,
        float(problem.clf_b),
        T,
        identity,
        float(problem.slack_weight),
        float(problem.clf_multiplier_limit),
        u,
        active,
    )
    if status < 0:
        parts = {"u_proposed": u_p, "cbf_a": cbf_a, "cbf_b": cbf_b, "limit": problem.limit}
        _raise_for(status, "", parts | ({"clf_a": clf_a, "clf_b": problem.clf_b} if use_clf else {}))
    result = QPResult(u, slack, status == 1, active_names(labels, active), residual, iterations)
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
    T, identity = metric_arrays(batch.H, m)
    weights = float(batch.slack_weight), float(batch.clf_multiplier_limit)
    return u_p, cbf_a, cbf_b, present, limit, use_clf, clf_a, clf_b, T, identity, *weights


def solve_batch(batch: QPBatch) -> BatchQPResult:
    """Every instance of ``batch`` by the one exact solver (the answers of :func:`solve`)."""
    _check_cap(batch.clf_multiplier_limit)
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


def compile_solver() -> None:
    """Compile the solver (or load it from the cache): one QP through :func:`solve`, which reaches
    every kernel the shields' and controllers' QPs run, for the types they call them with (the
    kernels are compiled for read-only arrays, whoever calls them: ``jit``'s ``reads``).  What
    ``geocbf compile`` and the helper process of ``SafetyFilter`` run
    (``systems.compilation.compile_beside``)."""
    solve(QPProblem(u_proposed=np.ones(3), cbf_a=np.eye(3)[:1], cbf_b=np.array([-5.0]), limit=np.full(3, 2.0)))
