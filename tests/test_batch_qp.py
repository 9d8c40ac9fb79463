"""The batched QP (control/qp/exact.py: the single kernel run per instance) gives the single
solver's answers, bit for bit."""

import collections
import dataclasses

import numpy as np
import pytest

from geocbf_gym.control.qp import QPBatch, solve, solve_batch

from .helpers import FAMILIES, make_instance


def batch_of(problems, H=None, slack_weight=100.0):
    """Instances of one row layout (same k, with or without a CLF row) as a QPBatch sharing H, λ."""
    use_clf = problems[0].clf_a is not None
    return QPBatch(
        u_proposed=np.array([p.u_proposed for p in problems]),
        cbf_a=np.array([p.cbf_a for p in problems]),
        cbf_b=np.array([p.cbf_b for p in problems]),
        limit=np.array([p.limit for p in problems]),
        clf_a=np.array([p.clf_a for p in problems]) if use_clf else None,
        clf_b=np.array([p.clf_b for p in problems]) if use_clf else None,
        H=H,
        slack_weight=slack_weight,
    )


def grouped_instances(count):
    """``count`` instances of every family, grouped by row layout."""
    groups = collections.defaultdict(list)
    for family in FAMILIES:
        for seed in range(count):
            p = make_instance(seed, family)
            groups[(family, len(p.cbf_b), p.clf_a is not None)].append(p)
    return groups


def _check_batch_equals_single(metric: str, count: int) -> None:
    """Six families (random, several active rows, zero rows, duplicate rows, infeasible, far
    outside the bounds), ``count`` instances each, 1–3 CBF rows, with and without the CLF row:
    the batch kernel runs the single solver's kernel per instance, so u, δ, the verdict and the
    active rows are identical."""
    H, slack_weight = None, 100.0
    if metric != "identity":
        M = np.random.default_rng(1).normal(size=(3, 3))
        H, slack_weight = M @ M.T + 0.1 * np.eye(3), 1e4
    infeasible = 0
    for key, problems in grouped_instances(count).items():
        problems = [dataclasses.replace(p, H=H, slack_weight=slack_weight) for p in problems]
        result = solve_batch(batch_of(problems, H, slack_weight))
        for i, p in enumerate(problems):
            single = solve(p)
            np.testing.assert_array_equal(result.u[i], single.u, err_msg=str((key, i)))
            assert result.slack[i] == single.slack, (key, i)
            assert result.feasible[i] == single.feasible, (key, i)
            assert result.active_labels(i) == single.active, (key, i)
            assert result.kkt_residual[i] == single.kkt_residual or np.isnan(single.kkt_residual)
            infeasible += not single.feasible
    assert infeasible > count // 4  # the least-violation rule is exercised through the batch too


@pytest.mark.parametrize("metric", ["identity", "ill-conditioned H, lambda 1e4"])
def test_batch_gives_the_single_solver_bits_on_random_and_degenerate_families(metric):
    _check_batch_equals_single(metric, count=30)


@pytest.mark.slow
@pytest.mark.parametrize("metric", ["identity", "ill-conditioned H, lambda 1e4"])
def test_batch_gives_the_single_solver_bits_on_400_instances_per_family(metric):
    _check_batch_equals_single(metric, count=400)


def test_several_active_rows_are_solved_with_their_labels():
    """Instances with 1, 2 and 3 rows active at the optimum (all rows through one point, the
    proposal beyond all of them): the batch reports the single solver's answer and active rows,
    and each is certified by its KKT residual."""
    sizes = collections.Counter()
    for k in (1, 2, 3):
        problems = [
            dataclasses.replace(make_instance(seed, "several-active"), H=None, clf_a=None) for seed in range(300)
        ]
        problems = [p for p in problems if len(p.cbf_b) == k]
        result = solve_batch(batch_of(problems))
        for i, p in enumerate(problems):
            single = solve(p)
            np.testing.assert_array_equal(result.u[i], single.u)
            assert set(result.active_labels(i)) == set(single.active)
            assert result.kkt_residual[i] <= 1e-12
            sizes[len(single.active)] += 1
    assert min(sizes[1], sizes[2], sizes[3]) > 50


def test_masked_rows_are_absent_rows():
    """A row an instance does not have (cbf_mask False) changes nothing, whatever its numbers."""
    rng = np.random.default_rng(4)
    problems = [make_instance(seed, "random") for seed in range(200)]
    problems = [dataclasses.replace(p, H=None, clf_a=None) for p in problems if len(p.cbf_b) == 2]
    batch = batch_of(problems)
    junk_a = rng.normal(size=(len(problems), 1, 3)) * 50
    junk_b = -np.abs(rng.normal(size=(len(problems), 1))) * 50  # would bind hard if present
    masked = dataclasses.replace(
        batch,
        cbf_a=np.concatenate((batch.cbf_a, junk_a), axis=1),
        cbf_b=np.concatenate((batch.cbf_b, junk_b), axis=1),
        cbf_mask=np.array([[True, True, False]] * len(problems)),
    )
    plain, with_mask = solve_batch(batch), solve_batch(masked)
    np.testing.assert_allclose(with_mask.u, plain.u, atol=1e-12)
    np.testing.assert_array_equal(with_mask.feasible, plain.feasible)
    assert not with_mask.active[:, 2].any()


def test_proposals_that_satisfy_every_row_come_back_unchanged():
    problems = [make_instance(seed, "random") for seed in range(1000)]
    problems = [dataclasses.replace(p, H=None, clf_a=None) for p in problems if len(p.cbf_b) == 1]
    result = solve_batch(batch_of(problems))

    def satisfies_every_row(p):
        inside = np.all(np.abs(p.u_proposed) <= p.limit)
        return inside and np.all(p.cbf_a @ p.u_proposed + p.cbf_b >= 0.0)

    unchanged = [i for i, p in enumerate(problems) if satisfies_every_row(p)]
    assert len(unchanged) > 20
    for i in unchanged:
        np.testing.assert_array_equal(result.u[i], problems[i].u_proposed)
        assert not result.active[i].any() and result.kkt_residual[i] == 0.0
