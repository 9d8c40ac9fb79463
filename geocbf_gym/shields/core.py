"""What the single and the vector shield share: the filter, its batch, the step, the report and the counters.

:class:`CBFShield` is a :class:`ShieldCore` of one env and :class:`VectorCBFShield` one of N.
The batch's inputs (states, regions, references, times, input bounds) *are* the env's compiled
arrays (``envs/base.py``'s ``EnvKernels``), so nothing is copied into it.  A shield's step is
one compiled call (:meth:`ShieldCore.step_envs`, ``control/safety_filter.py``'s
``shielded_step``): for the duration of the shield's step the core is the env's ``driver``, the
env validates and clips the action as it always does, then hands it to the core, whose kernel
solves the QP at the env's state and advances the env with its answer.  So the env applies the
shield's input by construction: there is no second validation, no unit round trip and no check
of ``info["u"]`` afterwards.  What the shield still checks is that the action the env received is
the one it was given (a wrapper under it that changes actions would make the report describe
another proposal), and that the env's step ran through it at all.

Both count with :meth:`ShieldCore.count`: steps, interventions, infeasible QPs, and the steps in
which each QP row was active (``total_active``, by row label).  The report is built once,
batched (:meth:`ShieldCore.live_report`; ``info["shield"]`` of the vector shield);
:func:`report_row` gives env i's part of it in the single shield's form (Python scalars,
``active`` as the labels of the active rows), which is what the single shield reports, and
:func:`report_rows` every env's, column by column, which is what the SB3 adapter splits a vector
step into (``train/sb3_vector.py``).

Report keys (``shields/cbf_shield.py``): ``u_proposed``, ``u_safe`` (physical inputs),
``intervened``, ``correction`` = |u_safe − u_proposed|, ``slack``, ``feasible``, ``active``,
``h``, ``kkt_residual``, ``guaranteed`` (the sampled-data options are those the system's
guarantee rests on, ``weakened_options``), ``tightened`` (the verified hold's re-solves in the
step, ``control/safety_filter.py``: 0 where the QP's answer kept every region over the
period); batched, ``active`` is an (N, rows) bool array over ``labels``, the row names as
an (N, rows) string array (the same row in every env: every entry of a vector env's info is
batched by sub-env, as gymnasium's ``DictInfoToList`` and RLlib require).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from geocbf_gym.control import BACKENDS, SafetyFilter, qp
from geocbf_gym.control.policies import gain_options
from geocbf_gym.control.safety_filter import clf_limit_for
from geocbf_gym.envs.base import validated_flag

__all__ = [
    "DEFAULT_LINEAR_RATE",
    "MAX_CONTROL_PERIOD",
    "MAX_ROBUST_CONTROL_PERIOD",
    "ShieldBypassError",
    "ShieldCore",
    "filter_overrides",
    "report_row",
    "report_rows",
    "require_no_action_wrappers",
    "require_supported_period",
    "require_unit_box",
    "weakened_options",
]

# κ of the linear class-K term added to μh³ (control/safety_filter.py), in 1/s.
DEFAULT_LINEAR_RATE = 20.0
# Longest control period (s) the shields accept: the sampled-data rule (a class-K rate the
# hold can follow and the verified hold, docs/theory/sampled-data.md) is shown to keep every
# episode safe up to it (``shields/cbf_shield.py``); the shields refuse longer ones.
MAX_CONTROL_PERIOD = 0.04
# Longest control period (s) of a shield robust to a declared plant error (its hold is
# verified on the model; the robust rows are measured up to it).
MAX_ROBUST_CONTROL_PERIOD = 0.02


# The system constants a shield's guarantee rests on (``weakened_options``).
_DECLARED = ("shield_margin", "shield_energy_limit")
# The report's entries that never change: shared, not copied, by ``ShieldCore.report``.
_SHARED = ("labels", "guaranteed")


class ShieldBypassError(RuntimeError):
    """The env's step did not go through the shield as given: a wrapper under the shield changed
    the proposed action, or did not pass the step on to the env; the shield's report would not
    describe what the env did."""


def filter_overrides(
    system,
    *,
    H,
    margin,
    energy_limit,
    linear_rate,
    disturbance_bound=None,
    model_scale=None,
    verify_hold=True,
    **gains,
) -> dict:
    """The :class:`~geocbf_gym.control.SafetyFilter` keywords a shield sets over the scenario's
    gains: the gains given (not None), H, the sampled-data choices, by default the system's
    own (``shield_margin``, ``shield_energy_limit``; ``shields/cbf_shield.py``), whether the
    step verifies the held input (``verify_hold``), and the declared plant error the rows are
    made robust to (None: the nominal rows)."""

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
        "disturbance_bound": disturbance_bound,
        "model_scale": model_scale,
        "verify_hold": validated_flag("verify_hold", verify_hold),
    }


def weakened_options(system, overrides: dict) -> list[str]:
    """The sampled-data options of ``overrides`` (:func:`filter_overrides`) that are weaker than
    the constants the system declares, on which the shield's guarantee rests (module docstring
    of ``shields/cbf_shield.py``): a margin below ``shield_margin``, an energy cap above
    ``shield_energy_limit`` (or none), a linear rate below ``DEFAULT_LINEAR_RATE``; each as
    ``"name=value (below/above the declared ...)"``."""

    def number(value) -> bool:  # anything else is SafetyFilter's to refuse, with its own message
        return isinstance(value, (int, float, np.number)) and not isinstance(value, (bool, np.bool_))

    weaker = []
    margin, given = getattr(system, "shield_margin", None), overrides["margin"]
    if margin is not None and number(given) and given < margin:
        weaker.append(f"margin={given!r} (below the declared {margin!r})")
    cap, given = getattr(system, "shield_energy_limit", None), overrides["energy_limit"]
    if cap is not None and (given is None or (number(given) and given > cap)):
        weaker.append(f"energy_limit={given!r} (above the declared {cap!r})")
    given = overrides["linear_rate"]
    if number(given) and given < DEFAULT_LINEAR_RATE:
        weaker.append(f"linear_rate={given!r} (below the default {DEFAULT_LINEAR_RATE!r})")
    if not overrides.get("verify_hold", True):
        weaker.append("verify_hold=False (the held input is not verified over the period)")
    return weaker


def require_supported_period(
    control_period: float, shield: str, limit: float = MAX_CONTROL_PERIOD, robust: bool = False
) -> None:
    """ValueError for a control period longer than the shield supports (``shields/cbf_shield.py``):
    ``limit``, and for a shield robust to a declared plant error at most
    ``MAX_ROBUST_CONTROL_PERIOD`` (its hold is verified on the model only)."""
    if control_period > limit:
        raise ValueError(
            f"{shield} supports control periods up to {limit * 1e3:g} ms (MAX_CONTROL_PERIOD), got "
            f"{control_period * 1e3:g} ms: beyond it the sampled-data rule is not shown to keep the env safe"
        )
    if robust and control_period > min(limit, MAX_ROBUST_CONTROL_PERIOD):
        raise ValueError(
            f"{shield} with a declared disturbance_bound or model_scale supports control periods up to "
            f"{MAX_ROBUST_CONTROL_PERIOD * 1e3:g} ms (MAX_ROBUST_CONTROL_PERIOD), got {control_period * 1e3:g} ms: "
            "its held input is verified on the model, and its robust rows are measured at those periods only"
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


def require_unit_box(space, shield: str, inputs: int) -> None:
    """The geocbf envs' action space Box(-1, 1, (inputs,)), or a TypeError naming the shield."""
    unit_box = isinstance(space, spaces.Box) and space.shape == (inputs,)
    if not (unit_box and np.all(space.low == -1) and np.all(space.high == 1)):
        raise TypeError(f"{shield} expects the Box(-1, 1, ({inputs},)) action space of the geocbf envs, got {space}")


class ShieldCore:
    """The filter of a shield for the scenario's gains, its batch over the env's N states, the
    step it drives and the counters.

    Args:
        system: the env's system.
        gains: the gains of the env's scenarios (validated now, before any reset).
        envs: the env's compiled step (``env.unwrapped.kernels``: N = 1 for the single shield).
        use_clf: add the soft CLF row.
        backend: the QP backend (``control.BACKENDS``).
        options: the shield's gain and sampled-data options (None: the default).
        control_period: the env's Δ (a held-input CLF multiplier cap is derived for it).
        name: the shield's name, for its errors.
    """

    def __init__(
        self,
        system,
        gains,
        envs,
        *,
        use_clf: bool,
        backend: str,
        options: dict[str, Any],
        control_period: float,
        name: str,
    ) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.system = system
        self.envs = envs
        self.n, self.slots = envs.X.shape[0], envs.regions.shape[1]
        self.name = name
        self.use_clf = validated_flag("use_clf", use_clf)
        options = dict(options)
        unsafe_ok = validated_flag("unsafe_ok", options.pop("unsafe_ok", False))
        cap = options.pop("clf_multiplier_limit", "held-input")
        self.overrides = filter_overrides(system, **options) | {"backend": backend}
        # The class-K term's rate capped at the held-input limit 1/Δ (control/safety_filter.py).
        self.overrides["barrier_rate_limit"] = 1.0 / control_period
        if self.use_clf:  # the cap is the CLF row's: without the row there is nothing to cap
            self.overrides["clf_multiplier_limit"] = clf_limit_for(system, cap, control_period, self.overrides["H"])
        weaker = weakened_options(system, self.overrides)
        if weaker and not unsafe_ok:
            raise ValueError(
                f"{name}: {', '.join(weaker)} would void the shield's guarantee, which rests on the constants "
                f"{type(system).__name__} declares (for the shipped systems, measured to keep every episode safe); "
                "pass unsafe_ok=True to run with them anyway (the report's 'guaranteed' is then False)"
            )
        # Whether the sampled-data constants are the measured ones (or more conservative): every
        # report says so.  A system that declares none has nothing measured to rest on.
        declared = all(getattr(system, attribute, None) is not None for attribute in _DECLARED)
        self.guaranteed = declared and not weaker
        self._guaranteed = np.broadcast_to(np.array(self.guaranteed), (envs.X.shape[0],))
        self.margin, self.energy_limit = self.overrides["margin"], self.overrides["energy_limit"]
        self.gains = None
        self.use_gains(gains)
        self.total_steps = self.total_interventions = self.total_infeasible = 0
        self.total_solve_seconds = 0.0
        # Steps in which each QP row was active (at its bound), by row: what the shield's
        # interventions were for (an energy cap and an obstacle are different stories).
        self.total_active = dict.fromkeys(self.batch.labels, 0)
        self.episode_interventions = np.zeros(self.n, dtype=np.int64)
        self.episode_infeasible = np.zeros(self.n, dtype=np.int64)
        self._proposal = None  # the action of the shield's step in progress (:meth:`drive`)
        self._driven = 0  # steps the env ran through :meth:`step_envs`

    def use_gains(self, gains) -> bool:
        """Solve with ``gains`` from now on; True if they differ from the last ones (a new filter,
        and a new batch on the env's arrays)."""
        if gains == self.gains:
            return False
        failures = self.filter.backend_failures if self.gains is not None else 0
        self.filter = SafetyFilter(self.system, use_clf=self.use_clf, **(gain_options(gains) | self.overrides))
        self.filter.backend_failures = failures  # counted over the shield's life, warned about once
        self.batch = self.filter.batch(self.n, self.slots)
        envs = self.envs
        # The env's arrays themselves (read-only views only inside the kernels): never copied.
        self.batch.replace(
            X=envs.X, regions=envs.regions, references=envs.references, times=envs.times, limit=envs.limit
        )
        # The report's labels: a read-only (N, rows) view of one row of names (module docstring).
        self.labels = np.broadcast_to(np.array(self.batch.labels), (self.n, len(self.batch.labels)))
        batch = self.batch
        # The batched report on the batch's own arrays: they are the kernel's outputs, never
        # replaced, so one dict serves every step (:meth:`live_report`).
        self._live = {
            "u_proposed": batch.u_p,
            "u_safe": batch.u,
            "intervened": batch.intervened,
            "correction": batch.correction,
            "slack": batch.slack,
            "feasible": batch.feasible,
            "active": batch.active,
            "labels": self.labels,
            "h": batch.h,
            "kkt_residual": batch.residual,
            "guaranteed": self._guaranteed,
            "tightened": batch.tightened,
        }
        self.gains = gains
        return True

    def solve(self, a: np.ndarray) -> np.ndarray:
        """The safe actions (N, m) for the proposed actions ``a`` (N, m) in [−1, 1] at the env's
        current states, without stepping; the rest of the answer stays in the batch for
        :meth:`live_report`."""
        batch = self.batch
        np.multiply(a, batch.limit, out=batch.u_proposed)
        self.total_solve_seconds += self.filter.run(batch)
        batch.tightened[:] = 0  # no period was held: nothing was verified
        return np.minimum(np.maximum(batch.u / batch.limit, -1.0), 1.0)

    def drive(self, step, action):
        """Run ``step(action)`` (the wrapped env's step, through the wrappers under the shield)
        with this core as the env's driver (module docstring); its result.  ShieldBypassError if
        the env's step did not run through :meth:`step_envs`."""
        envs = self.envs
        driven = self._driven
        envs.driver, self._proposal = self, action
        try:
            result = step(action)
        finally:
            envs.driver = self._proposal = None
        if self._driven == driven:
            raise ShieldBypassError(
                f"{self.name}: the env's step did not run through the shield (a wrapper under it returned without "
                "stepping the env, or another shield sits under this one)"
            )
        return result

    def step_envs(self, envs, action, period: float, minimum: int, observe: bool) -> None:
        """The env's step under the shield (called by the env, ``envs/base.py``): the QPs for
        its actions ``envs.A`` (``action`` clipped, as the env received it) and the step with
        their answers, in one compiled call (``SafetyFilter.step_envs``)."""
        proposal = self._proposal
        if action is not proposal and not _same_values(action, proposal):
            raise ShieldBypassError(
                f"{self.name}: the env received the action {np.asarray(action).tolist()} but the shield was given "
                f"{np.asarray(proposal).tolist()}; a wrapper between the shield and the env changes actions (only "
                "action-preserving wrappers may sit under it)"
            )
        self.total_solve_seconds += self.filter.step_envs(self.batch, envs, period, minimum, observe)
        self._driven += 1

    def live_report(self) -> dict[str, Any]:
        """The report of the last solve or step (module docstring), batched, on the batch's own
        arrays: valid until the next one (``report_row`` copies what it takes; the vector
        shield copies it whole, :meth:`report`).  The same dict at every call: read it, never
        change it."""
        return self._live

    def jacobian(self) -> np.ndarray:
        """∂a_safe/∂a_proposed (N, m, m) of the last solve or step, in action units: the QP's
        answer is a projection of the proposal, affine on each piece of fixed active rows
        (``qp.projection_jacobian``; with the CLF row, a projection of (u_p, 0) over (u, δ)).
        The proposal's clip to [−1, 1] makes a clipped entry's column 0; where the active set
        changes (a kink), this is the derivative of the piece the answer is on.  A learner can
        pass gradients through the shield with it (``train/differentiable.py``)."""
        batch, settings = self.batch, self.filter
        projector = qp.answer_jacobians(
            batch.active, batch.cbf_a, batch.clf_a if self.use_clf else None, settings.H, settings.slack_weight
        )
        limit = batch.limit
        unclipped = np.abs(batch.u_p) < limit  # a proposal entry at the bound was clipped there
        return projector * (limit[:, None, :] / limit[:, :, None]) * unclipped[:, None, :]

    def report(self) -> dict[str, Any]:
        """:meth:`live_report` on arrays of its own (the labels and the guarantee flags, read-only
        and never changed, are shared)."""
        return {key: value if key in _SHARED else value.copy() for key, value in self.live_report().items()}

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
        # Each row's count of active shielded envs as one product (numpy's sum over the env axis
        # of a bool array took 23 µs at N = 1024, the product 9); exact, the counts being far
        # below 2⁵³.
        active = report["active"]
        if active.any():
            weights = np.ones(self.n) if shielded is None else shielded.astype(float)
            for label, steps in zip(self.batch.labels, (weights @ active).tolist()):
                self.total_active[label] += int(steps)
        if shielded is not None:
            self.start_episodes(~shielded)

    def count_one(self, row: dict[str, Any]) -> None:
        """:meth:`count` for a single env's report row (``report_row``), on its Python scalars."""
        self.total_steps += 1
        if row["intervened"]:
            self.total_interventions += 1
            self.episode_interventions[0] += 1
        if not row["feasible"]:
            self.total_infeasible += 1
            self.episode_infeasible[0] += 1
        for label in row["active"]:
            self.total_active[label] += 1

    def start_episodes(self, envs) -> None:
        """Envs ``envs`` (a mask or indices) start new episodes: their episode counts restart."""
        self.episode_interventions[envs] = 0
        self.episode_infeasible[envs] = 0


def _same_values(action, proposal) -> bool:
    """Whether ``action`` holds the numbers of ``proposal`` (another array of the same values,
    e.g. a copy a wrapper made, is the same action)."""
    try:
        return np.array_equal(np.asarray(action, dtype=float), np.asarray(proposal, dtype=float))
    except (TypeError, ValueError):
        return False


def report_row(report: dict[str, Any], i: int, labels: tuple[str, ...] | None = None) -> dict[str, Any]:
    """Env i's part of a batched report, in the single shield's form (module docstring), on
    arrays and numbers of its own (``item`` gives Python's numbers without numpy's scalars).
    ``labels``: the row names as a tuple, if the caller has them (the report's are an array)."""
    flags = report["active"][i].tolist()
    return _report(
        report["u_proposed"][i].copy(),
        report["u_safe"][i].copy(),
        report["intervened"].item(i),
        report["correction"].item(i),
        report["slack"].item(i),
        report["feasible"].item(i),
        _active_names(flags, report, labels),
        report["h"][i].copy(),
        report["kkt_residual"].item(i),
        report["guaranteed"].item(i),
        report["tightened"].item(i),
    )


def report_rows(report: dict[str, Any], labels: tuple[str, ...] | None = None) -> list[dict[str, Any]]:
    """Every env's part of a batched report: ``[report_row(report, i) for i in range(N)]``,
    built column by column (one copy or ``tolist`` per entry for all the envs; 1.1 µs per env
    against 2.8 row by row at N = 64, which is what SB3's adapter splits at every step).  Each
    env's arrays are its rows of those copies: numbers no other env's dict shares."""
    columns = zip(
        report["u_proposed"].copy(),
        report["u_safe"].copy(),
        report["intervened"].tolist(),
        report["correction"].tolist(),
        report["slack"].tolist(),
        report["feasible"].tolist(),
        [_active_names(flags, report, labels) for flags in report["active"].tolist()],
        report["h"].copy(),
        report["kkt_residual"].tolist(),
        report["guaranteed"].tolist(),
        report["tightened"].tolist(),
    )
    return [_report(*entries) for entries in columns]


def _active_names(flags: list[bool], report: dict[str, Any], labels: tuple[str, ...] | None) -> tuple[str, ...]:
    """The names of the rows ``flags`` marks active (``qp.active_names``; the row names read
    from the report only when some row is active)."""
    if True not in flags:
        return ()
    return qp.active_names(report["labels"][0].tolist() if labels is None else labels, flags)


def _report(
    u_proposed, u_safe, intervened, correction, slack, feasible, active, h, kkt_residual, guaranteed, tightened
):
    """One env's report in the single shield's form (module docstring): its keys, in their order."""
    return {
        "u_proposed": u_proposed,
        "u_safe": u_safe,
        "intervened": intervened,
        "correction": correction,
        "slack": slack,
        "feasible": feasible,
        "active": active,
        "h": h,
        "kkt_residual": kkt_residual,
        "guaranteed": guaranteed,
        "tightened": tightened,
    }
