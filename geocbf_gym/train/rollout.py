"""One episode of a policy in a geocbf env, and what it measured: the loop every report runs.

:func:`rollout` resets the env (and its action space) with a seed, steps it with
``policy(env, obs) -> action`` until the episode ends (or ``max_steps``), and sums up what the
reports and the safety tests read, in an :class:`Episode`: the return, the violating steps, the
min of g over all substeps, the mean tracking error Ψ(q, q_d), and — through a shield — its
interventions, infeasible QPs and the steps each QP row was active (by the row labels of
``info["shield"]["active"]``).  ``observe(env, info)`` sees the reset and every step (the
reproduction's traces); ``frame_at`` renders one frame at a time in seconds.

:func:`rollouts` runs the first episode of every sub-env of a native vector env (shielded or
not) at once, with one ``policy(envs, obs)`` call per step for all of them, and sums up the same
:class:`Episode` per sub-env: sub-env i's is the single env's with the seed ``seeds[i]`` where
the policy acts on each sub-env as on the single env (the QP controllers do, bit for bit; an
agent's batched forward rounds as torch does for that batch, ``train/rl.py``).  Both loops add
their steps into one :class:`_Sums`, so an Episode means the same thing from either.

The evaluation of agents (``evaluate.py``, in batches), the hostile-policy evaluation
(``safety_eval.py``), the tour (``demo.py``), the reproduction (``reproduce.py``), the benchmark
(``benchmark.py``) and ``benchmarks/bench_substeps.py`` all run their episodes through these.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["Episode", "Policy", "rollout", "rollouts"]

#: A policy of a rollout: the action for the env (which exposes its model as ``env.unwrapped``)
#: and its latest observation, ``policy(env, obs)``; the baselines of ``control/policies.py``
#: take that call as they are (``rollout(env, CLFMinNorm(), seed)``).
Policy = Callable[[gym.Env, np.ndarray], Any]


@dataclass(frozen=True)
class Episode:
    """What one rollout measured (module docstring)."""

    steps: int
    episode_return: float
    violations: int  # steps with g_i < 0 at some substep
    g_min: float  # min over every region and every substep of the steps taken
    g_start: float  # min over the regions at the reset state
    tracking_error: float  # mean over the steps of Ψ(q, q_d) at the step's end
    interventions: int  # steps in which a shield changed the action (0 unshielded)
    infeasible: int  # steps in which a shield's QP was infeasible (0 unshielded)
    frame: np.ndarray | None = None  # the frame rendered at ``frame_at``, if asked
    active: dict[str, int] = field(default_factory=dict)  # steps each QP row was active, by label


class _Sums:
    """The running sums of n episodes (the fields of :class:`Episode`), one step at a time: each
    ``add`` takes the step's values of every episode as arrays (n,) and a mask ``live`` (n,) of
    the episodes still running (None: all), and leaves the others as they are."""

    def __init__(self, g_start: np.ndarray) -> None:
        n = len(g_start)
        self.g_start = g_start
        self.steps = np.zeros(n, dtype=np.int64)
        self.total = np.zeros(n)
        self.violations = np.zeros(n, dtype=np.int64)
        self.g_min = np.full(n, math.inf)
        self.psi = np.zeros(n)
        self.interventions = np.zeros(n, dtype=np.int64)
        self.infeasible = np.zeros(n, dtype=np.int64)
        self.active: dict[str, np.ndarray] = {}  # steps each QP row was active, by label

    def add(self, live, reward, violation, g_min, tracking) -> None:
        """A step's reward, violation flag, min g per region (n, K) and tracking error Ψ."""
        step_min = np.min(g_min, axis=1)
        if live is None:
            self.steps += 1
            self.total += reward
            self.violations += violation
            np.minimum(self.g_min, step_min, out=self.g_min)
            self.psi += tracking
            return
        self.steps += live
        self.total += np.where(live, reward, 0.0)  # x + 0.0 is x: the sums stay those of the live steps
        self.violations += live & violation
        np.minimum(self.g_min, np.where(live, step_min, math.inf), out=self.g_min)
        self.psi += np.where(live, tracking, 0.0)

    def add_shield(self, live, intervened, feasible, active, labels) -> None:
        """A step's shield report: interventions, feasibility and ``active`` (n, L) the rows of
        ``labels`` (L,) at their bound."""
        if live is not None:
            intervened, feasible, active = intervened & live, feasible | ~live, active & live[:, None]
        self.interventions += intervened
        self.infeasible += np.logical_not(feasible)  # not ~: the single shield's flags are Python bools
        for j in np.flatnonzero(active.any(axis=0)):  # most steps have none or a few
            counts = self.active.setdefault(str(labels[j]), np.zeros(len(self.steps), dtype=np.int64))
            counts += active[:, j]

    def episodes(self, frames=None) -> list[Episode]:
        """The Episode of each of the n episodes (with its frame, if ``frames`` has one)."""
        return [
            Episode(
                int(self.steps[i]),
                float(self.total[i]),
                int(self.violations[i]),
                float(self.g_min[i]),
                float(self.g_start[i]),
                float(self.psi[i] / max(int(self.steps[i]), 1)),
                int(self.interventions[i]),
                int(self.infeasible[i]),
                None if frames is None else frames[i],
                {label: int(counts[i]) for label, counts in self.active.items() if counts[i]},
            )
            for i in range(len(self.steps))
        ]


def rollout(
    env: gym.Env,
    policy: Policy,
    seed: int | None,
    *,
    max_steps: int | None = None,
    frame_at: float | None = None,
    observe: Callable[[gym.Env, dict], None] | None = None,
) -> Episode:
    """Run one episode of ``policy`` in ``env`` from ``reset(seed=seed)`` (module docstring).

    The env's action space is seeded with ``seed`` too, so a policy that samples it is
    reproducible.  The env is left open (the caller made it and closes it)."""
    obs, info = env.reset(seed=seed)
    env.action_space.seed(seed)
    model = env.unwrapped
    sums = _Sums(np.array([np.min(info["g"])]))
    if observe is not None:
        observe(env, info)
    frame = None
    done = False
    while not done and (max_steps is None or sums.steps[0] < max_steps):
        obs, reward, terminated, truncated, info = env.step(policy(env, obs))
        done = terminated or truncated
        sums.add(None, float(reward), bool(info["violation"]), np.reshape(info["g_min"], (1, -1)), model.tracking_error)
        shield = info.get("shield")
        if shield is not None:
            labels = shield["active"]  # the single shield's report names the active rows
            sums.add_shield(None, shield["intervened"], shield["feasible"], np.ones((1, len(labels)), bool), labels)
        if observe is not None:
            observe(env, info)
        if frame_at is not None and frame is None and model.time >= frame_at:
            frame = env.render()
    return sums.episodes([frame])[0]


def rollouts(envs: gym.vector.VectorEnv, policy: Policy, seeds, *, max_steps: int | None = None) -> list[Episode]:
    """The first episode of every sub-env of the native vector env ``envs`` (possibly under
    ``VectorCBFShield``) from ``reset(seed=seeds)``, one list of N seeds (module docstring);
    the batch steps until the last of them ends (or ``max_steps``).  ``policy(envs, obs)``
    returns the (N, m) actions.  The action space is seeded with ``seeds[0]``: a policy that
    samples it draws other actions than N single rollouts would.  The env is left open.

    ValueError for an env whose autoreset mode is not NEXT_STEP (with SAME_STEP an ended
    episode's last values are in ``final_info``; with DISABLED episodes that end apart stop the
    batch), or for a seed list of another length than N."""
    seeds = list(seeds)
    if len(seeds) != envs.num_envs:
        raise ValueError(f"rollouts needs one seed per sub-env ({envs.num_envs}), got {len(seeds)}")
    mode = envs.metadata.get("autoreset_mode")
    if mode != gym.vector.AutoresetMode.NEXT_STEP:
        raise ValueError(f"rollouts needs a vector env with autoreset_mode NEXT_STEP, got {mode}")
    obs, info = envs.reset(seed=seeds)
    envs.action_space.seed(seeds[0])
    model = envs.unwrapped
    sums = _Sums(np.min(info["g"], axis=1))
    live = np.ones(envs.num_envs, dtype=bool)
    steps = 0
    while live.any() and (max_steps is None or steps < max_steps):
        obs, reward, terminated, truncated, info = envs.step(policy(envs, obs))
        steps += 1
        every = None if live.all() else live
        sums.add(every, reward, info["violation"], info["g_min"], model.tracking_error)
        shield = info.get("shield")
        if shield is not None:
            sums.add_shield(every, shield["intervened"], shield["feasible"], shield["active"], shield["labels"][0])
        live &= ~(terminated | truncated)
    return sums.episodes()
