"""The unit sphere S² ⊂ R³: projection, normalisation, exp/log, geodesic distance, coordinates.

Symbols: ``q`` a unit vector, ``P_q = I − q qᵀ`` the projector onto the tangent plane at q
(docs/theory/index.md, notation), ``v`` a tangent vector (``q · v = 0``).  The spherical coordinates used by
the scenarios are the polar angle θ from +z and the azimuth φ:
``q = [sin θ cos φ, sin θ sin φ, cos θ]``.

Every function takes a leading batch axis ``(..., 3)``.
"""

from __future__ import annotations

import numpy as np

from geocbf_gym.geometry.so3 import cross, dot

__all__ = [
    "distance",
    "exp",
    "from_spherical",
    "log",
    "normalize",
    "spherical_derivatives",
    "tangent_projection",
    "to_tangent",
]

_SMALL_ANGLE = 1e-4  # see so3._SMALL_ANGLE


def normalize(x: np.ndarray) -> np.ndarray:
    """``x / |x|`` over the last axis; raises ``ValueError`` on a zero vector."""
    x = np.asarray(x, dtype=float)
    norm = np.sqrt(dot(x, x))
    if np.any(norm == 0.0):
        raise ValueError("cannot normalise a zero vector onto S²")
    return x / norm[..., None]


def tangent_projection(q: np.ndarray) -> np.ndarray:
    """The projector ``P_q = I − q qᵀ``, ``(..., 3) -> (..., 3, 3)``."""
    q = np.asarray(q, dtype=float)
    return np.eye(3) - q[..., :, None] * q[..., None, :]


def to_tangent(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``P_q v = v − (q·v) q``: the tangential part of ``v`` at ``q``."""
    return v - dot(q, v)[..., None] * q


def exp(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Point reached from ``q`` along the geodesic with initial tangent ``v`` after unit time."""
    theta = np.sqrt(dot(v, v))
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    sinc = np.where(small, 1.0 - theta * theta / 6.0, np.sin(safe) / safe)
    return np.cos(theta)[..., None] * q + sinc[..., None] * v


def log(q: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Tangent ``v`` at ``q`` with ``exp(q, v) == p`` (undefined only at the antipode)."""
    w = cross(q, p)
    sin_theta = np.sqrt(dot(w, w))
    theta = np.arctan2(sin_theta, dot(q, p))
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, sin_theta)
    ratio = np.where(small, 1.0 + theta * theta / 6.0, theta / safe)
    return ratio[..., None] * to_tangent(q, p)


def distance(q: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Geodesic (great-circle) distance, accurate for nearby and for antipodal points."""
    w = cross(q, p)
    return np.arctan2(np.sqrt(dot(w, w)), dot(q, p))


def from_spherical(polar: np.ndarray, azimuth: np.ndarray) -> np.ndarray:
    """Unit vector with polar angle θ (from +z) and azimuth φ, broadcast to ``(..., 3)``."""
    polar, azimuth = np.broadcast_arrays(np.asarray(polar, float), np.asarray(azimuth, float))
    s = np.sin(polar)
    return np.stack((s * np.cos(azimuth), s * np.sin(azimuth), np.cos(polar)), axis=-1)


def spherical_derivatives(polar, azimuth, polar_rate, azimuth_rate, polar_accel, azimuth_accel):
    """Point, velocity and acceleration of ``from_spherical(θ(t), φ(t))`` by the chain rule.

    Returns ``(q, q̇, q̈)``, each ``(..., 3)``; the caller supplies θ, θ̇, θ̈ and φ, φ̇, φ̈.
    """
    st, ct = np.sin(polar), np.cos(polar)
    sp, cp = np.sin(azimuth), np.cos(azimuth)
    q = np.stack((st * cp, st * sp, ct), axis=-1)
    # First derivatives of q with respect to θ and φ.
    q_t = np.stack((ct * cp, ct * sp, -st), axis=-1)
    q_p = np.stack((-st * sp, st * cp, np.zeros_like(st)), axis=-1)
    # Second derivatives.
    q_tt = -np.stack((st * cp, st * sp, ct), axis=-1)
    q_tp = np.stack((-ct * sp, ct * cp, np.zeros_like(st)), axis=-1)
    q_pp = np.stack((-st * cp, -st * sp, np.zeros_like(st)), axis=-1)
    td, pd = np.asarray(polar_rate)[..., None], np.asarray(azimuth_rate)[..., None]
    tdd, pdd = np.asarray(polar_accel)[..., None], np.asarray(azimuth_accel)[..., None]
    q_dot = q_t * td + q_p * pd
    q_ddot = q_tt * td**2 + 2.0 * q_tp * td * pd + q_pp * pd**2 + q_t * tdd + q_p * pdd
    return q, q_dot, q_ddot
