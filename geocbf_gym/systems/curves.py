"""Moving data with analytic derivatives: scalar radii, points in R³, curves on S², SO(3), SE(3).

Every curve gives, at a time ``t``, ``sample(t)``: a :class:`PointSample` ``(value, rate,
accel)`` of numpy arrays.  Scalars and R³ points give x, ẋ, ẍ; points on S² give c ∈ S² with the
ambient derivatives ċ, c̈; rotations give R_c with its body rate Ω_c = vee(R_cᵀ Ṙ_c) and Ω̇_c;
poses give the 4×4 matrix [[R, p], [0, 1]] with (ṗ, Ω) and (p̈, Ω̇) (inertial point velocity,
body rate: the free-flyer's velocity coordinates).

A curve is validated here and stored as a parameter **row** (:attr:`row`, ``CURVE_ROW`` numbers:
the kind code of ``systems/kernels.py`` and the kind's parameters).  The compiled kernel
``kernels.sample_curve`` evaluates any row; it is the one implementation of the formulas, used
by :meth:`sample` here and, on rows gathered into arrays, inside the env and shield kernels.

These are the c, ċ, c̈ and b, ḃ, b̈ that the CBF of eq. 13 needs; they are exact, never finite
differences.  Curves are immutable, so a scenario can be shared between envs, and a curve that
does not move is evaluated once, at construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple, Protocol

import numpy as np

from geocbf_gym.geometry import s2, so3
from geocbf_gym.systems import kernels

__all__ = [
    "HarmonicPoint",
    "ModulatedPoint",
    "MovingPoint",
    "PointSample",
    "PoseCurve",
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

    row: np.ndarray

    def sample(self, t: float) -> PointSample:
        """``(value, rate, accel)`` at time ``t``."""

    def values(self, times) -> np.ndarray:
        """The value at every time of ``times``, shape ``(T, *value_shape)``."""


class _Curve:
    """Shared ``sample``; subclasses build ``_row()`` and implement ``_is_constant()``."""

    value_shape: ClassVar[tuple[int, ...]] = ()

    def _freeze(self) -> None:
        row = self._row()
        row.setflags(write=False)
        object.__setattr__(self, "row", row)
        object.__setattr__(self, "_fixed_sample", self._evaluate(0.0) if self._is_constant() else None)

    def sample(self, t: float) -> PointSample:
        """``(value, rate, accel)`` at time ``t`` as numpy arrays (new arrays at every call)."""
        fixed = self._fixed_sample
        if fixed is not None:
            return PointSample(*(np.copy(part) for part in fixed))
        return self._evaluate(float(t))

    def values(self, times) -> np.ndarray:
        """The value at every time of ``times`` (T,), shape ``(T, *value_shape)``, in one call."""
        times = np.ascontiguousarray(times, dtype=float)
        values = np.empty((len(times), self.value_size))
        kernels.sample_values(self.row, times, values)
        return values.reshape((len(times), *self.value_shape))

    def _evaluate(self, t: float) -> PointSample:
        value, rate, accel = np.empty(self.value_size), np.empty(self.rate_size), np.empty(self.rate_size)
        kernels.sample_curve(self.row, t, value, rate, accel)
        if self.value_shape == ():
            return PointSample(float(value[0]), float(rate[0]), float(accel[0]))
        return PointSample(value.reshape(self.value_shape), rate, accel)

    @property
    def value_size(self) -> int:
        """Entries of the value."""
        return math.prod(self.value_shape)

    @property
    def rate_size(self) -> int:
        """Entries of the rate (and of the acceleration)."""
        return 1 if self.value_shape == () else 3

    @property
    def part_row(self) -> np.ndarray:
        """The row without the unused tail, as a pose embeds it (``kernels._PART_ROW``)."""
        return self.row[: kernels._PART_ROW]


def _new_row(kind: int) -> np.ndarray:
    row = np.zeros(kernels.CURVE_ROW)
    row[0] = kind
    return row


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
        """The curve that stays at ``value``."""
        return cls(offset=value)

    def _is_constant(self) -> bool:
        return self.slope == 0.0 and (self.amplitude == 0.0 or self.frequency == 0.0)

    def parameters(self) -> tuple[float, float, float, float, float]:
        """``(offset, slope, amplitude, frequency, phase)``, as the kernels read them."""
        return (self.offset, self.slope, self.amplitude, self.frequency, self.phase)

    def _row(self) -> np.ndarray:
        row = _new_row(kernels.SCALAR)
        row[1:6] = self.parameters()
        return row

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
        self._freeze()

    @classmethod
    def constant(cls, point) -> HarmonicPoint:
        """The point that stays at ``point``."""
        return cls(offset=point)

    def _components(self) -> list[ScalarCurve]:
        parts = zip(self.offset, self.amplitude, self.frequency, self.phase)
        return [ScalarCurve(o, 0.0, a, f, p) for o, a, f, p in parts]

    def _is_constant(self) -> bool:
        return all(c._is_constant() for c in self._components())

    def _row(self) -> np.ndarray:
        row = _new_row(kernels.HARMONIC)
        row[1:16] = [value for c in self._components() for value in c.parameters()]
        return row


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

    def _row(self) -> np.ndarray:
        row = _new_row(kernels.SPHERICAL)
        row[1:6] = self.polar.parameters()
        row[6:11] = self.azimuth.parameters()
        row[11:20] = self.frame.ravel()
        return row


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
        self._freeze()

    @classmethod
    def constant(cls, rotation) -> RotationCurve:
        """The rotation that stays at ``rotation``."""
        return cls(angle=ScalarCurve(), initial=rotation)

    def _is_constant(self) -> bool:
        return self.angle._is_constant()

    def _row(self) -> np.ndarray:
        # Rodrigues' form R0 + sin θ R0K + (1 − cos θ) R0K² needs the fixed products, once.
        K = so3.hat(self.axis)
        row = _new_row(kernels.ROTATION)
        row[1:6] = self.angle.parameters()
        row[6:15] = self.initial.ravel()
        row[15:24] = (self.initial @ K).ravel()
        row[24:33] = (self.initial @ K @ K).ravel()
        row[33:36] = self.axis
        return row


@dataclass(frozen=True)
class ModulatedPoint(_Curve):
    """A point in R³ whose components are products of two scalar curves,
    c_k(t) = envelope_k(t) · carrier_k(t): an orbit of breathing radius
    (ρ(t) cos ωt, ρ(t) sin ωt, ...), a Lissajous figure with a growing amplitude.  Derivatives by
    the product rule.  ``envelope`` and ``carrier`` are three :class:`ScalarCurve` each."""

    envelope: tuple[ScalarCurve, ScalarCurve, ScalarCurve]
    carrier: tuple[ScalarCurve, ScalarCurve, ScalarCurve]
    value_shape: ClassVar[tuple[int, ...]] = (3,)

    def __post_init__(self) -> None:
        for name in ("envelope", "carrier"):
            parts = tuple(getattr(self, name))
            if len(parts) != 3 or not all(isinstance(c, ScalarCurve) for c in parts):
                raise ValueError(f"ModulatedPoint.{name} must be three ScalarCurves, got {parts!r}")
            object.__setattr__(self, name, parts)
        self._freeze()

    def _is_constant(self) -> bool:
        return all(c._is_constant() for c in (*self.envelope, *self.carrier))

    def _row(self) -> np.ndarray:
        row = _new_row(kernels.MODULATED)
        for k in range(3):
            row[1 + 10 * k : 6 + 10 * k] = self.envelope[k].parameters()
            row[6 + 10 * k : 11 + 10 * k] = self.carrier[k].parameters()
        return row


@dataclass(frozen=True)
class PoseCurve(_Curve):
    """A pose of SE(3) moving as a point of R³ (``position``: a :class:`HarmonicPoint` or
    :class:`ModulatedPoint`) and a rotation (``attitude``: a :class:`RotationCurve`): the value is
    the 4×4 matrix [[R, p], [0, 1]], the rate (ṗ, Ω) and the acceleration (p̈, Ω̇)."""

    position: HarmonicPoint | ModulatedPoint
    attitude: RotationCurve
    value_shape: ClassVar[tuple[int, ...]] = (4, 4)

    def __post_init__(self) -> None:
        if not isinstance(self.position, (HarmonicPoint, ModulatedPoint)):
            raise ValueError(f"PoseCurve.position must be a HarmonicPoint or ModulatedPoint, got {self.position!r}")
        if not isinstance(self.attitude, RotationCurve):
            raise ValueError(f"PoseCurve.attitude must be a RotationCurve, got {self.attitude!r}")
        self._freeze()

    @property
    def rate_size(self) -> int:
        """Entries of the rate: the point's velocity and the body rate."""
        return 6

    def _is_constant(self) -> bool:
        return self.position._is_constant() and self.attitude._is_constant()

    def _row(self) -> np.ndarray:
        row = _new_row(kernels.POSE)
        part = kernels._PART_ROW
        row[1 : 1 + part] = self.position.part_row
        row[1 + part : 1 + 2 * part] = self.attitude.part_row
        return row
