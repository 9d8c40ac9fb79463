"""A plant that differs from the model: a bounded input disturbance and a mass and inertia scale.

The shield's model is the env's system; a real plant (hardware, another simulator) is not.  Two
env options make the env's plant differ in the ways the robust shield can be told about
(docs/theory/sampled-data.md, "Disturbances and model error"):

* ``disturbance=Disturbance(bound, mode)``: an additive disturbance d of the input, in the
  input's own coordinates and units (a force in N on the point mass, a body-frame force and
  torque on the free flyer), |d_j| ≤ d̄_j, held over each control period as the input is.  How it
  moves (``mode``): ``"constant"`` (drawn uniformly in the box at each reset, held for the
  episode), ``"random"`` (drawn uniformly at every control period), or a callable
  ``(env, rng) -> d`` called at every control period before the step (``env`` the unwrapped env
  at the sample, ``rng`` the disturbance's generator); its answer is clipped to the box, so the
  bound holds whatever it returns.  ``train.safety_eval.adversarial_disturbance`` is one: at
  each sample it pushes against the region closest to its boundary.
* ``model_scale=s`` (s > 0): the plant's mass and inertia are s times the model's.  The env
  integrates the model under the input (u + d)/s, which is exactly that plant for the shipped
  systems (every force on them is the input; the docs page shows it).

The disturbance's generator is its own, seeded from the env's seed at a seeded reset, so that a
disturbed env draws the same scenarios as an undisturbed one with the same seeds.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["DISTURBANCE_MODES", "DISTURBANCE_STREAM", "Disturbance"]

#: The named ways a :class:`Disturbance` moves (a callable is the third kind).
DISTURBANCE_MODES = ("constant", "random")
#: The disturbance generator's stream beside a seeded reset's seed: (seed, DISTURBANCE_STREAM).
DISTURBANCE_STREAM = 0xD157


@dataclass(frozen=True)
class Disturbance:
    """An additive input disturbance |d_j| ≤ d̄_j (module docstring).

    Args:
        bound: d̄, one number for every input or one per input, ≥ 0 and finite (the input's units).
        mode: ``"constant"``, ``"random"`` or a callable ``(env, rng) -> d``.
    """

    bound: Any
    mode: str | Callable = "random"

    def bounds(self, inputs: int) -> np.ndarray:
        """d̄ as an (inputs,) array, or a ValueError naming what is wrong (checked when an env
        is made with this disturbance)."""
        try:
            bound = np.broadcast_to(np.asarray(self.bound, dtype=float), (inputs,)).copy()
        except (TypeError, ValueError):
            raise ValueError(
                f"Disturbance bound must be one number or one per input ({inputs},), got {self.bound!r}"
            ) from None
        if not np.all(np.isfinite(bound) & (bound >= 0)):
            raise ValueError(f"Disturbance bound must be non-negative and finite, got {self.bound!r}")
        if not (callable(self.mode) or self.mode in DISTURBANCE_MODES):
            raise ValueError(f"Disturbance mode must be one of {DISTURBANCE_MODES} or a callable, got {self.mode!r}")
        return bound

    def at_reset(self, bound: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The disturbance of the episode's first period: a draw for ``"constant"`` (then held),
        else zero until :meth:`at_step` sets it."""
        return rng.uniform(-bound, bound) if self.mode == "constant" else np.zeros_like(bound)

    def at_step(self, env, bound: np.ndarray, rng: np.random.Generator, held: np.ndarray) -> np.ndarray:
        """The disturbance of the coming period at ``env``'s sample (``held``: the last one)."""
        if self.mode == "constant":
            return held
        if self.mode == "random":
            return rng.uniform(-bound, bound)
        d = np.asarray(self.mode(env, rng), dtype=float)
        if d.shape != bound.shape or not np.all(np.isfinite(d)):
            raise ValueError(f"the disturbance callable must return a finite array of shape {bound.shape}, got {d!r}")
        return np.minimum(np.maximum(d, -bound), bound)
