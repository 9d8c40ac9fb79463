"""Shared fixtures: the three systems, and a moving point of each kind for each manifold."""

import os

import numpy as np
import pytest
from hypothesis import settings

from geocbf_gym.geometry import so3
from geocbf_gym.systems import (
    HarmonicPoint,
    PointMass,
    RigidBodyPendulum,
    RotationCurve,
    ScalarCurve,
    SphericalCurve,
    SphericalPendulum,
)

# Tests draw off-screen, including render_mode="human".
os.environ.setdefault("MPLBACKEND", "Agg")

# In CI the property tests replay the same examples every run (no flaky discoveries on main);
# locally they explore new ones.
settings.register_profile("ci", derandomize=True, deadline=None)
if os.environ.get("CI"):
    settings.load_profile("ci")

SYSTEMS = {"R3": PointMass(), "S2": SphericalPendulum(), "SO3": RigidBodyPendulum()}


def moving_points(manifold: str):
    """A static and two moving points on ``manifold``, as in the scenarios and beyond."""
    if manifold == "R3":
        return [
            HarmonicPoint.constant([0.2, -0.4, 0.5]),
            HarmonicPoint(offset=[0.1, 0, 0], amplitude=[1.0, 0.5, 0.3], frequency=[0.5, 1.3, 0.8], phase=[0, 1, 2]),
            HarmonicPoint(amplitude=[-1, 1, 0], frequency=[1.25, 1.25, 0], phase=[0, np.pi / 2, 0]),
        ]
    if manifold == "S2":
        frame = so3.exp(np.array([0.3, -0.5, 0.8]))
        return [
            SphericalCurve.constant([0.0, 0.0, -1.0]),
            SphericalCurve(
                polar=ScalarCurve(offset=0.52, amplitude=0.34, frequency=0.6), azimuth=ScalarCurve(slope=0.8)
            ),
            SphericalCurve(
                polar=ScalarCurve(offset=1.1, amplitude=0.2, frequency=1.7),
                azimuth=ScalarCurve(slope=-0.4, amplitude=0.3, frequency=0.9),
                frame=frame,
            ),
        ]
    w = np.array([0.5, 0.0, np.sqrt(3) / 2])
    return [
        RotationCurve.constant(so3.exp(np.array([0.5, 1.5, 0.0]))),
        RotationCurve(angle=ScalarCurve(slope=1.0), axis=w),
        RotationCurve(
            angle=ScalarCurve(amplitude=1.2, frequency=0.7, slope=0.3),
            axis=w[[2, 0, 1]],
            initial=so3.exp(np.array([-0.4, 0.2, 1.0])),
        ),
    ]


def random_state(system, rng, speed: float = 1.0):
    """A random configuration and a random (tangent) velocity."""
    q = system.random_configuration(rng, scale=2.0)
    v = speed * rng.normal(size=3)
    if system.manifold == "S2":
        v = v - (v @ q) * q
    return q, v


@pytest.fixture(params=list(SYSTEMS), ids=list(SYSTEMS))
def system(request):
    return SYSTEMS[request.param]
