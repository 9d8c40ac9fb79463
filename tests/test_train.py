"""Training, evaluation and the command line (tiny runs; the committed agents come from
``geocbf train`` with the defaults of results/agents/*/config.json)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from geocbf_gym.train import evaluate
from geocbf_gym.train.cli import build_parser
from geocbf_gym.train.rl import TrainConfig, train


def _tiny(tmp_path, **overrides):
    config = TrainConfig(
        env_id="geocbf/PointMass3D-v0",
        scenario="random",
        total_timesteps=512,
        n_envs=2,
        net_arch=[8],
        checkpoint_every=256,
        output=str(tmp_path),
        name="tiny",
        **overrides,
    )
    return train(config, progress_bar=False)


def test_tiny_shielded_training_run_records_zero_violations_and_writes_its_files(tmp_path):
    summary = _tiny(tmp_path)
    run = tmp_path / "tiny"
    assert summary["violations"] == 0 and summary["steps"] >= 512
    for name in ("config.json", "summary.json", "model.zip", "vecnormalize.pkl", "monitor_0.monitor.csv"):
        assert (run / name).exists(), name
    assert list((run / "checkpoints").glob("*.zip"))
    assert list((run / "tensorboard").rglob("events.out.tfevents.*"))
    assert json.loads((run / "config.json").read_text())["shielded"] is True


def test_the_same_policy_unshielded_does_violate(tmp_path):
    # The contrast that makes the zero above mean something: a random-initialised policy without
    # the shield leaves the keep-in ball within a few hundred steps.
    summary = _tiny(tmp_path, shielded=False)
    assert summary["violations"] > 0


def test_intervention_penalty_lowers_the_reward_by_the_documented_term(tmp_path):
    from geocbf_gym.train.rl import make_env

    envs = [make_env("geocbf/PointMass3D-v0", "paper-static", True, penalty) for penalty in (0.0, 2.0)]
    for env in envs:
        env.reset(seed=0)
    toward = -np.array([1.5, 0.0, 1.1]) / np.linalg.norm([1.5, 0.0, 1.1])
    for _ in range(60):
        (_, r0, *_, info), (_, r1, *_) = (env.step(toward) for env in envs)
        limit = envs[0].unwrapped.action_limit
        assert r1 == pytest.approx(r0 - 2.0 * (info["shield"]["correction"] / limit) ** 2, rel=1e-12, abs=1e-15)


def test_evaluation_is_reproducible_for_a_fixed_seed(tmp_path):
    from geocbf_gym.train.rl import load_agent

    _tiny(tmp_path)
    act = evaluate._model_actor(load_agent(tmp_path / "tiny"))
    first, _ = evaluate.run_episode("geocbf/PointMass3D-v0", "random", 10_001, act, shielded=True)
    again, _ = evaluate.run_episode("geocbf/PointMass3D-v0", "random", 10_001, act, shielded=True)
    assert first == again and first.violations == 0


def test_invalid_training_configuration_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="algorithm"):
        train(TrainConfig(algorithm="dqn", output=str(tmp_path)), progress_bar=False)
    with pytest.raises(ValueError, match="env_id"):
        train(TrainConfig(env_id="CartPole-v1", output=str(tmp_path)), progress_bar=False)


@pytest.mark.parametrize("command", ["demo", "reproduce", "safety", "train", "evaluate", "report"])
def test_every_subcommand_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args([command, "--help"])
    assert exit_info.value.code == 0
    assert "usage: geocbf" in capsys.readouterr().out


def test_module_entry_point_runs():
    result = subprocess.run([sys.executable, "-m", "geocbf_gym", "--help"], capture_output=True, text=True, check=True)
    assert "reproduce" in result.stdout


def test_learning_curves_are_drawn_from_the_monitor_files(tmp_path):
    import matplotlib.image

    config = TrainConfig(
        env_id="geocbf/PointMass3D-v0",
        total_timesteps=2048,
        n_envs=2,
        net_arch=[8],
        checkpoint_every=0,
        output=str(tmp_path),
        name="PointMass3D-ppo-shielded",
    )
    train(config, progress_bar=False)
    figure = tmp_path / "curves.png"
    evaluate.learning_curves(tmp_path, "PointMass3D", figure)
    image = matplotlib.image.imread(figure)
    assert image.shape[0] > 200 and image.shape[1] > 600
    assert len(list(tmp_path.glob("PointMass3D-ppo-shielded/monitor_*.monitor.csv"))) == 2
