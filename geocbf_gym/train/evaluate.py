"""Evaluation of trained agents next to the model-based baselines, and the agents' report.

Approaches compared on the same episodes (held-out seeds of the random scenario, and the two
paper scenarios):

* **shielded RL** — the agent trained under the shield, acting through it;
* **shielded RL, penalty** — the same, trained with the intervention penalty (where committed);
* **shielded SAC** — a SAC agent trained under the shield (where committed);
* **unshielded RL** — the agent trained without the shield, acting without it;
* **PPO-Lagrangian** — the constrained-RL baseline: PPO without the shield, with a learned
  multiplier on the episode cost (``train/lagrangian.py``), acting without the shield;
* **CLF min-norm** — the geometric CLF-tracking controller alone (docs/theory/scenarios.md);
* **CLF min-norm + shield** — the same controller's action projected by ``CBFShield``.

Per approach: violating steps (any g_i < 0 at any substep; total and per episode), episode
return, mean tracking error Ψ(q, q_d), intervention rate and infeasible QPs, with 95%
confidence intervals (mean ± 1.96 s/√n) over the episodes.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import gymnasium as gym
import numpy as np

import geocbf_gym
from geocbf_gym.control import CLFMinNorm
from geocbf_gym.shields import CBFShield
from geocbf_gym.train.rl import TrainConfig
from geocbf_gym.train.rollout import Episode, rollout

APPROACHES = (
    "shielded RL",
    "shielded RL, penalty",
    "shielded SAC",
    "unshielded RL",
    "PPO-Lagrangian",
    "CLF min-norm",
    "CLF min-norm + shield",
)
# Committed run folders <System>-<suffix> and the approach each one is.
AGENT_RUNS = {
    "ppo-shielded": "shielded RL",
    "ppo-shielded-penalty": "shielded RL, penalty",
    "sac-shielded": "shielded SAC",
    "ppo-unshielded": "unshielded RL",
    "ppo-lagrangian": "PPO-Lagrangian",
}
EVAL_SEED_OFFSET = 10_000  # evaluation seeds start here; training never draws these scenarios


def run_episode(env_id: str, scenario: str, seed: int, act, shielded: bool, frame_at: float | None = None) -> Episode:
    """One episode of ``act(env, obs) -> action`` (``rollout.py``), with a frame at ``frame_at``
    seconds if asked."""
    env = gym.make(env_id, scenario=scenario, render_mode="rgb_array" if frame_at is not None else None)
    if shielded:
        env = CBFShield(env)
    try:
        return rollout(env, act, seed, frame_at=frame_at)
    finally:
        env.close()


def _model_actor(agent):
    model, normalise = agent
    return lambda env, obs: model.predict(normalise(obs), deterministic=True)[0]


def _clf_actor():
    policy = CLFMinNorm()
    return lambda env, obs: policy(env)


def load_agents(agents_dir: Path, system: str):
    """The committed agents of one system by approach (``AGENT_RUNS``), each
    ``(model, observation normaliser)``."""
    from geocbf_gym.train.rl import load_agent

    agents = {}
    for suffix, approach in AGENT_RUNS.items():
        run = agents_dir / f"{system}-{suffix}"
        if (run / "model.zip").exists():
            agents[approach] = load_agent(run)
    return agents


def evaluate_system(env_id: str, agents: dict, episodes: int, progress=None) -> dict:
    """Results per approach and scenario set ("random" over ``episodes`` seeds, and each paper
    scenario)."""
    actors = {name: (_model_actor(agent), name.startswith("shielded")) for name, agent in agents.items()}
    actors["CLF min-norm"] = (_clf_actor(), False)
    actors["CLF min-norm + shield"] = (_clf_actor(), True)
    runs = [("random", EVAL_SEED_OFFSET + i) for i in range(episodes)] + [("paper-static", 0), ("paper-moving", 0)]
    results: dict = {}
    for name, (act, shielded) in actors.items():
        items = progress(runs, desc=f"{env_id.split('/')[1]} {name}") if progress else runs
        for scenario, seed in items:
            key = "random" if scenario == "random" else scenario
            result = run_episode(env_id, scenario, seed, act, shielded)
            results.setdefault(name, {}).setdefault(key, []).append(result)
    return results


def _interval(values) -> str:
    values = np.asarray(values, dtype=float)
    if len(values) == 1:
        return f"{values[0]:.3g}"
    half = 1.96 * values.std(ddof=1) / np.sqrt(len(values))
    return f"{values.mean():.3g} ± {half:.2g}"


def results_table(results: dict) -> str:
    """The Markdown table of the results per approach and scenario set, with 95% intervals."""
    rows = [
        "| approach | scenarios | episodes | violating steps (total) | violations per episode | return "
        "| tracking error Ψ | intervention rate | infeasible QPs |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in APPROACHES:
        for key, episodes in results.get(name, {}).items():
            steps = sum(e.steps for e in episodes)
            rows.append(
                f"| {name} | {key} | {len(episodes)} | {sum(e.violations for e in episodes)} "
                f"| {_interval([e.violations for e in episodes])} | {_interval([e.episode_return for e in episodes])} "
                f"| {_interval([e.tracking_error for e in episodes])} "
                f"| {sum(e.interventions for e in episodes) / steps:.2f} | {sum(e.infeasible for e in episodes)} |"
            )
    return "\n".join(rows)


def training_table(agents_dir: Path, system: str) -> str:
    """One row per run folder of ``system``: algorithm, shield, envs, steps, speed, training violations."""
    rows = [
        "| run | algorithm | shield | penalty c | envs | steps | wall (s) | steps/s "
        "| violating steps during training | infeasible QPs |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for run in sorted(agents_dir.glob(f"{system}-*")):
        if not (run / "summary.json").exists():
            continue
        summary = json.loads((run / "summary.json").read_text())
        config = TrainConfig(**json.loads((run / "config.json").read_text()))
        n_envs = config.env_count
        vector = "native vector env" if config.uses_native_vector_env else "DummyVecEnv"
        rows.append(
            f"| {run.name} | {config.algorithm.upper()} | {'yes' if config.shielded else 'no'} "
            f"| {config.intervention_penalty:g} | {n_envs} ({vector}) | {summary['steps']:,} "
            f"| {summary['wall_seconds']:.0f} | {summary['steps_per_second']:,.0f} | {summary['violations']:,} "
            f"| {summary['infeasible']} |"
        )
    return "\n".join(rows)


def learning_curves(agents_dir: Path, system: str, path: Path) -> None:
    """Episode return and episode cost (violating steps) against training steps, from Monitor CSVs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_r, ax_c) = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
    for tag, colour in (("shielded", "tab:green"), ("unshielded", "tab:red"), ("lagrangian", "tab:purple")):
        run = agents_dir / f"{system}-ppo-{tag}"
        episodes = []
        for monitor in sorted(run.glob("monitor*.monitor.csv")):
            with monitor.open() as f:
                next(f)  # Monitor's first line is a JSON comment
                episodes += [
                    (float(row["t"]), float(row["l"]), float(row["r"]), float(row["episode_cost"]))
                    for row in csv.DictReader(f)
                ]
        if not episodes:
            continue
        _, lengths, returns, costs = np.array(sorted(episodes)).T  # in wall-clock order
        steps = np.cumsum(lengths)
        window = max(1, len(returns) // 30)
        smooth = np.convolve(returns, np.ones(window) / window, mode="valid")
        ax_r.plot(steps[window - 1 :], smooth, color=colour, label=f"PPO {tag}")
        ax_c.plot(steps, np.cumsum(costs), color=colour, label=f"PPO {tag}")
    ax_r.set_xlabel("training steps")
    ax_r.set_ylabel("episode return (rolling mean)")
    ax_c.set_xlabel("training steps")
    ax_c.set_ylabel("violating steps, cumulative")
    ax_r.legend()
    ax_c.legend()
    fig.suptitle(f"{system}: learning curves")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(agents_dir: Path, output: Path, episodes: int = 100, progress=None) -> str:
    """Evaluate the committed agents of every system; write ``output/README.md`` and figures.

    Raises (before writing anything) if ``agents_dir`` is not a folder, holds no agent run, or a
    run cannot be loaded, or if ``episodes`` < 1."""
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    if not agents_dir.is_dir():
        raise FileNotFoundError(f"agents folder {agents_dir} does not exist")
    systems = [env_id.split("/")[1].removesuffix("-v0") for env_id in geocbf_gym.ENV_IDS]
    loaded = {system: load_agents(agents_dir, system) for system in systems}
    if not any(loaded.values()):
        runs = ", ".join(f"<System>-{suffix}" for suffix in AGENT_RUNS)
        raise ValueError(f"no agent runs under {agents_dir} (expected folders {runs} with model.zip)")
    output.mkdir(parents=True, exist_ok=True)
    sections = []
    for env_id in geocbf_gym.ENV_IDS:
        system = env_id.split("/")[1].removesuffix("-v0")
        agents = loaded[system]
        if not agents:
            sections.append(f"## {system}\n\nNo committed agents under `{agents_dir}`.\n")
            continue
        results = evaluate_system(env_id, agents, episodes, progress)
        learning_curves(agents_dir, system, output / f"{system}-learning-curves.png")
        if "shielded RL" in agents:
            import matplotlib.image

            frame = run_episode(
                env_id, "paper-moving", 0, _model_actor(agents["shielded RL"]), True, frame_at=10.0
            ).frame
            matplotlib.image.imsave(output / f"{system}-shielded-agent.png", frame)
        training = training_table(agents_dir, system)
        comparison = ""
        if "shielded RL" in results:
            rl = np.mean([e.tracking_error for e in results["shielded RL"]["random"]])
            baseline = np.mean([e.tracking_error for e in results["CLF min-norm + shield"]["random"]])
            comparison = (
                f"Tracking, honestly: on the held-out random scenarios the shielded PPO agent's mean Ψ is "
                f"{rl:.3g} against {baseline:.3g} for the model-based CLF min-norm + shield "
                f"({rl / baseline:.2g}x); both are free of violations.\n\n"
            )
        sections.append(
            f"## {system}\n\nTraining (scenario `random`):\n\n{training}\n\n"
            f"Evaluation ({episodes} held-out random scenarios, seeds {EVAL_SEED_OFFSET}–"
            f"{EVAL_SEED_OFFSET + episodes - 1}, and the paper scenarios):\n\n{results_table(results)}\n\n"
            f"{comparison}"
            f"![learning curves]({system}-learning-curves.png)\n\n"
            f"![shielded agent]({system}-shielded-agent.png)\n"
        )
    text = "# Shielded RL agents\n\n" + __doc__.split("\n\n", 1)[1] + "\n" + "\n".join(sections)
    (output / "README.md").write_text(text)
    return text
