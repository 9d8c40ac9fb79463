"""Evaluation of trained agents over their training seeds, next to the model-based baselines.

An *approach* is one training configuration run with several seeds: the run folders
``<System>-<variant>-s<seed>`` under the agents folder (any depth), as ``geocbf sweep`` names
them, grouped by ``<variant>``.  Its label says what the agent is and how it acts:

* the algorithm (``PPO``, ``SAC``, ``PPO-Lagrangian``: PPO with a learned multiplier on the
  episode cost, the constrained-RL baseline, ``train/lagrangian.py``);
* ``residual`` — it learned a correction to the CLF controller (``train/residual.py``);
* ``on safe actions`` — its rollouts held the actions the shield let through, not those it
  proposed (``train/safe_action.py``);
* ``+ shield`` — it was trained, and acts, through ``CBFShield``; without it, it acts alone.

The baselines are the geometric CLF-tracking controller alone (**CLF min-norm**) and with its
action projected by the shield (**CLF min-norm + shield**).

Every approach runs the same episodes: held-out seeds of the random scenario (from
``EVAL_SEED_OFFSET`` on; training never draws them) and the named scenarios (the paper's two;
the free flyer's inspection).  An actor's episodes of one scenario run at once in one native
vector env (``batch_episodes``: sub-env i is the single env with its seed, and an agent acts on
the batch as SB3's batched ``predict`` does, docs/guides/training.md).  Per approach: violating
steps (any g_i < 0 at any substep), episode return, mean tracking error Ψ(q, q_d), intervention
rate (the share of steps in which the shield changed the action), the active rows (the share of
steps in which each QP row was at its bound: ``cbf:i`` region i's barrier, ``energy`` the
kinetic-energy cap, ``u_max:k``/``u_min:k`` input k's bounds; rows are often active together,
and a row can be active where the proposal already met it, so the shares neither add up to the
intervention rate nor are bounded by it) and infeasible QPs.  The spread that matters for a
learner is the one over training seeds, so an agent's figure is the mean over its seeds of each
seed's mean over the episodes, with a 95% Student-t interval over the seeds; a baseline (one
deterministic controller) gets the interval over the episodes.  Against **CLF min-norm +
shield** each agent's return is also compared pairwise, episode by episode, with the interval
over seeds.
"""

from __future__ import annotations

import collections
import concurrent.futures
import csv
import dataclasses
import itertools
import json
import multiprocessing
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

import geocbf_gym
from geocbf_gym.control import CLFMinNorm
from geocbf_gym.shields import CBFShield, VectorCBFShield
from geocbf_gym.train.rl import TrainConfig
from geocbf_gym.train.rollout import Episode, Policy, rollout, rollouts

__all__ = [
    "EVAL_SEED_OFFSET",
    "Approach",
    "batch_episodes",
    "evaluate_system",
    "find_approaches",
    "main",
    "run_episode",
    "submit_actors",
]

EVAL_SEED_OFFSET = 10_000  # evaluation seeds start here; training never draws these scenarios
BASELINE = "CLF min-norm + shield"  # what the agents' returns are compared with, pairwise
_ALGORITHM_LABELS = {"ppo": "PPO", "sac": "SAC", "ppo-lagrangian": "PPO-Lagrangian"}
_RUN_NAME = re.compile(r"^(?P<system>[A-Za-z0-9]+)-(?P<variant>.+)-s(?P<seed>\d+)$")
# Two-sided 95% Student-t quantiles t(0.975, ν) for ν = 1..30 degrees of freedom; beyond 30 the
# ν = 30 value is used (4% above the normal's 1.96: slightly conservative, never optimistic).
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228)
_T975 += (2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086)
_T975 += (2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


@dataclass(frozen=True)
class Approach:
    """One approach (module docstring): its label, whether it acts through the shield, and its
    runs' folders by seed (none for a baseline)."""

    label: str
    shielded: bool
    runs: dict[int, Path]
    config: TrainConfig | None = None  # the seed-independent part, from the first run


def run_episode(env_id: str, scenario: str, seed: int, act: Policy, shielded: bool, frame_at: float | None = None):
    """One episode of ``act(env, obs) -> action`` (``rollout.py``), with a frame at ``frame_at``
    seconds if asked."""
    env = gym.make(env_id, scenario=scenario, render_mode="rgb_array" if frame_at is not None else None)
    if shielded:
        env = CBFShield(env)
    try:
        return rollout(env, act, seed, frame_at=frame_at)
    finally:
        env.close()


def _clf_actor() -> Policy:
    return CLFMinNorm()


def _label(config: TrainConfig) -> str:
    label = _ALGORITHM_LABELS[config.algorithm] + (" residual" if config.residual_scale else "")
    label += " on safe actions" if config.learn_from == "safe" else ""  # train/safe_action.py
    return label + (" + shield" if config.shielded else "")


_SUMMARY_KEYS = ("steps", "wall_seconds", "steps_per_second", "violations", "infeasible")


def read_run_config(run: Path, env_id: str) -> TrainConfig:
    """The training configuration of the run folder ``run``, checked (module docstring): a
    finished run of ``env_id`` whose ``config.json`` is a valid configuration and whose
    ``summary.json`` has the numbers the report reads; a ValueError or FileNotFoundError names
    the file otherwise."""
    config_file, summary_file = run / "config.json", run / "summary.json"
    if not (run / "model.zip").exists():
        raise FileNotFoundError(
            f"{run} has a config.json but no model.zip: an unfinished or interrupted run (finish it or remove it; "
            "evaluating without it would drop its seed)"
        )
    try:
        data = json.loads(config_file.read_text())
    except ValueError as exc:
        raise ValueError(f"{config_file} is not valid JSON ({exc})") from None
    fields = {field.name for field in dataclasses.fields(TrainConfig)}
    if not isinstance(data, dict) or not set(data) <= fields:
        unknown = sorted(set(data) - fields) if isinstance(data, dict) else type(data).__name__
        raise ValueError(f"{config_file} is not a training configuration (unexpected: {unknown})")
    try:
        config = TrainConfig(**data)
        config.validate()
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{config_file}: {exc}") from None
    if config.env_id != env_id:
        raise ValueError(f"{config_file} trained {config.env_id}, but the folder name {run.name} says {env_id}")
    if not summary_file.exists():
        raise FileNotFoundError(f"{summary_file} is missing: the run did not finish")
    try:
        summary = json.loads(summary_file.read_text())
        numbers = all(isinstance(summary[key], (int, float)) for key in _SUMMARY_KEYS)
    except (ValueError, KeyError, TypeError):
        numbers = False
    if not numbers:
        raise ValueError(f"{summary_file} is not a training summary (it needs the numbers {list(_SUMMARY_KEYS)})")
    return config


def find_approaches(agents_dir: Path, system: str) -> list[Approach]:
    """The approaches of ``system`` under ``agents_dir``: its run folders (``config.json``, at any
    depth; each checked by :func:`read_run_config`) grouped by variant, shielded ones first and
    residual learners before plain ones.  Two runs of one variant and seed, or runs of one
    variant whose configurations differ in more than the seed, are a ValueError naming them
    (they would be averaged as if they were one approach); two variants of one label (say two
    residual scales) are labelled with their variants too."""
    env_id = f"geocbf/{system}-v0"
    groups: dict[str, dict[int, Path]] = {}
    for config_file in sorted(Path(agents_dir).glob("**/config.json")):
        run = config_file.parent
        match = _RUN_NAME.match(run.name)
        if not match or match["system"] != system:
            continue
        seeds = groups.setdefault(match["variant"], {})
        seed = int(match["seed"])
        if seed in seeds:
            raise ValueError(f"two runs of {system}-{match['variant']} with seed {seed}: {seeds[seed]} and {run}")
        seeds[seed] = run
    configs_of = {
        variant: {seed: read_run_config(run, env_id) for seed, run in runs.items()} for variant, runs in groups.items()
    }
    labels = collections.Counter(_label(configs[min(configs)]) for configs in configs_of.values())
    approaches = []
    for variant, runs in groups.items():
        configs = configs_of[variant]
        first = configs[min(configs)]
        for seed, config in configs.items():
            differing = [
                key
                for key, value in vars(config).items()
                if key not in ("seed", "name", "output") and value != getattr(first, key)
            ]
            if differing:
                raise ValueError(f"{runs[seed]} differs from {runs[min(runs)]} in {differing}, not only in the seed")
        # Two variants of one kind (e.g. two residual scales) keep apart by their folder names.
        label = _label(first) if labels[_label(first)] == 1 else f"{_label(first)} ({variant})"
        approaches.append(Approach(label, first.shielded, dict(sorted(runs.items())), first))
    # Shielded first, then by algorithm, residual before plain: the report's frame shows the first.
    approaches.sort(
        key=lambda a: (not a.shielded, list(_ALGORITHM_LABELS).index(a.config.algorithm), not a.config.residual_scale)
    )
    return approaches


def _episode_runs(env_id: str, episodes: int) -> list[tuple[str, int]]:
    named = geocbf_gym.scenario_names(env_id)[:-1]  # the paper's two; the free flyer's inspection
    return [("random", EVAL_SEED_OFFSET + i) for i in range(episodes)] + [(name, 0) for name in named]


def load_policies(approaches: list[Approach]) -> dict[Path, Policy]:
    """Every run's saved agent as a rollout policy, loaded once; a model or normalisation file
    that does not load is a ValueError naming the run (``rl.load_agent`` names missing files)."""
    from geocbf_gym.train.rl import agent_policy

    policies = {}
    for approach in approaches:
        for run in approach.runs.values():
            try:
                policies[run] = agent_policy(run)
            except (ValueError, FileNotFoundError):
                raise
            except Exception as exc:  # SB3 and zipfile raise their own kinds for a bad model.zip
                algorithm = approach.config.algorithm
                raise ValueError(f"{run / 'model.zip'} does not load as a {algorithm} model: {exc}") from None
    return policies


def batch_episodes(env_id: str, scenario: str, seeds: list[int], act: Policy, shielded: bool) -> list[Episode]:
    """The episodes of ``act(envs, obs) -> actions`` from ``seeds``, all at once in one native
    vector env (under ``VectorCBFShield`` if ``shielded``; ``rollout.rollouts``)."""
    envs = gym.make_vec(env_id, num_envs=len(seeds), vectorization_mode="vector_entry_point", scenario=scenario)
    if shielded:
        envs = VectorCBFShield(envs)
    try:
        return rollouts(envs, act, seeds)
    finally:
        envs.close()


def actor_episodes(
    env_id: str, run: Path | None, shielded: bool, episodes: list[tuple[str, int]], act: Policy | None = None
) -> list[Episode]:
    """The episodes ``(scenario, seed)`` of one actor, in that order: the agent of ``run`` (loaded
    here unless ``act`` is given), or the CLF controller for ``run`` None; shielded or not.  The
    episodes of each scenario run as one batch (:func:`batch_episodes`).  A worker process of
    :func:`evaluate_system` runs this with picklable arguments only."""
    if act is None:
        from geocbf_gym.train.rl import agent_policy

        act = agent_policy(run) if run is not None else _clf_actor()
    seeds: dict[str, list[int]] = {}
    for scenario, seed in episodes:
        seeds.setdefault(scenario, []).append(seed)
    batches = {scenario: iter(batch_episodes(env_id, scenario, s, act, shielded)) for scenario, s in seeds.items()}
    return [next(batches[scenario]) for scenario, _ in episodes]


def evaluation_pool(workers: int) -> concurrent.futures.Executor | None:
    """Worker processes for :func:`evaluate_system` (None for one: the episodes run here).  Fresh
    ("spawn") processes with one torch thread each: the results do not depend on the count."""
    if workers <= 1:
        return None
    return concurrent.futures.ProcessPoolExecutor(
        workers, mp_context=multiprocessing.get_context("spawn"), initializer=_one_torch_thread
    )


def _one_torch_thread() -> None:
    import torch

    torch.set_num_threads(1)


def evaluate_system(
    env_id: str,
    approaches: list[Approach],
    episodes: int,
    progress=None,
    policies: dict[Path, Policy] | None = None,
    pool: concurrent.futures.Executor | None = None,
    futures: list[concurrent.futures.Future] | None = None,
) -> dict:
    """``{label: {seed: {scenario set: [Episode]}}}`` for the approaches and the two baselines
    (seed 0), over ``episodes`` held-out random scenarios and each named scenario.  One actor
    (an agent seed, or a baseline) at a time, with the agents of ``policies``
    (:func:`load_policies`, loaded here if not given); or, given a ``pool``
    (:func:`evaluation_pool`), the actors in its worker processes, each loading its agent once
    (``futures``: their tasks, if :func:`submit_actors` submitted them already).  Every episode
    is seeded, so both give the same results."""
    actors = _actors(approaches)
    runs = _episode_runs(env_id, episodes)

    def shown(items):
        desc = f"{env_id.split('/')[1]}, {len(runs)} episodes each"
        return progress(items, desc=desc, unit="agent seeds and baselines") if progress else items

    if pool is None:
        policies = load_policies(approaches) if policies is None else policies
        outcomes = (
            actor_episodes(env_id, run, shielded, runs, policies[run] if run is not None else _clf_actor())
            for _, _, run, shielded in shown(actors)
        )
    else:
        if futures is None:
            futures = submit_actors(pool, {env_id: approaches}, episodes)[env_id]
        outcomes = (future.result() for future in shown(futures))
    results: dict = {}
    for (label, seed, _, _), episodes_of_actor in zip(actors, outcomes):
        for (scenario, _), result in zip(runs, episodes_of_actor):
            results.setdefault(label, {}).setdefault(seed, {}).setdefault(scenario, []).append(result)
    return results


def _actors(approaches: list[Approach]) -> list[tuple[str, int, Path | None, bool]]:
    """(label, seed, run folder, shielded) of every agent seed of ``approaches``, then the baselines'."""
    actors = [
        (approach.label, seed, run, approach.shielded) for approach in approaches for seed, run in approach.runs.items()
    ]
    return [*actors, ("CLF min-norm", 0, None, False), (BASELINE, 0, None, True)]


def submit_actors(pool: concurrent.futures.Executor, found: dict[str, list[Approach]], episodes: int) -> dict:
    """Every actor of every system (``found``: env id → approaches) submitted to ``pool``, the
    systems taking turns (one actor of each, then the next of each): the two workers start on
    different systems, so each compiles another system's kernels instead of both the same one.
    The futures by env id, in :func:`evaluate_system`'s order."""
    queues = {env_id: [(env_id, *actor) for actor in _actors(approaches)] for env_id, approaches in found.items()}
    futures: dict[str, list] = {env_id: [] for env_id in found}
    for turn in itertools.zip_longest(*queues.values()):
        for env_id, _, _, run, shielded in filter(None, turn):
            runs = _episode_runs(env_id, episodes)
            futures[env_id].append(pool.submit(actor_episodes, env_id, run, shielded, runs))
    return futures


def _t975(n: int) -> float:
    """The t quantile for the mean of ``n`` ≥ 2 samples (ν = n − 1)."""
    return _T975[min(n - 1, len(_T975)) - 1]


def interval(values) -> str:
    """``mean ± half-width`` of the 95% Student-t interval of ``values`` (the value alone for one)."""
    values = np.asarray(values, dtype=float)
    if len(values) == 1:
        return f"{values[0]:.3g}"
    half = _t975(len(values)) * values.std(ddof=1) / np.sqrt(len(values))
    return f"{values.mean():.3g} ± {half:.2g}"


def _spread(per_seed: dict[int, list[Episode]], metric) -> str:
    """The interval over the seeds of each seed's mean; for one seed, over its episodes."""
    if len(per_seed) == 1:
        (episodes,) = per_seed.values()
        return interval([metric(e) for e in episodes])
    return interval([np.mean([metric(e) for e in episodes]) for episodes in per_seed.values()])


def results_table(results: dict) -> str:
    """The Markdown table of the results per approach and scenario set (module docstring)."""
    rows = [
        "| approach | scenarios | seeds | episodes per seed | violating steps (all seeds) | return "
        "| tracking error Ψ | intervention rate | active rows (share of steps) | infeasible QPs |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, seeds in results.items():
        for scenario in next(iter(seeds.values())):
            per_seed = {seed: sets[scenario] for seed, sets in seeds.items()}
            every = [e for episodes in per_seed.values() for e in episodes]
            steps = sum(e.steps for e in every)
            rows.append(
                f"| {label} | {scenario} | {len(per_seed)} | {len(every) // len(per_seed)} "
                f"| {sum(e.violations for e in every):,} | {_spread(per_seed, lambda e: e.episode_return)} "
                f"| {_spread(per_seed, lambda e: e.tracking_error)} "
                f"| {sum(e.interventions for e in every) / steps:.2f} | {active_rows(every, steps)} "
                f"| {sum(e.infeasible for e in every)} |"
            )
    return "\n".join(rows)


def active_rows(episodes: list[Episode], steps: int) -> str:
    """The QP rows that were active in at least 0.5% of the ``steps`` of ``episodes``, most active
    first, with their share (``energy 0.83, cbf:0 0.77``); "–" where none was."""
    totals: dict[str, int] = {}
    for episode in episodes:
        for label, count in episode.active.items():
            totals[label] = totals.get(label, 0) + count
    shares = sorted(((count / steps, label) for label, count in totals.items()), key=lambda item: (-item[0], item[1]))
    shown = [f"{label} {share:.2f}" for share, label in shares if share >= 0.005]
    return ", ".join(shown) if shown else "–"


def comparison(results: dict) -> list[tuple[str, float, float, int]]:
    """Per agent: (label, mean over seeds of the return minus ``BASELINE``'s on the same random
    episodes, the 95% half-width over seeds (nan for one seed), seeds)."""
    baseline = np.array([e.episode_return for e in results[BASELINE][0]["random"]])
    out = []
    for label, seeds in results.items():
        if label in ("CLF min-norm", BASELINE):
            continue
        gaps = [np.mean([e.episode_return for e in sets["random"]] - baseline) for sets in seeds.values()]
        n = len(gaps)
        half = _t975(n) * np.std(gaps, ddof=1) / np.sqrt(n) if n > 1 else float("nan")
        out.append((label, float(np.mean(gaps)), float(half), n))
    return out


def _comparison_text(results: dict) -> str:
    lines = [
        f"Return against **{BASELINE}** on the same held-out random episodes (agent − baseline; mean over "
        "seeds of each seed's mean gap, 95% Student-t interval over seeds):",
        "",
    ]
    for label, gap, half, n in comparison(results):
        if n > 1 and gap - half > 0:
            verdict = "better, beyond the interval"
        elif gap >= 0:
            verdict = "not worse (the mean is at or above the baseline's)"
        else:
            verdict = f"worse by {-gap:.3g}"
        spread = f" ± {half:.2g}" if n > 1 else ""
        lines.append(f"* {label}: {gap:+.3g}{spread} over {n} seed{'s' * (n > 1)} — {verdict}.")
    return "\n".join(lines)


def _summaries(approach: Approach) -> list[dict]:
    return [json.loads((run / "summary.json").read_text()) for run in approach.runs.values()]


def training_table(approaches: list[Approach]) -> str:
    """One row per approach: its training configuration and, summed over its seeds, steps,
    violating steps and infeasible QPs (with the violating steps of each seed)."""
    rows = [
        "| approach | seeds | envs | steps per seed | wall per seed (s) | steps/s | violating steps "
        "(all seeds) | per seed | infeasible QPs |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for approach in approaches:
        summaries = _summaries(approach)
        config = approach.config
        vector = "native vector env" if config.uses_native_vector_env else "DummyVecEnv"
        per_seed = ", ".join(f"{s['violations']:,}" for s in summaries)
        mean = {key: np.mean([s[key] for s in summaries]) for key in ("steps", "wall_seconds", "steps_per_second")}
        rows.append(
            f"| {approach.label} | {', '.join(map(str, approach.runs))} | {config.env_count} ({vector}) "
            f"| {round(mean['steps']):,} | {mean['wall_seconds']:.0f} | {mean['steps_per_second']:,.0f} "
            f"| {sum(s['violations'] for s in summaries):,} | {per_seed} | {sum(s['infeasible'] for s in summaries)} |"
        )
    return "\n".join(rows)


def _monitor_episodes(run: Path) -> np.ndarray:
    """(steps at the episode's end, return, violating steps) per training episode, in order."""
    episodes = []
    for monitor in sorted(run.glob("monitor*.monitor.csv")):
        with monitor.open() as f:
            next(f)  # Monitor's first line is a JSON comment
            episodes += [
                (float(row["t"]), float(row["l"]), float(row["r"]), float(row["episode_cost"]))
                for row in csv.DictReader(f)
            ]
    if not episodes:
        return np.empty((0, 3))
    _, lengths, returns, costs = np.array(sorted(episodes)).T  # in wall-clock order
    return np.column_stack([np.cumsum(lengths), returns, costs])


def learning_curves(approaches: list[Approach], system: str, path: Path) -> None:
    """Episode return (rolling mean) and cumulative violating steps against training steps, per
    approach: the mean over seeds with a band from the lowest to the highest seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_r, ax_c) = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    for approach, colour in zip(approaches, plt.rcParams["axes.prop_cycle"].by_key()["color"] * 3):
        curves = [_monitor_episodes(run) for run in approach.runs.values()]
        curves = [c for c in curves if len(c) > 1]
        if not curves:
            continue
        grid = np.linspace(max(c[0, 0] for c in curves), min(c[-1, 0] for c in curves), 200)
        returns, costs = [], []
        for steps, episode_returns, episode_costs in (c.T for c in curves):
            window = max(1, len(episode_returns) // 30)
            smooth = np.convolve(episode_returns, np.ones(window) / window, mode="valid")
            returns.append(np.interp(grid, steps[window - 1 :], smooth))
            costs.append(np.interp(grid, steps, np.cumsum(episode_costs)))
        for ax, values in ((ax_r, np.array(returns)), (ax_c, np.array(costs))):
            ax.plot(grid, values.mean(axis=0), color=colour, label=f"{approach.label} ({len(curves)} seeds)")
            ax.fill_between(grid, values.min(axis=0), values.max(axis=0), color=colour, alpha=0.2, linewidth=0)
    ax_r.set_xlabel("training steps")
    ax_r.set_ylabel("episode return (rolling mean)")
    ax_c.set_xlabel("training steps")
    ax_c.set_ylabel("violating steps, cumulative")
    ax_c.set_yscale("symlog", linthresh=10)
    ax_r.legend(fontsize=7)
    ax_c.legend(fontsize=7)
    fig.suptitle(f"{system}: learning curves (mean over seeds; band: lowest to highest seed)")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(
    agents_dir: Path,
    output: Path,
    episodes: int = 30,
    progress=None,
    workers: int = 1,
    pool: concurrent.futures.Executor | None = None,
) -> str:
    """Evaluate the agents of every system; write ``output/README.md`` and figures.

    Nothing is written before everything is read: every run folder is checked
    (:func:`read_run_config`) and its agent loaded, once (:func:`load_policies`), before the
    first episode, so an agents folder that is not a folder or holds no run, an incomplete or
    corrupt run, runs that disagree (:func:`find_approaches`) or ``episodes`` < 1 raise with
    ``output`` untouched.  The report and its figures are written into a temporary folder
    beside ``output`` and moved in at the end: a failed evaluation leaves ``output`` as it was.
    ``workers`` > 1 runs the episodes in that many processes (:func:`evaluation_pool`), with the
    same results; a ``pool`` given (the main job's, shared with the reproduction) is used
    instead, and left running."""
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    if not agents_dir.is_dir():
        raise FileNotFoundError(f"agents folder {agents_dir} does not exist")
    systems = [env_id.split("/")[1].removesuffix("-v0") for env_id in geocbf_gym.ENV_IDS]
    found = {system: find_approaches(agents_dir, system) for system in systems}
    if not any(found.values()):
        expected = "folders <System>-<variant>-s<seed> with model.zip"
        raise ValueError(f"no agent runs under {agents_dir} (expected {expected})")
    policies = {system: load_policies(approaches) for system, approaches in found.items()}
    output.parent.mkdir(parents=True, exist_ok=True)
    own_pool = pool is None
    pool = evaluation_pool(workers) if own_pool else pool
    try:
        with tempfile.TemporaryDirectory(prefix=f".{output.name}.partial-", dir=output.parent) as staging:
            text = _write_report(Path(staging), agents_dir, found, policies, episodes, progress, pool)
            output.mkdir(exist_ok=True)
            for written in Path(staging).iterdir():
                os.replace(written, output / written.name)
    finally:
        if own_pool and pool is not None:
            pool.shutdown(cancel_futures=True)
    return text


def _write_report(staging: Path, agents_dir: Path, found: dict, policies: dict, episodes: int, progress, pool) -> str:
    """Evaluate every system's approaches and write the report and its figures into ``staging``."""
    import matplotlib.image

    by_env = {f"geocbf/{system}-v0": approaches for system, approaches in found.items() if approaches}
    submitted = submit_actors(pool, by_env, episodes) if pool is not None else {}
    sections = []
    for env_id in geocbf_gym.ENV_IDS:
        system = env_id.split("/")[1].removesuffix("-v0")
        approaches = found[system]
        if not approaches:
            sections.append(f"## {system}\n\nNo agent runs under `{agents_dir}`.\n")
            continue
        results = evaluate_system(env_id, approaches, episodes, progress, policies[system], pool, submitted.get(env_id))
        learning_curves(approaches, system, staging / f"{system}-learning-curves.png")
        shown = next((a for a in approaches if a.shielded), approaches[0])
        run = next(iter(shown.runs.values()))
        shown_scenario = geocbf_gym.scenario_names(env_id)[-2]  # paper-moving; inspection
        frame = run_episode(env_id, shown_scenario, 0, policies[system][run], shown.shielded, frame_at=10.0).frame
        matplotlib.image.imsave(staging / f"{system}-agent.png", frame)
        sections.append(
            f"## {system}\n\nTraining (scenario `random`):\n\n{training_table(approaches)}\n\n"
            f"Evaluation ({episodes} held-out random scenarios per seed, seeds {EVAL_SEED_OFFSET}–"
            f"{EVAL_SEED_OFFSET + episodes - 1}, and the named scenarios):\n\n{results_table(results)}\n\n"
            f"{_comparison_text(results)}\n\n"
            f"![learning curves]({system}-learning-curves.png)\n\n"
            f"![{shown.label}, seed {next(iter(shown.runs))}, {shown_scenario} at t = 10 s]({system}-agent.png)\n"
        )
    text = "# RL agents\n\n" + __doc__.split("\n\n", 1)[1] + "\n" + "\n".join(sections)
    (staging / "README.md").write_text(text)
    return text
