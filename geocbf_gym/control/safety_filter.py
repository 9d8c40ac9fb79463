"""The safety filter: CBF and CLF rows for the current state, assembled into the QP and solved.

:class:`SafetyFilter` is what the shield and the baseline policies share.  Given the state, the
time, the regions and the reference it builds the rows of :mod:`~geocbf_gym.control.certificates`
and solves the QP of :mod:`~geocbf_gym.control.qp`, all in one compiled kernel
(:func:`shield_kernel`) that loops over a batch of states: one shield is a batch of one, the
vector shield a batch of N, so the two give the same bits by construction:

* CBF row i: φ0_i·u + φ1_i + μ h_i³ + κ h_i ≥ 0 (hard), with h_i from the margin-tightened
  g_i − m; the paper's condition (eq. 15) is κ = 0.  A linear term κ > 0 (the shield's
  ``linear_rate``) is still a class-K function of h; it makes h return to the safe side at a
  rate proportional to its deficit, where h³ alone barely pushes back from small errors of the
  sampled-data hold, which then accumulate;
* CLF row (``use_clf=True``): ψ0·u + ψ1 + η V ≤ δ (soft, cost ½λδ², or its Huber form with
  the multiplier cap ``clf_multiplier_limit`` ρ: below);
* energy row (``energy_limit`` E_max): Ė ≤ κ (E_max − E) with E = ½ vᵀ W v (hard), W the
  system's energy weights (``ManifoldSystem.energy_metric_diagonal``): the kinetic metric M for
  the paper's systems, M scaled per block for the free flyer so that one row caps its speed
  and its spin separately (E ≤ 1 ⇔ ½m|v|²/E_p + ½ΩᵀJΩ/E_R ≤ 1);
* bounds |u_j| ≤ ū.

**Why an energy row.**  The CBF rows bound the speed *toward* each boundary but not along it,
and with bounded inputs a body sliding fast along a curved boundary (the S² band, the R³ ball)
needs more normal force than it has: the QP turns infeasible and safety is lost.  Capping the
kinetic energy keeps every state the policy can reach inside the part of the state space where
the bounded input can still satisfy the CBF rows.  The row is always feasible below the cap
(u = 0 gives Ė = vᵀM·drift = 0 for these systems), it is generic (E, Ė = (BᵀMv)·u + vᵀM f from
the error interface at a point held still), and it only applies to the shield; the paper's
CBF-CLF-QP has none.

**Robust rows** (``disturbance_bound``, ``model_scale``; docs/theory/sampled-data.md).  The
model's rows are affine in the input: a·u + b ≥ 0.  A plant that differs from the model by a
bounded input disturbance d (|d_j| ≤ d̄_j, in the input's own coordinates) and by its mass and
inertia scaled by s ∈ [s_min, s_max] moves, in the model's terms, under w = (u + d)/s (exactly so
for the shipped systems, whose every force scales with the input: the docs page derives it).
Since |u_j| ≤ ū_j, |w_j − u_j| ≤ c ū_j + d̄_j/s_min with c = max |1/s − 1| over the range, so
a·w + b ≥ a·u + b − Σ_j |a_j|(c ū_j + d̄_j/s_min): the robust filter asks every hard row (the
regions' and the energy row) for that much more, and its answer keeps the rows for every
plant within the declared bounds.  With neither option the rows are the nominal ones, bit for bit.

**The CLF row under a held input** (``clf_multiplier_limit``, :func:`held_input_clf_limit`;
docs/theory/sampled-data.md).  Where the CLF row binds, its multiplier y pushes the input by
−y H⁻¹ψ0 with ψ0 = Bᵀ(M e_v + a_c e_q), and over one period Δ of the held input e_v moves by
Δ B Δu: the e_v loop is e_v⁺ = (I − yΔ K) e_v with K = B H⁻¹ Bᵀ M.  For y Δ λ_max(K) > 2 it is
unstable, and the QP's answer flips from bound to bound every period (the inspection scenario's
attitude torque at λ = 100 and 20 ms, where y reaches about 420).  The cap ρ = 1/(Δ λ_max(K))
makes the stiffest direction deadbeat and every other one monotone: the QP then never pushes
harder than one period can follow.
"""

from __future__ import annotations

import functools
import math
import time
import warnings
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from geocbf_gym.control import qp
from geocbf_gym.control.certificates import barrier_row, energy_row, lyapunov_row
from geocbf_gym.control.qp.exact import QPWork, solve_instance, workspace
from geocbf_gym.systems import ManifoldSystem, MovingPoint, SafetyRegion, kernels
from geocbf_gym.systems.compilation import compile_beside, jit
from geocbf_gym.systems.kernels import copy_into
from geocbf_gym.systems.regions import region_rows

__all__ = [
    "BACKENDS",
    "INTERVENTION_TOLERANCE",
    "FilterBatch",
    "FilterInputs",
    "FilterOutputs",
    "FilterResult",
    "FilterSettings",
    "SafetyFilter",
    "ShieldArrays",
    "clf_limit_for",
    "held_input_clf_limit",
    "shield_kernel",
    "shielded_step",
]

BACKENDS = ("active-set", "cvxpy")

#: A correction |u − u_p| below this fraction of the largest input bound is rounding, not an
#: intervention.
INTERVENTION_TOLERANCE = 1e-12

# Entries of the settings array the kernel reads.
_GAMMA, _MU, _KAPPA, _MARGIN, _A_PSI, _A_C, _ETA, _E_MAX, _E_RATE, _LAMBDA, _GAIN_ERROR, _CLF_CAP, _RATE_CAP = range(13)


class FilterSettings(NamedTuple):
    """The filter's constants for :func:`shield_kernel`: the system's arrays and the gains."""

    p: np.ndarray  #: the system's parameters
    metric: np.ndarray  #: (nv,) diagonal of the kinetic metric M
    energy_metric: np.ndarray  #: (nv,) the energy row's weights W
    values: np.ndarray  #: γ, μ, κ, m, a_Ψ, a_c, η, E_max, κ_E, λ, c (the ``_GAMMA``, ... entries)
    disturbance: np.ndarray  #: (m,) the bound d̄/s_min on the plant's input error beside c ū (robust rows)
    use_clf: bool
    use_energy: bool
    T: np.ndarray  #: (m, m) T = L⁻ᵀ for the QP's cost H = L Lᵀ, and whether H is the identity
    identity: bool
    verify_hold: bool  #: the shielded step verifies the held input over the period (:func:`_verify_holds`)


class FilterInputs(NamedTuple):
    """What :func:`shield_kernel` reads per state i (``FilterBatch``)."""

    X: np.ndarray  #: (N, nx) flat states
    regions: np.ndarray  #: (N, K, REGION_ROW)
    references: np.ndarray  #: (N, CURVE_ROW)
    times: np.ndarray  #: (N,)
    u_proposed: np.ndarray  #: (N, m)
    proposed: np.ndarray  #: (N,) bool: False proposes u_ff
    limit: np.ndarray  #: (N, m) input bounds


class FilterOutputs(NamedTuple):
    """What :func:`shield_kernel` writes per state i: the QP data, h, V, u_ff and the answer."""

    cbf_a: np.ndarray  #: (N, K + 1, m): the region rows and the energy row
    cbf_b: np.ndarray  #: (N, K + 1)
    present: np.ndarray  #: (N, K + 1) bool
    clf_a: np.ndarray  #: (N, m)
    clf_b: np.ndarray  #: (N,)
    h: np.ndarray  #: (N, K), +inf in unused slots
    V: np.ndarray  #: (N,)
    feedforward: np.ndarray  #: (N, m)
    u_p: np.ndarray  #: (N, m): the proposal the QP projected
    u: np.ndarray  #: (N, m): the answer
    active: np.ndarray  #: (N, rows) bool
    status: np.ndarray  #: (N,) int
    slack: np.ndarray  #: (N,)
    residual: np.ndarray  #: (N,) KKT residual
    iterations: np.ndarray  #: (N,) int
    correction: np.ndarray  #: (N,) |u − u_p|
    intervened: np.ndarray  #: (N,) bool: the correction is more than rounding
    feasible: np.ndarray  #: (N,) bool: status 1, the QP's answer (not the least-violation rule's)
    tightened: np.ndarray  #: (N,) int: re-solves of the verified hold in the last step (:func:`_verify_holds`)
    start: np.ndarray  #: (N, nx) the states the last shielded step started from
    hold_work: np.ndarray  #: (2, m) the verified hold's work: the best answer, a saved disturbance


class ShieldArrays(NamedTuple):
    """The three bundles of :func:`shield_kernel`, passed to it as one ``kernels.pack``: a call
    from Python then unboxes one reference, not thirty arrays."""

    settings: FilterSettings
    inputs: FilterInputs
    outputs: FilterOutputs
    scratch: kernels.Scratch
    qp: QPWork  #: the QP solver's work arrays, shared by the states (solved one after another)


@jit(borrows=True, separate=True)
def _rows(system, arrays, feedforward_proposals):
    """The QP data of every state of ``arrays`` (the packed :class:`ShieldArrays`;
    :func:`_state_rows`), with the reference's CLF row and u_ff where they are needed: every
    state with ``use_clf``, and with ``feedforward_proposals`` the states without a proposal
    (``proposed[i]`` False), which propose u_ff.

    The loop over the states is here, and the bundles are taken from the pack here, because a
    call of a separate kernel copies every array of the bundles it is given (about forty, each
    numba's struct of a pointer, shape and strides): called once per state, that was 0.55 µs of
    a state's 0.85 µs of rows and QP when no row was active (the point mass, N = 1024); given
    the bundles once per call, with :func:`_solve`, 0.25 µs of a shield call's 0.6 µs overhead."""
    settings, inputs, outputs, scratch = arrays.settings, arrays.inputs, arrays.outputs, arrays.scratch
    use_clf, proposed = settings.use_clf, inputs.proposed
    for i in range(outputs.u.shape[0]):
        need_reference = use_clf or (feedforward_proposals and not proposed[i])
        _state_rows(system, settings, inputs, outputs, scratch, i, need_reference)


@jit(always_inline=True, borrows=True)
def _state_rows(system, settings, inputs, outputs, scratch, i, need_reference):
    """The QP data of state i (the bundles of :class:`ShieldArrays`): the CBF rows of its K
    region slots (inactive slots are absent), the energy row (``use_energy``), and, with
    ``need_reference``, the reference's CLF row, V and u_ff (NaN otherwise)."""
    p, values = settings.p, settings.values
    x, t, regions = inputs.X[i], inputs.times[i], inputs.regions
    cbf_a, cbf_b, present, h = outputs.cbf_a, outputs.cbf_b, outputs.present, outputs.h
    m = outputs.u.shape[1]
    k = regions.shape[1]
    out, work, value, rate, accel = scratch.errors, scratch.work, scratch.value, scratch.rate, scratch.accel
    gamma, mu, kappa, margin = values[_GAMMA], values[_MU], values[_KAPPA], values[_MARGIN]
    for slot in range(k):
        region = regions[i, slot]
        if region[kernels.REGION_ACTIVE] == 0.0:
            present[i, slot] = False
            h[i, slot] = np.inf
            cbf_b[i, slot] = 0.0
            cbf_a[i, slot] = 0.0
            continue
        row = cbf_a[i, slot]
        _, _, h_i, phi1 = barrier_row(system, x, p, region, t, gamma, margin, out, work, row, value, rate, accel)
        present[i, slot] = True
        h[i, slot] = h_i
        cbf_b[i, slot] = (
            phi1 + _class_k(h_i, mu, kappa, values[_RATE_CAP]) - _robust_tightening(row, settings, inputs, i)
        )
    present[i, k] = settings.use_energy
    if settings.use_energy:
        # Ė ≤ κ_E(E_max − E)  ⇔  −(BᵀMv)·u + κ_E(E_max − E) − vᵀM f ≥ 0.
        E, free = energy_row(system, x, p, settings.energy_metric, out, work, cbf_a[i, k], value, rate)
        for j in range(m):
            cbf_a[i, k, j] = -cbf_a[i, k, j]
        tightening = _robust_tightening(cbf_a[i, k], settings, inputs, i)
        cbf_b[i, k] = values[_E_RATE] * (values[_E_MAX] - E) - free - tightening
    else:
        cbf_a[i, k] = 0.0
        cbf_b[i, k] = 0.0
    V, feedforward, clf_a, clf_b = outputs.V, outputs.feedforward, outputs.clf_a, outputs.clf_b
    if need_reference:
        V[i], psi1 = lyapunov_row(
            system,
            x,
            p,
            settings.metric,
            inputs.references[i],
            t,
            values[_A_PSI],
            values[_A_C],
            out,
            work,
            clf_a[i],
            feedforward[i],
            value,
            rate,
            accel,
        )
        clf_b[i] = psi1 + values[_ETA] * V[i]
    else:
        V[i] = np.nan
        feedforward[i] = np.nan
        clf_a[i] = 0.0
        clf_b[i] = 0.0


@jit(always_inline=True, borrows=True)
def _class_k(h, mu, kappa, rate_cap):
    """The CBF row's class-K term α(h) = μh³ + κh, its rate |α(h)/h| capped at ``rate_cap`` (the
    held-input limit 1/Δ of a shield, ``barrier_rate_limit``; inf for none): α(h) = h·rate_cap
    where μh² + κ exceeds it.  Still class-K (the least of two), and over one held period of Δ
    it asks h to fall by at most what it has, never to overshoot to −h."""
    alpha = mu * h * h * h + kappa * h
    if abs(alpha) > rate_cap * abs(h):
        return rate_cap * h
    return alpha


@jit(always_inline=True, borrows=True)
def _robust_tightening(row, settings, inputs, i):
    """Σ_j |a_j| (c ū_ij + d_j) for the row a·u + b ≥ 0 of state i: the most the plant's input
    w, with |w_j − u_j| ≤ c ū_ij + d_j (``SafetyFilter``'s ``disturbance_bound`` and
    ``model_scale``), can take from a·u; 0 for the nominal filter (c = 0, d = 0)."""
    c, disturbance, limit = settings.values[_GAIN_ERROR], settings.disturbance, inputs.limit[i]
    tightening = 0.0
    for j in range(row.shape[0]):
        error = c * limit[j] + disturbance[j]
        if error != 0.0:  # the nominal filter's rows keep their bits
            tightening += abs(row[j]) * error
    return tightening


@jit(borrows=True, separate=True)
def _solve(arrays):
    """The QP of every state of ``arrays`` (the packed :class:`ShieldArrays`;
    :func:`_solve_state`), one after another on its one workspace; whether every QP had an
    answer (no status < 0).  The loop is here, and the bundles taken from the pack here, for
    the reason given at :func:`_rows`."""
    settings, inputs, outputs, work = arrays.settings, arrays.inputs, arrays.outputs, arrays.qp
    answered = True
    for i in range(outputs.u.shape[0]):
        _solve_state(settings, inputs, outputs, work, i)
        answered = answered and outputs.status[i] >= 0
    return answered


@jit(always_inline=True, borrows=True)
def _solve_state(settings, inputs, outputs, work, i):
    """The QP of state i from its data and the proposal ``u_p[i]`` (``qp.exact.solve_instance``),
    its distance |u − u_p| from the proposal and whether that is an intervention (more than
    ``INTERVENTION_TOLERANCE`` times the largest input bound)."""
    limit, u, u_p = inputs.limit, outputs.u, outputs.u_p
    outputs.status[i], outputs.slack[i], outputs.residual[i], outputs.iterations[i] = solve_instance(
        u_p[i],
        outputs.cbf_a[i],
        outputs.cbf_b[i],
        outputs.present[i],
        limit[i],
        settings.use_clf,
        outputs.clf_a[i],
        outputs.clf_b[i],
        settings.T,
        settings.identity,
        settings.values[_LAMBDA],
        settings.values[_CLF_CAP],
        u[i],
        outputs.active[i],
        work,
    )
    _measure_correction(inputs, outputs, i)
    outputs.feasible[i] = outputs.status[i] == 1  # 0: the least-violation rule answered


@jit(always_inline=True, borrows=True)
def _measure_correction(inputs, outputs, i):
    """State i's distance |u − u_p| of its answer from the proposal, and whether that is an
    intervention (more than ``INTERVENTION_TOLERANCE`` times the largest input bound)."""
    limit, u, u_p = inputs.limit, outputs.u, outputs.u_p
    squared = 0.0
    largest = 0.0
    for j in range(u.shape[1]):
        squared += (u[i, j] - u_p[i, j]) ** 2
        largest = max(largest, limit[i, j])
    outputs.correction[i] = math.sqrt(squared)
    outputs.intervened[i] = outputs.correction[i] > INTERVENTION_TOLERANCE * largest


@jit(borrows=True)
def shield_kernel(system, arrays):
    """For every state i: the QP data (:func:`_rows`; the CLF row and u_ff when needed:
    ``use_clf``, or no proposal: ``proposed[i]`` False proposes u_ff), then the QP
    (:func:`_solve`).

    Writes the QP data (``cbf_a`` (N, K + 1, m), ``cbf_b``, ``present``, ``clf_a``, ``clf_b``,
    ``u_p``), h (N, K; +inf in unused slots), V and u_ff (where computed), the QP's answer and
    its distance |u − u_p| from the proposal (``correction``).  ``arrays``: the
    :class:`ShieldArrays`, packed.  Returns whether every QP had an answer (no status < 0).

    Every kernel of the shield borrows its arrays (no reference counted), and is given the pack."""
    inputs, outputs = arrays.inputs, arrays.outputs
    u_proposed, proposed, feedforward, u_p = inputs.u_proposed, inputs.proposed, outputs.feedforward, outputs.u_p
    _rows(system, arrays, True)
    for i in range(u_p.shape[0]):
        kernels.copy_into(u_proposed[i] if proposed[i] else feedforward[i], u_p[i])
    return _solve(arrays)


@jit(borrows=True)
def shielded_step(system, arrays, env, period, minimum, observe, solve):
    """The shielded step of N envs in one call: the QP of every env at its state (``arrays``,
    :class:`ShieldArrays`, whose state, region, reference, time and bound inputs are the env's
    own arrays) for the proposal ``env.A[i] · limit[i]`` (with ``solve``; without, the answers
    already in ``arrays``), the answer held as the env's input U[i] (its action A[i] = U[i] / ū
    for the reward), then ``kernels.step`` of the envs (with ``observe``) or ``kernels.advance``.
    Its kernels are given the packs, as in :func:`shield_kernel`.

    Returns False, stepping no env, if some QP had no answer (non-finite data: status < 0)."""
    limit, u, u_p, A = arrays.inputs.limit, arrays.outputs.u, arrays.outputs.u_p, env.A
    n, m = u.shape
    if solve:
        _rows(system, arrays, False)
        for i in range(n):
            for j in range(m):
                u_p[i, j] = A[i, j] * limit[i, j]
        if not _solve(arrays):
            return False
    verify = arrays.settings.verify_hold
    for i in range(n):
        _hold(arrays, env, i)
        if verify:
            kernels.copy_into(env.X[i], arrays.outputs.start[i])
    kernels.advance(system, env, period, minimum)
    if verify:
        _verify_holds(system, arrays, env, period, minimum)
    if observe:
        kernels.conclude(system, env, period)
    return True


@jit(always_inline=True, borrows=True)
def _hold(arrays, env, i):
    """The answer u[i] as env i's held input U[i], and its action A[i] = U[i] / ū (for the reward)."""
    limit, u, U, A = arrays.inputs.limit, arrays.outputs.u, env.U, env.A
    for j in range(u.shape[1]):
        U[i, j] = u[i, j]
        # u is within the bounds up to rounding; the clip keeps the action in the box exactly.
        A[i, j] = min(max(u[i, j] / limit[i, j], -1.0), 1.0)


#: How many times the verified hold tightens the rows of one env in one step before it gives up.
MAX_TIGHTENINGS = 8


@jit(borrows=True, separate=True)
def _verify_holds(system, arrays, env, period, minimum):
    """The verified hold (docs/theory/sampled-data.md): every env whose held answer took one of
    its regions below g = 0 at a substep of the period just integrated (the env's own
    integration, which for the model's plant is the model's) is stepped again from its start
    with the rows of those regions tightened, until its period keeps every g ≥ 0, at most
    ``MAX_TIGHTENINGS`` times; the env then keeps the answer whose period reached the highest
    least g.  ``outputs.tightened[i]`` counts env i's re-solves (the QP's other outputs are
    those of its last solve, and the correction that of the answer kept).

    The tightening asks each such region's row for what its deficit d = m − g_min needs: the
    row is an acceleration of g (ḣ = γġ + g̈), and g̈ raised by 2d/Δ² over the period raises g at
    its end by d.  That is added to the row's value at the last answer, so that the row binds,
    and doubled at every further try.  A plant that is not the model (an input disturbance, a
    mass scale: ``envs/base.py``) is verified on the model, integrated apart, and then stepped
    under the answer kept: the shield never reads the plant's error."""
    settings, inputs, outputs, work = arrays.settings, arrays.inputs, arrays.outputs, arrays.qp
    X, D, gain, g_min, status = env.X, env.D, env.gain, env.g_min, env.status
    regions, cbf_a, cbf_b, u = inputs.regions, outputs.cbf_a, outputs.cbf_b, outputs.u
    best = outputs.hold_work[0]
    margin = settings.values[_MARGIN]
    m = u.shape[1]
    k = regions.shape[1]
    for i in range(X.shape[0]):
        outputs.tightened[i] = 0
        if not env.stepping[i] or status[i] != kernels.STEP_OK:
            continue
        model = gain[i] == 1.0
        for j in range(m):
            model = model and D[i, j] == 0.0
        if model:  # the period just integrated, the plant's, was the model's
            least = np.inf
            for slot in range(k):
                least = min(least, g_min[i, slot])
        else:
            least = _period_from_start(system, arrays, env, i, period, minimum, False)
        if not least < 0.0:
            if not model:
                _period_from_start(system, arrays, env, i, period, minimum, True)
            continue
        best_least = least
        copy_into(u[i], best)
        scale = 1.0
        tries = 0
        while tries < MAX_TIGHTENINGS and least < 0.0:
            tries += 1
            for slot in range(k):
                if regions[i, slot, kernels.REGION_ACTIVE] != 0.0 and g_min[i, slot] < margin:
                    value = cbf_b[i, slot]
                    for j in range(m):
                        value += cbf_a[i, slot, j] * u[i, j]
                    need = scale * 2.0 * (margin - g_min[i, slot]) / (period * period)
                    cbf_b[i, slot] -= max(value, 0.0) + need
            scale *= 2.0
            _solve_state(settings, inputs, outputs, work, i)
            if outputs.status[i] < 0:
                break
            _hold(arrays, env, i)
            least = _period_from_start(system, arrays, env, i, period, minimum, model)
            if status[i] != kernels.STEP_OK:
                break
            if least > best_least:
                best_least = least
                copy_into(u[i], best)
        outputs.tightened[i] = tries
        if not (least == best_least and status[i] == kernels.STEP_OK and outputs.status[i] >= 0):
            copy_into(best, u[i])  # the last try is not the best: the plant is stepped under the best
            _measure_correction(inputs, outputs, i)
            model = False
        _hold(arrays, env, i)
        if not model:
            _period_from_start(system, arrays, env, i, period, minimum, True)


@jit(borrows=True)
def _period_from_start(system, arrays, env, i, period, minimum, plant):
    """Env i's period again from its start (``outputs.start[i]``) under its held input: for its
    plant (what the env steps) with ``plant``, else for the model (no disturbance, gain 1; the
    plant's put back after); the least g of its regions over the period (+inf for none)."""
    D, gain, g_min = env.D, env.gain, env.g_min
    saved, plant_gain = arrays.outputs.hold_work[1], gain[i]
    if not plant:
        copy_into(D[i], saved)
        for j in range(D.shape[1]):
            D[i, j] = 0.0
        gain[i] = 1.0
    copy_into(arrays.outputs.start[i], env.X[i])
    kernels.advance_env(system, env, i, period, minimum)
    if not plant:
        copy_into(saved, D[i])
        gain[i] = plant_gain
    least = np.inf
    for slot in range(g_min.shape[1]):
        least = min(least, g_min[i, slot])
    return least


class FilterBatch:
    """The arrays of :func:`shield_kernel` for N states with K region slots: the inputs the caller
    fills (``X`` (N, state_size), ``regions`` (N, K, REGION_ROW), ``references`` (N, CURVE_ROW),
    ``times`` (N,), ``u_proposed`` (N, m), ``proposed`` (N,) bool, ``limit`` (N, m), the input
    bounds) and the outputs
    of the last :meth:`SafetyFilter.run`: the QP data, h, V, u_ff, the answer ``u`` with its
    ``status``, ``slack``, ``active`` rows, ``residual`` and ``iterations``, and ``correction``
    = |u − u_p| (u_p the proposal the QP projected).  A caller fills the inputs in place, or
    replaces them by other arrays of the same type and shape with :meth:`replace` (the vector
    shield passes the vector env's region rows, a read-only view, not a copy)."""

    def __init__(self, system: ManifoldSystem, n: int, slots: int, use_clf: bool, use_energy: bool) -> None:
        m = system.input_dim
        rows = slots + 1  # the region slots and the energy row
        self.slots = slots
        self.X = np.zeros((n, system.state_size))
        self.regions = np.zeros((n, slots, kernels.REGION_ROW))
        self.references = np.zeros((n, kernels.CURVE_ROW))
        self.times = np.zeros(n)
        self.u_proposed = np.zeros((n, m))
        self.proposed = np.ones(n, dtype=np.bool_)
        self.limit = np.ones((n, m))
        self.cbf_a = np.zeros((n, rows, m))
        self.cbf_b = np.zeros((n, rows))
        self.present = np.zeros((n, rows), dtype=np.bool_)
        self.clf_a = np.zeros((n, m))
        self.clf_b = np.zeros(n)
        self.h = np.zeros((n, slots))
        self.V = np.zeros(n)
        self.feedforward = np.zeros((n, m))
        self.u_p = np.zeros((n, m))
        self.u = np.zeros((n, m))
        self.labels = (
            (("clf",) if use_clf else ()) + tuple(f"cbf:{i}" for i in range(slots)) + ("energy",) + qp.box_labels(m)
        )
        self.active = np.zeros((n, len(self.labels)), dtype=np.bool_)
        self.status = np.zeros(n, dtype=np.int64)
        self.slack = np.zeros(n)
        self.residual = np.zeros(n)
        self.iterations = np.zeros(n, dtype=np.int64)
        self.correction = np.zeros(n)
        self.intervened = np.zeros(n, dtype=np.bool_)
        self.feasible = np.zeros(n, dtype=np.bool_)
        self.tightened = np.zeros(n, dtype=np.int64)
        self.start = np.zeros((n, system.state_size))
        self.hold_work = np.zeros((2, m))
        self.scratch = kernels.scratch(system.state_size, system.velocity_dim, m)
        self.qp_work = workspace(rows, m)
        # The arrays packed for the kernels, the compiled kernels bound to them (SafetyFilter.run,
        # SafetyFilter.step_envs) and the filter they were bound for.
        self.arrays = self.call = self.step_call = self.call_filter = None

    def __getstate__(self) -> dict:
        # Native entry points do not pickle.
        return {**self.__dict__, "arrays": None, "call": None, "step_call": None, "call_filter": None}

    def replace(self, **inputs: np.ndarray) -> None:
        """Replace input arrays by others of the same type and shape (e.g. ``X=``, ``regions=``)."""
        for name, array in inputs.items():
            setattr(self, name, array)
        self.arrays = self.call = self.step_call = None

    def problem(self, i: int, H, slack_weight: float, use_clf: bool, clf_cap: float = math.inf) -> qp.QPProblem:
        """The QP instance of state i of the last call (its present rows only)."""
        rows = self.present[i]
        return qp.QPProblem(
            u_proposed=self.u_p[i].copy(),
            cbf_a=self.cbf_a[i][rows].copy(),
            cbf_b=self.cbf_b[i][rows].copy(),
            cbf_labels=tuple(label for label, on in zip(self.labels[int(use_clf) :], rows) if on),
            limit=self.limit[i].copy(),
            clf_a=self.clf_a[i].copy() if use_clf else None,
            clf_b=float(self.clf_b[i]) if use_clf else 0.0,
            H=H,
            slack_weight=slack_weight,
            clf_multiplier_limit=clf_cap,
        )

    def result(self, i: int) -> qp.QPResult:
        """The QP answer of state i as a :class:`~geocbf_gym.control.qp.QPResult`."""
        return qp.QPResult(
            self.u[i].copy(),
            self.slack.item(i),
            self.feasible.item(i),
            qp.active_names(self.labels, self.active[i]),
            self.residual.item(i),
            self.iterations.item(i),
        )


@dataclass(frozen=True)
class FilterResult:
    """One state's answer: the QP result, h of each region, and V and u_ff of the reference
    (None when neither the CLF row nor u_ff was needed)."""

    qp: qp.QPResult
    h: np.ndarray
    V: float | None
    feedforward: np.ndarray | None
    solve_seconds: float


def _input_vector(name: str, value, m: int) -> np.ndarray:
    """``value`` (None, one number, or one per input) as a non-negative finite (m,) array, or a
    ValueError naming ``name``."""
    if value is None:
        return np.zeros(m)
    try:
        vector = np.broadcast_to(np.asarray(value, dtype=float), (m,)).copy()
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number or one number per input ({m},), got {value!r}") from None
    if not np.all(np.isfinite(vector) & (vector >= 0)):
        raise ValueError(f"{name} must be non-negative and finite, got {value!r}")
    return vector


def _scale_range(value) -> tuple[float, float]:
    """``model_scale`` (None, s, or (s_min, s_max)) as the range (s_min, s_max), or a ValueError."""
    if value is None:
        return 1.0, 1.0
    pair = (value, value) if np.ndim(value) == 0 else tuple(value)
    if len(pair) != 2:
        raise ValueError(f"model_scale must be a number s or a range (s_min, s_max), got {value!r}")
    low, high = (_positive("model_scale", entry) for entry in pair)
    if low > high:
        raise ValueError(f"model_scale must be a range (s_min, s_max) with s_min <= s_max, got {value!r}")
    return low, high


def _positive(name: str, value) -> float:
    if not (isinstance(value, (int, float, np.number)) and np.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return float(value)


def held_input_clf_limit(system: ManifoldSystem, period: float, H=None, samples: int = 16) -> float:
    """The CLF multiplier cap ρ = 1/(Δ λ_max) for the control period Δ = ``period`` (module
    docstring): λ_max the largest eigenvalue of K = B H⁻¹ Bᵀ M, the gain from the input's push
    −H⁻¹ψ0 to the rate of e_v, over ``samples`` random configurations (seeded: the same value at
    every call).  K is the same at every configuration for the shipped systems with H = I
    (B rotates or projects with q, M and H do not), and the sample maximum is then exact; where
    K varies with q (an anisotropic H on S², a user's system) it estimates the supremum from
    below: the stiffest configurations' loop then overshoots, and goes unstable only where the
    true λ_max exceeds twice the estimate."""
    period = _positive("period", period)
    m, metric = system.input_dim, system.metric_diagonal
    H = np.eye(m) if H is None else np.asarray(H, dtype=float)
    if H.shape != (m, m):
        raise ValueError(f"H must be ({m}, {m}) for {type(system).__name__}, got shape {H.shape}")
    root = np.sqrt(metric)
    rng = np.random.default_rng(0)
    largest = 0.0
    for _ in range(samples):
        B = system.input_matrix(system.random_configuration(rng))
        # K is similar to the symmetric M^½ B H⁻¹ Bᵀ M^½, whose eigenvalues are real and ≥ 0.
        scaled = root[:, None] * B
        largest = max(largest, float(np.linalg.eigvalsh(scaled @ np.linalg.solve(H, scaled.T))[-1]))
    if not largest > 0:
        raise ValueError(f"{type(system).__name__}'s inputs do not move e_v (B H⁻¹ Bᵀ M = 0): no CLF cap exists")
    return 1.0 / (period * largest)


def clf_limit_for(system: ManifoldSystem, choice, period: float, H=None) -> float | None:
    """The ``clf_multiplier_limit`` a controller or shield at the control period ``period`` passes
    to :class:`SafetyFilter` for its option ``choice``: ``"held-input"`` gives
    :func:`held_input_clf_limit`, None none, a positive number itself."""
    if choice is None:
        return None
    if isinstance(choice, str):
        if choice != "held-input":
            raise ValueError(f"clf_multiplier_limit must be a positive number, 'held-input' or None, got {choice!r}")
        return held_input_clf_limit(system, period, H)
    return _positive("clf_multiplier_limit", choice)


class SafetyFilter:
    """CBF-CLF-QP for one system (see module docstring); the gains are validated here.

    ``gamma``, ``mu`` (CBF), ``alpha``, ``epsilon``, ``eta`` (CLF), ``slack_weight`` (λ), ``H``
    (m×m symmetric positive definite cost, None for the identity), ``margin`` (m ≥ 0),
    ``use_clf`` and ``backend`` ("active-set" or "cvxpy": Clarabel's answer replaces the exact one
    where Clarabel solves; where it fails numerically the exact answer stands with its own
    verdict, ``backend_failures`` counts the QP and the first failure warns).

    ``disturbance_bound`` d̄ (one number or one per input, ≥ 0, in the input's units) and
    ``model_scale`` (s, or a range (s_min, s_max), s > 0) make the hard rows robust (module
    docstring): they hold for the plant's input w = (u + d)/s for every |d_j| ≤ d̄_j and s in the
    range, the model of an env with ``disturbance`` and ``model_scale`` (``envs/base.py``).

    ``clf_multiplier_limit`` ρ > 0 caps the CLF row's multiplier (Huber slack cost; module
    docstring): None for the paper's uncapped row, or :func:`held_input_clf_limit` for the
    control period the filter runs at.
    """

    def __init__(
        self,
        system: ManifoldSystem,
        *,
        gamma: float,
        mu: float,
        alpha: float,
        epsilon: float,
        eta: float = 1.0,
        slack_weight: float = 100.0,
        H=None,
        margin: float = 0.0,
        use_clf: bool = False,
        backend: str = "active-set",
        energy_limit: float | None = None,
        energy_rate: float = 5.0,
        linear_rate: float = 0.0,
        disturbance_bound=None,
        model_scale=None,
        clf_multiplier_limit: float | None = None,
        verify_hold: bool = True,
        barrier_rate_limit: float = math.inf,
    ) -> None:
        self.system = system
        if not barrier_rate_limit > 0:
            raise ValueError(f"barrier_rate_limit must be positive (inf for none), got {barrier_rate_limit!r}")
        self.barrier_rate_limit = float(barrier_rate_limit)
        if not isinstance(verify_hold, (bool, np.bool_)):
            raise TypeError(f"verify_hold must be a bool, got {verify_hold!r}")
        self.verify_hold = bool(verify_hold)
        self.gamma = _positive("gamma", gamma)
        self.mu = _positive("mu", mu)
        self.alpha = _positive("alpha", alpha)
        self.epsilon = _positive("epsilon", epsilon)
        self.eta = _positive("eta", eta)
        self.slack_weight = _positive("slack_weight (lambda)", slack_weight)
        self.clf_multiplier_limit = (
            None if clf_multiplier_limit is None else _positive("clf_multiplier_limit", clf_multiplier_limit)
        )
        if not (np.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin must be a non-negative finite number, got {margin!r}")
        self.margin = float(margin)
        if H is not None:
            H = np.array(H, dtype=float)
            m = system.input_dim
            if H.shape != (m, m) or not np.all(np.isfinite(H)):
                raise ValueError(f"H must be a finite {m}x{m} matrix, got shape {H.shape}")
            asymmetry = float(np.max(np.abs(H - H.T)))
            if asymmetry > 1e-12 * float(np.max(np.abs(H))):  # relative, rounding only: H = M @ M.T passes
                raise ValueError(
                    f"H must be symmetric, got max |H - H^T| = {asymmetry:.3g}, expected 0 (to 1e-12 relative)"
                )
            H = 0.5 * (H + H.T)
            if np.min(np.linalg.eigvalsh(H)) <= 0:
                raise ValueError(f"H must be positive definite, got eigenvalues {np.linalg.eigvalsh(H)}")
            if np.array_equal(H, np.eye(m)):
                H = None  # the identity has the fastest path
        self.H = H
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.backend = backend
        self.backend_failures = 0  # QPs the cvxpy backend could not solve (_backend_failed)
        self._single_batches: dict[int, FilterBatch] = {}  # solve_flat's, by slot count
        self.use_clf = bool(use_clf)
        if energy_limit is not None and energy_limit == float("inf"):
            energy_limit = None  # an infinite cap is no cap
        self.energy_limit = None if energy_limit is None else _positive("energy_limit", energy_limit)
        self.energy_rate = _positive("energy_rate", energy_rate)
        if not (np.isfinite(linear_rate) and linear_rate >= 0):
            raise ValueError(f"linear_rate must be a non-negative finite number, got {linear_rate!r}")
        self.linear_rate = float(linear_rate)
        m = system.input_dim
        self.disturbance_bound = _input_vector("disturbance_bound", disturbance_bound, m)
        self.model_scale = _scale_range(model_scale)
        # The plant's input is w = (u + d)/s with |d| ≤ d̄ and s in [s_min, s_max]: the rows are
        # kept for every such w (module docstring), |w − u| ≤ c ū + d̄/s_min.
        s_min, s_max = self.model_scale
        gain_error = max(abs(1.0 / s_min - 1.0), abs(1.0 / s_max - 1.0))
        self.disturbance = self.disturbance_bound / s_min

        a_psi, a_c = system.clf_weights(self.alpha, self.epsilon)
        self.settings = np.array(
            [
                self.gamma,
                self.mu,
                self.linear_rate,
                self.margin,
                a_psi,
                a_c,
                self.eta,
                np.inf if self.energy_limit is None else self.energy_limit,
                self.energy_rate,
                self.slack_weight,
                gain_error,
                math.inf if self.clf_multiplier_limit is None else self.clf_multiplier_limit,
                self.barrier_rate_limit,
            ]
        )
        self._metric = qp.metric_arrays(self.H, system.input_dim)
        # On an empty cache, the QP solver compiles in a second process while this one compiles
        # the system's kernels (its first solve loads it from the cache then): ``compile_beside``.
        compile_beside("geocbf_gym.control.qp:compile_solver", solve_instance)

    def batch(self, n: int, slots: int) -> FilterBatch:
        """The arrays for :meth:`run` on n states with ``slots`` region slots each."""
        return FilterBatch(self.system, n, slots, self.use_clf, self.energy_limit is not None)

    def run(self, batch: FilterBatch) -> float:
        """Solve the QP of every state of ``batch`` (its inputs filled in), into its outputs;
        returns the seconds the solve took.

        Raises ValueError for data with no answer (a non-finite state gives non-finite rows)."""
        call = batch.call
        if call is None or batch.call_filter is not self:
            arrays = self._packed(batch)
            call = batch.call = functools.partial(self.system.bound(shield_kernel, arrays), arrays)
        start = time.perf_counter()
        answered = call()
        elapsed = time.perf_counter() - start
        if not answered or self.backend == "cvxpy" or qp.problem_hooks:
            self._after_kernel(batch)
        return elapsed

    def step_envs(self, batch: FilterBatch, envs, period: float, minimum: int, observe: bool) -> float:
        """One shielded step of N envs whose arrays are the inputs of ``batch`` (state, regions,
        reference, time and bounds): the QP of every env for its action as the proposal, the
        answers held as the envs' inputs, and ``kernels.step`` (``observe``) or
        ``kernels.advance`` of the envs, in one compiled call (:func:`shielded_step`); returns
        its seconds.  ``envs``: the envs' compiled step (``envs/base.py``'s ``EnvKernels``: its
        packed ``arrays`` and its actions ``A``).

        Raises ValueError, before any env moves, for data with no answer.  The cvxpy backend and
        the problem hooks see every QP before the envs move, as in :meth:`run`."""
        call, env = batch.step_call, envs.arrays
        if call is None or batch.call_filter is not self:
            arrays = self._packed(batch)
            call = batch.step_call = functools.partial(
                self.system.bound(shielded_step, arrays, env, float(period), int(minimum), True, True), arrays
            )
        start = time.perf_counter()
        if self.backend == "cvxpy" or qp.problem_hooks:
            np.multiply(batch.limit, envs.A, out=batch.u_proposed)
            batch.proposed[:] = True
            self.run(batch)
            call(env, period, minimum, observe, False)
        elif not call(env, period, minimum, observe, True):
            self._after_kernel(batch)  # raises: some QP had no answer, and no env moved
        return time.perf_counter() - start

    def _packed(self, batch: FilterBatch):
        """``batch``'s arrays and this filter's settings packed for the kernels (``kernels.pack``),
        kept on the batch until its arrays are replaced (``FilterBatch.replace``) or another
        filter runs it.  The kernels are bound to them at their first use (:meth:`run`,
        :meth:`step_envs`), so a shield that only steps never compiles ``shield_kernel``."""
        if batch.arrays is not None and batch.call_filter is self:
            return batch.arrays
        T, identity = self._metric
        # The kernel only reads its settings and inputs: as read-only views they have one type
        # whether they are the batch's own arrays (a controller's), an env's (a shield's), the
        # library's cached read-only constants or their writable copies in an unpickled shield
        # (which otherwise compiled every shield kernel again: 18-54 s per env, cache filled).
        read_only = kernels.read_only
        settings = FilterSettings(
            read_only(self.system.parameters),
            read_only(self.system.metric_diagonal),
            read_only(self.system.energy_metric_diagonal),
            read_only(self.settings),
            read_only(self.disturbance),
            self.use_clf,
            self.energy_limit is not None,
            read_only(T),
            identity,
            self.verify_hold,
        )
        inputs = FilterInputs(*(kernels.read_only(getattr(batch, name)) for name in FilterInputs._fields))
        outputs = FilterOutputs(*(getattr(batch, name) for name in FilterOutputs._fields))
        batch.arrays = kernels.pack(ShieldArrays(settings, inputs, outputs, batch.scratch, batch.qp_work))
        batch.call = batch.step_call = None
        batch.call_filter = self
        return batch.arrays

    def _after_kernel(self, batch: FilterBatch) -> None:
        """What a plain shield step does not need: errors for data with no answer, the cvxpy
        reference backend (its answer replaces the exact one), and the problem hooks."""
        bad = np.flatnonzero(batch.status < 0)
        if len(bad):
            i = int(bad[0])
            where = f" (states {bad.tolist()})" if len(batch.status) > 1 else ""
            if batch.status[i] == qp.STATUS_BAD_LIMIT:
                raise ValueError(f"the input bound must be positive{where}, got limit={batch.limit[i].tolist()!r}")
            raise ValueError(
                f"QP data must be finite{where}: the state, its regions or the proposal are not finite "
                "(a lost state has no safe input)"
            )
        for i in range(len(batch.status)):
            problem = batch.problem(i, self.H, self.slack_weight, self.use_clf, float(self.settings[_CLF_CAP]))
            result = batch.result(i)
            if self.backend == "cvxpy":
                reference, status = qp.solve_cvxpy(problem)
                if reference is not None:
                    result = reference
                    batch.u[i], batch.slack[i], batch.status[i] = result.u, result.slack, 1
                    batch.feasible[i] = True
                    batch.active[i] = False
                    batch.residual[i] = result.kkt_residual
                    batch.correction[i] = np.linalg.norm(batch.u[i] - batch.u_p[i])
                elif not (status == "infeasible" and not result.feasible):
                    self._backend_failed(status)
            for hook in qp.problem_hooks:
                hook(problem, result)

    def _backend_failed(self, status: str) -> None:
        """Clarabel gave no answer where the exact solver found one (or found the QP feasible
        where Clarabel says infeasible): the exact answer stands, with its own verdict, and the
        failure is counted and warned about once; a solver's failure is never called infeasibility."""
        self.backend_failures += 1
        if self.backend_failures == 1:
            warnings.warn(
                f"the cvxpy backend failed on a QP (Clarabel status {status!r}); the exact solver's answer "
                "is used there, and the shield's total_backend_failures counts such QPs",
                RuntimeWarning,
                stacklevel=4,
            )

    def solve(
        self,
        q,
        v,
        t: float,
        regions: tuple[SafetyRegion, ...],
        reference: MovingPoint,
        u_proposed: np.ndarray | None,
        limit,
    ) -> FilterResult:
        """The safe input closest to ``u_proposed`` (u_ff when None: eq. 20 exactly) for one state,
        within the input bounds ``limit`` (one number, or one per input)."""
        return self.solve_flat(self.system.flatten_state(q, v), t, regions, reference, u_proposed, limit)

    def solve_flat(self, x, t: float, regions, reference: MovingPoint, u_proposed, limit) -> FilterResult:
        """:meth:`solve` for the flat state ``x = [q (row-major), v]`` (an env's ``state_flat``)."""
        # One batch per slot count, kept with its bound kernel: a controller calls this every step.
        batch = self._single_batches.get(len(regions))
        if batch is None:
            batch = self._single_batches[len(regions)] = self.batch(1, len(regions))
        batch.X[0] = x
        batch.regions[0] = region_rows(regions, len(regions))
        batch.references[0] = reference.row
        batch.times[0] = t
        batch.proposed[0] = u_proposed is not None
        if u_proposed is not None:
            batch.u_proposed[0] = u_proposed
        batch.limit[0] = qp.input_bounds(limit, self.system.input_dim)
        return self.result_of(batch, 0, self.run(batch))

    def result_of(self, batch: FilterBatch, i: int, elapsed: float) -> FilterResult:
        """State i's answer in ``batch`` after :meth:`run` (which took ``elapsed`` seconds); V and
        u_ff are in it where the kernel computed them (the CLF row, or u_ff as the proposal)."""
        needs_reference = self.use_clf or not batch.proposed[i]
        return FilterResult(
            qp=batch.result(i),
            h=batch.h[i].copy(),
            V=float(batch.V[i]) if needs_reference else None,
            feedforward=batch.feedforward[i].copy() if needs_reference else None,
            solve_seconds=elapsed,
        )
