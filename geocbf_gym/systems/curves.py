"""Moving data with analytic derivatives: scalar radii, points in R³, curves on S², on SO(3).

Every curve gives, at a time ``t`` (a Python float):

* ``sample(t)`` — a :class:`PointSample` ``(value, rate, accel)`` of numpy arrays, for the
  control code: scalars and R³ points give x, ẋ, ẍ; points on S² give c ∈ S² with the ambient
  derivatives ċ, c̈; rotations give R_c with its body rate Ω_c = vee(R_cᵀ Ṙ_c) and Ω̇_c;
* ``flat(t)`` — the same numbers as tuples of Python floats (a rotation row-major), for the
  env's hot path, where numpy's per-call overhead on 3-vectors would dominate.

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

    def flat(self, t: float):
        """``(value, rate, accel)`` at time ``t`` as Python floats (tuples for vectors)."""
        fixed = self._fixed_flat
        return fixed if fixed is not None else self._flat(t)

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
