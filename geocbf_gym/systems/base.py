"""The interface every manifold system provides, on top of its compiled kernels.

A fully actuated simple mechanical system has a configuration ``q`` on a manifold M, a velocity
``v`` (``velocity_dim`` coordinates of the tangent space: q̇ on R³ and S², the body rate Ω on
SO(3)) and an input ``u`` (``input_dim`` components).  A system is one file in ``systems/``: its
six compiled kernels (``systems/kernels.py``: dynamics, projection, rate bound, Ψ, the
configuration-error interface and Bᵀ) and this class, which holds its parameters and metadata
and offers the kernels to Python on numpy arrays with any leading batch axes.

The **configuration-error interface** (:meth:`ManifoldSystem.error_kinematics`): for the state
and a moving point ``c(t)`` on M (a reference or a region centre, given with its first two
derivatives) it returns what every CBF and CLF is built from (``control/certificates.py``):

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
``metric`` (M) is the kinetic-energy matrix used in ⟪e_v, e_v⟫ = e_vᵀ M e_v; it is diagonal for
every system here (``metric_diagonal``, what the kernels use).

The flat state is ``x = [q (row-major), v]``, ``state_size`` numbers; a batch of states is an
array (N, state_size).  Closed-form numpy statements of the same formulas live in
``tests/oracles.py``, where the tests compare the kernels with them.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import numpy as np

from geocbf_gym.systems import kernels
from geocbf_gym.systems.compilation import jit
from geocbf_gym.systems.curves import PointSample
from geocbf_gym.systems.kernels import MAX_SUBSTEPS, MAX_TURN_PER_SUBSTEP

__all__ = [
    "MAX_SUBSTEPS",
    "MAX_TURN_PER_SUBSTEP",
    "ErrorKind",
    "ErrorKinematics",
    "IntegrationError",
    "ManifoldSystem",
    "SystemKernels",
]


class SystemKernels(NamedTuple):
    """A system's six compiled kernels, in the order and with the signatures of
    ``systems/kernels.py``'s module docstring, and the ``(psi, errors)`` pairs of its further
    configuration errors for regions (error kinds 1, 2, ...; none for a system whose regions are
    measured like its reference)."""

    derivative: object
    project: object
    rate_bound: object
    psi: object
    errors: object
    input_transpose: object
    region_errors: tuple = ()

    def compiled(self) -> tuple:
        """Every kernel, the region error pairs' included."""
        return (*self[:6], *(kernel for pair in self.region_errors for kernel in pair))


class IntegrationError(RuntimeError):
    """The integrator cannot advance the state faithfully: the motion is too fast for
    ``MAX_SUBSTEPS`` substeps, or the state became non-finite.  Raised before the state changes.

    ``columns``: for a batch, the sub-envs concerned; None for one state."""

    def __init__(self, message: str, columns: list[int] | None = None) -> None:
        super().__init__(message)
        self.columns = columns


def too_fast_message(turn: float, period: float) -> str:
    """Why a control period of ``period`` s cannot be integrated when it needs ``turn`` substeps."""
    return (
        f"one control period of {period:g} s would need {turn:.3g} RK4 substeps of at most {MAX_TURN_PER_SUBSTEP} rad "
        f"each, more than MAX_SUBSTEPS={MAX_SUBSTEPS} (the body turns faster than "
        f"{MAX_SUBSTEPS * MAX_TURN_PER_SUBSTEP / period:.4g} rad/s within the period); the state is left unchanged"
    )


class ErrorKind(NamedTuple):
    """A configuration error regions can be measured with: its name, the shape of a region
    centre (a point, a rotation, a whole configuration), Ψ as a distance (``distance(psi)``,
    applied to b a region's radius) and the measure of ``{q : Ψ(q, c) ≤ b}`` (``measure(b)``),
    for the random draws' checks; ``whole`` the b beyond which that set is the whole factor
    space (2 for an attitude ball: Ψ ≤ 2 everywhere), None if it never is; ``embed(centres)``
    configurations (batch axes, then the configuration's shape) whose part of this kind is the
    given centres (batch axes, then ``centre_shape``), the rest arbitrary (Ψ of this kind ignores
    it), so that Ψ between two centres is ``psi(embed(a), b, kind)``; None for kind 0, whose
    centres are configurations."""

    name: str
    centre_shape: tuple[int, ...]
    distance: Callable
    measure: Callable
    whole: float | None = None
    embed: Callable | None = None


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


# ----------------------------------------------------------------------------- batch loops
# What the Python methods below run: one system kernel per row of a batch.
@jit
def _derivative_rows(system, X, U, p, out):
    for i in range(X.shape[0]):
        system.derivative(X[i], U[i], p, out[i])


@jit
def _project_rows(system, X, p):
    for i in range(X.shape[0]):
        system.project(X[i], p)


@jit
def _step_rows(system, X, U, p, dt):
    nx = X.shape[1]
    k1, k2, k3, k4, stage = np.empty(nx), np.empty(nx), np.empty(nx), np.empty(nx), np.empty(nx)
    for i in range(X.shape[0]):
        kernels.rk4_step(system, X[i], U[i], p, dt[i], k1, k2, k3, k4, stage)


@jit
def _psi_rows(system, kind, X, C, p, out):
    for i in range(X.shape[0]):
        out[i] = system.region_psi(kind, X[i], C[i], p)


@jit
def _errors_rows(system, kind, X, C, C_rate, C_accel, p, out):
    for i in range(X.shape[0]):
        system.region_errors(kind, X[i], C[i], C_rate[i], C_accel[i], p, out[i])


@jit
def _input_transpose_rows(system, X, W, p, out):
    for i in range(X.shape[0]):
        system.input_transpose(X[i], W[i], p, out[i])


@jit
def _substeps_rows(system, X, U, p, period, minimum, turn, out):
    for i in range(X.shape[0]):
        turn[i] = system.rate_bound(X[i], U[i], period, p) * (period / MAX_TURN_PER_SUBSTEP)
        out[i] = kernels.substep_count(system, X[i], U[i], p, period, minimum)


def _rows(a: np.ndarray, width: int) -> np.ndarray:
    """``a`` (..., width) as a C-contiguous float array (N, width)."""
    return np.ascontiguousarray(np.reshape(np.asarray(a, dtype=float), (-1, width)))


class ManifoldSystem(abc.ABC):
    """A fully actuated mechanical system on a manifold, with its configuration errors.

    A subclass sets the class attributes below and ``kernels``, stores its parameter array in
    ``self.parameters`` (what its kernels read as ``p``) and implements the numpy metadata at the
    end of the class (metric, CLF weights, drift from the manifold, region measures, sampling)."""

    #: Short name used in scenarios and reports ("R3", "S2", "SO3").
    manifold: ClassVar[str]
    #: Shape of one configuration: (3,) for a point in R³ or S², (3, 3) for a rotation.
    configuration_shape: ClassVar[tuple[int, ...]]
    velocity_dim: ClassVar[int] = 3
    input_dim: ClassVar[int] = 3
    #: The compiled kernels (``systems/kernels.py``).
    kernels: ClassVar[SystemKernels]
    #: The further configuration errors its regions may use (error kinds 1, 2, ...), one per
    #: pair of ``kernels.region_errors``, in that order (:meth:`error_kind`).
    region_error_kinds: ClassVar[tuple[ErrorKind, ...]] = ()
    #: The parameter array the kernels read (set by each instance).
    parameters: np.ndarray
    #: Largest |entry| of a configuration (1 on S² and SO(3)), None if unbounded: the
    #: observation space's bound.
    configuration_bound: ClassVar[float | None] = None
    #: The shield's defaults for this system (``shields/cbf_shield.py``): the region tightening
    #: m (in units of g) and the kinetic-energy cap E_max = ½vᵀMv, measured to keep every
    #: episode safe at the 20 ms control period.  None: a shield must be given them.
    shield_margin: ClassVar[float | None] = None
    shield_energy_limit: ClassVar[float | None] = None

    # ------------------------------------------------------------------ sizes and layout
    @property
    def configuration_size(self) -> int:
        """Entries of one configuration (3, or 9 for a rotation): also a curve value's length."""
        return math.prod(self.configuration_shape)

    @property
    def state_size(self) -> int:
        """Length of the flat state ``x = [q (row-major), v]``."""
        return self.configuration_size + self.velocity_dim

    def flatten_state(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``x = [q (row-major), v]`` as a new float array; with leading batch axes (..., state_size)."""
        q, v = np.asarray(q, dtype=float), np.asarray(v, dtype=float)
        batch = q.shape[: q.ndim - len(self.configuration_shape)]
        return np.concatenate((q.reshape((*batch, -1)), v.reshape((*batch, -1))), axis=-1)

    def unflatten_state(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of :meth:`flatten_state` (new arrays, batch axes first)."""
        x = np.asarray(x, dtype=float)
        n = self.configuration_size
        return x[..., :n].reshape(x.shape[:-1] + self.configuration_shape).copy(), x[..., n:].copy()

    @property
    def metric_diagonal(self) -> np.ndarray:
        """The diagonal of M as a read-only float array (M is diagonal for the systems here)."""
        diagonal = self.__dict__.get("_metric_diagonal")
        if diagonal is None:
            metric = np.asarray(self.metric, dtype=float)
            if not np.array_equal(metric, np.diag(np.diag(metric))):
                raise ValueError(f"{self.manifold}: the kernels need a diagonal metric, got {metric}")
            diagonal = np.ascontiguousarray(np.diag(metric))
            diagonal.setflags(write=False)
            self.__dict__["_metric_diagonal"] = diagonal
        return diagonal

    @property
    def energy_metric_diagonal(self) -> np.ndarray:
        """The diagonal weights W of the energy ½vᵀWv the shield's energy row caps
        (``control/safety_filter.py``): the kinetic metric M unless a system weighs its velocity
        blocks apart (the free flyer: speed and spin), read-only."""
        return self.metric_diagonal

    @classmethod
    def token(cls) -> kernels.SystemToken:
        """The :class:`~geocbf_gym.systems.kernels.SystemToken` through which generic kernels call
        this class's kernels (one per class).  Its key digests the code of the kernels and of
        everything they call, so an edit to any of it compiles afresh instead of loading a stale
        cache entry, and classes with the same kernels share their compiled generic kernels."""
        token = cls.__dict__.get("_token")
        if token is None:
            token = kernels.SystemToken(cls.kernels)
            type.__setattr__(cls, "_token", token)
        return token

    def bound(self, kernel, *example):
        """The generic ``kernel`` with its leading ``system`` argument bound to this system,
        compiled for the argument types of ``example`` once per system class (``kernels.bind``)."""
        cache = type(self).__dict__.get("_bound")
        if cache is None:
            cache = {}
            type.__setattr__(type(self), "_bound", cache)
        key = (kernel, tuple(_argument_key(a) for a in example))
        entry = cache.get(key)
        if entry is None:
            entry = cache[key] = kernels.bind(kernel, self.token(), example)
        return entry

    # ------------------------------------------------------------------ kernels on numpy arrays
    def _state_rows(self, q, v) -> tuple[np.ndarray, tuple[int, ...]]:
        x = self.flatten_state(q, v)
        return _rows(x, self.state_size), x.shape[:-1]

    def dynamics(self, q: np.ndarray, v: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Time derivatives ``(q̇, v̇)`` of the state under input ``u`` (the ``derivative`` kernel)."""
        X, batch = self._state_rows(q, v)
        U = _rows(np.broadcast_to(u, (*batch, self.input_dim)), self.input_dim)
        out = np.empty_like(X)
        self.bound(_derivative_rows, X, U, self.parameters, out)(X, U, self.parameters, out)
        return self.unflatten_state(out.reshape((*batch, -1)))

    def project(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The state moved back onto the manifold (and v onto its tangent space)."""
        X, batch = self._state_rows(q, v)
        self.bound(_project_rows, X, self.parameters)(X, self.parameters)
        return self.unflatten_state(X.reshape((*batch, -1)))

    def step(self, q: np.ndarray, v: np.ndarray, u: np.ndarray, dt) -> tuple[np.ndarray, np.ndarray]:
        """One RK4 step of length ``dt`` (a float, or one per state of a batch) under the held
        input ``u``, then the projection: the envs' integrator (``kernels.rk4_step``)."""
        X, batch = self._state_rows(q, v)
        U = _rows(np.broadcast_to(u, (*batch, self.input_dim)), self.input_dim)
        steps = np.ascontiguousarray(np.broadcast_to(np.asarray(dt, dtype=float), batch).reshape(-1))
        self.bound(_step_rows, X, U, self.parameters, steps)(X, U, self.parameters, steps)
        return self.unflatten_state(X.reshape((*batch, -1)))

    def psi(self, q: np.ndarray, c: np.ndarray, kind: int = 0) -> np.ndarray:
        """Configuration error Ψ(q, c) ≥ 0 of error kind ``kind`` (:meth:`error_kind`; c of that
        kind's centre shape), zero iff q is at c (broadcast over leading axes)."""
        centre_shape = self.error_kind(kind).centre_shape
        q, c = np.asarray(q, dtype=float), np.asarray(c, dtype=float)
        batch = np.broadcast_shapes(
            q.shape[: q.ndim - len(self.configuration_shape)], c.shape[: c.ndim - len(centre_shape)]
        )
        n = self.configuration_size
        X = np.zeros((math.prod(batch), self.state_size))
        X[:, :n] = np.broadcast_to(q, (*batch, *self.configuration_shape)).reshape(-1, n)
        C = _rows(np.broadcast_to(c, (*batch, *centre_shape)), math.prod(centre_shape))
        out = np.empty(len(X))
        self.bound(_psi_rows, kind, X, C, self.parameters, out)(kind, X, C, self.parameters, out)
        return out.reshape(batch)

    def error_kinematics(self, q: np.ndarray, v: np.ndarray, point: PointSample, kind: int = 0) -> ErrorKinematics:
        """Errors of the state ``(q, v)`` with respect to the moving point ``point`` (module
        docstring), measured with error kind ``kind``; state and point broadcast over their
        leading axes."""
        centre_shape = self.error_kind(kind).centre_shape
        c, c_rate, c_accel = (np.asarray(part, dtype=float) for part in point)
        nv, m = self.velocity_dim, self.input_dim
        q, v = np.asarray(q, dtype=float), np.asarray(v, dtype=float)
        batch = np.broadcast_shapes(
            q.shape[: q.ndim - len(self.configuration_shape)],
            v.shape[:-1],
            c.shape[: c.ndim - len(centre_shape)],
            c_rate.shape[:-1],
            c_accel.shape[:-1],
        )
        q = np.broadcast_to(q, (*batch, *self.configuration_shape))
        X = _rows(self.flatten_state(q, np.broadcast_to(v, (*batch, nv))), self.state_size)
        C = _rows(np.broadcast_to(c, (*batch, *centre_shape)), math.prod(centre_shape))
        C_rate = _rows(np.broadcast_to(c_rate, (*batch, c_rate.shape[-1])), c_rate.shape[-1])
        C_accel = _rows(np.broadcast_to(c_accel, (*batch, c_accel.shape[-1])), c_accel.shape[-1])
        out = np.empty((len(X), kernels.errors_size(nv, m)))
        p = self.parameters
        args = (kind, X, C, C_rate, C_accel, p, out)
        self.bound(_errors_rows, *args)(*args)
        parts = np.split(out, [1, 1 + nv, 1 + 2 * nv, 1 + 3 * nv, 1 + 4 * nv], axis=1)
        psi, e_q, e_v, e_q_dot, drift, feedforward = (part.reshape((*batch, -1)) for part in parts)
        return ErrorKinematics(
            psi=psi[..., 0],
            e_q=e_q,
            e_v=e_v,
            e_q_dot=e_q_dot,
            input_matrix=self.input_matrix(q),
            drift=drift,
            feedforward=feedforward,
        )

    def input_transpose(self, q: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Bᵀw at configuration q (broadcast over leading axes)."""
        q, w = np.asarray(q, dtype=float), np.asarray(w, dtype=float)
        batch = np.broadcast_shapes(q.shape[: q.ndim - len(self.configuration_shape)], w.shape[:-1])
        q = np.broadcast_to(q, (*batch, *self.configuration_shape))
        X = _rows(self.flatten_state(q, np.zeros((*batch, self.velocity_dim))), self.state_size)
        W = _rows(np.broadcast_to(w, (*batch, self.velocity_dim)), self.velocity_dim)
        out = np.empty((len(X), self.input_dim))
        self.bound(_input_transpose_rows, X, W, self.parameters, out)(X, W, self.parameters, out)
        return out.reshape((*batch, self.input_dim))

    def input_matrix(self, q: np.ndarray) -> np.ndarray:
        """B (..., velocity_dim, input_dim) of ė_v = B u + drift, from the Bᵀ kernel."""
        q = np.asarray(q, dtype=float)
        eye = np.eye(self.velocity_dim)
        batch = q.shape[: q.ndim - len(self.configuration_shape)]
        # Bᵀe_j is column j of Bᵀ, that is row j of B: stacked over j they are B itself.
        rows = self.input_transpose(np.expand_dims(q, len(batch)), eye)
        return rows.reshape((*batch, self.velocity_dim, self.input_dim))

    def substeps_for(self, x, u, period: float, minimum: int):
        """The substep count of one control period from the flat state ``x`` under the held
        input ``u`` (``kernels.substep_count``); one count per row for a batch (N, state_size).
        Raises :class:`IntegrationError` where more than ``MAX_SUBSTEPS`` would be needed."""
        x = np.asarray(x, dtype=float)
        X = _rows(x, self.state_size)
        U = _rows(np.broadcast_to(u, (len(X), self.input_dim)), self.input_dim)
        turn, out = np.empty(len(X)), np.empty(len(X), dtype=np.int64)
        args = (X, U, self.parameters, float(period), int(minimum), turn, out)
        self.bound(_substeps_rows, *args)(*args)
        bad = np.flatnonzero(out < 0)
        if len(bad):
            message = too_fast_message(float(turn[bad[0]]), period)
            raise IntegrationError(message, None if x.ndim == 1 else bad.tolist())
        return int(out[0]) if x.ndim == 1 else out

    # ------------------------------------------------------------------ error kinds
    def error_kind(self, kind: int) -> ErrorKind:
        """The configuration error a region of error kind ``kind`` is measured with (kernels:
        ``systems/kernels.py``): kind 0 is the system's own (:meth:`psi_to_distance`,
        :meth:`region_measure`), kinds 1, 2, ... those of :attr:`region_error_kinds`.  A
        ValueError names a kind the system does not offer."""
        if kind == 0 and not isinstance(kind, bool):
            return ErrorKind(self.manifold, self.configuration_shape, self.psi_to_distance, self.region_measure)
        kinds = self.region_error_kinds
        if not (isinstance(kind, (int, np.integer)) and not isinstance(kind, bool) and 1 <= kind <= len(kinds)):
            names = ", ".join(f"{i} ({k.name})" for i, k in enumerate((self.error_kind(0), *kinds)))
            raise ValueError(f"{self.manifold} offers the region error kinds {names}, got {kind!r}")
        return kinds[kind - 1]

    # ------------------------------------------------------------------ numpy metadata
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
    def force_input(self, q: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The input that applies the generalised force ``w`` (velocity coordinates) at q: the
        map of the geometric PD baseline (``control/policies.py``).  The input itself for the
        paper's systems, whose inputs act in those coordinates; a system with another input
        frame (the free flyer's body-frame thrust) overrides it."""
        return np.asarray(w, dtype=float)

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


def _argument_key(argument):
    """What the compiled specialisation of a bound kernel depends on (numba's type of the
    argument, without the cost of ``numba.typeof``): dtype, rank, layout and writability of
    arrays, the Python type of scalars, and those of every member of a tuple."""
    if isinstance(argument, np.ndarray):
        flags = argument.flags
        return (argument.dtype.str, argument.ndim, flags.c_contiguous, flags.writeable)
    if isinstance(argument, kernels.Bundle):  # kernels.pack: its numba type says it all
        return argument._numba_type_
    if isinstance(argument, tuple):  # a NamedTuple of arrays (a bundle with NUMBA_DISABLE_JIT=1)
        return (type(argument), *(_argument_key(item) for item in argument))
    return type(argument)
