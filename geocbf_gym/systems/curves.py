"""Moving data with analytic derivatives: scalar radii, points in R³, curves on S², on SO(3).

Every curve gives, at a time ``t`` (a Python float):

* ``sample(t)`` — a :class:`PointSample` ``(value, rate, accel)`` of numpy arrays, for the
  control code: scalars and R³ points give x, ẋ, ẍ; points on S² give c ∈ S² with the ambient
  derivatives ċ, c̈; rotations give R_c with its body rate Ω_c = vee(R_cᵀ Ṙ_c) and Ω̇_c;
* ``flat(t)`` — the same numbers as tuples of Python floats (a rotation row-major), for the
  env's hot path, where numpy's per-call overhead on 3-vectors would dominate.

Many curves of one class are evaluated at once through a :class:`CurveStack`
(``ScalarCurve.stack(n)``, ``HarmonicPoint.stack(n)``, ...): slot i holds the parameters of one
curve (``stack[i] = curve``) and ``stack.sample(t)`` evaluates slot i at ``t[i]`` with the same
formulas as ``flat`` on a leading batch axis of length n.  The vector envs keep one stack for the
reference and one for the region centres and radii of all their sub-envs.  A stack of one curve
broadcasts against any array of times, which samples one curve on a whole time grid.

These are the c, ċ, c̈ and b, ḃ, b̈ that the CBF of SPEC.md §1 (eq. 13) needs; they are exact,
never finite differences.  Curves are immutable, so a scenario can be shared between envs, and
a curve that does not move is evaluated once, at construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple, Protocol

import numpy as np

from geocbf_gym.geometry import s2, so3

__all__ = [
    "CurveStack",
    "HarmonicPoint",
    "MovingPoint",
    "PointSample",
    "RotationCurve",
    "ScalarCurve",
    "SphericalCurve",
]


class PointSample(NamedTuple):
    """A moving point at one time: value, first and second time derivative."""

    value: np.ndarray
    rate: np.ndarray
    accel: np.ndarray


class MovingPoint(Protocol):
    """A point moving on R³, S² or SO(3) (see module docstring)."""

    def sample(self, t: float) -> PointSample: ...

    def flat(self, t: float) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]: ...


class _Curve:
    """Shared ``sample`` and ``flat``; subclasses implement ``_flat(t)`` and ``_is_constant()``."""

    value_shape: ClassVar[tuple[int, ...]] = ()

    def _freeze(self) -> None:
        fixed = self._flat(0.0) if self._is_constant() else None
        object.__setattr__(self, "_fixed_flat", fixed)
        object.__setattr__(self, "_fixed_sample", None if fixed is None else self._to_sample(fixed))
        object.__setattr__(self, "_memo", (None, None))

    def flat(self, t: float):
        """``(value, rate, accel)`` at time ``t`` as Python floats (tuples for vectors).

        The last sample is kept: an env step and the shield after it sample the same curves at
        the same time (a pure function of t, so sharing the curve between envs is still safe)."""
        fixed = self._fixed_flat
        if fixed is not None:
            return fixed
        memo_t, memo = self._memo
        if t == memo_t:
            return memo
        value = self._flat(t)
        object.__setattr__(self, "_memo", (t, value))
        return value

    def sample(self, t: float) -> PointSample:
        """``(value, rate, accel)`` at time ``t`` as numpy arrays."""
        fixed = self._fixed_sample
        return fixed if fixed is not None else self._to_sample(self._flat(t))

    def _to_sample(self, flat) -> PointSample:
        value, rate, accel = flat
        return PointSample(np.array(value).reshape(self.value_shape), np.array(rate), np.array(accel))


def _as_float_array(x, name: str, shape: tuple[int, ...]) -> np.ndarray:
    a = np.array(x, dtype=float)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a}")
    a.setflags(write=False)
    return a


def _require_rotation(R: np.ndarray, name: str) -> None:
    if so3.orthogonality_error(R) > 1e-9 or np.linalg.det(R) < 0:
        raise ValueError(f"{name} must be a rotation matrix (RᵀR = I, det R = 1)")


@dataclass(frozen=True)
class ScalarCurve(_Curve):
    """x(t) = offset + slope·t + amplitude·sin(frequency·t + phase)."""

    offset: float = 0.0
    slope: float = 0.0
    amplitude: float = 0.0
    frequency: float = 0.0
    phase: float = 0.0

    def __post_init__(self) -> None:
        for name in ("offset", "slope", "amplitude", "frequency", "phase"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float, np.number)) and math.isfinite(value)):
                raise ValueError(f"ScalarCurve.{name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        self._freeze()

    @classmethod
    def constant(cls, value: float) -> ScalarCurve:
        return cls(offset=value)

    def _is_constant(self) -> bool:
        return self.slope == 0.0 and (self.amplitude == 0.0 or self.frequency == 0.0)

    def _flat(self, t: float):
        arg = self.frequency * t + self.phase
        s = self.amplitude * math.sin(arg)
        value = self.offset + self.slope * t + s
        rate = self.slope + self.amplitude * self.frequency * math.cos(arg)
        return value, rate, -self.frequency * self.frequency * s

    def _to_sample(self, flat) -> PointSample:
        return PointSample(*flat)

    def parameters(self) -> tuple[float, float, float, float, float]:
        """``(offset, slope, amplitude, frequency, phase)``: the row a :class:`CurveStack` holds."""
        return (self.offset, self.slope, self.amplitude, self.frequency, self.phase)

    @staticmethod
    def stack(n: int) -> CurveStack:
        """An empty stack of n scalar curves (module docstring)."""
        return _ScalarStack(n)

    def bounds(self, horizon: float) -> tuple[float, float]:
        """Lower and upper bound of x on [0, horizon] (exact for slope 0, conservative otherwise)."""
        ends = (self.offset, self.offset + self.slope * horizon)
        return min(ends) - abs(self.amplitude), max(ends) + abs(self.amplitude)


@dataclass(frozen=True)
class HarmonicPoint(_Curve):
    """A point in R³ moving componentwise: c_k(t) = offset_k + amplitude_k sin(frequency_k t + phase_k)."""

    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    amplitude: np.ndarray = field(default_factory=lambda: np.zeros(3))
    frequency: np.ndarray = field(default_factory=lambda: np.zeros(3))
    phase: np.ndarray = field(default_factory=lambda: np.zeros(3))
    value_shape: ClassVar[tuple[int, ...]] = (3,)

    def __post_init__(self) -> None:
        for name in ("offset", "amplitude", "frequency", "phase"):
            object.__setattr__(self, name, _as_float_array(getattr(self, name), f"HarmonicPoint.{name}", (3,)))
        object.__setattr__(
            self,
            "_components",
            [
                ScalarCurve(o, 0.0, a, f, p)
                for o, a, f, p in zip(self.offset, self.amplitude, self.frequency, self.phase)
            ],
        )
        self._freeze()

    @classmethod
    def constant(cls, point) -> HarmonicPoint:
        return cls(offset=point)

    def _is_constant(self) -> bool:
        return all(c._is_constant() for c in self._components)

    def _flat(self, t: float):
        x, y, z = (c._flat(t) for c in self._components)
        return (x[0], y[0], z[0]), (x[1], y[1], z[1]), (x[2], y[2], z[2])

    @staticmethod
    def stack(n: int) -> CurveStack:
        """An empty stack of n points of R³ (module docstring)."""
        return _HarmonicStack(n)


@dataclass(frozen=True)
class SphericalCurve(_Curve):
    """A curve on S²: ``frame @ [sin θ cos φ, sin θ sin φ, cos θ]`` with θ = polar(t), φ = azimuth(t).

    ``polar`` is the angle from the frame's +z axis, ``azimuth`` the angle about it.  The fixed
    rotation ``frame`` lets a curve circle any axis.  Keep a moving curve's polar angle away
    from 0 and π, where spherical coordinates are singular (a constant point may sit there).
    """

    polar: ScalarCurve
    azimuth: ScalarCurve = field(default_factory=ScalarCurve)
    frame: np.ndarray = field(default_factory=lambda: np.eye(3))
    value_shape: ClassVar[tuple[int, ...]] = (3,)

    def __post_init__(self) -> None:
        frame = _as_float_array(self.frame, "SphericalCurve.frame", (3, 3))
        _require_rotation(frame, "SphericalCurve.frame")
        object.__setattr__(self, "frame", frame)
        object.__setattr__(self, "_frame_rows", [tuple(row) for row in frame.tolist()])
        self._freeze()

    @classmethod
    def constant(cls, point) -> SphericalCurve:
        """The fixed point ``point`` (normalised), written as the pole of a rotated frame."""
        p = s2.normalize(_as_float_array(point, "point", (3,)))
        # Rotate +z onto p along the great circle (any rotation with frame @ e_z = p works).
        axis = so3.cross(np.array([0.0, 0.0, 1.0]), p)
        norm = np.linalg.norm(axis)
        angle = math.atan2(norm, p[2])
        axis = axis / norm if norm > 1e-12 else np.array([1.0, 0.0, 0.0])
        return cls(polar=ScalarCurve(), frame=so3.exp(angle * axis))

    def _is_constant(self) -> bool:
        return self.polar._is_constant() and self.azimuth._is_constant()

    def _flat(self, t: float):
        th, th_d, th_dd = self.polar._flat(t)
        ph, ph_d, ph_dd = self.azimuth._flat(t)
        st, ct, sp, cp = math.sin(th), math.cos(th), math.sin(ph), math.cos(ph)
        # q(θ, φ) = [st cp, st sp, ct]; q̇ and q̈ by the chain rule, written out (hot path).
        q = (st * cp, st * sp, ct)
        q_dot = (ct * cp * th_d - st * sp * ph_d, ct * sp * th_d + st * cp * ph_d, -st * th_d)
        a, b, c = th_d * th_d + ph_d * ph_d, 2.0 * th_d * ph_d, th_d * th_d
        q_ddot = (
            -st * cp * a - ct * sp * b + ct * cp * th_dd - st * sp * ph_dd,
            -st * sp * a + ct * cp * b + ct * sp * th_dd + st * cp * ph_dd,
            -ct * c - st * th_dd,
        )
        rows = self._frame_rows
        return _rotate(rows, q), _rotate(rows, q_dot), _rotate(rows, q_ddot)

    @staticmethod
    def stack(n: int) -> CurveStack:
        """An empty stack of n curves on S² (module docstring)."""
        return _SphericalStack(n)


def _rotate(rows, x):
    (a, b, c), (d, e, f), (g, h, i) = rows
    x0, x1, x2 = x
    return (a * x0 + b * x1 + c * x2, d * x0 + e * x1 + f * x2, g * x0 + h * x1 + i * x2)


@dataclass(frozen=True)
class RotationCurve(_Curve):
    """A rotation about a fixed body axis: R(t) = R0 · exp(θ(t) hat(n)), |n| = 1.

    Its body rate is Ω = θ̇ n and Ω̇ = θ̈ n (n is fixed in the body frame).  With R0 = I,
    n = w/|w| and θ = |w| t this is the paper's R_c(t) = exp(t hat(w)).  Evaluated by
    Rodrigues' formula with the fixed products R0 K, R0 K² (K = hat(n)) computed once.
    """

    angle: ScalarCurve
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    initial: np.ndarray = field(default_factory=lambda: np.eye(3))
    value_shape: ClassVar[tuple[int, ...]] = (3, 3)

    def __post_init__(self) -> None:
        axis = _as_float_array(self.axis, "RotationCurve.axis", (3,))
        norm = np.linalg.norm(axis)
        if abs(norm - 1.0) > 1e-9:
            raise ValueError(f"RotationCurve.axis must be a unit vector, got norm {norm}")
        initial = _as_float_array(self.initial, "RotationCurve.initial", (3, 3))
        _require_rotation(initial, "RotationCurve.initial")
        object.__setattr__(self, "axis", axis)
        object.__setattr__(self, "initial", initial)
        K = so3.hat(axis)
        products = (initial.ravel().tolist(), (initial @ K).ravel().tolist(), (initial @ K @ K).ravel().tolist())
        object.__setattr__(self, "_products", products)
        object.__setattr__(self, "_axis", tuple(axis.tolist()))
        self._freeze()

    @classmethod
    def constant(cls, rotation) -> RotationCurve:
        return cls(angle=ScalarCurve(), initial=rotation)

    def _is_constant(self) -> bool:
        return self.angle._is_constant()

    def _flat(self, t: float):
        th, th_d, th_dd = self.angle._flat(t)
        s, c1 = math.sin(th), 1.0 - math.cos(th)
        R0, R0K, R0KK = self._products
        value = tuple([r + s * rk + c1 * rkk for r, rk, rkk in zip(R0, R0K, R0KK)])
        n0, n1, n2 = self._axis
        return value, (th_d * n0, th_d * n1, th_d * n2), (th_dd * n0, th_dd * n1, th_dd * n2)

    @staticmethod
    def stack(n: int) -> CurveStack:
        """An empty stack of n rotation curves (module docstring)."""
        return _RotationStack(n)


# ----------------------------------------------------------------------------- stacks
def _scalar_columns(params: np.ndarray, t, derivatives: bool = True):
    """value, rate, accel of ScalarCurves with parameter rows ``params[..., 0:5]`` at times t
    (the formulas of ScalarCurve._flat, in the same order, so the numbers agree to rounding)."""
    offset, slope, amplitude, frequency, phase = np.moveaxis(params, -1, 0)
    arg = frequency * t + phase
    s = amplitude * np.sin(arg)
    value = offset + slope * t + s
    if not derivatives:
        return value, None, None
    rate = slope + amplitude * frequency * np.cos(arg)
    return value, rate, -frequency * frequency * s


class CurveStack:
    """n curves of one class, evaluated together (module docstring).

    Slots start empty (NaN parameters, so a slot that was never assigned cannot pass for a
    curve); ``stack[i] = curve`` fills slot i, ``stack.sample(t)`` evaluates every slot, slot i at
    ``t[i]``, and returns a :class:`PointSample` with a leading axis of length n.  As a single
    curve caches itself when it does not move, the stack evaluates its constant slots once (per
    assignment) and computes only the moving ones at each call."""

    curve_type: ClassVar[type]

    def __init__(self, n: int) -> None:
        if not (isinstance(n, (int, np.integer)) and n >= 1):
            raise ValueError(f"a curve stack needs a positive number of slots, got {n!r}")
        self.size = int(n)
        self._params = {name: np.full((self.size, *shape), np.nan) for name, shape in self._fields().items()}
        self._constant = np.zeros(self.size, dtype=bool)
        self._moving = np.arange(self.size)  # indices of the slots that are not constant
        self._fixed: PointSample | None = None  # every slot at t = 0 (valid for the constant ones)

    def __len__(self) -> int:
        return self.size

    def __setitem__(self, index: int, curve) -> None:
        if not isinstance(curve, self.curve_type):
            raise TypeError(f"this stack holds {self.curve_type.__name__} curves, got {type(curve).__name__}")
        for name, value in self._parameters_of(curve).items():
            self._params[name][index] = value
        self._constant[index] = curve._is_constant()
        self._fixed = None

    def sample(self, t) -> PointSample:
        """Slot i at time ``t[i]`` (``t`` of shape (n,), or a scalar for all slots; a stack of one
        slot takes any shape of times)."""
        return self._sample(t, derivatives=True)

    def values(self, t) -> np.ndarray:
        """``sample(t).value`` without the derivatives (cheaper: what a constraint check needs)."""
        return self._sample(t, derivatives=False)[0]

    def _sample(self, t, derivatives: bool) -> PointSample:
        t = np.asarray(t, dtype=float)
        if t.shape not in ((), (self.size,)):
            return self._evaluate(self._params, t, derivatives)
        if self._fixed is None:
            self._fixed = self._evaluate(self._params, np.zeros(self.size), True)
            self._moving = np.flatnonzero(~self._constant)
            self._moving_params = {name: p[self._moving] for name, p in self._params.items()}
        moving = self._moving
        if len(moving) == 0:
            return self._fixed
        t = np.broadcast_to(t, (self.size,))
        if len(moving) == self.size:
            return self._evaluate(self._params, t, derivatives)
        part = self._evaluate(self._moving_params, t[moving], derivatives)
        parts = []
        for whole, values in zip(self._fixed, part if derivatives else part[:1]):
            whole = whole.copy()
            whole[moving] = values
            parts.append(whole)
        return PointSample(*parts) if derivatives else PointSample(parts[0], None, None)

    @classmethod
    def _fields(cls) -> dict[str, tuple[int, ...]]:
        raise NotImplementedError

    def _parameters_of(self, curve) -> dict[str, object]:
        raise NotImplementedError

    def _evaluate(self, params: dict[str, np.ndarray], t: np.ndarray, derivatives: bool) -> PointSample:
        """The curves with parameter rows ``params`` at times ``t`` (broadcast together); without
        ``derivatives`` the rate and accel may be None."""
        raise NotImplementedError


class _ScalarStack(CurveStack):
    curve_type = ScalarCurve

    @classmethod
    def _fields(cls):
        return {"curve": (5,)}

    def _parameters_of(self, curve):
        return {"curve": curve.parameters()}

    def _evaluate(self, params, t, derivatives):
        return PointSample(*_scalar_columns(params["curve"], t, derivatives))


class _HarmonicStack(CurveStack):
    curve_type = HarmonicPoint

    @classmethod
    def _fields(cls):
        return {"components": (3, 5)}

    def _parameters_of(self, curve):
        return {"components": [c.parameters() for c in curve._components]}

    def _evaluate(self, params, t, derivatives):
        return PointSample(*_scalar_columns(params["components"], t[..., None], derivatives))


class _SphericalStack(CurveStack):
    curve_type = SphericalCurve

    @classmethod
    def _fields(cls):
        return {"polar": (5,), "azimuth": (5,), "frame": (3, 3)}

    def _parameters_of(self, curve):
        return {"polar": curve.polar.parameters(), "azimuth": curve.azimuth.parameters(), "frame": curve.frame}

    def _evaluate(self, params, t, derivatives):
        th, th_d, th_dd = _scalar_columns(params["polar"], t, derivatives)
        ph, ph_d, ph_dd = _scalar_columns(params["azimuth"], t, derivatives)
        st, ct, sp, cp = np.sin(th), np.cos(th), np.sin(ph), np.cos(ph)
        frame = params["frame"]
        q = np.stack((st * cp, st * sp, ct), axis=-1)
        if not derivatives:
            return PointSample(np.matvec(frame, q), None, None)
        # SphericalCurve._flat's chain rule, on arrays; rows are (q, q̇, q̈) in the curve's frame.
        a, b, c = th_d * th_d + ph_d * ph_d, 2.0 * th_d * ph_d, th_d * th_d
        local = np.stack(
            (
                q,
                np.stack((ct * cp * th_d - st * sp * ph_d, ct * sp * th_d + st * cp * ph_d, -st * th_d), axis=-1),
                np.stack(
                    (
                        -st * cp * a - ct * sp * b + ct * cp * th_dd - st * sp * ph_dd,
                        -st * sp * a + ct * cp * b + ct * sp * th_dd + st * cp * ph_dd,
                        -ct * c - st * th_dd,
                    ),
                    axis=-1,
                ),
            ),
            axis=-2,
        )
        rotated = local @ np.swapaxes(frame, -1, -2)  # each row times frameᵀ
        return PointSample(rotated[..., 0, :], rotated[..., 1, :], rotated[..., 2, :])


class _RotationStack(CurveStack):
    curve_type = RotationCurve

    @classmethod
    def _fields(cls):
        return {"angle": (5,), "R0": (3, 3), "R0K": (3, 3), "R0KK": (3, 3), "axis": (3,)}

    def _parameters_of(self, curve):
        R0, R0K, R0KK = (np.reshape(product, (3, 3)) for product in curve._products)
        return {"angle": curve.angle.parameters(), "R0": R0, "R0K": R0K, "R0KK": R0KK, "axis": curve.axis}

    def _evaluate(self, params, t, derivatives):
        # RotationCurve's Rodrigues form R0 + sin θ R0K + (1 − cos θ) R0K².
        th, th_d, th_dd = _scalar_columns(params["angle"], t, derivatives)
        s, c1 = np.sin(th)[..., None, None], (1.0 - np.cos(th))[..., None, None]
        value = params["R0"] + s * params["R0K"] + c1 * params["R0KK"]
        if not derivatives:
            return PointSample(value, None, None)
        axis = params["axis"]
        return PointSample(value, th_d[..., None] * axis, th_dd[..., None] * axis)
