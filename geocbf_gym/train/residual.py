"""Residual policies: the learner corrects the geometric CLF controller instead of replacing it.

With ``residual_scale`` s > 0 the learner's action a ∈ [−1, 1]ᵐ is a correction to the CLF
min-norm controller's action a_CLF (``control/policies.py``), and the proposal handed to the
shield (or to the env, unshielded) is

    a_proposed = clip(a_CLF(x, t) + s·a, −1, 1).

A policy that outputs a ≈ 0 is the model-based controller, so training starts from a working
tracker and only has to learn what the controller misses (here, mostly what the shield's
corrections cost it); this is a standard way for RL to improve on a controller without
re-learning it, and it keeps the unshielded learner from drifting off on the unbounded R³
workspace.  The learner is still trained on its own action a (PPO's log-probabilities stay
exact).  :class:`ResidualAction` is the env wrapper for training; :class:`ResidualPolicy` the same
map for evaluation, where the trained agent's action is turned into the proposal.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
from typing_extensions import override

from geocbf_gym.control import CLFMinNorm

__all__ = ["ResidualAction", "ResidualPolicy"]


class ResidualPolicy:
    """``(env, a) ↦ clip(a_CLF + s·a, −1, 1)`` (module docstring) for a geocbf env, possibly wrapped.

    Args:
        scale: s > 0, the largest correction as a fraction of the input bound (at most 2, which
            reaches every action from any a_CLF).
    """

    def __init__(self, scale: float) -> None:
        number = isinstance(scale, (int, float)) and not isinstance(scale, bool)  # True is no scale
        if not (number and math.isfinite(scale) and 0 < scale <= 2):
            raise ValueError(f"residual scale must be a number in (0, 2], got {scale!r}")
        self.scale = float(scale)
        self.controller = CLFMinNorm()

    def __call__(self, env, action) -> np.ndarray:
        """The proposal for ``env``'s current state and the learner's ``action`` (finite: an
        infinite correction would pass the clip as a full-force proposal; a ValueError)."""
        correction = np.asarray(action, dtype=float)
        if not np.all(np.isfinite(correction)):
            raise ValueError(f"the learner's action must be finite, got {correction.tolist()}")
        return np.clip(self.controller(env) + self.scale * correction, -1.0, 1.0)


class ResidualAction(gym.ActionWrapper):
    """Turns the learner's action into the residual proposal (module docstring); put it over the
    shield (``ResidualAction(CBFShield(env), s)``), so that the shield sees the whole proposal.

    Args:
        env: a geocbf env, possibly wrapped (in :class:`~geocbf_gym.shields.CBFShield`).
        scale: s of :class:`ResidualPolicy`.
    """

    def __init__(self, env: gym.Env, scale: float) -> None:
        super().__init__(env)
        self.residual = ResidualPolicy(scale)

    @override
    def action(self, action) -> np.ndarray:
        """The proposal for the learner's ``action``."""
        return self.residual(self.env, action)
