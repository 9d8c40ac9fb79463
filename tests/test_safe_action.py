"""PPO trained on the safe action (``train/safe_action.py``): the rollout holds what the shield
let through, in the learner's units, with that action's log-probability under the policy that
collected it; where the shield did not intervene, the sampled action as it was."""

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.vec_env import VecNormalize

from geocbf_gym.train.rl import TrainConfig, make_vec_env, train
from geocbf_gym.train.safe_action import SafeActionLearning
from geocbf_gym.train.sb3_vector import CORRECTION_KEY


class _Record(BaseCallback):
    """Each step's sampled actions (before the safe-action callback changes them) and reports."""

    def __init__(self) -> None:
        super().__init__()
        self.sampled, self.reports, self.corrections = [], [], []

    def _on_step(self) -> bool:
        self.sampled.append(self.locals["actions"].copy())
        self.reports.append([dict(info["shield"]) for info in self.locals["infos"]])
        self.corrections.append([info.get(CORRECTION_KEY) for info in self.locals["infos"]])
        return True


def _rollout(learn_from: str, residual_scale: float = 0.0, native: bool = False):
    """One PPO rollout of 64 steps of 4 point-mass envs (random scenarios) from an untrained
    policy with std 1 (so the shield corrects often): the buffer, the recorder and the model."""
    venv = make_vec_env(
        "geocbf/PointMass3D-v0",
        "random",
        True,
        4,
        native=native,
        residual_scale=residual_scale,
        record_corrections=learn_from == "safe",
    )
    venv.seed(3)
    venv = VecNormalize(venv, norm_obs=True, norm_reward=True)
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, seed=3, device="cpu", policy_kwargs={"net_arch": [8]})
    recorder = _Record()
    callbacks = [recorder] + ([SafeActionLearning(residual_scale)] if learn_from == "safe" else [])
    _, callback = model._setup_learn(256, CallbackList(callbacks))
    callback.on_training_start(locals(), globals())
    assert model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=64)
    return model.rollout_buffer, recorder, model, venv


@pytest.mark.parametrize("native", [False, True])
def test_the_rollout_holds_the_safe_action_and_its_log_probability(native):
    buffer, recorder, model, venv = _rollout("safe", native=native)
    limits = np.array(venv.get_attr("action_limit"), dtype=float)  # one bound per env (a number each)
    stored = buffer.actions  # (steps, envs, m)
    replaced = kept = 0
    for t, (sampled, reports) in enumerate(zip(recorder.sampled, recorder.reports)):
        for i, report in enumerate(reports):
            if report["intervened"]:
                # Without a residual the stored action is the safe input in action units.
                np.testing.assert_allclose(stored[t, i], report["u_safe"] / limits[i], rtol=0, atol=1e-6)
                replaced += 1
            else:
                np.testing.assert_array_equal(stored[t, i], sampled[i].astype(np.float32))
                kept += 1
    assert replaced > 20 and kept > 20  # both cases were met (41 and 215 at these seeds)
    # The stored log-probabilities are those of the stored actions under the collecting policy.
    with torch.no_grad():
        for t in range(buffer.buffer_size):
            observation = torch.as_tensor(buffer.observations[t])
            _, log_prob, _ = model.policy.evaluate_actions(observation, torch.as_tensor(stored[t]))
            np.testing.assert_allclose(buffer.log_probs[t], log_prob.numpy(), rtol=1e-5, atol=1e-5)


def test_by_default_the_rollout_holds_the_proposal_not_the_safe_action():
    # The test above would fail on the default learner: its intervened steps store the sample.
    buffer, recorder, _, venv = _rollout("proposal")
    limits = np.array(venv.get_attr("action_limit"), dtype=float)
    far = 0
    for t, (sampled, reports) in enumerate(zip(recorder.sampled, recorder.reports)):
        for i, report in enumerate(reports):
            np.testing.assert_array_equal(buffer.actions[t, i], sampled[i].astype(np.float32))
            far += report["intervened"] and np.max(np.abs(buffer.actions[t, i] - report["u_safe"] / limits[i])) > 1e-3
    assert far > 20


def test_a_residual_learner_stores_its_action_moved_by_the_correction_over_the_scale():
    scale = 0.5
    buffer, recorder, _, _ = _rollout("safe", residual_scale=scale)
    replaced = 0
    for t, (sampled, corrections) in enumerate(zip(recorder.sampled, recorder.corrections)):
        for i, correction in enumerate(corrections):
            expected = sampled[i] if not correction.any() else np.clip(sampled[i], -1, 1) + correction / scale
            replaced += bool(correction.any())
            np.testing.assert_allclose(buffer.actions[t, i], expected, rtol=0, atol=1e-6)
    assert replaced > 20


def test_a_shielded_ppo_run_learns_from_the_safe_action_with_zero_violations(tmp_path):
    config = TrainConfig(
        env_id="geocbf/PointMass3D-v0",
        total_timesteps=512,
        n_envs=2,
        net_arch=[8],
        checkpoint_every=0,
        learn_from="safe",
        output=str(tmp_path),
        name="safe",
    )
    summary = train(config, progress_bar=False)
    assert summary["violations"] == 0 and summary["interventions"] > 0


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"learn_from": "shield"}, "learn_from must be one of"),
        ({"learn_from": "safe", "shielded": False}, "needs a shielded PPO run"),
        ({"learn_from": "safe", "algorithm": "sac"}, "needs a shielded PPO run"),
    ],
)
def test_learning_from_the_safe_action_is_refused_where_there_is_none(tmp_path, overrides, message):
    with pytest.raises(ValueError, match=message):
        train(TrainConfig(output=str(tmp_path), **overrides), progress_bar=False)
    assert not any(tmp_path.iterdir())  # refused before anything was written


def test_a_sweep_and_the_evaluation_keep_safe_action_learners_apart():
    from geocbf_gym.train import evaluate, sweep

    base = TrainConfig(learn_from="safe", residual_scale=0.5)
    (config,) = sweep.grid(base, ["geocbf/Pendulum3D-v0"], ["ppo"], "on", [2])
    assert config.name == "Pendulum3D-ppo-residual-safe-action-shielded-s2"
    assert evaluate._label(config) == "PPO residual on safe actions + shield"
    assert evaluate._label(TrainConfig(residual_scale=0.5)) == "PPO residual + shield"
