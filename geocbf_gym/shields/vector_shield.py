"""``VectorCBFShield``: the CBF shield for the native vector envs, all N QPs solved at once.

It is :class:`~geocbf_gym.shields.CBFShield` applied to every sub-env of a
:class:`~geocbf_gym.envs.ManifoldSafetyVectorEnv`: the same rows (margin, linear class-K term,
kinetic-energy cap, optional CLF row; see ``shields/cbf_shield.py`` for why they make the
sampled-data hold safe, and for the sampled-data rule: the class-K rate capped at 1/Δ and the
verified hold), and the same step: one compiled call solves every sub-env's QP, advances the
sub-envs under the answers and verifies each sub-env's period (``shields/core.py``), the kernel
the single shield runs on a batch of one (``tests/test_vector_shield.py`` holds sub-env i to the
single shield with the same seed).

``info["shield"]`` holds the single shield's keys batched, with the mask ``info["_shield"]`` of
the sub-envs whose action was shielded (with NEXT_STEP autoreset, a sub-env that is being reset
ignores its action and is masked out): ``u_proposed``, ``u_safe`` (N, m), ``intervened``,
``correction``, ``slack``, ``feasible``, ``kkt_residual``, ``tightened`` (N,), ``h`` (N, K; +inf in unused
region slots), ``active`` (N, rows) bool over the row names ``labels`` (N, rows), the same in
every row: like every entry of the info, batched by sub-env, so gymnasium's ``DictInfoToList``
(and RLlib, which uses it) splits the info into one dict per sub-env.
Wall-clock time is kept on the wrapper (``total_solve_seconds``), not in the report.  Like the
single shield, it refuses control periods above ``MAX_CONTROL_PERIOD``, and a wrapper under it
that changes the actions raises ``ShieldBypassError`` before any sub-env moves.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.error import ResetNeeded

from geocbf_gym.envs.base import validated_action_array
from geocbf_gym.shields.core import (
    MAX_CONTROL_PERIOD,
    ShieldCore,
    require_no_action_wrappers,
    require_supported_period,
    require_unit_box,
)

__all__ = ["VectorCBFShield"]

_MODEL_ATTRIBUTES = (
    "system",
    "scenarios",
    "scenario_gains",
    "state_flat",
    "time",
    "action_limit",
    "kernels",
)


class VectorCBFShield(gym.vector.VectorWrapper):
    """Safety shield for the geocbf vector envs (module docstring); the arguments are those of
    :class:`~geocbf_gym.shields.CBFShield` (one value for all sub-envs), without ``backend``:
    the batched solver is the exact active-set one."""

    def __init__(
        self,
        env: gym.vector.VectorEnv,
        *,
        use_clf: bool = False,
        gamma: float | None = None,
        mu: float | None = None,
        alpha: float | None = None,
        epsilon: float | None = None,
        eta: float | None = None,
        slack_weight: float | None = None,
        H=None,
        margin: float | None = None,
        energy_limit: float | None = None,
        linear_rate: float | None = None,
        unsafe_ok: bool = False,
        disturbance_bound=None,
        model_scale=None,
        clf_multiplier_limit: float | str | None = "held-input",
        verify_hold: bool = True,
    ) -> None:
        super().__init__(env)
        model = env.unwrapped
        missing = [name for name in _MODEL_ATTRIBUTES if not hasattr(type(model), name) and not hasattr(model, name)]
        if missing:
            raise TypeError(
                f"VectorCBFShield needs a geocbf vector env (gym.make_vec(..., vectorization_mode="
                f"'vector_entry_point')) exposing {_MODEL_ATTRIBUTES}; {type(model).__name__} lacks {missing}"
            )
        require_no_action_wrappers(env, "VectorCBFShield")
        require_unit_box(env.single_action_space, "VectorCBFShield", model.system.input_dim)
        robust = disturbance_bound is not None or model_scale is not None
        require_supported_period(model.control_period, "VectorCBFShield", self.max_control_period, robust)
        options = dict(gamma=gamma, mu=mu, alpha=alpha, epsilon=epsilon, eta=eta, slack_weight=slack_weight)
        options |= dict(H=H, margin=margin, energy_limit=energy_limit, linear_rate=linear_rate, unsafe_ok=unsafe_ok)
        options |= dict(disturbance_bound=disturbance_bound, model_scale=model_scale)
        options["clf_multiplier_limit"] = clf_multiplier_limit
        options["verify_hold"] = verify_hold
        self._core = ShieldCore(
            model.system,
            model.scenario_gains,
            model.kernels,
            use_clf=use_clf,
            backend="active-set",
            options=options,
            control_period=model.control_period,
            name="VectorCBFShield",
        )
        self.use_clf, self.margin, self.energy_limit = self._core.use_clf, self._core.margin, self._core.energy_limit
        self._ready = False  # a reset of this wrapper must come first

    #: Longest control period accepted (as ``CBFShield.max_control_period``).
    max_control_period: float = MAX_CONTROL_PERIOD

    # The counters, from the shared core (``shields/core.py``); the episode counts are (N,).
    total_steps = property(lambda self: self._core.total_steps, doc="Shielded sub-env steps so far.")
    total_interventions = property(lambda self: self._core.total_interventions, doc="Sub-env steps changed.")
    total_infeasible = property(lambda self: self._core.total_infeasible, doc="Sub-env steps with an infeasible QP.")
    total_solve_seconds = property(lambda self: self._core.total_solve_seconds, doc="Wall-clock time in the QPs.")
    total_active = property(
        lambda self: dict(self._core.total_active),
        doc="Sub-env steps in which each QP row was active, by row label.",
    )
    episode_interventions = property(lambda self: self._core.episode_interventions.copy(), doc="Per sub-env (N,).")
    episode_infeasible = property(lambda self: self._core.episode_infeasible.copy(), doc="Per sub-env (N,).")

    def reset(self, *, seed=None, options: dict[str, Any] | None = None):
        """Reset the vector env (or the sub-envs of ``options["reset_mask"]``) and their episode counts."""
        obs, info = self.env.reset(seed=seed, options=options)
        scenarios = self.env.unwrapped.scenarios
        gains = scenarios[0].gains
        if any(scenario.gains != gains for scenario in scenarios):
            raise ValueError("VectorCBFShield needs the same controller gains in every sub-env's scenario")
        self._core.use_gains(gains)
        self._ready = True
        mask = (
            np.ones(self.num_envs, dtype=bool) if not options or "reset_mask" not in options else options["reset_mask"]
        )
        self._core.start_episodes(mask)
        return obs, info

    def shield(self, actions) -> tuple[np.ndarray, dict[str, Any]]:
        """The safe actions (N, m) for the proposed ``actions`` at the current states, and the
        report, without stepping."""
        self._require_reset()
        a = validated_action_array(actions, (self.num_envs, *self.single_action_space.shape), "proposed actions")
        safe_actions = self._core.solve(np.clip(a, -1.0, 1.0))
        return safe_actions, self._core.report()

    def jacobian(self) -> np.ndarray:
        """∂a_safe/∂a_proposed (N, m, m) of every sub-env at the last :meth:`shield` or :meth:`step`
        (action units; ``ShieldCore.jacobian``)."""
        self._require_reset()
        return self._core.jacobian()

    def step(self, actions):
        """Step the vector env with the safe actions for ``actions`` (N, m) (module docstring)."""
        self._require_reset()
        shielded = ~self.env.unwrapped.autoreset_pending if _next_step(self.env) else np.ones(self.num_envs, dtype=bool)
        obs, reward, terminated, truncated, info = self._core.drive(self.env.step, actions)
        report = self._core.report()
        info["shield"], info["_shield"] = report, shielded
        self._core.count(report, shielded)
        if not _next_step(self.env):  # SAME_STEP: the counts of an ended episode are in this step's report only
            self._core.start_episodes(terminated | truncated)
        return obs, reward, terminated, truncated, info

    def _require_reset(self) -> None:
        if not self._ready:
            raise ResetNeeded("call reset() before step()")


def _next_step(env) -> bool:
    return env.metadata.get("autoreset_mode") == gym.vector.AutoresetMode.NEXT_STEP
