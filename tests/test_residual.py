"""Residual policies (train/residual.py): a zero residual is the CLF controller, the proposal is
the documented map, the shield still sees and corrects the whole proposal, and training and
evaluation apply the same map."""

import gymnasium as gym
import numpy as np
import pytest

import geocbf_gym
from geocbf_gym.control import CLFMinNorm
from geocbf_gym.shields import CBFShield
from geocbf_gym.train.residual import ResidualAction, ResidualPolicy
from geocbf_gym.train.rl import TrainConfig, agent_policy, load_agent, train
from geocbf_gym.train.rollout import rollout


@pytest.mark.parametrize("env_id", geocbf_gym.PAPER_ENV_IDS)
def test_a_zero_residual_is_the_clf_controller_through_the_shield(env_id):
    clf = CLFMinNorm()
    controller = rollout(CBFShield(gym.make(env_id, scenario="random")), lambda env, obs: clf(env), 10_003)
    residual = ResidualAction(CBFShield(gym.make(env_id, scenario="random")), 0.3)
    zero = rollout(residual, lambda env, obs: np.zeros(3), 10_003)
    assert zero == controller and zero.violations == 0


def test_the_proposal_is_the_clipped_sum_and_the_shield_sees_it_whole():
    env = ResidualAction(CBFShield(gym.make("geocbf/PointMass3D-v0", scenario="paper-static")), 0.5)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    corrected = 0
    for _ in range(300):
        a = rng.uniform(-1, 1, size=3)
        expected = np.clip(CLFMinNorm()(env) + 0.5 * a, -1.0, 1.0)
        _, _, _, _, info = env.step(a)
        limit = env.unwrapped.action_limit
        np.testing.assert_allclose(info["shield"]["u_proposed"], limit * expected, rtol=0, atol=1e-12 * limit)
        assert not info["violation"]
        corrected += info["shield"]["intervened"]
    assert corrected > 0  # the shield corrected residual proposals, not only passed them


@pytest.mark.parametrize("scale", [0.0, -0.1, 2.5, float("nan"), "0.3", True])
def test_bad_scales_are_rejected(scale):
    with pytest.raises(ValueError, match="residual scale"):
        ResidualPolicy(scale)


def test_a_residual_run_trains_and_evaluates_through_the_same_map(tmp_path):
    config = TrainConfig(
        env_id="geocbf/SphericalPendulum-v0",
        residual_scale=0.2,
        total_timesteps=512,
        n_envs=2,
        net_arch=[8],
        checkpoint_every=0,
        output=str(tmp_path),
        name="residual",
    )
    summary = train(config, progress_bar=False)
    assert summary["violations"] == 0 and summary["steps"] >= 512
    policy = agent_policy(tmp_path / "residual")
    env = CBFShield(gym.make("geocbf/SphericalPendulum-v0", scenario="random"))
    model, normalise = load_agent(tmp_path / "residual")
    obs, _ = env.reset(seed=10_000)
    learner = model.predict(normalise(obs), deterministic=True)[0]
    expected = np.clip(CLFMinNorm()(env) + 0.2 * learner.astype(float), -1, 1)
    np.testing.assert_array_equal(policy(env, obs), expected)


def test_residual_configurations_are_checked():
    with pytest.raises(ValueError, match="residual_scale"):
        TrainConfig(residual_scale=3.0).validate()
    with pytest.raises(ValueError, match="single envs"):
        TrainConfig(residual_scale=0.2, vectorization="native").validate()
    with pytest.raises(ValueError, match="single envs"):
        TrainConfig(residual_scale=0.2, n_envs=32).validate()  # "auto" picks native from 16 envs
    TrainConfig(residual_scale=0.2, n_envs=32, vectorization="dummy").validate()
