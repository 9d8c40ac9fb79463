"""PPO-Lagrangian: the multiplier's dual ascent, the shaped reward, and a tiny training run."""

import json

import numpy as np
import pytest

from geocbf_gym.train.lagrangian import LagrangeMultiplier, VecCostPenalty
from geocbf_gym.train.rl import TrainConfig, make_vec_env, train


def test_the_multiplier_takes_projected_dual_ascent_steps():
    lam = LagrangeMultiplier(cost_limit=5.0, learning_rate=0.1)
    assert lam.update([10.0, 20.0]) == pytest.approx(0.1 * (15.0 - 5.0))  # grows above the budget
    assert lam.update([]) == pytest.approx(1.0)  # no episode ended: unchanged
    assert lam.update([0.0]) == pytest.approx(0.5)  # shrinks below it
    assert lam.update([0.0, 0.0, 0.0]) == 0.0  # and is projected onto λ ≥ 0
    for bad in ({"cost_limit": -1.0}, {"learning_rate": 0.0}, {"initial": float("nan")}):
        with pytest.raises(ValueError):
            LagrangeMultiplier(**({"cost_limit": 0.0, "learning_rate": 0.1} | bad))


def test_the_learner_sees_the_shaped_reward_and_the_monitor_the_task_reward():
    venv = make_vec_env("geocbf/PointMass3D-v0", "random", False, 2, native=False)
    lam = LagrangeMultiplier(0.0, 0.1, initial=3.0)
    shaped = VecCostPenalty(venv, lam)
    plain = make_vec_env("geocbf/PointMass3D-v0", "random", False, 2, native=False)
    for v in (shaped, plain):
        v.seed(0)
        v.reset()
    costs = 0
    for _ in range(400):  # full force outward: the unshielded mass leaves the ball and violates
        actions = np.ones((2, 3))
        (_, r_shaped, _, infos), (_, r_plain, _, _) = shaped.step(actions), plain.step(actions)
        cost = np.array([info["cost"] for info in infos])
        costs += cost.sum()
        np.testing.assert_allclose(r_shaped, (r_plain - 3.0 * cost) / 4.0, rtol=1e-5, atol=1e-6)
    assert costs > 50


def test_a_tiny_ppo_lagrangian_run_grows_its_multiplier_while_it_violates(tmp_path):
    config = TrainConfig(
        env_id="geocbf/PointMass3D-v0",
        algorithm="ppo-lagrangian",
        shielded=False,
        total_timesteps=4096,
        n_envs=4,
        net_arch=[8],
        checkpoint_every=0,
        lagrangian_lr=0.01,
        output=str(tmp_path),
        name="lag",
    )
    summary = train(config, progress_bar=False)
    assert summary["violations"] > 0 and summary["lagrange_multiplier"] > 0
    assert json.loads((tmp_path / "lag" / "summary.json").read_text())["lagrange_multiplier"] > 0
    with pytest.raises(ValueError, match="lagrangian_lr"):
        train(TrainConfig(algorithm="ppo-lagrangian", lagrangian_lr=-1.0, output=str(tmp_path)), progress_bar=False)
