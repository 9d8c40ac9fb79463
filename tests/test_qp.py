"""The exact QP solver against quadprog (an exact active-set library) and cvxpy + Clarabel."""

import dataclasses
import itertools
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from geocbf_gym.control.qp import QPProblem, active_names, solve, solve_cvxpy, solve_quadprog
from geocbf_gym.control.qp.problem import input_bounds

from . import oracles
from .helpers import FAMILIES, make_instance


def _check_against_quadprog(seed: int, family: str) -> None:
    problem = make_instance(seed, family)
    result = solve(problem)
    assert result.kkt_residual < 1e-9  # relative to the problem's scale
    assert np.all(np.abs(result.u) <= problem.limit * (1 + 1e-12))  # bounds always hold
    reference = solve_quadprog(problem)
    if family == "infeasible":
        assert reference is None and not result.feasible
    assert result.feasible == (reference is not None)
    if reference is None:  # the least-violation rule: test_least_violation_* below
        return
    u_ref, slack_ref = reference
    assert np.linalg.norm(result.u - u_ref) <= 1e-9 * max(1.0, np.linalg.norm(u_ref))
    assert abs(result.slack - slack_ref) <= 1e-9 * max(1.0, abs(slack_ref))


@settings(max_examples=2_000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), family=st.sampled_from(FAMILIES))
def test_agrees_with_quadprog_on_2000_instances(seed, family):
    _check_against_quadprog(seed, family)


@pytest.mark.slow
@settings(max_examples=10_000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), family=st.sampled_from(FAMILIES))
def test_agrees_with_quadprog_on_10000_instances(seed, family):
    _check_against_quadprog(seed, family)


def _row_norms(problem):
    """|Tᵀa_i| with H = L Lᵀ, T = L⁻ᵀ: the rows' norms in the H-metric."""
    H = np.eye(len(problem.u_proposed)) if problem.H is None else problem.H
    T = np.linalg.inv(np.linalg.cholesky(H)).T
    return np.linalg.norm(problem.cbf_a @ T, axis=1)


def _violations(problem, u):
    """σ_i(u) of the least-violation rule: violations in the H-metric (control/qp.py); zero rows,
    whose violation does not depend on u, count as 0."""
    norms = _row_norms(problem)
    live = norms > 1e-14
    return np.maximum(-(problem.cbf_a[live] @ u + problem.cbf_b[live]), 0.0) / norms[live]


def two_stage_reference(problem):
    """The least-violation rule by independent solvers: stage 1 (least Σσ²) by cvxpy + Clarabel,
    stage 2 (closest input with σ ≤ σ*) by quadprog.  Returns (u, δ) or None if either fails."""
    import cvxpy as cp

    # A zero row's violation does not depend on u: it takes no part in either stage.
    live = _row_norms(problem) > 1e-14
    problem = dataclasses.replace(problem, cbf_a=problem.cbf_a[live], cbf_b=problem.cbf_b[live])
    norms = _row_norms(problem)
    N, c = problem.cbf_a / norms[:, None], problem.cbf_b / norms
    u = cp.Variable(len(problem.u_proposed))
    stage1 = cp.Problem(cp.Minimize(cp.sum_squares(cp.pos(-(N @ u + c)))), [cp.abs(u) <= problem.limit])
    stage1.solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12, max_iter=200)
    if stage1.status != "optimal":
        return None
    sigma = np.maximum(0.0, -(N @ u.value + c))
    # σ* from Clarabel is accurate to ~1e-9; the relaxed rows get that much room.
    relaxed = dataclasses.replace(problem, cbf_b=problem.cbf_b + (sigma + 1e-9) * norms)
    return solve_quadprog(relaxed)


def _made_infeasible(seed: int, m: int) -> QPProblem:
    """An instance of m inputs (the test families for m = 3) with one more row out of the box's
    reach (a·u ≥ (1.01..3) Σ_j |a_j| ū_j), so that the least-violation rule answers."""
    rng = np.random.default_rng(seed)
    if m == 3:
        base = make_instance(seed, FAMILIES[seed % len(FAMILIES)])
    else:
        k = int(rng.integers(1, 4))
        limit = rng.uniform(0.5, 20, size=m)
        M = rng.normal(size=(m, m))
        base = QPProblem(
            rng.normal(size=m) * limit,
            rng.normal(size=(k, m)) * rng.uniform(0.01, 10, size=(k, 1)),
            rng.normal(size=k) * limit.max(),
            limit,
            rng.normal(size=m) if rng.random() < 0.5 else None,
            float(rng.normal() * 10),
            M @ M.T + 0.1 * np.eye(m) if rng.random() < 0.3 else None,
            slack_weight=float(rng.choice([1.0, 100.0, 1e4])),
        )
    a = np.vstack([base.cbf_a, rng.normal(size=m)])
    reach = float(np.abs(a[-1]) @ np.broadcast_to(base.limit, (m,)))
    return dataclasses.replace(base, cbf_a=a, cbf_b=np.append(base.cbf_b, -reach * rng.uniform(1.01, 3)))


@pytest.mark.parametrize("scale", [1.0, 1e-6, 1e6, 1e12])
@pytest.mark.parametrize("m", [3, 6])
@pytest.mark.parametrize("seed", range(30))
def test_least_violation_agrees_with_an_independent_two_stage_solver(seed, m, scale):
    # Infeasible instances (3 inputs: every family, made infeasible by a far-off row; 6 inputs:
    # one bound per input); the answer must not depend on how the rows are scaled (a row times
    # s > 0 is the same condition).
    problem = dataclasses.replace(_made_infeasible(seed, m), clf_a=None)
    scaled = dataclasses.replace(problem, cbf_a=problem.cbf_a * scale, cbf_b=problem.cbf_b * scale)
    result, reference_result = solve(scaled), solve(problem)
    limit = float(np.max(problem.limit))
    assert not result.feasible
    assert np.all(np.abs(result.u) <= problem.limit)
    np.testing.assert_allclose(result.u, reference_result.u, rtol=0, atol=1e-9 * limit)
    reference = two_stage_reference(problem)
    assert reference is not None
    u_ref, _ = reference
    # Stage 1: no input violates less (Clarabel's answer included); stage 2: the same input.
    best = np.sum(_violations(problem, result.u) ** 2)
    assert best <= np.sum(_violations(problem, u_ref) ** 2) * (1 + 1e-9) + 1e-12
    assert np.linalg.norm(result.u - u_ref) <= 1e-5 * max(1.0, limit)


@pytest.mark.parametrize("seed", range(40))
def test_least_violation_with_offsets_near_1e12_is_the_minimiser(seed):
    # Offsets of 1e12 make Σσ² ~ 1e24 while u moves it by ~1e13: a weighted objective loses the
    # closeness term to rounding; the lexicographic rule must still find the true minimiser.
    rng = np.random.default_rng(seed)
    k = int(rng.integers(2, 5))
    a = rng.normal(size=(k, 3))
    b = -rng.uniform(0.5, 2.0, size=k) * 1e12
    limit = float(rng.uniform(1, 30))
    problem = QPProblem(rng.normal(size=3) * limit, a, b, limit)
    result = solve(problem)
    assert not result.feasible and np.all(np.abs(result.u) <= limit)
    best = np.sum(_violations(problem, result.u) ** 2)
    corners = np.array(list(itertools.product((-limit, limit), repeat=3)))
    candidates = np.vstack([corners, rng.uniform(-limit, limit, size=(2000, 3))])
    for u in candidates:
        assert np.sum(_violations(problem, u) ** 2) >= best * (1 - 1e-15)


@pytest.mark.parametrize("seed", range(200))
def test_least_violation_rule_on_infeasible_instances(seed):
    # Without the soft CLF row, whose slack would also pull on u, the rule's meaning is plain.
    problem = dataclasses.replace(make_instance(seed, "infeasible"), clf_a=None)
    result = solve(problem)
    assert not result.feasible
    assert np.all(np.abs(result.u) <= problem.limit * (1 + 1e-12))
    # a·u ≥ |a| and −a·u ≥ |a| cannot both hold: the least total violation splits it evenly
    # (a·u = 0, σ = (1, 1) in the H-metric up to the row norm), and among those inputs the rule
    # takes the one closest to the proposal.
    a = problem.cbf_a[0]
    assert abs(a @ result.u) <= 1e-9 * np.linalg.norm(a) * problem.limit
    rng = np.random.default_rng(seed)
    best = np.sum(_violations(problem, result.u) ** 2)
    for u in rng.uniform(-problem.limit, problem.limit, size=(200, 3)):
        assert np.sum(_violations(problem, u) ** 2) >= best * (1 - 1e-12)
    if problem.H is None:
        n = a / np.linalg.norm(a)
        projection = problem.u_proposed - (n @ problem.u_proposed) * n
        if np.all(np.abs(projection) <= problem.limit):
            np.testing.assert_allclose(result.u, projection, atol=1e-9 * problem.limit)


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


def test_active_names_are_the_labels_of_the_set_flags_in_order_and_the_result_is_immutable():
    labels = ("clf", "cbf:0", "cbf:1", "u_max:0", "u_min:0")
    rng = np.random.default_rng(0)
    for flags in [np.zeros(5, dtype=bool), np.ones(5, dtype=bool), *(rng.random(5) < 0.4 for _ in range(20))]:
        expected = tuple(label for label, on in zip(labels, flags) if on)
        assert active_names(labels, flags) == expected == active_names(labels, flags.tolist())
    result = solve(QPProblem(np.zeros(3), np.array([[1.0, 0, 0]]), np.array([-2.0]), 10.0))
    with pytest.raises(AttributeError):
        result.u = np.ones(3)
    assert result._replace(slack=1.0).slack == 1.0 and result.slack == 0.0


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


def test_the_kernel_runs_as_plain_python_with_numba_disable_jit():
    """NUMBA_DISABLE_JIT=1 (for debugging) runs the same kernels as Python: the same answers on
    feasible and infeasible instances (to rounding: the compiled kernels contract some sums)."""
    cases = [(seed, family) for family in FAMILIES for seed in range(6)]
    script = (
        "import json, sys; sys.path.insert(0, 'tests'); import numba; assert numba.config.DISABLE_JIT\n"
        "from helpers import make_instance; from geocbf_gym.control.qp import solve\n"
        f"cases = {cases!r}\n"
        "print(json.dumps([[solve(make_instance(s, f)).u.tolist(), solve(make_instance(s, f)).feasible] "
        "for s, f in cases]))"
    )
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run(
        [sys.executable, "-c", script],
        env=os.environ | {"NUMBA_DISABLE_JIT": "1"},
        cwd=root,
        capture_output=True,
        text=True,
        check=True,
    )
    interpreted = json.loads(out.stdout)
    for (seed, family), (u, feasible) in zip(cases, interpreted):
        problem = make_instance(seed, family)
        compiled = solve(problem)
        assert feasible == compiled.feasible, (seed, family)
        np.testing.assert_allclose(u, compiled.u, rtol=0, atol=1e-9 * max(1.0, problem.limit), err_msg=family)


def _check_against_the_enumeration(seed: int, m: int) -> None:
    problem = _made_infeasible(seed, m)
    result = solve(problem)
    u, slack, sigma = oracles.least_violation(problem)
    scale = max(1.0, float(np.max(problem.limit)))
    assert not result.feasible and np.isfinite(result.kkt_residual) and result.kkt_residual < 1e-9
    np.testing.assert_allclose(result.u, u, rtol=0, atol=1e-9 * scale)
    assert abs(result.slack - slack) <= 1e-9 * max(1.0, slack)
    np.testing.assert_allclose(_violations(problem, result.u), sigma, rtol=1e-9, atol=1e-9 * scale)


@pytest.mark.parametrize("m", [2, 3, 4])
@pytest.mark.parametrize("seed", range(20))
def test_least_violation_agrees_with_the_enumeration(seed, m):
    # The active-set stages against the exhaustive enumeration they replaced (tests/oracles.py):
    # the same input, slack and violations, with and without the CLF row and a metric H.
    _check_against_the_enumeration(seed, m)


@pytest.mark.slow
@pytest.mark.parametrize("m", [2, 3, 4])
@pytest.mark.parametrize("seed", range(20, 100))
def test_least_violation_agrees_with_the_enumeration_on_more_seeds(seed, m):
    _check_against_the_enumeration(seed, m)


def test_least_violation_takes_few_iterations_on_six_inputs():
    # The documented bound: stage 1 stops within 3(m + L) + 10 iterations, stage 2 is the QP's own
    # dual active set (≤ 60).  Measured over 600 infeasible 6-input instances, with the most used.
    counts = []
    for seed in range(600):
        problem = _made_infeasible(seed, 6)
        result = solve(problem)
        assert not result.feasible and result.kkt_residual < 1e-9, seed
        assert np.all(np.abs(result.u) <= problem.limit)
        counts.append(result.iterations)
    assert max(counts) <= 3 * (6 + 5) + 10 + 60
    assert np.median(counts) <= 20, np.median(counts)


def make_six_input_instance(seed: int) -> QPProblem:
    """A free-flyer-sized instance: 6 inputs with one bound each (force 30, torque 4, scaled)."""
    rng = np.random.default_rng(seed)
    k = int(rng.integers(1, 5))
    limit = np.array([30.0, 30.0, 30.0, 4.0, 4.0, 4.0]) * rng.uniform(0.2, 2.0)
    u_p = rng.normal(size=6) * limit * rng.uniform(0.2, 1.5)
    a = rng.normal(size=(k, 6)) * rng.uniform(0.01, 10, size=(k, 1))
    b = rng.normal(size=k) * float(np.abs(a @ limit).max())
    use_clf = bool(rng.integers(0, 2))
    return QPProblem(u_p, a, b, limit, rng.normal(size=6) if use_clf else None, float(rng.normal() * 10))


@pytest.mark.parametrize("seed", range(200))
def test_per_input_bounds_agree_with_quadprog_and_cvxpy(seed):
    # A box with one bound per input (body-frame force and torque limits): the exact answer is
    # quadprog's, each bound holds, and a proposal beyond only the small (torque) bounds is
    # corrected there, where one common bound would leave it alone.
    problem = make_six_input_instance(seed)
    result = solve(problem)
    assert np.all(np.abs(result.u) <= problem.limit * (1 + 1e-12))
    reference = solve_quadprog(problem)
    assert result.feasible == (reference is not None)
    if reference is not None:
        assert result.kkt_residual < 1e-9
        np.testing.assert_allclose(result.u, reference[0], rtol=0, atol=1e-9 * max(1.0, np.linalg.norm(reference[0])))
    if seed < 20 and reference is not None:
        clarabel, _ = solve_cvxpy(problem)
        if clarabel is not None:
            np.testing.assert_allclose(result.u, clarabel.u, rtol=0, atol=1e-5 * np.max(problem.limit))


def test_per_input_bounds_clip_each_input_to_its_own_bound():
    limit = np.array([30.0, 30.0, 30.0, 4.0, 4.0, 4.0])
    u_p = np.array([10.0, -20.0, 25.0, 10.0, -10.0, 3.0])
    result = solve(QPProblem(u_p, np.zeros((0, 6)), np.zeros(0), limit))
    np.testing.assert_array_equal(result.u, [10.0, -20.0, 25.0, 4.0, -4.0, 3.0])
    assert set(result.active) == {"u_max:3", "u_min:4"}
    with pytest.raises(ValueError, match=r"one per input \(6,\)"):
        solve(QPProblem(u_p, np.zeros((0, 6)), np.zeros(0), limit[:3]))
    with pytest.raises(ValueError, match="input bound must be positive"):
        solve(QPProblem(u_p, np.zeros((0, 6)), np.zeros(0), np.r_[limit[:5], 0.0]))


# ----------------------------------------------------------------------------- the CLF multiplier cap
def _huber_objective(problem, u):
    """½|u − u_p|²_H + Huber(δ(u)) with δ(u) = max(0, ψ0·u + c), the capped problem's cost
    written out independently of both solvers."""
    H = np.eye(len(u)) if problem.H is None else problem.H
    lam, cap = problem.slack_weight, problem.clf_multiplier_limit
    delta = max(0.0, problem.clf_a @ u + problem.clf_b)
    knee = cap / lam
    slack = 0.5 * lam * delta**2 if delta <= knee else cap * delta - 0.5 * cap**2 / lam
    d = u - problem.u_proposed
    return 0.5 * d @ H @ d + slack


def _capped_instances():
    """Feasible instances with a CLF row (3 and 6 inputs, with and without H), each with a cap
    at 0.3 of its uncapped multiplier λδ (so that it binds) or at 3 times it (so that it does not)."""
    for seed in range(160):
        problem = make_instance(seed, FAMILIES[seed % 3]) if seed % 2 else make_six_input_instance(seed)
        rng = np.random.default_rng(seed)
        problem = dataclasses.replace(problem, clf_a=rng.normal(size=len(problem.u_proposed)), clf_b=5.0 + rng.random())
        soft = solve(problem)
        if not soft.feasible or soft.slack < 1e-6:  # rounding-sized slacks have no multiplier to cap
            continue
        factor = 0.3 if seed % 4 < 3 else 3.0
        yield seed, soft, dataclasses.replace(problem, clf_multiplier_limit=factor * problem.slack_weight * soft.slack)


def test_the_capped_clf_row_is_the_optimum_of_the_huber_cost():
    # Against Clarabel on cvxpy's huber, and against the cost itself: no other point is cheaper.
    binding = agreed = 0
    for seed, soft, problem in _capped_instances():
        result = solve(problem)
        cap, lam = problem.clf_multiplier_limit, problem.slack_weight
        assert result.feasible and np.all(np.abs(result.u) <= input_bounds(problem.limit, len(result.u)) * (1 + 1e-12))
        assert result.slack == pytest.approx(max(0.0, problem.clf_a @ result.u + problem.clf_b), abs=1e-9)
        if lam * soft.slack > cap:  # the cap binds: the row's multiplier is ρ, so δ ≥ ρ/λ
            binding += 1
            assert result.slack >= cap / lam * (1 - 1e-9) and "clf" not in result.active
        else:  # it does not: the soft answer, bit for bit
            np.testing.assert_array_equal(result.u, soft.u)
        reference, _ = solve_cvxpy(problem)
        if reference is not None:
            agreed += 1
            scale = max(1.0, float(np.max(input_bounds(problem.limit, len(result.u)))))
            np.testing.assert_allclose(result.u, reference.u, rtol=0, atol=1e-5 * scale, err_msg=str(seed))
        # Optimality by the cost: random feasible points nearby cost no less (within rounding).
        rng = np.random.default_rng(seed)
        best = _huber_objective(problem, result.u)
        assert best <= _huber_objective(problem, soft.u) + 1e-9 * max(1.0, abs(best))
        for _ in range(50):
            trial = result.u + rng.normal(size=result.u.shape) * 1e-3 * (1 + np.abs(result.u))
            trial = np.clip(trial, -input_bounds(problem.limit, len(trial)), input_bounds(problem.limit, len(trial)))
            if np.all(problem.cbf_a @ trial + problem.cbf_b >= 0):
                assert _huber_objective(problem, trial) >= best - 1e-9 * max(1.0, abs(best))
    assert binding >= 40 and agreed >= 40, (binding, agreed)


def test_the_batch_solver_caps_as_the_single_solver_does():
    from geocbf_gym.control.qp import QPBatch, solve_batch

    problems = [problem for _, _, problem in _capped_instances() if len(problem.u_proposed) == 6][:20]
    cap = min(problem.clf_multiplier_limit for problem in problems)
    problems = [
        dataclasses.replace(problem, clf_multiplier_limit=cap, H=None, slack_weight=100.0) for problem in problems
    ]
    k = max(len(problem.cbf_b) for problem in problems)
    mask = np.array([[i < len(p.cbf_b) for i in range(k)] for p in problems])
    batch = QPBatch(
        u_proposed=np.array([p.u_proposed for p in problems]),
        cbf_a=np.array([np.vstack([p.cbf_a, np.zeros((k - len(p.cbf_b), 6))]) for p in problems]),
        cbf_b=np.array([np.r_[p.cbf_b, np.zeros(k - len(p.cbf_b))] for p in problems]),
        limit=np.array([input_bounds(p.limit, 6) for p in problems]),
        cbf_mask=mask,
        clf_a=np.array([p.clf_a for p in problems]),
        clf_b=np.array([p.clf_b for p in problems]),
        clf_multiplier_limit=cap,
    )
    results = solve_batch(batch)
    for i, problem in enumerate(problems):
        np.testing.assert_array_equal(results.u[i], solve(problem).u)


@pytest.mark.parametrize("cap", [0.0, -1.0, float("nan")])
def test_a_cap_that_is_not_positive_is_refused(cap):
    problem = dataclasses.replace(make_six_input_instance(1), clf_a=np.ones(6), clf_multiplier_limit=cap)
    with pytest.raises(ValueError, match="clf_multiplier_limit must be positive"):
        solve(problem)
    with pytest.raises(ValueError, match="quadprog cannot solve a capped CLF multiplier"):
        solve_quadprog(dataclasses.replace(problem, clf_multiplier_limit=1.0))
