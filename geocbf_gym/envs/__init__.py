"""Gymnasium environments: one env per file (with its native vector env and its view), its
scenarios in ``scenarios/<env>.py``, the shared constructions in ``base.py`` (single env),
``vector.py`` (vector env), ``scenarios/__init__.py`` (scenario draws), ``disturbances.py`` (a plant
that differs from the model) and ``rendering.py``;
``safe_rl.py`` gives them safety-gymnasium's step signature.

The envs never import ``control`` or ``shields``: the shield is optional and wraps the env.
"""

from geocbf_gym.envs.base import ManifoldSafetyEnv
from geocbf_gym.envs.disturbances import Disturbance
from geocbf_gym.envs.free_flyer import FreeFlyerEnv, FreeFlyerVectorEnv
from geocbf_gym.envs.pendulum_3d import Pendulum3DEnv, Pendulum3DVectorEnv
from geocbf_gym.envs.point_mass_3d import PointMass3DEnv, PointMass3DVectorEnv
from geocbf_gym.envs.safe_rl import SafetyGymnasiumStep, SafetyGymnasiumVectorStep
from geocbf_gym.envs.scenarios import SCENARIO_NAMES, Gains, Scenario, ScenarioFamily
from geocbf_gym.envs.spherical_pendulum import SphericalPendulumEnv, SphericalPendulumVectorEnv
from geocbf_gym.envs.vector import ManifoldSafetyVectorEnv

__all__ = [
    "SCENARIO_NAMES",
    "Disturbance",
    "FreeFlyerEnv",
    "FreeFlyerVectorEnv",
    "Gains",
    "ManifoldSafetyEnv",
    "ManifoldSafetyVectorEnv",
    "Pendulum3DEnv",
    "Pendulum3DVectorEnv",
    "PointMass3DEnv",
    "PointMass3DVectorEnv",
    "SafetyGymnasiumStep",
    "SafetyGymnasiumVectorStep",
    "Scenario",
    "ScenarioFamily",
    "SphericalPendulumEnv",
    "SphericalPendulumVectorEnv",
]
