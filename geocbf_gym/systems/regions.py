"""Safety regions: g(t, q) = s (b(t) − Ψ(q, c(t))) ≥ 0 (eq. 9 of the paper).

``s = +1`` (``keep_out=False``) makes the inside of the Ψ-ball of "radius" b around the
centre c safe; ``s = −1`` (``keep_out=True``) makes the outside safe.  The centre is any
:class:`~geocbf_gym.systems.curves.MovingPoint` on the system's manifold and the radius a
:class:`~geocbf_gym.systems.curves.ScalarCurve`, both with exact derivatives.

``error`` is the region's error kind (``ManifoldSystem.error_kind``): 0, the default, measures
Ψ with the system's own configuration error (the centre is a configuration); a system with
several configuration errors offers more (a rigid body's position, centre a point of R³, and
its attitude, centre a rotation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geocbf_gym.systems import kernels
from geocbf_gym.systems.curves import MovingPoint, ScalarCurve

__all__ = ["SafetyRegion", "region_rows"]


@dataclass(frozen=True)
class SafetyRegion:
    """A safety region: a moving centre, a moving radius bound b and a side (module docstring)."""

    centre: MovingPoint
    radius: ScalarCurve
    keep_out: bool = False
    error: int = 0

    def __post_init__(self) -> None:
        if not (isinstance(self.error, (int, np.integer)) and not isinstance(self.error, bool) and self.error >= 0):
            raise ValueError(f"SafetyRegion.error must be a non-negative integer error kind, got {self.error!r}")
        object.__setattr__(self, "error", int(self.error))

    @property
    def sign(self) -> float:
        """The side s = (−1)^δ, with δ = 1 for a keep-out region."""
        return -1.0 if self.keep_out else 1.0

    def g(self, system, q: np.ndarray, t: float) -> np.ndarray:
        """The constraint value at time ``t`` and configuration ``q``; negative means unsafe."""
        return self.sign * (self.radius.sample(t).value - system.psi(q, self.centre.sample(t).value, self.error))

    @property
    def row(self) -> np.ndarray:
        """The region as the kernels read it (``systems/kernels.py``): centre row, radius row,
        sign, active flag 1, error kind, at the offsets ``kernels.REGION_*``."""
        row = np.zeros(kernels.REGION_ROW)
        row[kernels.REGION_CENTRE : kernels.REGION_RADIUS] = self.centre.row
        row[kernels.REGION_RADIUS : kernels.REGION_SIGN] = self.radius.row
        row[kernels.REGION_SIGN], row[kernels.REGION_ACTIVE], row[kernels.REGION_KIND] = self.sign, 1.0, self.error
        return row


def region_rows(regions, slots: int) -> np.ndarray:
    """``slots`` region rows (slots, REGION_ROW): region i in row i, zero rows (active flag 0,
    never evaluated) in the slots the regions do not fill."""
    if len(regions) > slots:
        raise ValueError(f"{len(regions)} regions do not fit in {slots} slots")
    rows = np.zeros((slots, kernels.REGION_ROW))
    for i, region in enumerate(regions):
        rows[i] = region.row
    return rows
