"""The interface every manifold system provides, and the integrator they share.

A fully actuated simple mechanical system has a configuration ``q`` on a manifold
M, a velocity ``v`` (R³ coordinates of the tangent space: q̇ on R³ and S², the body rate Ω on
SO(3)) and an input ``u ∈ R³``.  Each system supplies

* its dynamics ``(q̇, v̇) = f(q, v, u)`` and a projection back onto M after each step;
* its **configuration-error interface** (:meth:`ManifoldSystem.error_kinematics`): for the
  state and a moving point ``c(t)`` on M (a reference or a region centre, given with its
  first two derivatives), the quantities that every CBF and CLF is built from (``control/certificates.py``):

  ======================  ====================================================================
  ``psi``                 configuration error Ψ(q, c) ≥ 0
  ``e_q``                 position error d₁Ψ(q, c), in velocity coordinates
  ``e_v``                 velocity error e_v = v − T ċ
  ``e_q_dot``             time derivative of e_q along the motion
  ``input_matrix`` (B)    ė_v = B u + ``drift``: the input enters the velocity error
  ``drift``               the input-free part of ė_v
  ``feedforward``         u_ff with B u_ff + drift = 0: the input that makes c an exact
                          trajectory (tangential part only)
  ======================  ====================================================================

  so that ``Ψ̇ = e_q · e_v`` and ``Ψ̈ = e_q_dot · e_v + e_q · (B u + drift)``, affine in u.
  ``metric`` (M) is the kinetic-energy matrix used in ⟪e_v, e_v⟫ = e_vᵀ M e_v (eq. 4).

Everything above takes a leading batch axis (``q`` of shape ``(...,) + configuration_shape``,
vectors ``(..., 3)``), so control code and vector envs share one implementation.

**Scalar fast path.**  A single env steps one 6- or 12-dimensional state; there numpy's
per-call overhead on 3-vectors makes an RK4 step cost several times the same arithmetic on
Python floats (results/benchmarks.md, section 3).  So each system also
implements its dynamics, projection and Ψ on a flat list of floats ``x = [q (row-major), v]``
(the ``*_flat`` methods); :meth:`ManifoldSystem.step_flat` is the same RK4 + projection.

**One stepping code for one state and for a batch.**  The flat methods are plain arithmetic,
so they run unchanged on *component rows*: a list whose entry k is an array holding component k
of every state of a batch (:meth:`~ManifoldSystem.state_rows`).  The batched
:meth:`~ManifoldSystem.step` and :meth:`~ManifoldSystem.project` and the vector envs step that
way, so a batch and N single envs follow bit-identical trajectories by construction (IEEE
arithmetic is exactly rounded, and :func:`sqrt` is correctly rounded on both).  The batched
:meth:`~ManifoldSystem.psi` sums in the flat order too (:func:`dot3`); the other batched
quantities (error kinematics) agree with their flat versions to rounding.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from geocbf_gym.systems.curves import PointSample

__all__ = [
    "MAX_SUBSTEPS",
    "MAX_TURN_PER_SUBSTEP",
    "ErrorKinematics",
    "IntegrationError",
    "ManifoldSystem",
    "dot3",
    "sqrt",
]

#: Largest rotation (rad) one RK4 substep may make: RK4's local error is then about
#: (0.1)⁵/120 ≈ 1e-7 relative, and the SO(3) projection converges in one or two steps.
MAX_TURN_PER_SUBSTEP = 0.1
#: Most RK4 substeps one control period may take.  A period that would need more (a body
#: spinning faster than ``MAX_SUBSTEPS · MAX_TURN_PER_SUBSTEP / Δ`` rad/s, 5000 rad/s at
#: Δ = 20 ms) raises :class:`IntegrationError` at once instead of hanging or losing the state.
MAX_SUBSTEPS = 1000


class IntegrationError(RuntimeError):
    """The integrator cannot advance the state faithfully: the motion is too fast for
    ``MAX_SUBSTEPS`` substeps, or the state became non-finite.  Raised before the state changes.

    ``columns``: for component rows, the columns (sub-envs) concerned; None for one state."""

    def __init__(self, message: str, columns: list[int] | None = None) -> None:
        super().__init__(message)
        self.columns = columns


def _too_fast_message(turn: float, period: float) -> str:
    return (
        f"one control period of {period:g} s would need {turn:.3g} RK4 substeps of at most {MAX_TURN_PER_SUBSTEP} rad "
        f"each, more than MAX_SUBSTEPS={MAX_SUBSTEPS} (the body turns faster than "
        f"{MAX_SUBSTEPS * MAX_TURN_PER_SUBSTEP / period:.4g} rad/s within the period); the state is left unchanged"
    )


def sqrt(x):
    """√x of a float (math.sqrt, fast) or of an array (np.sqrt); both are correctly rounded, so
    the flat path gives the same bits on floats and on component arrays."""
    return math.sqrt(x) if isinstance(x, float) else np.sqrt(x)


def dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a·b over the last axis (length 3), summed left to right as the float path sums
    (``np.vecdot`` may pair or fuse the terms differently, which changes the last bit)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


@dataclass(frozen=True)
class ErrorKinematics:
    """Configuration and velocity errors with respect to a moving point (see module docstring)."""

    psi: np.ndarray
    e_q: np.ndarray
    e_v: np.ndarray
    e_q_dot: np.ndarray
    input_matrix: np.ndarray
    drift: np.ndarray
    feedforward: np.ndarray

    @property
    def psi_dot(self) -> np.ndarray:
        """dΨ/dt = ⟨d₁Ψ, e_v⟩ (the chain rule along the motion: d₁Ψ is Ψ's derivative in q)."""
        return np.vecdot(self.e_q, self.e_v)


class ManifoldSystem(abc.ABC):
    """A fully actuated mechanical system on a manifold, with its configuration errors."""

    #: Short name used in scenarios and reports ("R3", "S2", "SO3").
    manifold: ClassVar[str]
    #: Shape of one configuration: (3,) for a point in R³ or S², (3, 3) for a rotation.
    configuration_shape: ClassVar[tuple[int, ...]]
    velocity_dim: ClassVar[int] = 3
    input_dim: ClassVar[int] = 3

    # ------------------------------------------------------------------ dynamics
    @abc.abstractmethod
    def dynamics(self, q: np.ndarray, v: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Time derivatives ``(q̇, v̇)`` of the state under input ``u``."""

    @abc.abstractmethod
    def project(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return the state moved back onto the manifold (and v onto its tangent space)."""

    def step(self, q: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """One classical Runge–Kutta (RK4) step in the embedding, then :meth:`project`.

        The input is held constant over the step (zero-order hold).  RK4 alone leaves the
        manifold by O(dt⁵) per step; the projection removes that, so the drift stays at
        rounding level however many steps are taken, and the local error stays O(dt⁵)
        (the projection moves the state by no more than the RK4 error).  ``dt`` is a float or,
        for a batch of states, an array of one step length per state (the vector envs).
        """
        x = self.step_flat(self.state_rows(q, v), self.input_rows(u), np.asarray(dt, dtype=float))
        return self.rows_to_state(x)

    # ------------------------------------------------------------------ component rows
    def state_rows(self, q: np.ndarray, v: np.ndarray) -> list[np.ndarray]:
        """A batch of states as the flat path's rows: row k holds component k of every state."""
        rows = [q[(..., *index)] for index in np.ndindex(*self.configuration_shape)]
        return rows + [v[..., k] for k in range(self.velocity_dim)]

    def input_rows(self, u: np.ndarray) -> tuple[np.ndarray, ...]:
        """A batch of inputs as rows (component k of every input)."""
        return tuple(u[..., k] for k in range(self.input_dim))

    def rows_to_state(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of :meth:`state_rows`: ``(q, v)`` with the batch axes first."""
        n = self.state_size - self.velocity_dim
        q = np.stack(x[:n], axis=-1)
        return q.reshape(q.shape[:-1] + self.configuration_shape), np.stack(x[n:], axis=-1)

    # ------------------------------------------------------------------ scalar fast path
    @property
    def state_size(self) -> int:
        """Length of the flat state ``x = [q (row-major), v]``."""
        return int(np.prod(self.configuration_shape)) + self.velocity_dim

    def flatten_state(self, q: np.ndarray, v: np.ndarray) -> list[float]:
        return np.ravel(q).tolist() + np.ravel(v).tolist()

    def unflatten_state(self, x: list[float]) -> tuple[np.ndarray, np.ndarray]:
        n = self.state_size - self.velocity_dim
        return np.array(x[:n]).reshape(self.configuration_shape), np.array(x[n:])

    @abc.abstractmethod
    def derivative_flat(self, x: list[float], u: tuple[float, float, float]) -> tuple[float, ...]:
        """:meth:`dynamics` on the flat state: ``ẋ`` as a tuple of floats."""

    @abc.abstractmethod
    def project_flat(self, x: list[float]) -> list[float]:
        """:meth:`project` on the flat state."""

    @abc.abstractmethod
    def psi_flat(self, x: list[float], c: tuple[float, ...]) -> float:
        """Ψ(q, c) with ``c`` flat (a curve's ``flat(t)[0]``)."""

    @abc.abstractmethod
    def rate_bound_flat(self, x, u, duration):
        """An upper bound on the angular speed (rad/s) that the exact motion from the flat state
        ``x`` under the input ``u`` held for ``duration`` seconds can reach: it sets how many RK4
        substeps one control period needs (:meth:`substeps_for`).  Zero for systems whose step is
        exact at any speed (the point mass).  Plain arithmetic, so it runs on component rows."""

    def substeps_for(self, x, u, period: float, minimum: int):
        """The substep count of one control period from ``x`` under the held input ``u``:
        ``n = max(minimum, ⌈ω̄ Δ / MAX_TURN_PER_SUBSTEP⌉)`` with ω̄ = :meth:`rate_bound_flat`, so that
        no substep turns the body by more than ``MAX_TURN_PER_SUBSTEP`` at any time of the period.

        On component rows it returns one count per column.  Raises :class:`IntegrationError` where
        more than ``MAX_SUBSTEPS`` would be needed (or the bound is not finite), before any work."""
        turn = self.rate_bound_flat(x, u, period) * (period / MAX_TURN_PER_SUBSTEP)
        if isinstance(turn, float):
            if not turn <= MAX_SUBSTEPS:  # also catches NaN
                raise IntegrationError(_too_fast_message(turn, period))
            return max(minimum, math.ceil(turn))
        turn = np.asarray(turn, dtype=float)
        bad = ~(turn <= MAX_SUBSTEPS)
        if bad.any():
            columns = np.flatnonzero(bad)
            raise IntegrationError(_too_fast_message(float(turn[columns[0]]), period), columns.tolist())
        return np.maximum(minimum, np.ceil(turn)).astype(np.int64)

    @abc.abstractmethod
    def error_kinematics_flat(self, x: list[float], point) -> tuple:
        """:meth:`error_kinematics` on floats, for one state and ``point = curve.flat(t)``:
        ``(psi, e_q, e_v, e_q_dot, drift, feedforward)``, the vectors as 3-tuples."""

    @abc.abstractmethod
    def input_transpose_flat(self, x: list[float], w) -> tuple[float, float, float]:
        """Bᵀw for the input matrix B of ė_v = B u + drift at the flat state x."""

    @property
    def metric_diagonal(self) -> tuple[float, float, float]:
        """The diagonal of M (diagonal for the three systems here), as floats (computed once)."""
        diagonal = self.__dict__.get("_metric_diagonal")
        if diagonal is None:
            diagonal = self.__dict__["_metric_diagonal"] = tuple(np.diag(self.metric).tolist())
        return diagonal

    def step_flat(self, x: list[float], u: tuple[float, float, float], dt: float) -> list[float]:
        """:meth:`step` (RK4, then projection) on the flat state."""
        f = self.derivative_flat
        half = 0.5 * dt
        k1 = f(x, u)
        k2 = f([a + half * b for a, b in zip(x, k1)], u)
        k3 = f([a + half * b for a, b in zip(x, k2)], u)
        k4 = f([a + dt * b for a, b in zip(x, k3)], u)
        sixth = dt / 6.0
        return self.project_flat([a + sixth * (b + 2.0 * (c + d) + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)])

    def step_rows(self, x: np.ndarray, u, dt) -> np.ndarray:
        """:meth:`step_flat` on a 2-D array of component rows (state_size, N), with one step
        length per column: the same operations in the same order, each on a whole array, so every
        column gets the float path's bits (what the vector envs step)."""
        f = self.derivative_flat
        half = 0.5 * dt
        k1 = np.array(f(x, u))
        k2 = np.array(f(x + half * k1, u))
        k3 = np.array(f(x + half * k2, u))
        k4 = np.array(f(x + dt * k3, u))
        sixth = dt / 6.0
        return np.array(self.project_flat(x + sixth * (k1 + 2.0 * (k2 + k3) + k4)))

    @abc.abstractmethod
    def manifold_drift(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Distance of the state from the manifold (|‖q‖ − 1| on S², ‖RᵀR − I‖ on SO(3))."""

    # ------------------------------------------------------------------ geometry
    @property
    @abc.abstractmethod
    def metric(self) -> np.ndarray:
        """Kinetic-energy matrix M (3×3): ⟪e_v, e_v⟫ = e_vᵀ M e_v."""

    @abc.abstractmethod
    def clf_weights(self, alpha: float, epsilon: float) -> tuple[float, float]:
        """(a_Ψ, a_c) of V = a_Ψ Ψ + ½⟪e_v, e_v⟫ + a_c e_q·e_v that give the paper's CLF with gains α, ε."""

    @abc.abstractmethod
    def psi(self, q: np.ndarray, c: np.ndarray) -> np.ndarray:
        """Configuration error Ψ(q, c) ≥ 0, zero iff q = c."""

    @abc.abstractmethod
    def error_kinematics(self, q: np.ndarray, v: np.ndarray, point: PointSample) -> ErrorKinematics:
        """Errors of the state ``(q, v)`` with respect to the moving point ``point`` (see module)."""

    @abc.abstractmethod
    def psi_to_distance(self, psi):
        """Geodesic distance between q and c as a function of Ψ(q, c): |q − c| on R³, the angle
        on S² and SO(3).  Applied to b it gives a region's radius."""

    @abc.abstractmethod
    def region_measure(self, b: float) -> float:
        """Volume (R³) or measure of the set ``{q : Ψ(q, c) ≤ b}`` (independent of c)."""

    @abc.abstractmethod
    def random_configuration(self, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
        """A configuration drawn from ``rng`` (uniform on S² and SO(3); a ball of radius ``scale`` in R³)."""

    # ------------------------------------------------------------------ helpers
    def kinetic_energy(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """½ vᵀ M v."""
        return 0.5 * np.einsum("...i,ij,...j->...", v, self.metric, v)

    def validate_state(self, q: np.ndarray, v: np.ndarray, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
        """Check shapes, finiteness and that the state lies on the manifold; return float copies."""
        q = np.array(q, dtype=float)
        v = np.array(v, dtype=float)
        if q.shape != self.configuration_shape:
            raise ValueError(f"{self.manifold} configuration must have shape {self.configuration_shape}, got {q.shape}")
        if v.shape != (self.velocity_dim,):
            raise ValueError(f"{self.manifold} velocity must have shape ({self.velocity_dim},), got {v.shape}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(v))):
            raise ValueError(f"{self.manifold} state must be finite, got q={q}, v={v}")
        drift = float(self.manifold_drift(q, v))
        if drift > tol:
            raise ValueError(f"{self.manifold} state is off the manifold by {drift:.3g}, expected <= {tol:g}")
        return q, v
