"""Shielded reinforcement learning with stable-baselines3: configuration, env factory, training.

**Which action the learner learns from.**  By default the learner is trained on the action it
*proposed*; the shield is part of the environment it acts in (its transition maps the proposal
to the safe input).  This keeps on-policy PPO exact (its log-probabilities are those of the
actions it sampled) and needs no change to SB3.  ``learn_from="safe"`` trains PPO on the safe
action instead (``train/safe_action.py``).  The learner does not see the correction directly, so an
optional *intervention penalty* −c·|u_safe − u_proposed|²/ū² per step (``intervention_penalty``
c ≥ 0, default 0) can be added to the reward to teach it to propose safe actions itself.  With
``residual_scale`` s > 0 the learner's action is a correction to the CLF min-norm controller
(the proposal is clip(a_CLF + s·a, −1, 1); ``train/residual.py``), and :func:`agent_policy`
applies the same map when a saved agent is evaluated.

Observations and returns are normalised by SB3's ``VecNormalize`` during training; its
observation statistics are saved beside the model as plain data (``normalization.json``: a
format version, the running mean and variance, ε and the clip range; never a pickle, which runs
code when loaded) and applied at evaluation (:func:`load_agent`).

**Trust.**  ``model.zip`` is SB3's format, and loading it deserialises Python objects: load
only models from a source you trust (the committed agents were trained by this project's
``geocbf train``).  The normalisation file is plain JSON and is validated on load.

**Vectorisation.**  ``vectorization="native"`` makes the ``n_envs`` training envs one native
vector env (``gym.make_vec(..., vectorization_mode="vector_entry_point")``), shielded by
:class:`~geocbf_gym.shields.VectorCBFShield` (all QPs at once) and handed to SB3 through
:class:`~geocbf_gym.train.sb3_vector.GymnasiumVecEnv`; ``"dummy"`` builds SB3's ``DummyVecEnv``
of single shielded envs.  Both give the learner the same observations, rewards and infos
(tests/test_train.py), through the same safety statistics and one ``VecMonitor`` file
(:func:`make_vec_env`).  A native step has a fixed overhead whatever N, so it pays only from
some tens of envs on (results/benchmarks.md, PPO section); the default ``"auto"`` picks native
from ``NATIVE_FROM_ENVS`` envs on.

Every step's safety data reach the logs through
:class:`~geocbf_gym.train.sb3_vector.VecSafetyStatistics` (per-episode columns in the monitor
file) and :class:`ShieldLogger` (TensorBoard: ``safety/violations`` is the running count of
violating steps over all training steps, ``shield/*`` the intervention statistics).

**Run folders are never mixed.**  A run writes into a folder of its own (:func:`claim_run_folder`):
a ``name`` that exists already is refused unless ``overwrite`` (which removes the old run's files
first), and a default name carries the time to the microsecond, with a counter where two runs
still meet.  ``config.json`` (the :class:`TrainConfig` without ``output``, with ``name`` the run
folder's: a run folder can move), ``normalization.json``, ``model.zip`` and ``summary.json`` are
written to a temporary name and renamed (:func:`write_atomically`), so an interrupted run leaves
no half-written file.
"""

from __future__ import annotations

import datetime
import functools
import itertools
import json
import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import geocbf_gym
from geocbf_gym.shields import CBFShield
from geocbf_gym.train.residual import ResidualAction, ResidualPolicy

ALGORITHMS = ("ppo", "sac", "ppo-lagrangian")
ON_POLICY = ("ppo", "ppo-lagrangian")  # these train on n_envs envs; SAC on one
LEARN_FROM = ("proposal", "safe")  # TrainConfig.learn_from
VECTORIZATIONS = ("auto", "native", "dummy")
NATIVE_FROM_ENVS = 16  # "auto": the native vector env from this many envs on (module docstring)
NORMALIZATION_FILE = "normalization.json"  # observation statistics the policy was trained with (plain data)
NORMALIZATION_FORMAT = 1  # the version of that file's layout
MONITOR_FILE = "monitor"  # the run's VecMonitor file, monitor.monitor.csv
EPISODE_KEYS = ("episode_cost", "episode_interventions", "episode_infeasible", "episode_g_min")


@dataclass
class TrainConfig:
    """Everything a training run depends on; saved as ``config.json`` beside its results."""

    env_id: str = "geocbf/SphericalPendulum-v0"
    """Gymnasium id of the env (one of ``geocbf_gym.ENV_IDS``)."""
    scenario: str = "random"
    """Scenario name: "random" (a new draw every episode), or a named one ("paper-static",
    "paper-moving"; the free flyer's "inspection")."""
    algorithm: str = "ppo"
    """"ppo" or "sac" (stable-baselines3), or "ppo-lagrangian" (PPO with a learned multiplier on
    the episode cost, the constrained-RL baseline; ``train/lagrangian.py``)."""
    shielded: bool = True
    """Wrap every training env in :class:`~geocbf_gym.shields.CBFShield`."""
    total_timesteps: int = 100_000
    """Environment steps over all envs."""
    n_envs: int = 8
    """Parallel envs; SAC uses 1."""
    vectorization: str = "auto"
    """"native": one native vector env with the batched shield; "dummy": SB3's DummyVecEnv of
    single envs; "auto": native from ``NATIVE_FROM_ENVS`` = 16 envs on."""
    seed: int = 0
    """Seed of the learner and of the envs (env i gets seed + i)."""
    intervention_penalty: float = 0.0
    """c ≥ 0 of the reward term −c·|u_safe − u_proposed|²/ū², which teaches the learner to
    propose safe actions itself."""
    learn_from: str = "proposal"
    """Which action a shielded PPO learner's rollout holds: "proposal" (the action it sampled; the
    shield is part of the environment) or "safe" (the action the shield let through, in the
    learner's units, with its log-probability: ``train/safe_action.py``; measured to stop plain
    PPO learning, and to change residual PPO within the noise: docs/guides/training.md)."""
    net_arch: list[int] = field(default_factory=lambda: [64, 64])
    """Hidden layers of the policy (and value / Q) networks."""
    learning_rate: float = 3e-4
    """Adam step size."""
    log_std_init: float = 0.0
    """PPO: the initial log standard deviation of the policy's Gaussian actions (0: std 1, SB3's
    default).  A residual learner starts at the controller, and its first rollouts' noise is
    s·std of the input bound: a negative value keeps them near the controller."""
    residual_scale: float = 0.0
    """s ≥ 0: 0 learns the action itself; s > 0 learns a residual on the CLF min-norm controller,
    proposing clip(a_CLF + s·a, −1, 1) (``train/residual.py``; single envs only, not ``native``)."""
    cost_limit: float = 0.0
    """ppo-lagrangian: the budget d of violating steps per episode."""
    lagrangian_lr: float = 0.01
    """ppo-lagrangian: the multiplier's step size per rollout."""
    checkpoint_every: int = 50_000
    """Save a checkpoint every this many env steps (0: none)."""
    output: str = "runs"
    """Folder under which the run's folder is created."""
    name: str | None = None
    """The run folder's name (one folder, inside ``output``); by default built from env, scenario,
    algorithm, shield, seed and the time to the microsecond."""

    def validate(self) -> None:
        """ValueError naming the first bad field; called before anything is written."""
        if self.env_id not in geocbf_gym.ENV_IDS:
            raise ValueError(f"env_id must be one of {geocbf_gym.ENV_IDS}, got {self.env_id!r}")
        names = geocbf_gym.scenario_names(self.env_id)
        if self.scenario not in names:
            raise ValueError(f"scenario must be one of {names}, got {self.scenario!r}")
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm must be one of {ALGORITHMS}, got {self.algorithm!r}")
        if self.vectorization not in VECTORIZATIONS:
            raise ValueError(f"vectorization must be one of {VECTORIZATIONS}, got {self.vectorization!r}")
        for name in ("total_timesteps", "n_envs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if not (math.isfinite(self.intervention_penalty) and self.intervention_penalty >= 0):
            raise ValueError(f"intervention_penalty must be a finite number >= 0, got {self.intervention_penalty}")
        if self.learn_from not in LEARN_FROM:
            raise ValueError(f"learn_from must be one of {LEARN_FROM}, got {self.learn_from!r}")
        if self.learn_from == "safe" and not (self.shielded and self.algorithm in ON_POLICY):
            raise ValueError("learn_from='safe' needs a shielded PPO run (the safe action replaces the rollout's)")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"learning_rate must be a positive finite number, got {self.learning_rate}")
        if not math.isfinite(self.log_std_init):
            raise ValueError(f"log_std_init must be a finite number, got {self.log_std_init}")
        if self.log_std_init and self.algorithm not in ON_POLICY:
            raise ValueError("log_std_init is PPO's: SAC's actor learns its standard deviation per state")
        if not (math.isfinite(self.residual_scale) and 0 <= self.residual_scale <= 2):
            raise ValueError(f"residual_scale must be a number in [0, 2], got {self.residual_scale}")
        if self.residual_scale and self.uses_native_vector_env:
            raise ValueError(
                "residual_scale > 0 needs single envs (the CLF controller runs per env): set vectorization='dummy' "
                f"or n_envs < {NATIVE_FROM_ENVS}"
            )
        if not (math.isfinite(self.cost_limit) and self.cost_limit >= 0):
            raise ValueError(f"cost_limit must be a finite number >= 0, got {self.cost_limit}")
        if not (math.isfinite(self.lagrangian_lr) and self.lagrangian_lr > 0):
            raise ValueError(f"lagrangian_lr must be a positive finite number, got {self.lagrangian_lr}")
        if not all(isinstance(width, int) and width >= 1 for width in self.net_arch):
            raise ValueError(f"net_arch must be layer widths >= 1, got {list(self.net_arch)}")
        if not (isinstance(self.checkpoint_every, int) and self.checkpoint_every >= 0):
            raise ValueError(f"checkpoint_every must be a step count >= 0 (0: none), got {self.checkpoint_every}")
        if self.name is not None and (
            self.name in ("", ".", "..") or os.sep in self.name or (os.altsep or os.sep) in self.name
        ):
            raise ValueError(f"name must be one folder name inside output (no path), got {self.name!r}")

    @property
    def env_count(self) -> int:
        """How many envs the run trains on: ``n_envs`` for PPO, one for SAC."""
        return self.n_envs if self.algorithm in ON_POLICY else 1

    @property
    def uses_native_vector_env(self) -> bool:
        """Whether the run trains through one native vector env (``vectorization``, module docstring)."""
        n_envs = self.env_count
        return self.vectorization == "native" or (self.vectorization == "auto" and n_envs >= NATIVE_FROM_ENVS)

    def default_name(self) -> str:
        """A run folder's name from env, scenario, algorithm, shield, seed and the time now (to
        the microsecond: runs started in the same second get their own folders)."""
        system = self.env_id.split("/")[1].removesuffix("-v0")
        shield = "shielded" if self.shielded else "unshielded"
        now = datetime.datetime.now().strftime("%Y%m%d-%H%M%S-%f")
        return f"{system}_{self.scenario}_{self.algorithm}_{shield}_s{self.seed}_{now}"


def claim_run_folder(config: TrainConfig, overwrite: bool = False) -> Path:
    """Create the run's folder, empty, and return it (module docstring): ``config.name`` must not
    exist already unless ``overwrite`` (its old files are removed, so none stays beside the new
    run's); a default name that exists gets a counter.  Creating the folder is the claim, so two
    runs started together never share one."""
    output = Path(config.output)
    output.mkdir(parents=True, exist_ok=True)
    if config.name is not None:
        run_dir = output / config.name
        if overwrite and run_dir.exists():
            shutil.rmtree(run_dir)
        try:
            run_dir.mkdir()
        except FileExistsError:
            raise FileExistsError(
                f"{run_dir} exists already: pass --overwrite (train(..., overwrite=True)) to replace that run, "
                "or choose another --name"
            ) from None
        return run_dir
    base = config.default_name()
    for count in itertools.count():
        run_dir = output / (base if count == 0 else f"{base}-{count}")
        try:
            run_dir.mkdir()
            return run_dir
        except FileExistsError:
            continue
    raise AssertionError("unreachable")


def write_atomically(path: Path, write: Callable[[Path], None]) -> None:
    """``write(temporary)`` into a temporary name beside ``path``, then rename it to ``path``: a
    reader sees the old file or the whole new one, never a part."""
    temporary = path.with_name(f".{path.stem}.partial{path.suffix}")
    write(temporary)
    os.replace(temporary, path)


def _write_json(path: Path, data) -> None:
    write_atomically(path, lambda temporary: temporary.write_text(json.dumps(data, indent=2)))


def make_vec_env(
    env_id: str,
    scenario: str,
    shielded: bool,
    n_envs: int,
    *,
    native: bool,
    intervention_penalty: float = 0.0,
    residual_scale: float = 0.0,
    monitor_file: str | None = None,
    record_corrections: bool = False,
    **env_kwargs,
):
    """The SB3 ``VecEnv`` a run trains in (module docstring): ``n_envs`` envs, either the
    sub-envs of one native vector env (SAME_STEP autoreset) under the batched shield, seen
    through :class:`~geocbf_gym.train.sb3_vector.GymnasiumVecEnv`, or SB3's ``DummyVecEnv`` of
    single envs each under :class:`~geocbf_gym.shields.CBFShield` (and, with ``residual_scale``
    > 0, :class:`~geocbf_gym.train.residual.ResidualAction` over it); then, for both, the safety
    statistics (:class:`~geocbf_gym.train.sb3_vector.VecSafetyStatistics`, with the optional
    intervention penalty, and with ``record_corrections`` the shield's corrections in the infos)
    and ``VecMonitor`` with the safety columns (one monitor file)."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    from geocbf_gym.train.sb3_vector import GymnasiumVecEnv, VecSafetyStatistics

    if native:
        if residual_scale:
            raise ValueError("residual_scale > 0 needs single envs (native=False)")
        from gymnasium.vector import AutoresetMode

        from geocbf_gym.shields import VectorCBFShield

        envs = gym.make_vec(
            env_id,
            num_envs=n_envs,
            vectorization_mode="vector_entry_point",
            scenario=scenario,
            autoreset_mode=AutoresetMode.SAME_STEP,
            **env_kwargs,
        )
        venv = GymnasiumVecEnv(VectorCBFShield(envs) if shielded else envs)
    else:

        def single_env() -> gym.Env:
            env = gym.make(env_id, scenario=scenario, **env_kwargs)
            env = CBFShield(env) if shielded else env
            return ResidualAction(env, residual_scale) if residual_scale else env

        venv = DummyVecEnv([single_env] * n_envs)
    statistics = VecSafetyStatistics(venv, intervention_penalty, record_corrections)
    return VecMonitor(statistics, monitor_file, info_keywords=EPISODE_KEYS)


def _shield_logger_class():
    from stable_baselines3.common.callbacks import BaseCallback

    class ShieldLogger(BaseCallback):
        """Logs the running violation count over every training step and shield statistics."""

        def __init__(self) -> None:
            super().__init__()
            self.violations = self.steps = self.interventions = self.infeasible = 0
            self.active: dict[str, int] = {}  # steps each QP row was active, by row label
            self._corrections: list[float] = []
            self._slacks: list[float] = []
            self.returns: list[float] = []  # of every finished episode (VecMonitor's, unnormalised)

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                self.steps += 1
                self.violations += info["violation"]
                if "episode" in info:
                    self.returns.append(float(info["episode"]["r"]))
                shield = info.get("shield")
                if shield is not None:
                    self.interventions += shield["intervened"]
                    self.infeasible += not shield["feasible"]
                    self._corrections.append(shield["correction"])
                    self._slacks.append(shield["slack"])
                    for label in shield["active"]:
                        self.active[label] = self.active.get(label, 0) + 1
            self.logger.record("safety/violations", self.violations)
            self.logger.record("safety/steps", self.steps)
            if self._corrections:
                self.logger.record("shield/intervention_rate", self.interventions / self.steps)
                self.logger.record("shield/correction_mean", float(np.mean(self._corrections)))
                self.logger.record("shield/slack_mean", float(np.mean(self._slacks)))
                self.logger.record("shield/infeasible", self.infeasible)
                for label, steps in self.active.items():
                    self.logger.record(f"shield/active_rate/{label}", steps / self.steps)
                self._corrections.clear()
                self._slacks.clear()
            return True

    return ShieldLogger


def train(config: TrainConfig, progress_bar: bool = True, overwrite: bool = False) -> dict[str, Any]:
    """Train one agent into a folder of its own (:func:`claim_run_folder`; ``overwrite`` replaces
    a run of the same ``name``); returns the summary also written to ``<run>/summary.json``."""
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback
    from stable_baselines3.common.vec_env import VecNormalize

    config.validate()
    torch.set_num_threads(1)  # SB3 on CPU: one thread is fastest for these small networks
    run_dir = claim_run_folder(config, overwrite)
    # Where the folder sits is not part of the run (committed runs move between machines): the
    # saved configuration leaves ``output`` out and names the folder the run claimed.
    saved = {key: value for key, value in asdict(config).items() if key != "output"}
    _write_json(run_dir / "config.json", saved | {"name": run_dir.name})
    n_envs = config.env_count

    venv = make_vec_env(
        config.env_id,
        config.scenario,
        config.shielded,
        n_envs,
        native=config.uses_native_vector_env,
        intervention_penalty=config.intervention_penalty,
        residual_scale=config.residual_scale,
        monitor_file=str(run_dir / MONITOR_FILE),
        record_corrections=config.learn_from == "safe",
    )
    venv.seed(config.seed)
    multiplier = None
    if config.algorithm == "ppo-lagrangian":
        from geocbf_gym.train.lagrangian import LagrangeMultiplier, VecCostPenalty

        multiplier = LagrangeMultiplier(config.cost_limit, config.lagrangian_lr)
        venv = VecCostPenalty(venv, multiplier)  # the learner's reward; the monitor keeps the task's
    # Running normalisation of observations and returns (standard for SB3 on continuous control;
    # the tracking cost on R³ spans orders of magnitude).  Monitor, inside, records raw rewards.
    venv = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=0.99)
    policy_kwargs = {"net_arch": list(config.net_arch)}
    if config.algorithm in ON_POLICY:
        policy_kwargs["log_std_init"] = config.log_std_init
    common = {
        "seed": config.seed,
        "verbose": 0,
        "tensorboard_log": str(run_dir / "tensorboard"),
        "learning_rate": config.learning_rate,
        "policy_kwargs": policy_kwargs,
        "device": "cpu",
    }
    if config.algorithm in ON_POLICY:
        model = PPO("MlpPolicy", venv, n_steps=max(16, 2048 // n_envs), batch_size=256, **common)
    else:
        model = SAC("MlpPolicy", venv, learning_starts=1000, **common)
    logger = _shield_logger_class()()
    callbacks = [logger]
    if config.learn_from == "safe":
        from geocbf_gym.train.safe_action import SafeActionLearning

        callbacks.append(SafeActionLearning(config.residual_scale))
    if multiplier is not None:
        from geocbf_gym.train.lagrangian import LagrangianCallback

        callbacks.append(LagrangianCallback(multiplier))
    if config.checkpoint_every:
        callbacks.append(CheckpointCallback(max(1, config.checkpoint_every // n_envs), str(run_dir / "checkpoints")))
    start = time.perf_counter()
    model.learn(
        config.total_timesteps, callback=CallbackList(callbacks), progress_bar=progress_bar, tb_log_name="train"
    )
    wall = time.perf_counter() - start
    write_atomically(run_dir / "model.zip", model.save)
    save_normalization(venv, run_dir / NORMALIZATION_FILE)
    summary = {
        "run": run_dir.name,
        "steps": logger.steps,
        "wall_seconds": wall,
        "steps_per_second": logger.steps / wall,
        "violations": logger.violations,
        "interventions": logger.interventions,
        "infeasible": logger.infeasible,
        "active_rows": logger.active,
        "episodes": len(logger.returns),
        # The return of the training episodes: all of them, and the last ten (the latest policy's).
        "episode_return_mean": float(np.mean(logger.returns)) if logger.returns else None,
        "episode_return_last_10": float(np.mean(logger.returns[-10:])) if logger.returns else None,
    }
    if multiplier is not None:
        summary["lagrange_multiplier"] = multiplier.value
    _write_json(run_dir / "summary.json", summary)
    venv.close()
    return summary | {"run_dir": str(run_dir)}


def save_normalization(venv, path: Path) -> None:
    """Write the observation statistics of SB3's ``VecNormalize`` ``venv`` to ``path`` as JSON."""
    rms = venv.obs_rms
    data = {
        "format_version": NORMALIZATION_FORMAT,
        "mean": np.asarray(rms.mean, dtype=float).tolist(),
        "var": np.asarray(rms.var, dtype=float).tolist(),
        "count": float(rms.count),
        "epsilon": float(venv.epsilon),
        "clip_obs": float(venv.clip_obs),
    }
    write_atomically(Path(path), lambda temporary: temporary.write_text(json.dumps(data)))


def load_normalization(path: Path, size: int):
    """The observation normaliser saved by :func:`save_normalization`:
    ``obs ↦ clip((obs − mean)/√(var + ε), ±clip_obs)``, as SB3's ``VecNormalize.normalize_obs``.
    A missing, corrupt or mismatched file (``size`` observation entries) is a ValueError or
    FileNotFoundError naming the problem: evaluating without the training statistics would
    silently give another policy."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: the run's observation normalisation statistics are needed")
    try:
        data = json.loads(path.read_text())
        version = data["format_version"]
        mean, var = np.array(data["mean"], dtype=float), np.array(data["var"], dtype=float)
        epsilon, clip = float(data["epsilon"]), float(data["clip_obs"])
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path} is not a valid normalisation file ({type(exc).__name__}: {exc})") from None
    if version != NORMALIZATION_FORMAT:
        raise ValueError(f"{path} has format_version {version!r}, this version reads {NORMALIZATION_FORMAT}")
    if mean.shape != (size,) or var.shape != (size,):
        raise ValueError(f"{path} has statistics of shape {mean.shape}/{var.shape}, the env observes {size} entries")
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(var)) and np.all(var >= 0) and epsilon > 0 and clip > 0):
        raise ValueError(f"{path} has non-finite or negative statistics")
    scale = np.sqrt(var + epsilon)
    return lambda obs: np.clip((obs - mean) / scale, -clip, clip)


def load_agent(run_dir: Path):
    """``(model, normalise)`` of a saved run: the SB3 model and the observation normaliser it was
    trained with.

    ``model.zip`` is loaded with SB3, which deserialises Python objects: load runs from trusted
    sources only (module docstring).  Missing files are a FileNotFoundError naming them; a model
    whose spaces are not those of the run's env is a ValueError (it was trained on another)."""
    from stable_baselines3 import PPO, SAC

    run_dir = Path(run_dir)
    for name in ("config.json", "model.zip"):
        if not (run_dir / name).exists():
            raise FileNotFoundError(f"{run_dir / name} is missing: not a run folder written by geocbf train")
    config = json.loads((run_dir / "config.json").read_text())
    algorithm = config.get("algorithm")
    if algorithm not in ALGORITHMS:
        raise ValueError(f"{run_dir / 'config.json'} names algorithm {algorithm!r}, expected one of {ALGORITHMS}")
    # SB3 appends ".zip" to a path it cannot find; the path is checked above, so pass it as is.
    env_id = config.get("env_id")
    if env_id not in geocbf_gym.ENV_IDS:
        raise ValueError(f"{run_dir / 'config.json'} names env_id {env_id!r}, expected one of {geocbf_gym.ENV_IDS}")
    model = (SAC if algorithm == "sac" else PPO).load(run_dir / "model.zip", device="cpu")
    env = gym.make(env_id)
    expected = (env.observation_space.shape, env.action_space.shape)
    env.close()
    if (model.observation_space.shape, model.action_space.shape) != expected:
        raise ValueError(
            f"{run_dir / 'model.zip'} observes {model.observation_space.shape} and acts {model.action_space.shape}, "
            f"but {env_id} (its config.json) observes {expected[0]} and acts {expected[1]}"
        )
    normalise = load_normalization(run_dir / NORMALIZATION_FILE, model.observation_space.shape[0])
    return model, normalise


def agent_policy(run_dir: Path):
    """The saved agent of ``run_dir`` as a rollout policy ``(env, obs) -> action``
    (``train/rollout.py``): its deterministic action on the normalised observation, made the
    residual proposal if the run learned a residual (``residual_scale``).  Loads with
    :func:`load_agent` (trusted sources only)."""
    model, normalise = load_agent(run_dir)
    act = deterministic_actor(model)
    scale = json.loads((Path(run_dir) / "config.json").read_text()).get("residual_scale", 0.0)
    if not scale:
        return lambda env, obs: act(normalise(obs))
    residual = ResidualPolicy(scale)
    return lambda env, obs: residual(env, act(normalise(obs)))


def deterministic_actor(model):
    """``obs -> action``: what ``model.predict(obs, deterministic=True)[0]`` returns for one
    observation (m,), or for a batch (N, m) of them, the same numbers (tests/test_train.py;
    a batch's float32 rounding is torch's for that batch size, as in SB3's own batched predict,
    and may differ from one observation's in the last bit), at a fraction of its cost: SB3's predict
    sets the training mode, builds an action distribution and converts types on every call, and
    each layer's ``nn.Module`` call costs more than its arithmetic; together they took more time
    than the env and the shield in an evaluation episode.  PPO's action is its Gaussian's mean,
    clipped to the box; SAC's the squashed mean, unscaled to the box; both through the layers'
    own torch functions.  Any other policy falls back to ``predict``."""
    import torch
    from stable_baselines3.common.distributions import DiagGaussianDistribution
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.torch_layers import FlattenExtractor
    from stable_baselines3.sac.policies import SACPolicy

    policy = model.policy
    policy.set_training_mode(False)
    shape, low, high = model.action_space.shape, model.action_space.low, model.action_space.high
    ppo = (
        isinstance(policy, ActorCriticPolicy)
        and isinstance(policy.action_dist, DiagGaussianDistribution)
        and isinstance(policy.pi_features_extractor, FlattenExtractor)
    )
    sac = isinstance(policy, SACPolicy) and isinstance(policy.actor.features_extractor, FlattenExtractor)
    if ppo:
        layers = _torch_functions([*policy.mlp_extractor.policy_net, policy.action_net])
    elif sac and not policy.actor.use_sde:
        layers = _torch_functions([*policy.actor.latent_pi, policy.actor.mu])
    else:
        layers = None
    if layers is None:
        return lambda obs: model.predict(obs, deterministic=True)[0]

    size = model.observation_space.shape[0]

    def act(obs):
        batched = np.ndim(obs) == 2
        with torch.no_grad():
            x = torch.as_tensor(obs, dtype=torch.float32).reshape(-1, size)  # as predict's preprocessing
            for layer in layers:
                x = layer(x)
        out_shape = (x.shape[0], *shape) if batched else shape
        if ppo:
            return np.clip(x.numpy().reshape(out_shape), low, high)
        return policy.unscale_action(torch.tanh(x).numpy().reshape(out_shape))  # the squashed mean

    return act


def _torch_functions(modules):
    """The layers ``modules`` (Linear, Tanh, ReLU) as the torch functions their ``forward`` calls,
    without ``nn.Module``'s call machinery; None if another kind of layer is among them."""
    import torch

    functions = []
    for module in modules:
        if isinstance(module, torch.nn.Linear):
            functions.append(functools.partial(torch.nn.functional.linear, weight=module.weight, bias=module.bias))
        elif isinstance(module, torch.nn.Tanh):
            functions.append(torch.tanh)
        elif isinstance(module, torch.nn.ReLU):
            functions.append(torch.relu)
        else:
            return None
    return functions
