"""``CBFShield``: projects any proposed action through the geometric CBF(-CLF)-QP.

At every step the shield reads the model from ``env.unwrapped`` (system, scenario, state,
time, action limit), builds the CBF rows of every safety region (and, with ``use_clf=True``, the
CLF row of the reference) and returns the input closest to the proposed one in the H-metric
that satisfies ḣ_i + μ h_i³ ≥ 0 for every region within the input bounds (docs/theory/qp.md,
``control/qp/``).  The env then applies it for one control period.

**Sampled-data safety.**  The QP certifies the CBF condition at the sampling instant only; the
input is then held for the control period Δ while the state and the regions move.  Three
documented choices make that safe in practice (``control/safety_filter.py``):

* a *margin* m: every region is tightened to g_i − m ≥ 0, so what the hold loses between
  samples is taken from m, not from the true set;
* a *linear class-K term* κh added to the paper's μh³ (``linear_rate``): h³ barely pulls back
  small hold errors, which then accumulate; κh returns h to the safe side at a rate ∝ its deficit;
* a *kinetic-energy cap* (``energy_limit``): without it, a policy can slide the body fast along a
  curved boundary until the bounded input cannot hold it and the QP turns infeasible.

Weaker options void that: a smaller margin, a smaller κ, a higher or no energy cap than the
system declares (``shield_margin``, ``shield_energy_limit``; κ = ``DEFAULT_LINEAR_RATE``), or the
verified hold off (``verify_hold=False``, below) are a ValueError naming them, unless
``unsafe_ok=True`` (for experiments), and every report of such a shield has ``guaranteed`` False.
Measured under the adversarial policy in 4 random scenarios per env, 1,000 steps each, at 20 ms:
with the defaults no violating step; with ``margin=0`` and the verified hold off 391–905
violating steps in 15 of the 16 episodes, every QP feasible (with the verified hold on, none);
before the verified hold, ``linear_rate=0`` gave up to 857 on S², SO(3) and SE(3), and no energy
cap up to 943, with infeasible QPs (``tests/test_shield.py``).  Stricter options are accepted.

The defaults were chosen by measurement: at Δ = 20 ms they give zero violations at substep
resolution and zero infeasible QPs under random and adversarial policies in every paper
scenario and 50 random ones per env (``geocbf safety``, results/shield/; ``tests/test_shield.py``
keeps it so).  Alone they do not carry to longer periods (the hold error grows like Δ²); the
**sampled-data rule** does (docs/theory/sampled-data.md, ``control/safety_filter.py``): the
class-K term's rate is capped at 1/Δ, so that one held period never asks h to fall by more than
it has, and the step **verifies the held input**: it integrates the period under the QP's answer
with the env's own kernel and, where a region's g went below 0 at a substep, solves again with
that region's row tightened (``info["shield"]["tightened"]`` counts the re-solves).  For the
model's plant a verified period is free of violations by construction; that a verified input
exists at every sample is measured, and holds up to 40 ms on every shipped system.  So the
shield **refuses control periods above** ``MAX_CONTROL_PERIOD`` = 40 ms at construction, naming
the limit (results/shield/ has the table for 5–100 ms), and a shield robust to a declared plant
error (below) those above ``MAX_ROBUST_CONTROL_PERIOD`` = 20 ms.  ``verify_hold=False`` turns
the verified hold off (a weaker option: it needs ``unsafe_ok=True``).

**The env applies the shield's input by construction.**  A shielded step is one compiled call:
the shield's step passes the action down the wrappers under it as any step does, and the env,
driven by the shield for the duration of that step, solves the QP at its state and integrates
the period under the answer in one kernel (``shields/core.py``).  The action is validated and
clipped once, by the env, and the answer is held exactly (no rescaling round trip), so
``info["u"]`` is ``u_safe`` bit for bit.  A wrapper between the shield and the env that changes
actions (``TransformAction``, ``RescaleAction``, ``ClipAction``: any ``gymnasium.ActionWrapper``)
would make the report describe another proposal, so such wrappers are refused at construction,
and a wrapper that changes the action otherwise, or does not pass the step on to the env, raises
:class:`ShieldBypassError` at its first step, before the env moves.  Wrappers that leave actions
alone may sit under it: gymnasium's ``TimeLimit``, ``OrderEnforcing``, ``PassiveEnvChecker``,
``RecordEpisodeStatistics``, observation and reward wrappers, SB3's ``Monitor``.

**A plant that differs from the model.**  The shield's model is the env's system.  An env
made with ``disturbance`` or ``model_scale`` (``envs/disturbances.py``) has a plant that is not:
an input disturbance up to d̄, a mass and inertia s times the model's.  Given the bounds
(``disturbance_bound=d̄``, ``model_scale=s`` or ``(s_min, s_max)``), every hard row asks for the
most that such a plant can take from it (``control/safety_filter.py``, "Robust rows"), so the
rows hold for the plant as they do for the model.  Measured in results/shield/disturbances.md:
the nominal shield violates under the declared error where the robust one does not.

**Infeasibility.**  If the input bounds cannot satisfy every CBF row, the QP's least-violation
rule picks the action (``control/qp.py``), ``info["shield"]["feasible"]`` is False and the
counter ``infeasible`` grows; the proposed action is never passed through silently.

``info["shield"]`` holds ``u_proposed`` and ``u_safe`` (physical inputs), ``intervened``,
``correction`` (|u_safe − u_proposed|), ``slack`` (the CLF slack δ), ``feasible``, ``active``
(labels of the active rows: "clf", "cbf:i", "u_max:j", "u_min:j"), ``h`` (the CBF values at the
sample, one per region slot as ``info["g"]``), ``kkt_residual``, ``guaranteed`` (whether the
sampled-data options are the measured ones or stricter) and ``tightened`` (the verified hold's
re-solves in this step; 0 from :meth:`CBFShield.shield`, which holds no period).  The report is a function of
the state and the action alone (gymnasium's and SB3's ``check_env`` compare infos of identical
steps): wall-clock time is kept on the wrapper instead, in ``total_solve_seconds`` (the shield's
compiled calls: in a step, the QP with the env's integration under its answer).
Gymnasium's SyncVectorEnv batches these reports too (``wrappers=[CBFShield]``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from geocbf_gym.envs.base import validated_action_array
from geocbf_gym.shields.core import (
    DEFAULT_LINEAR_RATE,
    MAX_CONTROL_PERIOD,
    MAX_ROBUST_CONTROL_PERIOD,
    ShieldBypassError,
    ShieldCore,
    report_row,
    require_no_action_wrappers,
    require_supported_period,
    require_unit_box,
)

__all__ = ["DEFAULT_LINEAR_RATE", "MAX_CONTROL_PERIOD", "MAX_ROBUST_CONTROL_PERIOD", "CBFShield", "ShieldBypassError"]

_MODEL_ATTRIBUTES = ("system", "scenario", "scenario_gains", "state", "time", "action_limit", "kernels")


class CBFShield(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Safety shield for the geocbf envs (see the module docstring).

    Args:
        env: a geocbf env, possibly wrapped.
        use_clf: add the soft CLF row (with the proposal u_ff this is the paper's CBF-CLF-QP).
        gamma, mu: CBF gains (default: the scenario's, docs/theory/scenarios.md).
        alpha, epsilon, eta, slack_weight: CLF gains and λ (default: the scenario's).
        H: m×m symmetric positive definite cost metric (default identity).
        margin: region tightening m ≥ 0 for sampled-data safety (default: the system's
            ``shield_margin``).
        energy_limit: kinetic-energy cap E_max that keeps the CBF rows feasible under the input
            bounds (default: the system's ``shield_energy_limit``; ``math.inf`` turns it off; see
            control/safety_filter.py).
        linear_rate: κ of the linear class-K term κh added to μh³ (default
            ``DEFAULT_LINEAR_RATE``; 0 gives the paper's condition).
        backend: "active-set" (exact, default) or "cvxpy" (Clarabel reference).
        unsafe_ok: accept a margin, energy cap or linear rate weaker than the measured ones
            (module docstring); without it they are a ValueError.  The report's ``guaranteed``
            is then False.
        disturbance_bound, model_scale: the plant error to be robust to (module docstring):
            an input disturbance |d_j| ≤ d̄_j (one number or one per input, the input's units)
            and a mass and inertia scale s, or a range (s_min, s_max); None: the nominal model.
        verify_hold: verify the held input over each period and tighten the rows where it
            would leave a region (module docstring); False is a weaker option (``unsafe_ok``).
        clf_multiplier_limit: with ``use_clf``, the cap ρ on the CLF row's multiplier:
            ``"held-input"`` (default) derives it from the control period (so that the CLF row
            does not make the held input chatter: ``control.safety_filter.held_input_clf_limit``), None
            leaves the paper's uncapped row, a positive number is ρ itself.
    """

    #: Longest control period the shield accepts (``MAX_CONTROL_PERIOD``); a subclass may raise
    #: it only to *measure* what happens beyond (results/shield/), never to claim safety there.
    max_control_period: float = MAX_CONTROL_PERIOD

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
        unsafe_ok: bool = False,
        disturbance_bound=None,
        model_scale=None,
        clf_multiplier_limit: float | str | None = "held-input",
        verify_hold: bool = True,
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
            unsafe_ok=unsafe_ok,
            disturbance_bound=disturbance_bound,
            model_scale=model_scale,
            clf_multiplier_limit=clf_multiplier_limit,
            verify_hold=verify_hold,
        )
        gym.utils.RecordConstructorArgs.__init__(self, use_clf=use_clf, backend=backend, **options)
        gym.Wrapper.__init__(self, env)
        model = env.unwrapped
        missing = [name for name in _MODEL_ATTRIBUTES if not hasattr(type(model), name) and not hasattr(model, name)]
        if missing:
            raise TypeError(
                f"CBFShield needs a geocbf env exposing {_MODEL_ATTRIBUTES}; {type(model).__name__} lacks {missing}"
            )
        # The wrappers first: ClipAction or RescaleAction under the shield also change the space.
        require_no_action_wrappers(env, "CBFShield")
        require_unit_box(env.action_space, "CBFShield", model.system.input_dim)
        robust = disturbance_bound is not None or model_scale is not None
        require_supported_period(model.control_period, "CBFShield", self.max_control_period, robust)
        self._core = ShieldCore(
            model.system,
            model.scenario_gains,
            model.kernels,
            use_clf=use_clf,
            backend=backend,
            options=options,
            control_period=model.control_period,
            name="CBFShield",
        )
        self.use_clf, self.margin, self.energy_limit = self._core.use_clf, self._core.margin, self._core.energy_limit
        self._ready = False  # a reset of this wrapper must come first

    # The counters, from the shared core (``shields/core.py``).  The row labels of
    # ``total_active``: ``cbf:i`` region i's barrier row, ``energy`` the kinetic-energy cap,
    # ``clf`` the CLF row, ``u_max:k`` / ``u_min:k`` the bounds of input k.
    total_steps = property(lambda self: self._core.total_steps, doc="Shielded steps so far.")
    total_interventions = property(lambda self: self._core.total_interventions, doc="Steps the shield changed.")
    total_infeasible = property(lambda self: self._core.total_infeasible, doc="Steps with an infeasible QP.")
    total_solve_seconds = property(lambda self: self._core.total_solve_seconds, doc="Wall-clock time in the QP.")
    total_active = property(
        lambda self: dict(self._core.total_active),
        doc="Steps in which each QP row was active, by row label.",
    )
    total_backend_failures = property(
        lambda self: self._core.filter.backend_failures,
        doc='QPs the "cvxpy" backend could not solve (the exact answer was used there).',
    )
    episode_interventions = property(
        lambda self: int(self._core.episode_interventions[0]), doc="Interventions in this episode."
    )
    episode_infeasible = property(
        lambda self: int(self._core.episode_infeasible[0]), doc="Infeasible QPs in this episode."
    )

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset the env, take the new scenario's gains and restart the shield's episode counts
        (the regions, the reference and the bounds are the env's own arrays)."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._core.use_gains(self.env.unwrapped.scenario.gains)
        self._core.start_episodes(0)
        self._ready = True
        return obs, info

    def shield(self, action) -> tuple[np.ndarray, dict[str, Any]]:
        """The safe action for ``action`` at the env's current state, and the shield's report,
        without stepping.  The step solves the same QP and applies this action, unless holding
        it over the period would take a region below g = 0: then the step's verified hold
        tightens the rows and applies the answer it verified (module docstring; its report's
        ``tightened`` > 0)."""
        self._require_reset()
        a = validated_action_array(action, self.env.action_space.shape, "proposed action")
        safe_actions = self._core.solve(np.minimum(np.maximum(a, -1.0), 1.0)[None])
        return safe_actions[0], report_row(self._core.live_report(), 0, self._core.batch.labels)

    def jacobian(self) -> np.ndarray:
        """∂a_safe/∂a_proposed (m, m) at the last :meth:`shield` or :meth:`step` (action units;
        ``ShieldCore.jacobian``): how the safe action moves with the proposal."""
        self._require_reset()
        return self._core.jacobian()[0]

    def step(self, action):
        """Step the env with the safe action for ``action`` (the module docstring: one compiled
        call solves the QP and integrates); ``info["shield"]`` holds the report."""
        self._require_reset()
        core = self._core
        obs, reward, terminated, truncated, info = core.drive(self.env.step, action)
        info["shield"] = report = report_row(core.live_report(), 0, core.batch.labels)
        core.count_one(report)
        return obs, reward, terminated, truncated, info

    def _require_reset(self) -> None:
        if not self._ready:
            raise gym.error.ResetNeeded("call reset() before step()")
