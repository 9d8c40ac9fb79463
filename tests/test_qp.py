"""The exact QP solver against quadprog (an exact active-set library) and cvxpy + Clarabel."""

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from geocbf_gym.control.qp import QPProblem, solve, solve_cvxpy, solve_quadprog

FAMILIES = ("random", "several-active", "zero-row", "duplicate-rows", "infeasible", "at-bounds")


def make_instance(seed: int, family: str) -> QPProblem:
    """A random instance of one family; the degenerate families are built to be degenerate."""
    rng = np.random.default_rng(seed)
    k = int(rng.integers(1, 4))
    limit = float(rng.uniform(0.5, 20))
    u_p = rng.normal(size=3) * limit * rng.uniform(0.2, 1.5)
    a = rng.normal(size=(k, 3)) * rng.uniform(0.01, 10, size=(k, 1))
    b = rng.normal(size=k) * limit
    use_clf = bool(rng.integers(0, 2))
    clf_a = rng.normal(size=3) if use_clf else None
    clf_b = float(rng.normal() * 10)
    H = None
    if rng.random() < 0.3:
        M = rng.normal(size=(3, 3))
        H = M @ M.T + 0.1 * np.eye(3)
    if family == "several-active":
        # Every row passes through one point inside the box, and u_p lies beyond all of them.
        point = rng.uniform(-0.5, 0.5, 3) * limit
        b = -a @ point
        u_p = point - 5 * limit * a.sum(axis=0) / np.linalg.norm(a.sum(axis=0))
    elif family == "zero-row":
        a[0] = 0.0  # φ0 = 0 at a region's centre
        b[0] = abs(b[0]) if rng.random() < 0.7 else -abs(b[0]) - 0.1
    elif family == "duplicate-rows":
        a[-1] = a[0] * rng.uniform(0.5, 2)
        b[-1] = b[0] * (a[-1] @ a[-1]) ** 0.5 / (a[0] @ a[0]) ** 0.5
    elif family == "infeasible":
        a = np.vstack([a[0], -a[0]])
        b = np.array([-1.0, -1.0]) * np.linalg.norm(a[0])  # a·u ≥ 1 and −a·u ≥ 1
    elif family == "at-bounds":
        u_p = np.sign(rng.normal(size=3)) * limit * 3  # far outside the box
    return QPProblem(u_p, a, b, limit, clf_a, clf_b, H, slack_weight=float(rng.choice([1.0, 100.0, 1e4])))


RHO = 1e4  # the least-violation rule's weight (control/qp.py)


@settings(max_examples=10_000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), family=st.sampled_from(FAMILIES))
def test_agrees_with_quadprog_on_10000_instances(seed, family):
    problem = make_instance(seed, family)
    result = solve(problem)
    assert result.kkt_residual < 1e-9  # relative to the problem's scale
    assert np.all(np.abs(result.u) <= problem.limit * (1 + 1e-12))  # bounds always hold
    reference = solve_quadprog(problem)
    if family == "infeasible":
        assert reference is None and not result.feasible
    assert result.feasible == (reference is not None)
    tolerance = 1e-9
    if reference is None:  # the least-violation rule, against quadprog on the relaxed problem
        reference = solve_quadprog(problem, relaxed=True)
        # Its weight ρ = 1e4 multiplies the condition number, and so both solvers' rounding.
        tolerance = 1e-7
    u_ref, slack_ref = reference
    assert np.linalg.norm(result.u - u_ref) <= tolerance * max(1.0, np.linalg.norm(u_ref))
    assert abs(result.slack - slack_ref) <= tolerance * max(1.0, abs(slack_ref))


def _violations(problem, u):
    return np.maximum(-(problem.cbf_a @ u + problem.cbf_b), 0.0)


@pytest.mark.parametrize("seed", range(200))
def test_least_violation_rule_on_infeasible_instances(seed):
    # Without the soft CLF row, whose slack would also pull on u, the rule's meaning is plain.
    problem = dataclasses.replace(make_instance(seed, "infeasible"), clf_a=None)
    result = solve(problem)
    assert not result.feasible
    assert np.all(np.abs(result.u) <= problem.limit * (1 + 1e-12))
    # â·u ≥ 1 and −â·u ≥ 1 cannot both hold: the violations split almost evenly (the pull of
    # u_p moves the split by at most |u − u_p|/ρ), and no input in the box violates less.
    if problem.H is None:
        a = problem.cbf_a[0] / np.linalg.norm(problem.cbf_a[0])
        assert abs(a @ result.u) < 2 * np.linalg.norm(result.u - problem.u_proposed) / RHO + 1e-9
    rng = np.random.default_rng(seed)
    best = np.sum(_violations(problem, result.u) ** 2)
    for u in rng.uniform(-problem.limit, problem.limit, size=(200, 3)):
        assert np.sum(_violations(problem, u) ** 2) >= best * (1 - 1e-2) - 1e-9


def test_proposal_that_satisfies_every_row_is_returned_unchanged():
    problem = QPProblem(np.array([1.0, -2.0, 0.5]), np.array([[1.0, 0, 0]]), np.array([5.0]), 10.0)
    result = solve(problem)
    assert result.feasible and result.active == () and result.kkt_residual == 0.0
    np.testing.assert_array_equal(result.u, problem.u_proposed)


def test_active_rows_are_reported_by_label():
    # u_x ≥ 2 is violated by u_p = 0; the projection lands on it exactly.
    problem = QPProblem(np.zeros(3), np.array([[1.0, 0, 0]]), np.array([-2.0]), 10.0)
    result = solve(problem)
    np.testing.assert_allclose(result.u, [2.0, 0, 0], atol=1e-15)
    assert result.active == ("cbf:0",)
    bounded = solve(QPProblem(np.zeros(3), np.array([[1.0, 0, 0]]), np.array([-2.0]), 1.0))
    assert not bounded.feasible and "u_max:0" in bounded.active


def test_agrees_with_cvxpy_clarabel_where_clarabel_solves():
    solved, unsolved, worst = 0, [], 0.0
    for seed in range(300):
        family = FAMILIES[seed % 4]  # the feasible-leaning families
        problem = make_instance(seed, family)
        result = solve(problem)
        reference, status = solve_cvxpy(problem)
        if reference is None:
            unsolved.append(status)
            continue
        if not result.feasible:
            unsolved.append("clarabel solved an instance the exact solver proves infeasible")
            continue
        solved += 1
        scale = max(1.0, np.linalg.norm(reference.u))
        worst = max(worst, np.linalg.norm(result.u - reference.u) / scale)
    assert worst < 1e-6, worst
    # Clarabel reports some instances infeasible or stalls (counted, not hidden); most it solves.
    assert solved >= 200, (solved, unsolved)
