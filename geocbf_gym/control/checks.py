"""``check_system``: probe a new system's kernels, and check its interface identities (docs: adding a system).

numba does not check indices, so a kernel that writes one entry past its output array, or reads
past an input, corrupts memory or reads garbage without a word, and a wrong sign in the error
interface makes every CBF and CLF row wrong while everything still runs.  :func:`check_system`
finds both before a system is used:

* **Memory**, first, at the reference's start.  Each of the system's compiled kernels
  (``systems/kernels.py``: ``derivative``, ``project``, ``rate_bound``, ``psi``, ``errors``,
  ``input_transpose``, and the ``psi``/``errors`` pair of every further error kind a region
  given uses) runs on arrays of exactly the size it is owed, each followed in memory by a guard
  band, twice: once with the guards NaN, once with them a large finite number.  A guard changed
  is a write past an array's end; results that differ between the two runs are reads past an
  input's end; a non-finite result at a valid state is reported too.  The inputs are
  read-only views, as the library's kernels pass them (``kernels.READ_ARGUMENTS``), so a kernel
  that writes into one does not compile, and is reported.
* **Identities**, by Richardson-extrapolated central differences along the motion under a held
  random input from valid states (random configurations moved for half a second), against
  the interface's own values (docs: the configuration-error interface): Ψ̇ = e_q·e_v, the
  derivative of e_q, ė_v = B u + drift, Bᵀ(B u_ff + drift) = 0 (u_ff makes the point a
  trajectory, up to what the input cannot reach), V̇ = ψ0·u + ψ1 of the CLF, Ė = a·u + b of the
  energy row, and, for every region given, ġ and ḣ = φ0·u + φ1 of its barrier row.  Relative
  errors up to ``tolerance`` (1e-6) pass: the differences are accurate to about 1e-10 here.

A :class:`SystemCheckError` (a ValueError) lists every check that failed; a passing system gets
the worst relative error of each identity.
"""

from __future__ import annotations

from collections.abc import Sequence

import numba
import numpy as np

from geocbf_gym.control.certificates import barrier_rows, energy_rows, lyapunov_rows
from geocbf_gym.systems import ManifoldSystem, MovingPoint, SafetyRegion, kernels

__all__ = ["SystemCheckError", "check_system"]

_GUARD = 8  # entries of the guard band after each array
_FILLS = (np.nan, -7.5e7)  # the guard bands' two contents
_STEP = 1e-3  # the differences' step in seconds (Richardson: truncation about 1e-12)


class SystemCheckError(ValueError):
    """A system failed :func:`check_system`; ``failures`` lists what, one line each."""

    def __init__(self, system: ManifoldSystem, failures: list[str]) -> None:
        super().__init__(f"{type(system).__name__} fails {len(failures)} check(s):\n  " + "\n  ".join(failures))
        self.failures = failures


def check_system(
    system: ManifoldSystem,
    reference: MovingPoint,
    regions: Sequence[SafetyRegion] = (),
    *,
    states: int = 5,
    seed: int = 0,
    tolerance: float = 1e-6,
) -> dict[str, float]:
    """Probe ``system``'s kernels and check its interface identities (module docstring), with
    ``reference`` as the moving point (a curve on the system's manifold, e.g. a scenario's
    reference) and ``regions`` as the regions whose barrier rows are checked, at ``states``
    random states drawn with ``seed``.  Returns the worst relative error of each identity;
    raises :class:`SystemCheckError` listing every failure."""
    rng = np.random.default_rng(seed)
    # The kernels' memory first, at the reference's start (on the manifold, with its velocity),
    # before any library kernel runs them: a kernel that writes past its arrays would corrupt
    # the integrator's memory in the identity checks.
    start = reference.sample(0.0)
    x = system.flatten_state(np.asarray(start.value, dtype=float), np.asarray(start.rate, dtype=float))
    failures = _memory_failures(system, x, reference, regions, rng)
    if failures:
        raise SystemCheckError(system, [*failures, "(the identities are checked once the kernels' memory is)"])
    worst: dict[str, float] = {}
    for q, v in (_random_state(system, rng) for _ in range(states)):
        u = rng.normal(size=system.input_dim) * 2.0
        t = float(rng.uniform(0.0, 5.0))
        for identity, error in _identity_errors(system, q, v, u, t, reference, regions).items():
            worst[identity] = max(worst.get(identity, 0.0), error)
    failures = [
        f"{identity}: relative error {error:.3g} > {tolerance:g}"
        for identity, error in worst.items()
        if not error <= tolerance
    ]
    if failures:
        raise SystemCheckError(system, failures)
    return worst


def _random_state(system: ManifoldSystem, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A valid state with a velocity the dynamics produced: a random configuration moved for
    0.5 s from rest under a random held input."""
    q, v = system.random_configuration(rng), np.zeros(system.velocity_dim)
    u = rng.normal(size=system.input_dim)
    for _ in range(50):
        q, v = system.step(q, v, u, 0.01)
    return q, v


# ----------------------------------------------------------------------------- memory
def _memory_failures(system, x, reference, regions, rng) -> list[str]:
    """The memory probes of every kernel (module docstring), at the flat state ``x``."""
    nx, nv, m = system.state_size, system.velocity_dim, system.input_dim
    p = system.parameters
    u, w = rng.normal(size=m), rng.normal(size=nv)
    point = reference.sample(0.7)
    compiled = system.kernels
    probes = [
        ("derivative", compiled.derivative, [("in", x), ("in", u), ("in", p), ("out", nx)]),
        ("project", compiled.project, [("inout", x), ("in", p)]),
        ("rate_bound", compiled.rate_bound, [("in", x), ("in", u), ("number", 0.02), ("in", p)]),
        ("input_transpose", compiled.input_transpose, [("in", x), ("in", w), ("in", p), ("out", m)]),
    ]
    pairs = {0: (compiled.psi, compiled.errors, point)}
    for region in regions:  # a further error kind's pair, at one of its regions' centres
        if region.error and region.error not in pairs:
            region_psi, region_errors = compiled.region_errors[region.error - 1]
            pairs[region.error] = (region_psi, region_errors, region.centre.sample(0.7))
    for kind, (psi, errors, at) in pairs.items():
        c, c_rate, c_accel = (np.ravel(part) for part in at)
        suffix = "" if kind == 0 else f" (error kind {kind})"
        probes.append((f"psi{suffix}", psi, [("in", x), ("in", c), ("in", p)]))
        outputs = kernels.errors_size(nv, m)
        arguments = [("in", x), ("in", c), ("in", c_rate), ("in", c_accel), ("in", p), ("out", outputs)]
        probes.append((f"errors{suffix}", errors, arguments))
    failures = []
    for name, kernel, arguments in probes:
        failures += _probe(name, kernel, arguments)
    return failures


def _probe(name: str, kernel, arguments) -> list[str]:
    """Run ``kernel`` on guarded arrays with both guard contents (module docstring); the failures."""
    arrays = [(role, value if role == "out" else len(value)) for role, value in arguments if role != "number"]
    runs = []
    for fill in _FILLS:
        buffers, call = [], []
        for role, value in arguments:
            if role == "number":
                call.append(value)
                continue
            size = value if role == "out" else len(value)
            buffer = np.full(size + _GUARD, fill)
            buffer[:size] = 0.0 if role == "out" else value
            buffers.append(buffer)
            # An input reaches the kernel read-only, as the library's kernels pass it.
            call.append(kernels.read_only(buffer[:size]) if role == "in" else buffer[:size])
        try:
            returned = kernel(*call)
        except numba.core.errors.TypingError as error:
            if "readonly" not in str(error):
                raise
            return [f"{name} writes into an input (an argument it must only read; numba: Cannot modify readonly array)"]
        results = [np.atleast_1d(np.asarray(() if returned is None else returned, dtype=float))]
        results += [buffer[:size].copy() for (role, size), buffer in zip(arrays, buffers) if role != "in"]
        runs.append((fill, [buffer[size:] for (_, size), buffer in zip(arrays, buffers)], results))
    failures = []
    for fill, guards, _ in runs:
        for (role, size), guard in zip(arrays, guards):
            if not np.array_equal(guard, np.full(_GUARD, fill), equal_nan=True):
                failures.append(f"{name} writes past the end of an argument of {size} entries ({role})")
    (_, _, first), (_, _, second) = runs
    if not all(np.array_equal(a, b, equal_nan=True) for a, b in zip(first, second)):
        failures.append(f"{name} reads past the end of an input (its results depend on the memory after it)")
    elif not all(np.all(np.isfinite(result)) for result in first):
        failures.append(f"{name} gives non-finite values at a valid state")
    return list(dict.fromkeys(failures))  # each failure once (both runs may find it)


# ----------------------------------------------------------------------------- identities
def _derivatives(f):
    """Time derivatives at 0 of each output of ``f(dt)``, by Richardson-extrapolated central differences."""

    def central(step):
        plus, minus = f(step), f(-step)
        return [(np.asarray(a, float) - np.asarray(b, float)) / (2 * step) for a, b in zip(plus, minus)]

    coarse, fine = central(_STEP), central(_STEP / 2)
    return [(4 * b - a) / 3 for a, b in zip(coarse, fine)]


def _relative(approx, exact) -> float:
    approx, exact = np.ravel(approx), np.ravel(exact)
    return float(np.linalg.norm(approx - exact) / max(np.linalg.norm(exact), 1e-3))


def _identity_errors(system, q, v, u, t, reference, regions) -> dict[str, float]:
    """The relative error of each identity (module docstring) at (q, v, t) under the held input u."""
    alpha, epsilon, gamma = 2.0, 0.5, 3.0  # any gains: the identities hold for all

    def measured(dt):
        q1, v1 = system.step(q, v, u, dt)
        kin = system.error_kinematics(q1, v1, reference.sample(t + dt))
        clf = lyapunov_rows(system, q1, v1, t + dt, reference, alpha, epsilon)
        energy, _, _ = energy_rows(system, q1, v1)
        values = [kin.psi, kin.e_q, kin.e_v, clf.V, energy]
        if regions:
            rows = barrier_rows(system, q1, v1, t + dt, regions, gamma)
            values += [rows.g, rows.h]
        return values

    rates = _derivatives(measured)
    kin = system.error_kinematics(q, v, reference.sample(t))
    clf = lyapunov_rows(system, q, v, t, reference, alpha, epsilon)
    _, a, b = energy_rows(system, q, v)
    residual = kin.input_matrix @ kin.feedforward + kin.drift
    reach = np.linalg.norm(kin.input_matrix.T @ (kin.input_matrix @ u)) + np.linalg.norm(kin.drift) + 1e-3
    errors = {
        "Ψ̇ = e_q·e_v": _relative(kin.psi_dot, rates[0]),
        "ė_q": _relative(kin.e_q_dot, rates[1]),
        "ė_v = B u + drift": _relative(kin.input_matrix @ u + kin.drift, rates[2]),
        "Bᵀ(B u_ff + drift) = 0": float(np.linalg.norm(kin.input_matrix.T @ residual) / reach),
        "V̇ = ψ0·u + ψ1 (CLF)": _relative(clf.psi0 @ u + clf.psi1, rates[3]),
        "Ė = a·u + b (energy row)": _relative(a @ u + b, rates[4]),
    }
    if regions:
        rows = barrier_rows(system, q, v, t, regions, gamma)
        errors["ġ of the regions"] = _relative(rows.g_dot, rates[5])
        errors["ḣ = φ0·u + φ1 of the regions"] = _relative(rows.phi0 @ u + rows.phi1, rates[6])
    return errors
