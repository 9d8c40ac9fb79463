"""What the single and the vector shield share: the filter, its batch, the report and the counters.

:class:`CBFShield` is a :class:`ShieldCore` of one env and :class:`VectorCBFShield` one of N;
both fill the batch's inputs from their env, call :meth:`ShieldCore.solve` and count with
:meth:`ShieldCore.count`.  The report is built once, batched (:meth:`ShieldCore.live_report`;
``info["shield"]`` of the vector shield); :func:`report_row` gives env i's part of it in the
single shield's form (Python scalars, ``active`` as the labels of the active rows), which is
what the single shield reports and what the SB3 adapter splits a vector step into
(``train/sb3_vector.py``).

Report keys (``shields/cbf_shield.py``): ``u_proposed``, ``u_safe`` (physical inputs),
``intervened``, ``correction`` = |u_safe − u_proposed|, ``slack``, ``feasible``, ``active``,
``h``, ``kkt_residual``; batched, ``active`` is an (N, rows) bool array over ``labels``, the
row names as an (N, rows) string array (the same row in every env: every entry of a vector
env's info is batched by sub-env, as gymnasium's ``DictInfoToList`` and RLlib require).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from geocbf_gym.control import BACKENDS, SafetyFilter
from geocbf_gym.control.policies import gain_options
from geocbf_gym.envs.base import validated_flag

__all__ = [
    "DEFAULT_LINEAR_RATE",
    "MAX_CONTROL_PERIOD",
    "ShieldBypassError",
    "ShieldCore",
    "check_applied_input",
    "filter_overrides",
    "report_row",
    "require_no_action_wrappers",
    "require_supported_period",
    "require_unit_box",
]

# κ of the linear class-K term added to μh³ (control/safety_filter.py), in 1/s.
DEFAULT_LINEAR_RATE = 20.0
# Longest control period (s) at which the defaults are measured to keep every episode safe
# (``shields/cbf_shield.py``); the shields refuse longer ones.
MAX_CONTROL_PERIOD = 0.02
# Relative agreement of the applied input info["u"] with u_safe: the env rescales the action
# (u_safe / ū) · ū, which costs a few ulps.
_APPLIED_INPUT_RTOL = 1e-9


class ShieldBypassError(RuntimeError):
    """The env applied an input other than the shield's safe one (a wrapper under the shield
    changed the action); the shield cannot vouch for the state any more."""


# A correction below this fraction of the input bound is rounding, not an intervention.
_INTERVENTION_TOLERANCE = 1e-12


def filter_overrides(system, *, H, margin, energy_limit, linear_rate, **gains) -> dict:
    """The :class:`~geocbf_gym.control.SafetyFilter` keywords a shield sets over the scenario's
    gains: the gains given (not None), H, and the sampled-data choices, by default the system's
    own (``shield_margin``, ``shield_energy_limit``; ``shields/cbf_shield.py``)."""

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
    """ValueError for a control period longer than the shield supports (``shields/cbf_shield.py``)."""
    if control_period > limit:
        raise ValueError(
            f"{shield} supports control periods up to {limit * 1e3:g} ms (MAX_CONTROL_PERIOD), got "
            f"{control_period * 1e3:g} ms: beyond it the sampled-data margin is not measured to keep the env safe"
        )


def require_no_action_wrappers(env, shield: str) -> None:
    """TypeError if a wrapper that changes actions sits between the shield and the env (a single
    env's ``gym.ActionWrapper`` or a vector env's ``gym.vector.VectorActionWrapper``)."""
    while isinstance(env, (gym.Wrapper, gym.vector.VectorWrapper)):
        if isinstance(env, (gym.ActionWrapper, gym.vector.VectorActionWrapper)):
            raise TypeError(
                f"{shield} must sit directly over the env's actions, but {type(env).__name__} (an ActionWrapper) is "
                "between them and would change the safe action; put action wrappers outside the shield"
            )
        env = env.env


def check_applied_input(u_applied, u_safe, limit, shield: str, rows=None) -> None:
    """ShieldBypassError unless the env applied ``u_safe`` (to rounding).  ``limit`` is the input
    bound, one number or one per input (m,); for a batch (N,) or (N, m), and ``rows`` (N,) bool
    selects the sub-envs that applied an input this step."""
    if rows is not None and not np.any(rows):
        return  # no sub-env applied an input in this step (all were being reset)
    if u_applied is None:
        raise ShieldBypassError(f"{shield} cannot check the applied input: the step's info has no 'u'")
    if rows is None and isinstance(u_applied, np.ndarray) and u_applied.shape == np.shape(u_safe):
        # One env: compare on floats (a third of the numpy version's cost, on every step).
        tolerance = _APPLIED_INPUT_RTOL * float(np.max(limit))
        if all(abs(x - y) <= tolerance for x, y in zip(u_applied.tolist(), u_safe.tolist())):
            return
    u_applied, u_safe, limit = np.asarray(u_applied, dtype=float), np.asarray(u_safe), np.asarray(limit, dtype=float)
    tolerance = _APPLIED_INPUT_RTOL * (limit[:, None] if limit.ndim == 1 and rows is not None else limit)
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


class ShieldCore:
    """The filter of a shield for the scenario's gains, its batch of N states, and the counters.

    Args:
        system: the env's system.
        gains: the gains of the env's scenarios (validated now, before any reset).
        n: how many envs (1 for the single shield).
        slots: region slots per env.
        use_clf: add the soft CLF row.
        backend: the QP backend (``control.BACKENDS``).
        options: the shield's gain and sampled-data options (None: the default).
    """

    def __init__(
        self, system, gains, n: int, slots: int, *, use_clf: bool, backend: str, options: dict[str, Any]
    ) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.system = system
        self.n, self.slots = n, slots
        self.use_clf = validated_flag("use_clf", use_clf)
        self.overrides = filter_overrides(system, **options) | {"backend": backend}
        self.margin, self.energy_limit = self.overrides["margin"], self.overrides["energy_limit"]
        self.gains = None
        self.use_gains(gains)
        self.total_steps = self.total_interventions = self.total_infeasible = 0
        self.total_solve_seconds = 0.0
        self.episode_interventions = np.zeros(n, dtype=np.int64)
        self.episode_infeasible = np.zeros(n, dtype=np.int64)

    def use_gains(self, gains) -> bool:
        """Solve with ``gains`` from now on; True if they differ from the last ones (a new filter
        and a new batch, whose inputs the caller fills again)."""
        if gains == self.gains:
            return False
        failures = self.filter.backend_failures if self.gains is not None else 0
        self.filter = SafetyFilter(self.system, use_clf=self.use_clf, **(gain_options(gains) | self.overrides))
        self.filter.backend_failures = failures  # counted over the shield's life, warned about once
        self.batch = self.filter.batch(self.n, self.slots)
        # The report's labels: a read-only (N, rows) view of one row of names (module docstring).
        self.labels = np.broadcast_to(np.array(self.batch.labels), (self.n, len(self.batch.labels)))
        self.gains = gains
        return True

    def solve(self, a: np.ndarray, limit: np.ndarray) -> np.ndarray:
        """The safe actions (N, m) for the proposed actions ``a`` (N, m) in [−1, 1] with the input
        bounds ``limit`` (N,) or, one per input, (N, m), at the states and times the caller filled
        into :attr:`batch`; the rest of the answer stays in the batch for :meth:`live_report`."""
        batch = self.batch
        bounds = limit[:, None] if limit.ndim == 1 else limit
        np.multiply(a, bounds, out=batch.u_proposed)
        batch.limit[:] = bounds
        self.total_solve_seconds += self.filter.run(batch)
        return np.minimum(np.maximum(batch.u / bounds, -1.0), 1.0)

    def live_report(self) -> dict[str, Any]:
        """The report of the last :meth:`solve` (module docstring), batched, on the batch's own
        arrays: valid until the next solve (``report_row`` copies what it takes; the vector
        shield copies it whole, :meth:`report`)."""
        batch = self.batch
        return {
            "u_proposed": batch.u_proposed,
            "u_safe": batch.u,
            "intervened": batch.correction > _INTERVENTION_TOLERANCE * batch.limit.max(axis=1),
            "correction": batch.correction,
            "slack": batch.slack,
            "feasible": batch.status == 1,
            "active": batch.active,
            "labels": self.labels,
            "h": batch.h,
            "kkt_residual": batch.residual,
        }

    def report(self) -> dict[str, Any]:
        """:meth:`live_report` on arrays of its own (the labels, read-only and never changed, are shared)."""
        return {key: value if key == "labels" else value.copy() for key, value in self.live_report().items()}

    def count(self, report: dict[str, Any], shielded: np.ndarray | None = None) -> None:
        """Add a step's report to the counters, for the envs ``shielded`` (N,) bool whose action
        was shielded (None: all); an env that was not (being reset) restarts its episode counts."""
        intervened, infeasible = report["intervened"], ~report["feasible"]
        if shielded is not None:
            intervened, infeasible = intervened & shielded, infeasible & shielded
        self.total_steps += self.n if shielded is None else int(np.count_nonzero(shielded))
        # Most steps have no intervention and no infeasible QP: skip the array updates then.
        interventions, infeasibles = int(np.count_nonzero(intervened)), int(np.count_nonzero(infeasible))
        if interventions:
            self.total_interventions += interventions
            self.episode_interventions += intervened
        if infeasibles:
            self.total_infeasible += infeasibles
            self.episode_infeasible += infeasible
        if shielded is not None:
            self.start_episodes(~shielded)

    def start_episodes(self, envs) -> None:
        """Envs ``envs`` (a mask or indices) start new episodes: their episode counts restart."""
        self.episode_interventions[envs] = 0
        self.episode_infeasible[envs] = 0


def report_row(report: dict[str, Any], i: int) -> dict[str, Any]:
    """Env i's part of a batched report, in the single shield's form (module docstring), on
    arrays and numbers of its own."""
    flags = report["active"][i].tolist()
    return {
        "u_proposed": report["u_proposed"][i].copy(),
        "u_safe": report["u_safe"][i].copy(),
        "intervened": bool(report["intervened"][i]),
        "correction": float(report["correction"][i]),
        "slack": float(report["slack"][i]),
        "feasible": bool(report["feasible"][i]),
        # Most steps have no active row: skip building the tuple then.
        "active": tuple(str(label) for label, on in zip(report["labels"][i], flags) if on) if True in flags else (),
        "h": report["h"][i].copy(),
        "kkt_residual": float(report["kkt_residual"][i]),
    }
