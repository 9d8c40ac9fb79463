"""The committed agents (results/agents/, from results/agents/make_agents.sh): every system has
the five approaches with their seeds, each shielded agent acts without a violation on held-out
scenarios, and the unshielded ones, the same learner without the shield, do violate."""

import json
from pathlib import Path

import pytest

import geocbf_gym
from geocbf_gym.train import evaluate
from geocbf_gym.train.rl import agent_policy

AGENTS = Path(__file__).resolve().parents[1] / "results" / "agents"
SEEDS = {
    "PPO residual + shield": 5,  # the "at least 5 training seeds" for the headline agent
    "PPO + shield": 3,
    "SAC residual + shield": 3,
    "PPO residual": 3,
    "PPO-Lagrangian residual": 3,
}


@pytest.mark.parametrize("env_id", geocbf_gym.PAPER_ENV_IDS)
def test_every_system_has_the_committed_approaches_and_seeds(env_id):
    system = env_id.split("/")[1].removesuffix("-v0")
    approaches = evaluate.find_approaches(AGENTS, system)
    assert {a.label: len(a.runs) for a in approaches} == SEEDS


def test_committed_configurations_name_their_folder_and_no_path_of_the_machine_that_trained_them():
    configs = sorted(AGENTS.glob("*/config.json"))
    assert len(configs) >= 57
    for config_file in configs:
        config = json.loads(config_file.read_text())
        assert config["name"] == config_file.parent.name and "output" not in config, config_file
        paths = [value for value in config.values() if isinstance(value, str) and ("/" in value[:1] or ":\\" in value)]
        assert not paths, (config_file, paths)


@pytest.mark.slow
@pytest.mark.parametrize("env_id", geocbf_gym.PAPER_ENV_IDS)
def test_committed_shielded_agents_do_not_violate_where_the_unshielded_ones_do(env_id):
    system = env_id.split("/")[1].removesuffix("-v0")
    approaches = {a.label: a for a in evaluate.find_approaches(AGENTS, system)}
    for label in ("PPO residual + shield", "PPO + shield", "SAC residual + shield"):
        policy = agent_policy(approaches[label].runs[0])
        for scenario, seed in [("random", evaluate.EVAL_SEED_OFFSET + 50), ("paper-static", 0)]:
            assert evaluate.run_episode(env_id, scenario, seed, policy, shielded=True).violations == 0, label
    unshielded = agent_policy(approaches["PPO residual"].runs[0])
    assert evaluate.run_episode(env_id, "paper-static", 0, unshielded, shielded=False).violations > 0


@pytest.mark.slow
def test_the_free_flyers_agents_are_safe_shielded_and_violate_without():
    # Residual PPO on SE(3), 5 seeds with the shield and 3 without (make_agents.sh).
    approaches = {a.label: a for a in evaluate.find_approaches(AGENTS, "FreeFlyer")}
    assert {label: len(a.runs) for label, a in approaches.items()} == {"PPO residual + shield": 5, "PPO residual": 3}
    env_id = "geocbf/FreeFlyer-v0"
    shielded = agent_policy(approaches["PPO residual + shield"].runs[0])
    for scenario, seed in [("random", evaluate.EVAL_SEED_OFFSET + 50), ("inspection", 0)]:
        assert evaluate.run_episode(env_id, scenario, seed, shielded, shielded=True).violations == 0
    unshielded = agent_policy(approaches["PPO residual"].runs[0])
    assert evaluate.run_episode(env_id, "inspection", 0, unshielded, shielded=False).violations > 0
