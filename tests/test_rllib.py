"""RLlib through the geocbf env creator (train/rllib.py): the creator's configs, and RLlib PPO
trained a couple of iterations under the shield with zero violations, where the same run
without the shield violates.

The RLlib runs need ``ray[rllib]`` (the ``rllib`` extra, which pins gymnasium 1.2.2); they are
skipped where it is not installed, except when ``GEOCBF_REQUIRE_RLLIB`` is set (``.ci/run``'s
gymnasium-1.2.2 environment), where a missing RLlib is a failure."""

import os
import pickle

import gymnasium as gym
import pytest

import geocbf_gym
from geocbf_gym.shields import CBFShield, VectorCBFShield
from geocbf_gym.train import rllib as geocbf_rllib


def test_the_creator_builds_single_and_vector_envs_shielded_or_not():
    config = {"env_id": "geocbf/PointMass3D-v0", "scenario": "paper-moving", "control_period": 0.01}
    env = geocbf_rllib.make_env(config)
    assert isinstance(env, CBFShield) and env.unwrapped.control_period == 0.01
    assert env.unwrapped.scenario.name == "paper-moving"
    assert not isinstance(geocbf_rllib.make_env(config | {"shielded": False}), CBFShield)
    assert geocbf_rllib.make_env(config | {"shield": {"use_clf": True}}).use_clf
    envs = geocbf_rllib.make_env(config | {"num_envs": 3})  # RLlib's vector_entry_point mode
    assert isinstance(envs, VectorCBFShield) and envs.num_envs == 3
    assert not isinstance(geocbf_rllib.make_env(config | {"num_envs": 2, "shielded": False}), gym.vector.VectorWrapper)
    # RLlib ships the creator and its config to every worker
    creator, copied = pickle.loads(pickle.dumps((geocbf_rllib.make_env, config)))
    assert creator is geocbf_rllib.make_env and copied == config


@pytest.mark.parametrize(
    "config, message",
    [
        ({}, "env_id"),
        ({"env_id": "CartPole-v1"}, "env_id"),
        ({"env_id": geocbf_gym.PAPER_ENV_IDS[0], "shielded": "yes"}, "shielded"),
        ({"env_id": geocbf_gym.PAPER_ENV_IDS[0], "shield": ["use_clf"]}, "shield"),
        ({"env_id": geocbf_gym.PAPER_ENV_IDS[0], "scenario": "nowhere"}, "scenario"),
        # Each of these was a TypeError or AttributeError, or was accepted (issue: the creator's configs).
        (None, "env_config must be a dict"),
        ({"env_id": geocbf_gym.PAPER_ENV_IDS[0], "shield": {"gama": 1.0}}, r"env_config\['shield'\] has \['gama'\]"),
        ({"env_id": geocbf_gym.PAPER_ENV_IDS[0], "num_envs": 2, "shield": {"backend": "cvxpy"}}, "backend"),
        ({"env_id": geocbf_gym.PAPER_ENV_IDS[0], "shield": {"use_clf": "yes"}}, r"env_config\['shield'\]"),
        ({"env_id": geocbf_gym.PAPER_ENV_IDS[0], "wind": 3.0}, r"env_config \(the env's keywords\).*wind"),
        ({"env_id": geocbf_gym.PAPER_ENV_IDS[0], "num_envs": 2, "max_episode_steps": 10}, "max_episode_steps"),
        ({"env_id": geocbf_gym.PAPER_ENV_IDS[0], "num_envs": 2, "vectorization_mode": "sync"}, "vectorization_mode"),
        ({"env_id": geocbf_gym.PAPER_ENV_IDS[0], "shield": []}, "shield"),
        ({"env_id": geocbf_gym.PAPER_ENV_IDS[0], "shield": 0}, "shield"),
        ({"env_id": geocbf_gym.PAPER_ENV_IDS[0], "shielded": False, "shield": {"gamma": -5}}, "shielded=False"),
    ],
)
def test_bad_env_configs_are_rejected_by_name(config, message):
    with pytest.raises(ValueError, match=message):
        geocbf_rllib.make_env(config)


def test_the_violation_callback_names_the_extra_it_needs_without_rllib(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def without_rllib(name, *args, **kwargs):
        if name.startswith("ray.rllib"):
            raise ModuleNotFoundError("No module named 'tree'")
        return real_import(name, *args, **kwargs)

    monkeypatch.delitem(geocbf_rllib.__dict__, "ViolationCallback", raising=False)
    monkeypatch.setattr(builtins, "__import__", without_rllib)
    with pytest.raises(ImportError, match=r"pip install -e '\.\[rllib\]'"):
        geocbf_rllib.ViolationCallback  # noqa: B018  (the attribute access builds the class)


def _require_rllib():
    if os.environ.get("GEOCBF_REQUIRE_RLLIB"):
        import ray.rllib  # noqa: F401  (a missing RLlib fails here)
    else:
        pytest.importorskip("ray.rllib", reason="needs the rllib extra (ray[rllib], gymnasium 1.2.2)")


@pytest.fixture(scope="module")
def local_ray():
    _require_rllib()
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def _train_ppo(env_config: dict, iterations: int, vector: bool) -> dict:
    from ray.rllib.algorithms.ppo import PPOConfig

    config = (
        PPOConfig()
        .environment(env=geocbf_rllib.register(), env_config=env_config)
        .env_runners(
            num_env_runners=1,  # one remote worker: the creator and the callback cross a process
            num_envs_per_env_runner=4,
            gym_env_vectorize_mode="vector_entry_point" if vector else "sync",
        )
        .training(train_batch_size_per_learner=512, minibatch_size=128, num_epochs=2)
        .callbacks(geocbf_rllib.ViolationCallback)
        .debugging(seed=0)
    )
    algo = config.build_algo()
    try:
        for _ in range(iterations):
            result = algo.train()
    finally:
        algo.stop()
    return result["env_runners"]


@pytest.mark.slow  # RLlib on a local Ray instance
@pytest.mark.parametrize("vector", [True, False], ids=["native-vector-env", "sync-vector-env"])
def test_rllib_ppo_trains_through_the_shield_with_zero_violations(local_ray, vector):
    env_config = {"env_id": "geocbf/PointMass3D-v0", "scenario": "paper-static"}
    shielded = _train_ppo(env_config, iterations=2, vector=vector)
    assert shielded["geocbf/steps"] == shielded["num_env_steps_sampled_lifetime"] == 1024
    assert shielded["geocbf/violations"] == 0
    assert shielded["geocbf/interventions"] > 0  # the shield had work to do
    if not vector:
        return
    # The same run without the shield violates: the zero above is the shield's doing.
    unshielded = _train_ppo(env_config | {"shielded": False}, iterations=2, vector=vector)
    assert unshielded["geocbf/steps"] == 1024 and unshielded["geocbf/violations"] > 0
