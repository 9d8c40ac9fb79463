"""PPO-Lagrangian: the constrained-RL baseline, learning a multiplier on the episode cost.

The constrained problem is: maximise the return J_r subject to the episode cost J_c ≤ d, where
the cost is ``info["cost"]`` (1 for a step with a violation at any substep) and d is the cost
budget ``cost_limit``.  Its Lagrangian relaxation is max over π, min over λ ≥ 0 of
J_r − λ (J_c − d).  PPO works on the policy with the shaped reward

    r' = (r − λ c) / (1 + λ)

(the division keeps the reward's scale bounded as λ grows, as common PPO-Lagrangian
implementations do with their advantages).  After every rollout the multiplier takes one step
of projected dual ascent on the episodes that ended in it:

    λ ← max(0, λ + η_λ (mean episode cost − d)).

So λ grows while the policy violates more than the budget and shrinks back when it stays below
it.  Unlike the shield, this gives no guarantee: the constraint is met, at best, on average and
only after the multiplier has grown.  It is the standard comparison in safe RL.
"""

from __future__ import annotations

import math

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from typing_extensions import override

__all__ = ["LagrangeMultiplier", "LagrangianCallback", "VecCostPenalty"]


class LagrangeMultiplier:
    """The multiplier λ ≥ 0 of the episode-cost constraint J_c ≤ ``cost_limit`` (module docstring).

    Args:
        cost_limit: the budget d ≥ 0 of violating steps per episode.
        learning_rate: the dual step size η_λ > 0.
        initial: λ at the start, ≥ 0.
    """

    def __init__(self, cost_limit: float, learning_rate: float, initial: float = 0.0) -> None:
        for name, value, low in (("cost_limit", cost_limit, 0.0), ("initial", initial, 0.0)):
            if not (math.isfinite(value) and value >= low):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if not (math.isfinite(learning_rate) and learning_rate > 0):
            raise ValueError(f"learning_rate must be a positive finite number, got {learning_rate!r}")
        self.cost_limit = float(cost_limit)
        self.learning_rate = float(learning_rate)
        self.value = float(initial)

    def update(self, episode_costs) -> float:
        """One step of projected dual ascent on the mean of ``episode_costs``; returns the new λ
        (unchanged when no episode ended)."""
        costs = np.asarray(episode_costs, dtype=float)
        if costs.size:
            self.value = max(0.0, self.value + self.learning_rate * (float(costs.mean()) - self.cost_limit))
        return self.value


class VecCostPenalty(VecEnvWrapper):
    """The shaped reward (r − λ c) / (1 + λ) of every step, c = ``info["cost"]``, with λ read from
    ``multiplier`` at each step (so the callback's updates take effect at once)."""

    def __init__(self, venv: VecEnv, multiplier: LagrangeMultiplier) -> None:
        super().__init__(venv)
        self.multiplier = multiplier

    @override
    def reset(self):
        return self.venv.reset()

    @override
    def step_wait(self):
        obs, reward, dones, infos = self.venv.step_wait()
        cost = np.array([info["cost"] for info in infos], dtype=np.float32)
        lam = np.float32(self.multiplier.value)
        return obs, (reward - lam * cost) / (1.0 + lam), dones, infos


class LagrangianCallback(BaseCallback):
    """Collects the costs of the episodes that end in a rollout (``info["episode_cost"]``, from
    the safety statistics) and updates the multiplier at the rollout's end; logs
    ``lagrangian/lambda`` and ``lagrangian/episode_cost``."""

    def __init__(self, multiplier: LagrangeMultiplier) -> None:
        super().__init__()
        self.multiplier = multiplier
        self._costs: list[float] = []
        self.updates = 0

    @override
    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            if "episode_cost" in info:
                self._costs.append(float(info["episode_cost"]))
        return True

    @override
    def _on_rollout_end(self) -> None:
        if self._costs:
            self.logger.record("lagrangian/episode_cost", float(np.mean(self._costs)))
            self.updates += 1
        self.multiplier.update(self._costs)
        self.logger.record("lagrangian/lambda", self.multiplier.value)
        self._costs.clear()
