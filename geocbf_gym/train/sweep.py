"""Sweeps on Ray Tune: a grid of env × algorithm × shield × seed, each trial one training run.

``geocbf sweep`` (the optional ``scale`` extra: ``ray[tune]``) builds one :class:`TrainConfig`
per grid point from a base configuration, checks every one before anything runs, and runs each
as a Tune trial: the existing :func:`~geocbf_gym.train.rl.train` with its run folder under the
sweep's folder.  What a trial reports at its end is the training summary (steps, wall time,
throughput, violating steps, interventions, infeasible QPs) and the mean return and violating
steps of its last training episodes, read from its monitor file.

* **Where it runs.**  On a local Ray instance by default (this machine's cores, one trial per
  core), or on an existing cluster with ``address`` (``"auto"`` or ``"ray://host:port"``).
* **Resumable.**  The sweep's folder holds Tune's experiment and the grid.  Running the same
  sweep again on it restores the experiment (``Tuner.restore``): finished trials are kept,
  unfinished and errored ones are started again from scratch.  A different grid on the same
  folder is refused (ValueError) rather than mixed in.
* **Failures are reported, not hidden.**  A trial that raises is listed with its error in the
  summary and ``sweep.md``, and the command exits with status 1.  So is one that did not finish
  (the sweep was stopped, e.g. by Ctrl-C): ``sweep.md`` lists it, and running the same sweep again
  resumes it.
* **Checked first.**  A trial needs at most the CPUs there are (``cpus_per_trial`` against this
  machine's cores, or the cluster's), and a ``grid.json`` already in the folder must be readable:
  both before anything is written or started.

    geocbf sweep --envs geocbf/SphericalPendulum-v0 --algorithms ppo --shield both --seeds 0 1 2
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from geocbf_gym.train.rl import MONITOR_FILE, TrainConfig, train

__all__ = ["SHIELD_OPTIONS", "SweepResult", "collect", "grid", "report", "run_sweep", "train_trial"]

#: ``shield`` choices of a sweep: the shielded runs, the unshielded ones, or both.
SHIELD_OPTIONS = {"on": (True,), "off": (False,), "both": (True, False)}
_LAST_EPISODES = 20  # the training episodes a trial's final return and violations average over
_REPORT = "sweep.md"


def grid(
    base: TrainConfig,
    env_ids: Sequence[str],
    algorithms: Sequence[str],
    shield: str,
    seeds: Sequence[int],
) -> list[TrainConfig]:
    """One configuration per point of env × algorithm × shield × seed, the rest from ``base``;
    every one validated (ValueError naming the first bad one) and given a distinct run name."""
    if shield not in SHIELD_OPTIONS:
        raise ValueError(f"shield must be one of {sorted(SHIELD_OPTIONS)}, got {shield!r}")
    for name, values in (("envs", env_ids), ("algorithms", algorithms), ("seeds", seeds)):
        if not values:
            raise ValueError(f"a sweep needs at least one of {name}")
    configs = []
    for env_id, algorithm, shielded, seed in itertools.product(env_ids, algorithms, SHIELD_OPTIONS[shield], seeds):
        system = str(env_id).split("/")[-1].removesuffix("-v0")
        residual = "-residual" if base.residual_scale else ""
        safe = "-safe-action" if base.learn_from == "safe" else ""
        name = f"{system}-{algorithm}{residual}{safe}-{'shielded' if shielded else 'unshielded'}-s{seed}"
        config = dataclasses.replace(
            base, env_id=env_id, algorithm=algorithm, shielded=shielded, seed=seed, name=name, output=""
        )
        config.validate()
        configs.append(config)
    if len({config.name for config in configs}) != len(configs):
        raise ValueError("the sweep's grid has repeated points (an env, algorithm or seed given twice)")
    return configs


def _last_episodes(run_dir: Path) -> dict[str, float]:
    """Mean return and violating steps of the run's last training episodes (its monitor file)."""
    rows = []
    for monitor in sorted(run_dir.glob(f"{MONITOR_FILE}*.monitor.csv")):
        with monitor.open() as handle:
            next(handle)  # the JSON header line
            rows += [row for row in csv.DictReader(handle)]
    rows.sort(key=lambda row: float(row["t"]))
    last = rows[-_LAST_EPISODES:]
    if not last:
        return {"episodes": 0, "return_last": float("nan"), "cost_last": float("nan")}
    return {
        "episodes": len(rows),
        "return_last": sum(float(row["r"]) for row in last) / len(last),
        "cost_last": sum(float(row["episode_cost"]) for row in last) / len(last),
    }


def train_trial(params: dict[str, Any]) -> None:
    """The Tune trainable: train the grid point ``params["trial"]`` (its ``config`` into its
    ``output``) and report the summary."""
    from ray import tune

    trial = params["trial"]
    config = TrainConfig(**(trial["config"] | {"output": trial["output"]}))
    # Tune starts a trial again only when it did not finish: what its folder holds is partial.
    summary = train(config, progress_bar=False, overwrite=True)
    metrics = {key: value for key, value in summary.items() if isinstance(value, (int, float))}
    tune.report(metrics | _last_episodes(Path(summary["run_dir"])))


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """The outcome of a sweep: one row per finished trial (its grid point and metrics), the
    failed trials and those that did not finish."""

    rows: list[dict[str, Any]]
    failures: list[tuple[str, str]]  # (run name, error)
    experiment: Path
    unfinished: list[str] = dataclasses.field(default_factory=list)  # run names

    @property
    def ok(self) -> bool:
        """True if every trial finished without an error."""
        return not self.failures and not self.unfinished


def run_sweep(
    configs: Sequence[TrainConfig],
    output: Path,
    *,
    address: str | None = None,
    cpus_per_trial: float = 1.0,
    trainable: Callable[[dict[str, Any]], None] = train_trial,
    verbose: int = 1,
) -> SweepResult:
    """Run ``configs`` as Tune trials with their run folders under ``output`` (module docstring).

    Writes ``output/sweep.md`` and ``output/sweep.json``.  ``trainable`` is the function each
    trial runs, given ``{"trial": {"config": ..., "output": ...}}`` (a test passes one that
    fails, to see the failure reported)."""
    import ray
    from ray import tune

    output = Path(output).resolve()
    runs = output / "runs"
    experiment = output / "tune"
    if not (cpus_per_trial > 0):
        raise ValueError(f"cpus_per_trial must be positive, got {cpus_per_trial!r}")
    local = address is None and not ray.is_initialized()
    if local and cpus_per_trial > os.cpu_count():
        raise ValueError(
            f"cpus_per_trial={cpus_per_trial:g} is more than this machine's {os.cpu_count()} cores: "
            "no trial could start"
        )
    trials = [{"config": dataclasses.asdict(config), "output": str(runs)} for config in configs]
    grid_file = output / "grid.json"
    # Checked before anything is written or started: a folder holds one sweep.
    if grid_file.exists():
        try:
            existing = json.loads(grid_file.read_text())
        except ValueError as exc:
            raise ValueError(f"{grid_file} is not valid JSON ({exc}); remove it to start this sweep afresh") from None
        if existing != trials:
            raise ValueError(f"{output} holds a different sweep; resume it with the same grid, or use another output")
    if not ray.is_initialized():  # else the caller's Ray instance is used
        if address is None:
            ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=verbose > 1)
        else:
            ray.init(address=address, log_to_driver=verbose > 1)
    cpus = ray.cluster_resources().get("CPU", 0)
    if cpus_per_trial > cpus:
        raise ValueError(f"cpus_per_trial={cpus_per_trial:g} is more than the Ray cluster's {cpus:g} CPUs")
    output.mkdir(parents=True, exist_ok=True)
    grid_file.write_text(json.dumps(trials, indent=2))
    trainable = tune.with_resources(trainable, {"cpu": cpus_per_trial})
    if tune.Tuner.can_restore(experiment):
        tuner = tune.Tuner.restore(str(experiment), trainable=trainable, restart_errored=True)
    else:
        tuner = tune.Tuner(
            trainable,
            param_space={"trial": tune.grid_search(trials)},
            tune_config=tune.TuneConfig(
                reuse_actors=False, trial_name_creator=_trial_name, trial_dirname_creator=_trial_name
            ),
            run_config=tune.RunConfig(
                name=experiment.name,
                storage_path=str(experiment.parent),
                verbose=verbose,
                failure_config=tune.FailureConfig(max_failures=0),
            ),
        )
    sweep = collect(tuner.fit(), experiment)
    (output / "sweep.json").write_text(
        json.dumps({"rows": sweep.rows, "failures": sweep.failures, "unfinished": sweep.unfinished}, indent=2)
    )
    (output / _REPORT).write_text(report(sweep))
    return sweep


def collect(results, experiment: Path) -> SweepResult:
    """The :class:`SweepResult` of Tune's results: a trial with an error failed; one without the
    final metrics of :func:`train_trial` did not finish (the sweep was stopped before it ended)."""
    rows, failures, unfinished = [], [], []
    for result in results:
        config = result.config["trial"]["config"]
        name = config["name"]
        if result.error is not None:
            failures.append((name, _error_text(result.error)))
            continue
        metrics = result.metrics or {}
        if any(metrics.get(key) is None for key in _METRICS):
            unfinished.append(name)
            continue
        rows.append(
            {
                "run": name,
                "env_id": config["env_id"],
                "algorithm": config["algorithm"],
                "shielded": config["shielded"],
                "seed": config["seed"],
                **{key: metrics.get(key) for key in _METRICS},
            }
        )
    rows.sort(key=lambda row: row["run"])
    return SweepResult(rows, sorted(failures), experiment, sorted(unfinished))


def _trial_name(trial) -> str:
    """A trial's name in Tune's tables and folders: its run's name."""
    return trial.config["trial"]["config"]["name"]


def _error_text(error: BaseException) -> str:
    """The trial's own exception in one line (Ray wraps it in a RayTaskError with its ``cause``)."""
    cause = getattr(error, "cause", None) or error
    message = str(cause).strip().splitlines()
    return f"{type(cause).__name__}: {message[0]}" if message else type(cause).__name__


_METRICS = ("steps", "wall_seconds", "steps_per_second", "violations", "interventions", "infeasible")
_METRICS += ("episodes", "return_last", "cost_last")


def report(sweep: SweepResult) -> str:
    """The sweep as Markdown: a row per finished trial, then the failed ones with their errors."""
    lines = [
        "# Sweep",
        "",
        f"Tune experiment: `{sweep.experiment}`; run folders under `runs/`.",
        "",
        "| run | steps | steps/s | violating steps (training) | interventions | infeasible QPs "
        f"| mean return, last {_LAST_EPISODES} episodes | violating steps per episode, last {_LAST_EPISODES} |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in sweep.rows:
        lines.append(
            f"| {row['run']} | {row['steps']:,} | {row['steps_per_second']:,.0f} | {row['violations']} "
            f"| {row['interventions']} | {row['infeasible']} | {row['return_last']:.3g} | {row['cost_last']:.3g} |"
        )
    if sweep.failures:
        lines += ["", "## Failed trials", ""] + [f"* `{name}`: {error}" for name, error in sweep.failures]
    if sweep.unfinished:
        lines += ["", "## Trials that did not finish (run the same sweep again to resume them)", ""]
        lines += [f"* `{name}`" for name in sweep.unfinished]
    return "\n".join(lines) + "\n"
