"""``VectorCBFShield``: the CBF shield for the native vector envs, all N QPs solved at once.

It is :class:`~geocbf_gym.shields.CBFShield` applied to every sub-env of a
:class:`~geocbf_gym.envs.ManifoldSafetyVectorEnv`: the same rows (margin, linear class-K term,
kinetic-energy cap, optional CLF row; see ``shields/cbf_shield.py`` for why they make the
sampled-data hold safe), built by the same float code run on rows of N states, and the same QP
solver: ``qp.solve_batch`` runs the single shield's compiled QP kernel for every sub-env
(``control/qp/exact.py``; ``tests/test_vector_shield.py`` holds every sub-env's safe action within
1e-9 of the single shield's).

``info["shield"]`` holds the single shield's keys batched, with the mask ``info["_shield"]`` of
the sub-envs whose action was shielded (with NEXT_STEP autoreset, a sub-env that is being reset
ignores its action and is masked out): ``u_proposed``, ``u_safe`` (N, 3), ``intervened``,
``correction``, ``slack``, ``feasible``, ``kkt_residual`` (N,), ``h`` (N, K; +inf in unused
region slots) and ``active`` (N, rows) bool over the row names in ``info["shield"]["labels"]``.
Wall-clock time is kept on the wrapper (``total_solve_seconds``), not in the report.  Like the
single shield, it refuses control periods above ``MAX_CONTROL_PERIOD`` and checks after every
step that each sub-env applied its ``u_safe`` (``ShieldBypassError`` otherwise).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.error import ResetNeeded

from geocbf_gym.control import SafetyFilter
from geocbf_gym.control.policies import gain_options
from geocbf_gym.envs.base import validated_action_array, validated_flag
from geocbf_gym.shields.cbf_shield import (
    MAX_CONTROL_PERIOD,
    check_applied_input,
    filter_overrides,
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
    "region_rows",
    "reference_rows",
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
    ) -> None:
        super().__init__(env)
        model = env.unwrapped
        missing = [name for name in _MODEL_ATTRIBUTES if not hasattr(type(model), name) and not hasattr(model, name)]
        if missing:
            raise TypeError(
                f"VectorCBFShield needs a geocbf vector env (gym.make_vec(..., vectorization_mode="
                f"'vector_entry_point')) exposing {_MODEL_ATTRIBUTES}; {type(model).__name__} lacks {missing}"
            )
        require_unit_box(env.single_action_space, "VectorCBFShield", model.system.input_dim)
        require_supported_period(model.control_period, "VectorCBFShield", self.max_control_period)
        self.use_clf = validated_flag("use_clf", use_clf)
        self._overrides = filter_overrides(
            model.system,
            **dict(gamma=gamma, mu=mu, alpha=alpha, epsilon=epsilon, eta=eta, slack_weight=slack_weight),
            **dict(H=H, margin=margin, energy_limit=energy_limit, linear_rate=linear_rate),
        )
        self.margin, self.energy_limit = self._overrides["margin"], self._overrides["energy_limit"]
        # Validate the gains now, before any reset (the env knows its scenarios' gains already).
        self._gains = model.scenario_gains
        self._filter: SafetyFilter = self._make_filter(self._gains)
        self._batch = self._filter.batch(self.num_envs, model.max_regions)
        self._ready = False  # a reset of this wrapper must come first
        n = self.num_envs
        self.total_steps = self.total_interventions = self.total_infeasible = 0
        self.total_solve_seconds = 0.0
        self.episode_interventions = np.zeros(n, dtype=np.int64)
        self.episode_infeasible = np.zeros(n, dtype=np.int64)

    #: Longest control period accepted (as ``CBFShield.max_control_period``).
    max_control_period: float = MAX_CONTROL_PERIOD

    def _make_filter(self, gains) -> SafetyFilter:
        options = gain_options(gains) | self._overrides
        return SafetyFilter(self.env.unwrapped.system, use_clf=self.use_clf, **options)

    def reset(self, *, seed=None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        scenarios = self.env.unwrapped.scenarios
        gains = scenarios[0].gains
        if any(scenario.gains != gains for scenario in scenarios):
            raise ValueError("VectorCBFShield needs the same controller gains in every sub-env's scenario")
        if gains != self._gains:
            self._filter, self._gains = self._make_filter(gains), gains
            self._batch = self._filter.batch(self.num_envs, self.env.unwrapped.max_regions)
        self._ready = True
        mask = (
            np.ones(self.num_envs, dtype=bool) if not options or "reset_mask" not in options else options["reset_mask"]
        )
        self.episode_interventions[mask] = 0
        self.episode_infeasible[mask] = 0
        return obs, info

    def shield(self, actions) -> tuple[np.ndarray, dict[str, Any]]:
        """The safe actions (N, 3) for the proposed ``actions`` at the current states, and the report."""
        if not self._ready:
            raise ResetNeeded("call reset() before step()")
        a = validated_action_array(actions, (self.num_envs, *self.single_action_space.shape), "proposed actions")
        model = self.env.unwrapped
        limit = model.action_limit
        u_proposed = limit[:, None] * np.clip(a, -1.0, 1.0)
        batch = self._batch
        batch.replace(  # the env's rows (read-only views), not copies
            X=model.state_flat,
            regions=model.region_rows,
            references=model.reference_rows,
            times=model.time,
            u_proposed=u_proposed,
            limit=limit,
        )
        self.total_solve_seconds += self._filter.run(batch)
        u_safe = batch.u.copy()
        correction = np.sqrt(np.sum((u_safe - u_proposed) ** 2, axis=1))
        report = {
            "u_proposed": u_proposed,
            "u_safe": u_safe,
            "intervened": correction > 1e-12 * limit,
            "correction": correction,
            "slack": batch.slack.copy(),
            "feasible": batch.status == 1,
            "active": batch.active.copy(),
            "labels": batch.labels,
            "h": batch.h.copy(),
            "kkt_residual": batch.residual.copy(),
        }
        return np.clip(u_safe / limit[:, None], -1.0, 1.0), report

    def step(self, actions):
        safe_actions, report = self.shield(actions)
        shielded = ~self.env.unwrapped.autoreset_pending if _next_step(self.env) else np.ones(self.num_envs, dtype=bool)
        obs, reward, terminated, truncated, info = self.env.step(safe_actions)
        applied = info.get("_u", shielded) & shielded
        check_applied_input(
            info.get("u"), report["u_safe"], self.env.unwrapped.action_limit, "VectorCBFShield", applied
        )
        info["shield"], info["_shield"] = report, shielded
        intervened = report["intervened"] & shielded
        infeasible = ~report["feasible"] & shielded
        self.total_steps += int(np.sum(shielded))
        self.total_interventions += int(np.sum(intervened))
        self.total_infeasible += int(np.sum(infeasible))
        # A sub-env that is reset in this step (NEXT_STEP) starts its episode counts at zero.
        self.episode_interventions = np.where(shielded, self.episode_interventions + intervened, 0)
        self.episode_infeasible = np.where(shielded, self.episode_infeasible + infeasible, 0)
        if not _next_step(self.env):  # SAME_STEP: the counts of an ended episode are in this step's report only
            ended = terminated | truncated
            self.episode_interventions[ended] = 0
            self.episode_infeasible[ended] = 0
        return obs, reward, terminated, truncated, info


def _next_step(env) -> bool:
    return env.metadata.get("autoreset_mode") == gym.vector.AutoresetMode.NEXT_STEP
