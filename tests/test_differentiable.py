"""The shield's Jacobian ∂a_safe/∂a_proposed and the differentiable layer on it
(``shields/core.py``'s ``ShieldCore.jacobian``, ``train/differentiable.py``), against finite
differences of the exact solver."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch

import geocbf_gym
from geocbf_gym.shields import CBFShield, VectorCBFShield
from geocbf_gym.train.differentiable import safe_actions

STEP = 1e-6  # central differences of a piecewise-affine map: exact up to rounding, off the kinks


def _finite_difference_errors(shield, proposals):
    """The largest |FD − J| per instance of ``proposals`` (N, m) whose active rows are the same at
    a ± STEP eₖ for every k (off the kinks, and no entry within STEP of the clip at ±1), and the
    mask of those instances; the shield's states as they are."""
    _, report = shield.shield(proposals)
    jacobian, active = shield.jacobian(), report["active"].copy()
    n, m = proposals.shape
    errors, same = np.zeros(n), np.abs(np.abs(proposals) - 1.0).min(axis=1) > 2 * STEP
    for k in range(m):
        step = np.zeros(m)
        step[k] = STEP
        (plus, report_plus), (minus, report_minus) = shield.shield(proposals + step), shield.shield(proposals - step)
        same &= (report_plus["active"] == active).all(axis=1) & (report_minus["active"] == active).all(axis=1)
        errors = np.maximum(errors, np.abs((plus - minus) / (2 * STEP) - jacobian[:, :, k]).max(axis=1))
    return errors, same, active


@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
@pytest.mark.parametrize("use_clf", [False, True], ids=["cbf", "cbf-clf"])
def test_the_jacobian_is_the_solvers_derivative_off_the_kinks(env_id, use_clf):
    envs = VectorCBFShield(
        gym.make_vec(env_id, 8, vectorization_mode="vector_entry_point", scenario="random"), use_clf=use_clf
    )
    envs.reset(seed=1)
    m = envs.single_action_space.shape[0]
    rng = np.random.default_rng(2)
    worst, checked, with_rows = 0.0, 0, 0
    for _ in range(25):
        proposals = rng.uniform(-1.3, 1.3, (8, m))  # some entries outside the box: their columns are 0
        errors, same, active = _finite_difference_errors(envs, proposals)
        worst = max(worst, errors[same].max(initial=0.0))
        checked += int(same.sum())
        with_rows += int((same & active[:, : active.shape[1] - 2 * m].any(axis=1)).sum())  # a CLF, CBF or energy row
        envs.step(proposals)
    assert worst < 1e-6 and checked >= 100 and with_rows >= 10, (worst, checked, with_rows)


def test_the_jacobian_takes_a_row_that_binds_twice():
    # Two identical obstacles give two identical rows.  The solver keeps one of them in its active set; the
    # projection's pseudo-inverse takes both where a caller passes both (AH⁻¹Aᵀ singular): the same projector.
    from geocbf_gym.control.qp import projection_jacobian

    rng = np.random.default_rng(3)
    a, bound = rng.normal(size=3), np.eye(3)[1]
    M = rng.normal(size=(3, 3))
    H = M @ M.T + np.eye(3)
    once = projection_jacobian(np.array([a, bound]), H)
    np.testing.assert_allclose(projection_jacobian(np.array([a, a, bound, 2 * a]), H), once, atol=1e-12)
    np.testing.assert_allclose(once @ np.linalg.solve(H, a), 0.0, atol=1e-12)  # nothing moves across the row
    np.testing.assert_allclose(once @ once, once, atol=1e-12)  # a projector
    env = gym.make("geocbf/PointMass3D-v0", scenario="paper-static").unwrapped
    keep_in, obstacle = env.scenario.regions
    twice = dataclasses.replace(env.scenario, regions=(keep_in, obstacle, obstacle))
    shield = CBFShield(type(env)(scenario=twice))
    shield.reset(seed=0)
    toward = -np.array([1.5, 0.0, 1.1]) / np.linalg.norm([1.5, 0.0, 1.1])  # into the obstacle
    bound = 0
    for _ in range(60):
        _, report = shield.shield(toward)
        if {"cbf:1", "cbf:2"} & set(report["active"]):
            bound += 1
            errors, same, _ = _finite_difference_errors(_Batched(shield), toward[None])
            assert same[0] and errors[0] < 1e-6, errors
        shield.step(toward)
    assert bound >= 5


class _Batched:
    """A single shield seen as a batch of one (what ``_finite_difference_errors`` takes)."""

    def __init__(self, shield):
        self.single = shield

    def shield(self, proposals):
        safe, row = self.single.shield(proposals[0])
        labels = self.single._core.batch.labels
        return safe[None], {"active": np.array([[label in row["active"] for label in labels]])}

    def jacobian(self):
        return self.single.jacobian()[None]


def test_the_differentiable_layer_passes_gradcheck_and_reaches_the_proposal():
    envs = VectorCBFShield(gym.make_vec("geocbf/Pendulum3D-v0", 4, vectorization_mode="vector_entry_point"))
    envs.reset(seed=0)
    for _ in range(40):  # into the paper's keep-out cap, until its row binds in some sub-env
        _, report = envs.shield(np.full((4, 3), 0.9))
        if report["active"].any():
            break
        envs.step(np.full((4, 3), 0.9))
    assert report["active"].any()
    proposals = torch.full((4, 3), 0.9, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p: safe_actions(envs, p), (proposals,), eps=1e-6, atol=1e-6)
    safe = safe_actions(envs, proposals)
    np.testing.assert_array_equal(safe.detach().numpy(), envs.shield(np.full((4, 3), 0.9))[0])
    (safe**2).sum().backward()
    expected = np.einsum("nj,njk->nk", 2 * safe.detach().numpy(), envs.jacobian())
    np.testing.assert_allclose(proposals.grad.numpy(), expected, rtol=1e-12, atol=1e-15)


def _random_batch(rng, n, m, use_clf, cap=np.inf):
    """A batch of random QPs (3 CBF rows, bounds 1–3, and a CLF row where ``use_clf``)."""
    from geocbf_gym.control import qp

    return qp.QPBatch(
        u_proposed=rng.normal(size=(n, m)),
        cbf_a=rng.normal(size=(n, 3, m)),
        cbf_b=rng.normal(size=(n, 3)),
        limit=rng.uniform(1.0, 3.0, size=(n, m)),
        clf_a=rng.normal(size=(n, m)) if use_clf else None,
        clf_b=rng.normal(size=n) if use_clf else None,
        H=np.diag(rng.uniform(0.5, 2.0, size=m)),
        slack_weight=10.0,
        clf_multiplier_limit=cap,
    )


@pytest.mark.parametrize("m", [3, 6])
@pytest.mark.parametrize("clf", ["none", "soft", "capped"])
def test_the_qp_layer_is_the_batch_solvers_derivative_off_the_kinks(m, clf):
    from geocbf_gym.control import qp
    from geocbf_gym.train.differentiable import qp_answers

    rng = np.random.default_rng(m)
    batch = _random_batch(rng, 200, m, clf != "none", cap=0.5 if clf == "capped" else np.inf)
    proposals = torch.tensor(batch.u_proposed, requires_grad=True)
    weights = torch.tensor(rng.normal(size=(200, m)))
    (qp_answers(batch, proposals) * weights).sum().backward()
    base = qp.solve_batch(batch)
    np.testing.assert_array_equal(qp_answers(batch, proposals.detach()).numpy(), base.u)
    # Central differences of the solver, on the instances whose active rows stay put.
    fd, same = np.zeros((200, m)), np.ones(200, dtype=bool)
    for k in range(m):
        step = np.zeros(m)
        step[k] = STEP
        plus = qp.solve_batch(dataclasses.replace(batch, u_proposed=batch.u_proposed + step))
        minus = qp.solve_batch(dataclasses.replace(batch, u_proposed=batch.u_proposed - step))
        same &= (plus.active == base.active).all(axis=1) & (minus.active == base.active).all(axis=1)
        fd[:, k] = (((plus.u - minus.u) / (2 * STEP)) * weights.numpy()).sum(axis=1)  # (wᵀ ∂u/∂u_p)_k
    with_rows = same & base.active[:, : base.active.shape[1] - 2 * m].any(axis=1)  # a CLF or CBF row binds
    assert same.sum() >= 150 and with_rows.sum() >= 30, (same.sum(), with_rows.sum())
    np.testing.assert_allclose(proposals.grad.numpy()[same], fd[same], atol=1e-6)
    if clf == "capped":  # some answers push at the cap (the CLF row is then not active)
        assert (base.feasible & ~base.active[:, 0] & (base.slack > 0)).sum() > 0


def test_the_qp_layer_passes_gradcheck_and_refuses_proposals_of_another_shape():
    from geocbf_gym.train.differentiable import qp_answers

    batch = _random_batch(np.random.default_rng(7), 6, 3, True)
    proposals = torch.tensor(batch.u_proposed, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p: qp_answers(batch, p), (proposals,), eps=1e-6, atol=1e-5)
    with pytest.raises(ValueError, match=r"proposals must be \(6, 3\)"):
        qp_answers(batch, torch.zeros(5, 3))
