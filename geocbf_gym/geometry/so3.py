"""The rotation group SO(3): hat/vee, exponential and logarithm maps, projection.

Symbols: ``w`` is a rotation vector (axis times angle θ = |w|), ``R`` a rotation matrix,
``hat(x)`` the skew matrix with ``hat(x) @ y = x × y`` and ``vee`` its inverse (docs/theory/index.md,
notation).  ``exp`` is Rodrigues' formula, ``log`` its inverse on θ ∈ [0, π].  Both are
numerically careful where the textbook formulas lose precision: near θ = 0 (series for
sin θ / θ and (1 − cos θ) / θ²) and near θ = π (the axis is read off the symmetric part of
R, since R − Rᵀ vanishes there).

Every function takes a leading batch axis: vectors ``(..., 3)``, matrices ``(..., 3, 3)``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["cross", "dot", "exp", "from_unit_quaternion", "hat", "log", "orthogonality_error", "project", "vee"]

# Below this angle the trigonometric ratios are replaced by their Taylor series; at 1e-4 the
# first omitted term (θ⁴/120) is below 1e-18, so the series is exact to rounding.
_SMALL_ANGLE = 1e-4


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Inner product over the last axis, ``(..., n) × (..., n) -> (...)``."""
    return np.vecdot(a, b)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis; several times faster than ``np.cross`` on 3-vectors."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), axis=-1)


def hat(x: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix of ``x``: ``hat(x) @ y == x × y``; shape ``(..., 3) -> (..., 3, 3)``."""
    x = np.asarray(x, dtype=float)
    out = np.zeros((*x.shape[:-1], 3, 3))
    out[..., 0, 1] = -x[..., 2]
    out[..., 0, 2] = x[..., 1]
    out[..., 1, 0] = x[..., 2]
    out[..., 1, 2] = -x[..., 0]
    out[..., 2, 0] = -x[..., 1]
    out[..., 2, 1] = x[..., 0]
    return out


def vee(A: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat`, reading the skew part ``(A − Aᵀ)/2``; ``(..., 3, 3) -> (..., 3)``."""
    A = np.asarray(A, dtype=float)
    return 0.5 * np.stack(
        (A[..., 2, 1] - A[..., 1, 2], A[..., 0, 2] - A[..., 2, 0], A[..., 1, 0] - A[..., 0, 1]),
        axis=-1,
    )


def exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix ``exp(hat(w))`` by Rodrigues' formula, ``(..., 3) -> (..., 3, 3)``.

    ``R = I + a hat(w) + b hat(w)²`` with ``a = sin θ / θ`` and ``b = (1 − cos θ)/θ²``.
    """
    w = np.asarray(w, dtype=float)
    theta2 = dot(w, w)
    theta = np.sqrt(theta2)
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    W = hat(w)
    return np.eye(3) + a[..., None, None] * W + b[..., None, None] * (W @ W)


def log(R: np.ndarray) -> np.ndarray:
    """Rotation vector ``w`` with ``exp(w) == R`` and ``|w| = θ ∈ [0, π]``; ``(..., 3, 3) -> (..., 3)``.

    θ is taken from ``atan2(|vee(R)|, (tr R − 1)/2)``, accurate at every angle (arccos of the
    trace alone loses half the digits near 0 and π).  Away from π, ``w = θ / sin θ · vee(R)``.
    Near π, vee(R) carries no information; there the symmetric part gives the axis,
    ``(R + Rᵀ)/2 − cos θ I = (1 − cos θ) n nᵀ``, and its sign comes from vee(R).
    """
    R = np.asarray(R, dtype=float)
    v = vee(R)  # = sin θ · n
    sin_theta = np.sqrt(dot(v, v))
    cos_theta = np.minimum(np.maximum(0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0), -1.0), 1.0)
    theta = np.arctan2(sin_theta, cos_theta)

    small = theta < _SMALL_ANGLE
    safe_sin = np.where(small, 1.0, sin_theta)
    ratio = np.where(small, 1.0 + theta * theta / 6.0, theta / safe_sin)
    w = ratio[..., None] * v

    near_pi = cos_theta < -0.9  # θ > ~154°: the symmetric-part formula is well conditioned
    if np.any(near_pi):
        S = 0.5 * (R + np.swapaxes(R, -1, -2)) - cos_theta[..., None, None] * np.eye(3)
        diag = np.diagonal(S, axis1=-2, axis2=-1)
        k = np.argmax(diag, axis=-1)
        col = np.take_along_axis(S, k[..., None, None].repeat(3, axis=-2), axis=-1)[..., 0]
        # Entries away from π are overwritten below; the floor only keeps their arithmetic finite.
        n = col / np.sqrt(np.maximum(np.take_along_axis(diag, k[..., None], axis=-1), 1e-300))
        n = n / np.sqrt(np.maximum(dot(n, n), 1e-300))[..., None]
        sign = np.where(dot(n, v) < 0.0, -1.0, 1.0)
        w = np.where(near_pi[..., None], (sign * theta)[..., None] * n, w)
    return w


def project(A: np.ndarray) -> np.ndarray:
    """Closest rotation to ``A`` in the Frobenius norm (polar factor by SVD, det fixed to +1)."""
    U, _, Vt = np.linalg.svd(np.asarray(A, dtype=float))
    d = np.sign(np.linalg.det(U @ Vt))
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def orthogonality_error(R: np.ndarray) -> np.ndarray:
    """Drift from SO(3): the Frobenius norm ``‖RᵀR − I‖``; shape ``(..., 3, 3) -> (...)``."""
    E = np.swapaxes(R, -1, -2) @ R - np.eye(3)
    return np.sqrt(np.einsum("...ij,...ij->...", E, E))


def from_unit_quaternion(quaternion) -> np.ndarray:
    """The rotation of the unit quaternion (w, a, b, c) (w the scalar part); a uniformly
    distributed unit quaternion gives a Haar-uniform rotation."""
    w, a, b, c = quaternion
    return np.array(
        [
            [1 - 2 * (b * b + c * c), 2 * (a * b - c * w), 2 * (a * c + b * w)],
            [2 * (a * b + c * w), 1 - 2 * (a * a + c * c), 2 * (b * c - a * w)],
            [2 * (a * c - b * w), 2 * (b * c + a * w), 1 - 2 * (a * a + b * b)],
        ]
    )
