"""The three simple mechanical systems and their moving data.

``PointMass`` (R³), ``SphericalPendulum`` (S²) and ``RigidBodyPendulum`` (SO(3)) share the
interface of :class:`ManifoldSystem`: compiled kernels for the dynamics, a manifold-preserving
RK4 step and the configuration-error interface from which ``control/`` builds every CBF and CLF
(``systems/kernels.py``).
"""

from geocbf_gym.systems.base import (
    MAX_SUBSTEPS,
    MAX_TURN_PER_SUBSTEP,
    ErrorKinematics,
    IntegrationError,
    ManifoldSystem,
    SystemKernels,
)
from geocbf_gym.systems.curves import (
    HarmonicPoint,
    MovingPoint,
    PointSample,
    RotationCurve,
    ScalarCurve,
    SphericalCurve,
)
from geocbf_gym.systems.pendulum3d import RigidBodyPendulum
from geocbf_gym.systems.point_mass import PointMass
from geocbf_gym.systems.regions import SafetyRegion
from geocbf_gym.systems.spherical_pendulum import SphericalPendulum

__all__ = [
    "MAX_SUBSTEPS",
    "MAX_TURN_PER_SUBSTEP",
    "ErrorKinematics",
    "HarmonicPoint",
    "IntegrationError",
    "ManifoldSystem",
    "MovingPoint",
    "PointMass",
    "PointSample",
    "RigidBodyPendulum",
    "RotationCurve",
    "SafetyRegion",
    "ScalarCurve",
    "SphericalCurve",
    "SphericalPendulum",
    "SystemKernels",
]
