"""``CBFShield``: projects any proposed action through the geometric CBF(-CLF)-QP.

At every step the shield reads the model from ``env.unwrapped`` (system, scenario, state,
time, action limit), builds the CBF rows of every safety region (and, with ``use_clf=True``, the
CLF row of the reference) and returns the input closest to the proposed one in the H-metric
that satisfies ḣ_i + μ h_i³ ≥ 0 for every region within the input bounds (SPEC.md §1,
``control/qp.py``).  The env then applies it for one control period.

**Sampled-data safety.**  The QP certifies the CBF condition at the sampling instant only; the
input is then held for the control period Δ while the state and the regions move.  Three
documented choices make that safe in practice (``control/safety_filter.py``):

* a *margin* m: every region is tightened to g_i − m ≥ 0, so what the hold loses between
  samples is taken from m, not from the true set;
* a *linear class-K term* κh added to the paper's μh³ (``linear_rate``): h³ barely pulls back
  small hold errors, which then accumulate; κh returns h to the safe side at a rate ∝ its deficit;
* a *kinetic-energy cap* (``energy_limit``): without it, a policy can slide the body fast along a
  curved boundary until the bounded input cannot hold it and the QP turns infeasible.

The defaults were chosen by measurement: at Δ = 20 ms they give zero violations at substep
resolution and zero infeasible QPs under random and adversarial policies in every paper
scenario and 50 random ones per env (``geocbf safety``, results/shield/; ``tests/test_shield.py``
keeps it so), and so do the shorter periods measured (5 and 10 ms).  Longer periods lose it: at
40 ms the adversarial policy drives some random R³ scenarios into violations and infeasible QPs,
at 100 ms all three envs violate — the hold error grows like Δ² and the fixed margin no longer
covers it.  So the shield **refuses control periods above** ``MAX_CONTROL_PERIOD`` = 20 ms at
construction, naming the limit, rather than accept a period at which its guarantee is not
measured to hold (results/shield/ has the table for 5–100 ms).

**It checks that the env applied its input.**  A wrapper between the shield and the env that
changes actions (``TransformAction``, ``RescaleAction``, ``ClipAction``: any
``gymnasium.ActionWrapper``) would silently defeat it, so such wrappers are refused at
construction, and after every step the shield compares ``info["u"]`` (the input the env
applied) with its ``u_safe`` and raises :class:`ShieldBypassError` if they differ.  Wrappers that
leave actions alone may sit under it: gymnasium's ``TimeLimit``, ``OrderEnforcing``,
``PassiveEnvChecker``, ``RecordEpisodeStatistics``, observation and reward wrappers, SB3's
``Monitor``.

**Infeasibility.**  If the input bounds cannot satisfy every CBF row, the QP's least-violation
rule picks the action (``control/qp.py``), ``info["shield"]["feasible"]`` is False and the
counter ``infeasible`` grows; the proposed action is never passed through silently.

``info["shield"]`` holds ``u_proposed`` and ``u_safe`` (physical inputs), ``intervened``,
``correction`` (|u_safe − u_proposed|), ``slack`` (the CLF slack δ), ``feasible``, ``active``
(labels of the active rows: "clf", "cbf:i", "u_max:j", "u_min:j"), ``h`` (the CBF values at the
sample, one per region slot as ``info["g"]``) and ``kkt_residual``.  The report is a function of
the state and the action alone (gymnasium's and SB3's ``check_env`` compare infos of identical
steps): wall-clock time is kept on the wrapper instead, in ``total_solve_seconds``.
Gymnasium's SyncVectorEnv batches these reports too (``wrappers=[CBFShield]``).
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from geocbf_gym.control import BACKENDS, SafetyFilter
from geocbf_gym.control.policies import gain_options
from geocbf_gym.envs.base import validated_action_array, validated_flag
from geocbf_gym.systems.regions import region_rows

__all__ = [
    "DEFAULT_LINEAR_RATE",
    "MAX_CONTROL_PERIOD",
    "CBFShield",
    "ShieldBypassError",
    "filter_overrides",
]

# κ of the linear class-K term added to μh³ (control/safety_filter.py), in 1/s.
DEFAULT_LINEAR_RATE = 20.0
# Longest control period (s) at which the defaults are measured to keep every episode safe
# (module docstring); the shields refuse longer ones.
MAX_CONTROL_PERIOD = 0.02
# Relative agreement of the applied input info["u"] with u_safe: the env rescales the action
# (u_safe / ū) · ū, which costs a few ulps.
_APPLIED_INPUT_RTOL = 1e-9


class ShieldBypassError(RuntimeError):
    """The env applied an input other than the shield's safe one (a wrapper under the shield
    changed the action); the shield cannot vouch for the state any more."""


_MODEL_ATTRIBUTES = ("system", "scenario", "scenario_gains", "state", "time", "action_limit")


def filter_overrides(system, *, H, margin, energy_limit, linear_rate, **gains) -> dict:
    """The :class:`~geocbf_gym.control.SafetyFilter` keywords a shield sets over the scenario's
    gains: the gains given (not None), H, and the sampled-data choices, by default the system's
    own (``shield_margin``, ``shield_energy_limit``; module docstring)."""

    def default(name: str, given):
        if given is not None:
            return given
        value = getattr(system, name, None)
        if value is None:
            option = name.removeprefix("shield_")
            raise ValueError(f"{type(system).__name__} declares no {name}; give the shield {option}= explicitly")
        return value

    return {name: value for name, value in gains.items() if value is not None} | {
        "H": H,
        "margin": default("shield_margin", margin),
        "energy_limit": default("shield_energy_limit", energy_limit),
        "linear_rate": DEFAULT_LINEAR_RATE if linear_rate is None else linear_rate,
    }


def require_supported_period(control_period: float, shield: str, limit: float = MAX_CONTROL_PERIOD) -> None:
    """ValueError for a control period longer than the shield supports (module docstring)."""
    if control_period > limit:
        raise ValueError(
            f"{shield} supports control periods up to {limit * 1e3:g} ms (MAX_CONTROL_PERIOD), got "
            f"{control_period * 1e3:g} ms: beyond it the sampled-data margin is not measured to keep the env safe"
        )


def require_no_action_wrappers(env, shield: str) -> None:
    """TypeError if a wrapper that changes actions sits between the shield and the env."""
    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.ActionWrapper):
            raise TypeError(
                f"{shield} must sit directly over the env's actions, but {type(env).__name__} (an ActionWrapper) is "
                "between them and would change the safe action; put action wrappers outside the shield"
            )
        env = env.env


def check_applied_input(u_applied, u_safe, limit, shield: str, rows=None) -> None:
    """ShieldBypassError unless the env applied ``u_safe`` (to rounding).  For a batch, ``limit``
    is (N,) and ``rows`` (N,) bool selects the sub-envs that applied an input this step."""
    if rows is not None and not np.any(rows):
        return  # no sub-env applied an input in this step (all were being reset)
    if u_applied is None:
        raise ShieldBypassError(f"{shield} cannot check the applied input: the step's info has no 'u'")
    if rows is None and isinstance(u_applied, np.ndarray) and u_applied.shape == np.shape(u_safe):
        # One env: compare on floats (a third of the numpy version's cost, on every step).
        tolerance = _APPLIED_INPUT_RTOL * float(limit)
        if all(abs(x - y) <= tolerance for x, y in zip(u_applied.tolist(), u_safe.tolist())):
            return
    u_applied, u_safe, limit = np.asarray(u_applied, dtype=float), np.asarray(u_safe), np.asarray(limit, dtype=float)
    tolerance = _APPLIED_INPUT_RTOL * (limit[:, None] if limit.ndim else limit)
    differs = np.abs(u_applied - u_safe) > tolerance if u_applied.shape == u_safe.shape else np.True_
    if rows is not None and u_applied.shape == u_safe.shape:
        differs = differs & np.asarray(rows)[:, None]
    if np.any(differs):
        raise ShieldBypassError(
            f"{shield}: the env applied u = {u_applied.tolist()} but the shield chose u_safe = {u_safe.tolist()}; a "
            "wrapper between the shield and the env changes actions (only action-preserving wrappers may sit under it)"
        )


def require_unit_box(space, shield: str, inputs: int) -> None:
    """The geocbf envs' action space Box(-1, 1, (inputs,)), or a TypeError naming the shield."""
    unit_box = isinstance(space, spaces.Box) and space.shape == (inputs,)
    if not (unit_box and np.all(space.low == -1) and np.all(space.high == 1)):
        raise TypeError(f"{shield} expects the Box(-1, 1, ({inputs},)) action space of the geocbf envs, got {space}")


def _active_labels(labels: tuple[str, ...], flags: list[bool]) -> tuple[str, ...]:
    """The labels of the active rows (most steps have none)."""
    return tuple(label for label, on in zip(labels, flags) if on) if True in flags else ()


class CBFShield(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Safety shield for the geocbf envs (see the module docstring).

    Args:
        env: a geocbf env, possibly wrapped.
        use_clf: add the soft CLF row (with the proposal u_ff this is the paper's CBF-CLF-QP).
        gamma, mu: CBF gains (default: the scenario's, SPEC.md §6).
        alpha, epsilon, eta, slack_weight: CLF gains and λ (default: the scenario's).
        H: 3×3 symmetric positive definite cost metric (default identity).
        margin: region tightening m ≥ 0 for sampled-data safety (default: the system's
            ``shield_margin``).
        energy_limit: kinetic-energy cap E_max that keeps the CBF rows feasible under the input
            bounds (default: the system's ``shield_energy_limit``; ``math.inf`` turns it off; see
            control/safety_filter.py).
        linear_rate: κ of the linear class-K term κh added to μh³ (default
            ``DEFAULT_LINEAR_RATE``; 0 gives the paper's condition).
        backend: "active-set" (exact, default) or "cvxpy" (Clarabel reference).
    """

    def __init__(
        self,
        env: gym.Env,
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
        backend: str = "active-set",
    ) -> None:
        options = dict(
            gamma=gamma,
            mu=mu,
            alpha=alpha,
            epsilon=epsilon,
            eta=eta,
            slack_weight=slack_weight,
            H=H,
            margin=margin,
            energy_limit=energy_limit,
            linear_rate=linear_rate,
        )
        gym.utils.RecordConstructorArgs.__init__(self, use_clf=use_clf, backend=backend, **options)
        gym.Wrapper.__init__(self, env)
        model = env.unwrapped
        missing = [name for name in _MODEL_ATTRIBUTES if not hasattr(type(model), name) and not hasattr(model, name)]
        if missing:
            raise TypeError(
                f"CBFShield needs a geocbf env exposing {_MODEL_ATTRIBUTES}; {type(model).__name__} lacks {missing}"
            )
        require_unit_box(env.action_space, "CBFShield", model.system.input_dim)
        require_no_action_wrappers(env, "CBFShield")
        require_supported_period(model.control_period, "CBFShield", self.max_control_period)
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.use_clf = validated_flag("use_clf", use_clf)
        overrides = filter_overrides(model.system, **options)
        self.margin, self.energy_limit = overrides["margin"], overrides["energy_limit"]
        self._overrides = overrides | {"backend": backend}
        # Validate the gains now, before any reset (the env knows its scenarios' gains already).
        self._filter = self._make_filter(model.scenario_gains)
        self._slots = getattr(model, "max_regions", None)
        self._batch = None  # the filter's arrays for this env, made at reset
        self._scenario = model.scenario
        self._ready = False  # a reset of this wrapper must come first
        self.total_steps = self.total_interventions = self.total_infeasible = 0
        self.total_solve_seconds = 0.0
        self.episode_interventions = self.episode_infeasible = 0

    #: Longest control period the shield accepts (``MAX_CONTROL_PERIOD``); a subclass may raise
    #: it only to *measure* what happens beyond (results/shield/), never to claim safety there.
    max_control_period: float = MAX_CONTROL_PERIOD

    def _make_filter(self, gains) -> SafetyFilter:
        model = self.env.unwrapped
        self._filter_gains = gains
        return SafetyFilter(model.system, use_clf=self.use_clf, **(gain_options(gains) | self._overrides))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        model = self.env.unwrapped
        scenario = model.scenario
        if scenario is not self._scenario or self._batch is None:
            if scenario.gains != self._filter_gains:
                self._filter = self._make_filter(scenario.gains)
            self._batch = self._filter.batch(1, self._slots or len(scenario.regions))
            self._batch.regions[0] = region_rows(scenario.regions, self._batch.slots)
            self._batch.references[0] = scenario.reference.row
            self._scenario = scenario
        self._ready = True
        self.episode_interventions = self.episode_infeasible = 0
        return obs, info

    def shield(self, action) -> tuple[np.ndarray, dict[str, Any]]:
        """The safe action for ``action`` at the env's current state, and the shield's report."""
        if not self._ready:
            raise gym.error.ResetNeeded("call reset() before step()")
        a = validated_action_array(action, self.env.action_space.shape, "proposed action")
        model = self.env.unwrapped
        limit = model.action_limit
        u_proposed = limit * np.minimum(np.maximum(a, -1.0), 1.0)  # np.clip's wrapper costs more than the work
        batch = self._batch
        batch.X[0] = model.state_flat if hasattr(model, "state_flat") else model.system.flatten_state(*model.state)
        batch.times[0] = model.time
        batch.u_proposed[0] = u_proposed
        batch.limit[0] = limit
        self.total_solve_seconds += self._filter.run(batch)
        u_safe = batch.u[0].copy()
        difference = u_safe - u_proposed
        correction = math.sqrt(float(difference @ difference))
        report = {
            "u_proposed": u_proposed,
            "u_safe": u_safe,
            "intervened": correction > 1e-12 * limit,
            "correction": correction,
            "slack": float(batch.slack[0]),
            "feasible": bool(batch.status[0] == 1),
            "active": _active_labels(batch.labels, batch.active[0].tolist()),
            "h": batch.h[0].copy(),
            "kkt_residual": float(batch.residual[0]),
        }
        return np.minimum(np.maximum(u_safe / limit, -1.0), 1.0), report

    def step(self, action):
        safe_action, report = self.shield(action)
        obs, reward, terminated, truncated, info = self.env.step(safe_action)
        check_applied_input(info.get("u"), report["u_safe"], self.env.unwrapped.action_limit, "CBFShield")
        info["shield"] = report
        self.total_steps += 1
        self.total_interventions += report["intervened"]
        self.episode_interventions += report["intervened"]
        self.total_infeasible += not report["feasible"]
        self.episode_infeasible += not report["feasible"]
        return obs, reward, terminated, truncated, info
