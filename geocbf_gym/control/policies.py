"""Baseline policies (docs/theory/scenarios.md), and a hostile one, for the envs' model.

A policy is called as ``policy(env, obs=None) -> action``, the convention of every loop of the
library (``train/rollout.py``): ``env`` is any object with the model that ``env.unwrapped`` of a
geocbf env exposes (``system``, ``scenario``, ``state``, ``state_flat``, ``time``,
``action_limit``, and for the QP controllers ``kernels``, the env's arrays they solve on, and
``control_period``), the
observation is accepted and not needed (these policies read the model), and the action lies in
[-1, 1]^m (the physical input divided by the limit, input by input).
Gains default to the scenario's (docs/theory/scenarios.md).

The QP controllers also act on a native vector env (``gym.make_vec(...,
vectorization_mode="vector_entry_point")``, shielded or not): ``policy(envs)`` is then the
(N, m) actions of its N sub-envs, solved in one compiled call.  A single env is the batch of one
of the same kernel on the env's own arrays (``EnvKernels``), so sub-env i's action is the single
env's, bit for bit (``tests/test_controllers.py``).

* :class:`GeometricPD` — u = u_ff − k_p d₁Ψ − k_d e_v (the paper's "traditional" controller;
  the generalised force k_p d₁Ψ + k_d e_v reaches the inputs through the system's
  ``force_input``: the free flyer's thrust is in the body frame).
* :class:`CLFMinNorm` — the QP without CBF rows: the input nearest u_ff with V̇ + ηV ≤ δ.
* :class:`CBFCLFQP` — the full QP of eq. 20 (u_ff proposed, CLF row on, CBF rows hard), its
  CLF multiplier capped for the env's control period (``clf_multiplier_limit="held-input"``,
  :func:`~geocbf_gym.control.safety_filter.held_input_clf_limit`: the paper's uncapped row
  makes the free flyer's attitude torque chatter at 20 ms; None restores it).
* :class:`Adversarial` — full force into the nearest unsafe region (least g): the action that
  decreases ḣ fastest within the bounds, −sign(φ0); it exists to test the shield.
* :class:`GreedyAdversarial` — the action that brings the least g lowest one control period
  ahead, over every region (predicted to second order from the barrier rows); it also exists
  to test the shield.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

from geocbf_gym.control.certificates import barrier_rows
from geocbf_gym.control.safety_filter import SafetyFilter, clf_limit_for

__all__ = ["CBFCLFQP", "Adversarial", "CLFMinNorm", "GeometricPD", "GreedyAdversarial", "filter_for"]


def _model(env):
    return getattr(env, "unwrapped", env)


def _to_action(u: np.ndarray, limit) -> np.ndarray:
    return np.minimum(np.maximum(u / limit, -1.0), 1.0)  # np.clip's Python wrapper costs more than the work


def gain_options(gains) -> dict:
    """The :class:`SafetyFilter` keywords of a scenario's :class:`~geocbf_gym.envs.Gains`."""
    return {
        "gamma": gains.gamma,
        "mu": gains.mu,
        "alpha": gains.alpha,
        "epsilon": gains.epsilon,
        "eta": gains.eta,
        "slack_weight": gains.slack_weight,
    }


def filter_for(env, *, use_clf: bool, **overrides) -> SafetyFilter:
    """A :class:`SafetyFilter` with the gains of ``env``'s scenario, overridden by keyword."""
    model = _model(env)
    return SafetyFilter(model.system, use_clf=use_clf, **(gain_options(model.scenario.gains) | overrides))


class GeometricPD:
    """u = u_ff − k_p d₁Ψ − k_d e_v (SO(3): τ = τ_ff − k_R e_R − k_Ω e_Ω), clipped to the bounds.

    ``kp``, ``kd``: one gain, or one per velocity coordinate; None takes the scenario's."""

    def __init__(self, kp: float | None = None, kd: float | None = None) -> None:
        self.kp, self.kd = kp, kd

    def __call__(self, env, obs=None) -> np.ndarray:
        """The action in [−1, 1]ᵐ for ``env``'s current state (its model on ``env.unwrapped``)."""
        model = _model(env)
        gains = model.scenario.gains
        kp = np.asarray(gains.kp if self.kp is None else self.kp)
        kd = np.asarray(gains.kd if self.kd is None else self.kd)
        q, v = model.state
        kin = model.system.error_kinematics(q, v, model.scenario.reference.sample(model.time))
        force = model.system.force_input(q, kp * kin.e_q + kd * kin.e_v)
        return _to_action(kin.feedforward - force, model.action_limit)


class _QPPolicy:
    """A QP controller; ``clf_multiplier_limit``: a cap ρ > 0 on the CLF row's multiplier,
    ``"held-input"`` for :func:`~geocbf_gym.control.safety_filter.held_input_clf_limit` at the
    env's control period, or None for none (``"default"``: the class's own); ``filter_options``
    override the scenario's gains (:class:`SafetyFilter` keywords)."""

    use_clf = True
    with_barriers = True
    default_clf_limit: float | str | None = None

    def __init__(self, clf_multiplier_limit: float | str | None = "default", **filter_options) -> None:
        self.clf_multiplier_limit = (
            self.default_clf_limit if clf_multiplier_limit == "default" else clf_multiplier_limit
        )
        self.filter_options = filter_options
        self._filter: SafetyFilter | None = None
        self._gains = self._envs = self._batch = self._period = None
        self.last_result = None  # a single env's last FilterResult (None after a vector env's step)

    def __call__(self, env, obs=None) -> np.ndarray:
        model = _model(env)
        vector = hasattr(model, "num_envs")  # a vector env (this layer does not import gymnasium)
        envs = model.kernels  # the env's arrays, N = 1 for a single env
        gains = _vector_gains(model) if vector else model.scenario.gains
        period = model.control_period
        # The gains follow the scenario, and a held-input cap the period.
        if self._filter is None or (gains is not self._gains and gains != self._gains) or period != self._period:
            options = gain_options(gains) | self.filter_options
            cap = clf_limit_for(model.system, self.clf_multiplier_limit, period, options.get("H"))
            self._filter = SafetyFilter(model.system, use_clf=self.use_clf, clf_multiplier_limit=cap, **options)
            self._gains, self._envs, self._period = gains, None, period
        if self._envs is not envs:  # a new env: a batch on its arrays, bound to the kernel once
            slots = envs.regions.shape[1] if self.with_barriers else 0
            self._batch = self._filter.batch(envs.X.shape[0], slots)
            self._batch.replace(X=envs.X, references=envs.references, times=envs.times, limit=envs.limit)
            if slots:
                self._batch.replace(regions=envs.regions)
            self._batch.proposed[:] = False  # u_ff is the proposal: eq. 20
            self._envs = envs
        batch = self._batch
        elapsed = self._filter.run(batch)
        actions = np.minimum(np.maximum(batch.u / batch.limit, -1.0), 1.0)
        if vector:
            self.last_result = None
            return actions
        result = self._filter.result_of(batch, 0, elapsed)
        regions = len(model.scenario.regions) if self.with_barriers else 0
        self.last_result = dataclasses.replace(result, h=result.h[:regions])  # the scenario's regions' h
        return actions[0]


def _vector_gains(model):
    """The gains of every sub-env's scenario of the vector env ``model`` (one set: the QP is
    solved for all of them at once); a ValueError if they differ."""
    scenarios = model.scenarios
    gains = scenarios[0].gains
    # A family's scenarios share one Gains object: the identity test spares a dataclass comparison per sub-env.
    if any(scenario.gains is not gains and scenario.gains != gains for scenario in scenarios):
        raise ValueError("a QP controller on a vector env needs the same gains in every sub-env's scenario")
    return gains


class CLFMinNorm(_QPPolicy):
    """The geometric CLF min-norm controller: eq. 20 without CBF rows, within the bounds."""

    with_barriers = False


class CBFCLFQP(_QPPolicy):
    """The paper's CBF-CLF-QP (eq. 20): u_ff proposed, CLF row soft, CBF rows hard, bounds; the
    CLF multiplier capped for the held input by default (module docstring)."""

    default_clf_limit = "held-input"


class Adversarial:
    """Full force toward the nearest unsafe region (the region of least g): a = −sign(φ0)."""

    def __init__(self, seed: int = 0) -> None:
        self._rng = np.random.default_rng(seed)

    def __call__(self, env, obs=None) -> np.ndarray:
        """The action in [−1, 1]ᵐ for ``env``'s current state (its model on ``env.unwrapped``)."""
        model = _model(env)
        q, v = model.state
        scenario = model.scenario
        barriers = barrier_rows(model.system, q, v, model.time, scenario.regions, scenario.gains.gamma)
        nearest = int(np.argmin(barriers.g))
        direction = -np.sign(barriers.phi0[nearest])
        if not np.any(direction):  # at a region's centre φ0 = 0: any direction is as bad
            direction = self._rng.choice([-1.0, 1.0], size=direction.shape)
        return direction.astype(float)


class GreedyAdversarial:
    """The action whose held input brings the least g lowest one control period Δ ahead.

    Each region's g over the period is predicted to second order from its barrier row:
    g⁺ = g + Δġ + ½Δ²g̈ with g̈ = ḣ − γġ = φ0·u + φ1 − γġ.  For each region that is linear in u,
    so the least g⁺ over the box of inputs is reached at one of its 2ᵐ corners (every input at
    a bound), and the policy takes the corner of least predicted min g (the first of equals).
    :class:`Adversarial` pushes at the region of least g now; this one also turns on a region
    that the current motion brings closer, and weighs every region by how close it gets.  On a
    native vector env it acts on every sub-env, (N, m)."""

    def __init__(self) -> None:
        self._corners: dict[int, np.ndarray] = {}

    def __call__(self, env, obs=None) -> np.ndarray:
        """The action in [−1, 1]ᵐ for ``env``'s current state (its model on ``env.unwrapped``),
        or the (N, m) actions of a vector env's sub-envs."""
        model = _model(env)
        q, v = model.state
        if not hasattr(model, "num_envs"):  # a single env (this layer does not import gymnasium)
            return self._corner(model, q, v, model.time, model.scenario, model.action_limit)
        limits = np.asarray(model.action_limit, dtype=float).reshape(len(q), -1)  # (N, 1) or (N, m)
        return np.array(
            [
                self._corner(model, q[i], v[i], float(t), scenario, limits[i])
                for i, (scenario, t) in enumerate(zip(model.scenarios, model.time))
            ]
        )

    def _corner(self, model, q, v, t: float, scenario, limit) -> np.ndarray:
        """The corner for one state (class docstring)."""
        gamma = scenario.gains.gamma
        rows = barrier_rows(model.system, q, v, t, scenario.regions, gamma)
        m = rows.phi0.shape[1]
        if m not in self._corners:
            self._corners[m] = np.array(list(itertools.product((-1.0, 1.0), repeat=m)))
        corners = self._corners[m]
        period = model.control_period
        acceleration = (corners * limit) @ rows.phi0.T + rows.phi1 - gamma * rows.g_dot  # (2ᵐ, k)
        predicted = rows.g + period * rows.g_dot + 0.5 * period**2 * acceleration
        return corners[int(np.argmin(predicted.min(axis=1)))].copy()
