"""Reference backends for the QP of ``problem.py``: cvxpy + Clarabel and quadprog.

The exact solver (``exact.py``) is tested against both.  :func:`solve_cvxpy` is also a shield
backend (``backend="cvxpy"``): the same problem as a parametrised cvxpy problem, built once per
row layout and reused.  :func:`solve_quadprog` calls quadprog (Goldfarb–Idnani in Fortran) on
prebuilt arrays; quadprog is an optional dependency (the ``dev`` extra).
"""

from __future__ import annotations

import warnings

import numpy as np

from geocbf_gym.control.qp.exact import ZERO_ROW
from geocbf_gym.control.qp.problem import QPProblem, QPResult, input_bounds

__all__ = ["quadprog_arrays", "solve_cvxpy", "solve_quadprog"]

_CVXPY_CACHE: dict = {}

#: Clarabel's tolerances, tightest first.  Its defaults (1e-8 gaps, 1e-6 KKT ratio) leave errors
#: near 1e-5 on these problems.  Measured on 1000 free-flyer QPs along shielded episodes: at 1e-12
#: 146 raise SolverError (the rest agree with the exact solver to 7e-7), at 1e-10 4 (agreement
#: 7e-6), at 1e-9 none (1.5e-5); the defaults are the last resort.
CVXPY_TOLERANCES = tuple(
    {"tol_gap_abs": tol, "tol_gap_rel": tol, "tol_feas": tol, "tol_ktratio": tol * 100}
    for tol in (1e-12, 1e-10, 1e-9, 1e-8)
)


def solve_cvxpy(problem: QPProblem, **solver_options) -> tuple[QPResult | None, str]:
    """The same QP through cvxpy + Clarabel (parametrised, built once per shape and reused).

    Returns ``(result, status)``; the result is None unless Clarabel reports it solved.  The
    hard rows are normalised (Clarabel's accuracy needs it).  Clarabel runs at the tightest of
    :data:`CVXPY_TOLERANCES` it can meet: a numerical failure (cvxpy's ``SolverError``, status
    ``"error: SolverError"``, or an inaccurate answer) is retried at the next; a proof of
    infeasibility is final.  ``solver_options`` override the tolerances of every attempt.
    """
    import cvxpy as cp

    k = len(problem.cbf_b)
    m = len(problem.u_proposed)
    use_clf = problem.clf_a is not None
    H = np.eye(m) if problem.H is None else problem.H
    cap = float(problem.clf_multiplier_limit)
    key = (k, m, use_clf, H.tobytes(), problem.slack_weight, cap)
    if key not in _CVXPY_CACHE:
        u, delta = cp.Variable(m), cp.Variable()
        params = {"H_u_p": cp.Parameter(m), "limit": cp.Parameter(m, nonneg=True)}
        # ½(u − u_p)ᵀH(u − u_p) up to a constant, written so that the problem is DPP (reusable).
        objective = 0.5 * cp.quad_form(u, H, assume_PSD=True) - params["H_u_p"] @ u
        if np.isfinite(cap) and use_clf:
            # Huber's cost: ½λδ² up to δ = ρ/λ, ρδ − ρ²/2λ beyond (cvxpy's huber(x, M) is x² for
            # |x| ≤ M and 2M|x| − M² beyond).
            objective += 0.5 * problem.slack_weight * cp.huber(delta, cap / problem.slack_weight)
        else:
            objective += 0.5 * problem.slack_weight * cp.square(delta)
        constraints = [u <= params["limit"], -u <= params["limit"]]
        if k:
            params["cbf_a"], params["cbf_b"] = cp.Parameter((k, m)), cp.Parameter(k)
            constraints.append(params["cbf_a"] @ u + params["cbf_b"] >= 0)
        if use_clf:
            params["clf_a"], params["clf_b"] = cp.Parameter(m), cp.Parameter()
            constraints.append(params["clf_a"] @ u + params["clf_b"] <= delta)
        else:
            constraints.append(delta == 0)
        _CVXPY_CACHE[key] = (cp.Problem(cp.Minimize(objective), constraints), u, delta, params)
    prob, u, delta, params = _CVXPY_CACHE[key]
    params["H_u_p"].value = H @ problem.u_proposed
    params["limit"].value = input_bounds(problem.limit, m)
    if k:
        norms = np.linalg.norm(problem.cbf_a, axis=1)
        norms = np.where(norms > ZERO_ROW, norms, 1.0)  # a zero row stays a constant row
        params["cbf_a"].value = problem.cbf_a / norms[:, None]
        params["cbf_b"].value = problem.cbf_b / norms
    if use_clf:
        # The soft CLF row is left as it is: scaling it would rescale δ and change the cost.
        params["clf_a"].value = problem.clf_a
        params["clf_b"].value = problem.clf_b
    for tolerances in CVXPY_TOLERANCES:
        try:
            with warnings.catch_warnings():
                # "Solution may be inaccurate" comes with status optimal_inaccurate: retried.
                warnings.filterwarnings("ignore", message="Solution may be inaccurate")
                # No warm start: the answer must not depend on which QP the cached problem solved last.
                prob.solve(solver="CLARABEL", warm_start=False, **(tolerances | {"max_iter": 200} | solver_options))
        except cp.SolverError as exc:  # Clarabel stalled numerically
            status = f"error: {type(exc).__name__}"
            continue
        status = prob.status
        if status == "optimal":
            return QPResult(np.array(u.value), float(delta.value), True, (), float("nan"), 0), status
        if status == "infeasible":
            break
    return None, status


# ----------------------------------------------------------------------------- quadprog reference
def _without_parallel_duplicates(columns, rhs, meq):
    """Rows for quadprog, which can cycle on positively parallel rows: the tightest of each group."""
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
    m = len(problem.u_proposed)
    H = np.eye(m) if problem.H is None else problem.H
    n = m + 1
    G = np.eye(n)
    G[:m, :m] = H
    G[m, m] = problem.slack_weight
    linear = np.zeros(n)
    linear[:m] = H @ problem.u_proposed
    columns, rhs, meq = [], [], 0
    if problem.clf_a is None:
        columns.append(np.eye(n)[m])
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
    bounds = input_bounds(problem.limit, m)
    for j in range(m):
        e = np.eye(n)[j]
        columns += [-e, e]
        rhs += [-bounds[j], -bounds[j]]
    columns, rhs = _without_parallel_duplicates(columns, rhs, meq)
    return G, linear, np.array(columns).T, np.array(rhs), meq


def solve_quadprog(problem: QPProblem):
    """The same QP through quadprog (Goldfarb–Idnani in Fortran; variables u and δ): ``(u, δ)``,
    or None when quadprog finds the constraints inconsistent.  An independent reference for the
    tests and ``geocbf benchmark``; quadprog is an optional dependency (the ``dev`` extra).

    Raises ValueError for a capped CLF multiplier: Huber's linear branch has no positive
    definite quadratic form, which quadprog requires (:func:`solve_cvxpy` solves it)."""
    import quadprog

    if problem.clf_a is not None and np.isfinite(problem.clf_multiplier_limit):
        raise ValueError("solve_quadprog cannot solve a capped CLF multiplier (clf_multiplier_limit); use solve_cvxpy")

    arrays = quadprog_arrays(problem)
    if arrays is None:
        return None
    m = len(problem.u_proposed)
    try:
        x = quadprog.solve_qp(*arrays)[0]
    except ValueError:
        return None
    return x[:m], x[m]
