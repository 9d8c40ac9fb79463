"""The CBF-CLF-QP with input bounds: one instance (:class:`QPProblem`), N of them
(:class:`QPBatch`), and their answers.

Problem, over the input u ∈ Rᵐ and the CLF slack δ::

    minimise   ½ (u − u_p)ᵀ H (u − u_p) + ½ λ δ²
    subject to ψ0·u + ψ1 + η V ≤ δ                  (CLF row, soft; optional)
               φ0_i·u + φ1_i + μ h_i³ ≥ 0           (CBF rows, hard, one per region)
               −ū_j ≤ u_j ≤ ū_j                     (input bounds, hard; one per input)

With u_p = u_ff this is the paper's CBF-CLF-QP exactly; a shield puts the policy's action in u_p.

A cap ρ on the CLF row's multiplier (``clf_multiplier_limit``; none by default) replaces ½λδ²
by its Huber form: ½λδ² for δ ≤ ρ/λ and ρδ − ρ²/(2λ) beyond, so the row never pushes u harder
than ρ H⁻¹ψ0 (a control period's bound on the CLF loop's gain: docs/theory/sampled-data.md).
``cbf_a``/``cbf_b`` hold the CBF rows as ``cbf_a @ u + cbf_b >= 0`` (φ1 + μh³ folded into b) and
``clf_a``/``clf_b`` the CLF row as ``clf_a @ u + clf_b <= δ``.  The solver is in
:mod:`~geocbf_gym.control.qp.exact`; the rows are named in every answer: ``"clf"``, ``"cbf:i"``
(or the problem's ``cbf_labels``), ``"u_max:j"``, ``"u_min:j"``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import compress
from typing import NamedTuple

import numpy as np

__all__ = [
    "BatchQPResult",
    "QPBatch",
    "QPProblem",
    "QPResult",
    "active_names",
    "answer_jacobians",
    "batch_input_bounds",
    "box_labels",
    "input_bounds",
    "projection_jacobian",
]


def box_labels(m: int) -> tuple[str, ...]:
    """Names of the 2m bound rows, in the solver's order (u_max:0, u_min:0, u_max:1, ...)."""
    return tuple(label for j in range(m) for label in (f"u_max:{j}", f"u_min:{j}"))


def projection_jacobian(rows: np.ndarray, metric: np.ndarray) -> np.ndarray:
    """∂z/∂z_p of z = argmin ½(z − z_p)ᵀG(z − z_p) over a polyhedron, on the piece of z_p where
    the constraints ``rows`` (k, n) bind: I − G⁻¹Aᵀ(AG⁻¹Aᵀ)⁺A, the G-orthogonal projector onto
    their null space (G = ``metric``, (n, n) symmetric positive definite).  The pseudo-inverse
    takes dependent rows (a row twice, a row that is a bound).  The answer is piecewise affine in
    z_p; where the active set changes (a kink) this is the derivative of the piece whose rows are
    given.  The shield's QP is such a projection of (u_p, 0) with z = (u, δ) and G = diag(H, λ)
    (module docstring), and so is the least-violation rule's second stage, with the rows it
    relaxed."""
    n = metric.shape[0]
    if len(rows) == 0:
        return np.eye(n)
    inverse_rows = np.linalg.solve(metric, rows.T)  # G⁻¹Aᵀ (n, k)
    return np.eye(n) - inverse_rows @ np.linalg.pinv(rows @ inverse_rows, hermitian=True) @ rows


def answer_jacobians(active: np.ndarray, cbf_a: np.ndarray, clf_a, H, slack_weight: float) -> np.ndarray:
    """∂u/∂u_p (N, m, m) of a batch's answers, each on the piece of its active rows
    (:func:`projection_jacobian`): ``active`` (N, rows) in the answers' layout ("clf" where
    ``clf_a`` (N, m) is given, the k rows of ``cbf_a`` (N, k, m), then u_max:j, u_min:j per
    input), ``H`` (m, m) or None for the identity, λ = ``slack_weight``.  With the CLF row the
    answer projects (u_p, 0) over z = (u, δ) with G = diag(H, λ), where the row ψ0·u − δ ≤ −b
    has the normal (ψ0, −1).  A capped CLF row that pushes at its cap is not active: the answer
    is then the projection of the proposal moved by a constant, with the same derivative."""
    n, k, m = cbf_a.shape
    offset = 0 if clf_a is None else 1
    size = m + offset  # the slack δ joins u in the CLF's projection
    metric = np.zeros((size, size))
    metric[:m, :m] = np.eye(m) if H is None else H
    if offset:
        metric[m, m] = slack_weight
    unit = np.eye(size)
    jacobians = np.empty((n, m, m))
    for i in range(n):
        flags = active[i]
        rows = [np.r_[cbf_a[i, r], [0.0] * offset] for r in range(k) if flags[offset + r]]
        rows += [unit[j] for j in np.flatnonzero(flags[offset + k :].reshape(m, 2).any(axis=1))]
        if offset and flags[0]:
            rows.append(np.r_[clf_a[i], -1.0])
        jacobians[i] = projection_jacobian(np.array(rows).reshape(-1, size), metric)[:m, :m]
    return jacobians


def input_bounds(limit, m: int) -> np.ndarray:
    """The bounds ū (m,) as a float array from ``limit``: one number for every input, or one per
    input (m,), for the solver to read.  A writable contiguous float array (m,) is returned as
    it is (a copy cost 0.15 µs of a 4.6 µs ``solve``, and no caller writes to the bounds); any
    other array is copied into one, so that the kernels always see one array type.  A ValueError
    names a wrong shape; the solver flags non-positive bounds."""
    bounds = np.asarray(limit, dtype=float)
    if bounds.ndim:
        if bounds.shape != (m,):
            raise ValueError(f"the input bound must be a number or one per input ({m},), got shape {bounds.shape}")
        flags = bounds.flags
        return bounds if flags.c_contiguous and flags.writeable else bounds.copy()
    # A controller calls this every step: fill (0.25 µs) where np.full costs 0.6-0.8 µs, and
    # never np.broadcast_to (a read-only view of another type).
    out = np.empty(m)
    out.fill(bounds)
    return out


def batch_input_bounds(limit, n: int, m: int) -> np.ndarray:
    """The bounds (n, m) of a batch from ``limit``: one number, one per instance (n,), or one
    per instance and input (n, m)."""
    bounds = np.asarray(limit, dtype=float)
    if bounds.shape in ((), (n,)):
        bounds = np.reshape(bounds, (-1, 1))
    elif bounds.shape != (n, m):
        raise ValueError(f"the input bounds must be a number, ({n},) or ({n}, {m}), got shape {bounds.shape}")
    return np.ascontiguousarray(np.broadcast_to(bounds, (n, m)))


@dataclass(frozen=True)
class QPProblem:
    """One instance of the QP in the module docstring (physical units).

    ``u_proposed`` (m,); ``cbf_a`` (k, m) and ``cbf_b`` (k,); ``clf_a`` (m,) and ``clf_b``, or
    ``clf_a=None`` without a CLF row; ``limit`` the bound ū, one number or one per input (m,)
    (a box in the input's own coordinates: the body frame for a free-flyer); ``H`` (m, m)
    symmetric positive definite, None for the identity; ``slack_weight`` λ; ``cbf_labels`` names
    the CBF rows (default ``"cbf:i"``); ``clf_multiplier_limit`` ρ > 0 caps the CLF row's
    multiplier (module docstring; inf: no cap)."""

    u_proposed: np.ndarray
    cbf_a: np.ndarray
    cbf_b: np.ndarray
    limit: float | np.ndarray
    clf_a: np.ndarray | None = None
    clf_b: float = 0.0
    H: np.ndarray | None = None
    slack_weight: float = 100.0
    cbf_labels: tuple[str, ...] | None = None
    clf_multiplier_limit: float = math.inf

    @property
    def labels(self) -> tuple[str, ...]:
        """Names of all rows in the solver's order: "clf" (if any), the CBF rows, the bounds."""
        k = len(self.cbf_b)
        cbf = self.cbf_labels or tuple(f"cbf:{i}" for i in range(k))
        return (("clf",) if self.clf_a is not None else ()) + tuple(cbf) + box_labels(len(self.u_proposed))


class QPResult(NamedTuple):
    """The answer to one :class:`QPProblem`.

    ``feasible`` is False where the hard rows cannot all hold; ``u`` then follows the
    least-violation rule (:mod:`~geocbf_gym.control.qp.exact`).  ``active`` names the rows active
    at the solution.  ``kkt_residual`` is the largest violation of the KKT conditions of the problem
    solved, relative to its scale (for the least-violation rule: of its second stage's
    constraints, relative to max(1, max_j ū_j); NaN if no candidate could be certified).

    A named tuple: immutable, read by name, and made at every ``qp.solve`` for 0.4 µs (a frozen
    dataclass's constructor, which sets each field through ``object.__setattr__``, cost 1.2)."""

    u: np.ndarray
    slack: float
    feasible: bool
    active: tuple[str, ...]
    kkt_residual: float
    iterations: int


def active_names(labels: tuple[str, ...], flags) -> tuple[str, ...]:
    """The ``labels`` whose entry of ``flags`` (a bool array or list, one per label) is set.
    Most answers have no active row: then no look-up at all."""
    if isinstance(flags, np.ndarray):
        flags = flags.tolist()
    return tuple(compress(labels, flags)) if True in flags else ()


@dataclass(frozen=True)
class QPBatch:
    """N instances of :class:`QPProblem` with one row layout (physical units).

    ``u_proposed`` (N, m); ``cbf_a`` (N, k, m) and ``cbf_b`` (N, k); ``cbf_mask`` (N, k) bool,
    the rows each instance has (None: all; a vector env's sub-envs may have fewer regions than
    slots); ``limit`` (N,) or (N, m) (per input); ``clf_a`` (N, m) and ``clf_b`` (N,), or None without a CLF row;
    ``H``, ``slack_weight`` and ``clf_multiplier_limit`` are shared by all instances."""

    u_proposed: np.ndarray
    cbf_a: np.ndarray
    cbf_b: np.ndarray
    limit: np.ndarray
    cbf_mask: np.ndarray | None = None
    clf_a: np.ndarray | None = None
    clf_b: np.ndarray | None = None
    H: np.ndarray | None = None
    slack_weight: float = 100.0
    cbf_labels: tuple[str, ...] | None = None
    clf_multiplier_limit: float = math.inf

    def problem(self, i: int) -> QPProblem:
        """Instance i as a single :class:`QPProblem` (its present rows only)."""
        k = self.cbf_b.shape[1]
        rows = np.ones(k, dtype=bool) if self.cbf_mask is None else np.asarray(self.cbf_mask[i], dtype=bool)
        cbf = self.cbf_labels or tuple(f"cbf:{j}" for j in range(k))
        return QPProblem(
            u_proposed=self.u_proposed[i],
            cbf_a=self.cbf_a[i][rows],
            cbf_b=self.cbf_b[i][rows],
            limit=batch_input_bounds(self.limit, len(self.u_proposed), self.u_proposed.shape[1])[i],
            clf_a=None if self.clf_a is None else self.clf_a[i],
            clf_b=0.0 if self.clf_b is None else float(self.clf_b[i]),
            H=self.H,
            slack_weight=self.slack_weight,
            cbf_labels=tuple(label for label, present in zip(cbf, rows) if present),
            clf_multiplier_limit=self.clf_multiplier_limit,
        )

    @property
    def labels(self) -> tuple[str, ...]:
        """Names of all rows in order: "clf" (with a CLF row), the CBF rows, the bounds."""
        k = self.cbf_b.shape[1]
        cbf = self.cbf_labels or tuple(f"cbf:{i}" for i in range(k))
        return (("clf",) if self.clf_a is not None else ()) + tuple(cbf) + box_labels(self.u_proposed.shape[1])


@dataclass(frozen=True)
class BatchQPResult:
    """Per instance: ``u`` (N, m), ``slack`` (N,), ``feasible`` (N,), ``active`` (N, rows) over
    ``labels``, ``kkt_residual`` (N,) and ``iterations`` (N,): each instance is the answer of the
    one exact solver, as :func:`~geocbf_gym.control.qp.solve` gives it."""

    u: np.ndarray
    slack: np.ndarray
    feasible: np.ndarray
    active: np.ndarray
    labels: tuple[str, ...]
    kkt_residual: np.ndarray
    iterations: np.ndarray

    def active_labels(self, i: int) -> tuple[str, ...]:
        """Labels of the rows active in instance i (as ``QPResult.active``)."""
        return active_names(self.labels, self.active[i])
