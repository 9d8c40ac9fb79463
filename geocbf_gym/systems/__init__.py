"""The simple mechanical systems and their moving data.

``PointMass`` (R³), ``SphericalPendulum`` (S²), ``RigidBodyPendulum`` (SO(3)) and ``FreeFlyer``
(SE(3)) share the
interface of :class:`ManifoldSystem`: compiled kernels for the dynamics, a manifold-preserving
RK4 step and the configuration-error interface from which ``control/`` builds every CBF and CLF
(``systems/kernels.py``).
"""

from geocbf_gym.systems.base import (
    MAX_SUBSTEPS,
    MAX_TURN_PER_SUBSTEP,
    ErrorKind,
    ErrorKinematics,
    IntegrationError,
    ManifoldSystem,
    SystemKernels,
)
from geocbf_gym.systems.curves import (
    HarmonicPoint,
    ModulatedPoint,
    MovingPoint,
    PointSample,
    PoseCurve,
    RotationCurve,
    ScalarCurve,
    SphericalCurve,
)
from geocbf_gym.systems.free_flyer import FreeFlyer
from geocbf_gym.systems.pendulum3d import RigidBodyPendulum
from geocbf_gym.systems.point_mass import PointMass
from geocbf_gym.systems.regions import SafetyRegion
from geocbf_gym.systems.spherical_pendulum import SphericalPendulum

__all__ = [
    "MAX_SUBSTEPS",
    "MAX_TURN_PER_SUBSTEP",
    "ErrorKind",
    "ErrorKinematics",
    "FreeFlyer",
    "HarmonicPoint",
    "IntegrationError",
    "ManifoldSystem",
    "ModulatedPoint",
    "MovingPoint",
    "PointMass",
    "PointSample",
    "PoseCurve",
    "RigidBodyPendulum",
    "RotationCurve",
    "SafetyRegion",
    "ScalarCurve",
    "SphericalCurve",
    "SphericalPendulum",
    "SystemKernels",
]
