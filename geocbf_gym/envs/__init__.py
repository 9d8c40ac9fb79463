"""Gymnasium environments: one env per file, scenarios in ``scenarios.py``.

The envs never import ``control`` or ``shields``: the shield is optional and wraps the env.
"""

from geocbf_gym.envs.base import ManifoldSafetyEnv
from geocbf_gym.envs.pendulum_3d import Pendulum3DEnv
from geocbf_gym.envs.point_mass_3d import PointMass3DEnv
from geocbf_gym.envs.scenarios import SCENARIO_NAMES, Gains, Scenario, make_scenario
from geocbf_gym.envs.spherical_pendulum import SphericalPendulumEnv

__all__ = [
    "SCENARIO_NAMES",
    "Gains",
    "ManifoldSafetyEnv",
    "Pendulum3DEnv",
    "PointMass3DEnv",
    "Scenario",
    "SphericalPendulumEnv",
    "make_scenario",
]
