"""One episode of a policy in a geocbf env, and what it measured: the loop every report runs.

:func:`rollout` resets the env (and its action space) with a seed, steps it with
``policy(env, obs) -> action`` until the episode ends (or ``max_steps``), and sums up what the
reports and the safety tests read, in an :class:`Episode`: the return, the violating steps, the
min of g over all substeps, the mean tracking error Ψ(q, q_d), and — through a shield — its
interventions, infeasible QPs and the steps each QP row was active (by the row labels of
``info["shield"]["active"]``).  ``observe(env, info)`` sees the reset and every step (the
reproduction's traces); ``frame_at`` renders one frame at a time in seconds.

The evaluation of agents (``evaluate.py``), the hostile-policy evaluation (``safety_eval.py``),
the tour (``demo.py``), the reproduction (``reproduce.py``), the benchmark (``benchmark.py``) and
``benchmarks/bench_substeps.py`` all run their episodes through it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["Episode", "Policy", "rollout"]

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
    g_start = float(np.min(info["g"]))
    if observe is not None:
        observe(env, info)
    steps = violations = interventions = infeasible = 0
    total = psi_sum = 0.0
    g_min, frame = math.inf, None
    active: dict[str, int] = {}
    done = False
    while not done and (max_steps is None or steps < max_steps):
        obs, reward, terminated, truncated, info = env.step(policy(env, obs))
        done = terminated or truncated
        steps += 1
        total += float(reward)
        violations += bool(info["violation"])
        g_min = min(g_min, float(np.min(info["g_min"])))
        psi_sum += model.tracking_error
        shield = info.get("shield")
        if shield is not None:
            interventions += bool(shield["intervened"])
            infeasible += not shield["feasible"]
            for label in shield["active"]:
                active[label] = active.get(label, 0) + 1
        if observe is not None:
            observe(env, info)
        if frame_at is not None and frame is None and model.time >= frame_at:
            frame = env.render()
    tracking = psi_sum / max(steps, 1)
    return Episode(steps, total, violations, g_min, g_start, tracking, interventions, infeasible, frame, active)
