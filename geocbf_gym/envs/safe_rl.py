"""The envs in the step signature of safety-gymnasium and OmniSafe (docs: using the envs).

Those stacks step an env as ``obs, reward, cost, terminated, truncated, info = env.step(a)``:
the safety cost is a return value, not an ``info`` entry.  :class:`SafetyGymnasiumStep` gives a
single env that signature and :class:`SafetyGymnasiumVectorStep` a vector env (its cost one
float per sub-env).  The cost is the env's own ``info["cost"]``: 1.0 on a step with a violation
(g_i < 0 at some substep), else 0.0.  Put the wrapper outermost, over a shield if there is one
(a shield's step keeps Gymnasium's five values).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

__all__ = ["SafetyGymnasiumStep", "SafetyGymnasiumVectorStep"]


class SafetyGymnasiumStep(gym.Wrapper):
    """A geocbf env (or a shield over one) whose ``step`` returns
    ``(obs, reward, cost, terminated, truncated, info)``; ``reset`` is Gymnasium's."""

    def step(self, action):
        """Gymnasium's step with the cost (``info["cost"]``, a float) after the reward."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, float(info["cost"]), terminated, truncated, info


class SafetyGymnasiumVectorStep(gym.vector.VectorWrapper):
    """A geocbf vector env (or a vector shield over one) whose ``step`` returns
    ``(obs, reward, cost, terminated, truncated, info)`` with ``cost`` (N,) float64.

    A sub-env that only reset in this step (NEXT_STEP autoreset) took no step and costs 0; on
    the step where every sub-env resets, the info has no ``cost`` at all (docs: vector envs)."""

    def step(self, actions):
        """The vector env's step with the cost of every sub-env after the rewards."""
        obs, reward, terminated, truncated, info = self.env.step(actions)
        if "cost" in info:
            cost = np.where(info["_cost"], info["cost"], 0.0).astype(np.float64)
        else:
            cost = np.zeros(self.num_envs)
        return obs, reward, cost, terminated, truncated, info
