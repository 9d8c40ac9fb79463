"""geocbf_gym: safe reinforcement learning on manifolds.

Importing the package registers the environments::

    import gymnasium as gym
    import geocbf_gym  # noqa: F401

    env = gym.make("geocbf/Pendulum3D-v0", scenario="paper-moving")
    envs = gym.make_vec("geocbf/Pendulum3D-v0", num_envs=64, vectorization_mode="vector_entry_point")

Layout (docs/api.md): ``geometry`` ← ``systems`` ← ``control`` ← ``shields``; ``systems`` ←
``envs``; ``train`` on top.
"""

from gymnasium.envs.registration import register

__version__ = "0.1.0"

ENV_IDS = ("geocbf/PointMass3D-v0", "geocbf/SphericalPendulum-v0", "geocbf/Pendulum3D-v0")

# No max_episode_steps: the horizon depends on the scenario (10, 20 or 48 s), so each env
# truncates itself at its scenario's horizon instead of through a fixed TimeLimit.
register(
    id=ENV_IDS[0],
    entry_point="geocbf_gym.envs.point_mass_3d:PointMass3DEnv",
    vector_entry_point="geocbf_gym.envs.point_mass_3d:PointMass3DVectorEnv",
)
register(
    id=ENV_IDS[1],
    entry_point="geocbf_gym.envs.spherical_pendulum:SphericalPendulumEnv",
    vector_entry_point="geocbf_gym.envs.spherical_pendulum:SphericalPendulumVectorEnv",
)
register(
    id=ENV_IDS[2],
    entry_point="geocbf_gym.envs.pendulum_3d:Pendulum3DEnv",
    vector_entry_point="geocbf_gym.envs.pendulum_3d:Pendulum3DVectorEnv",
)

__all__ = ["ENV_IDS", "__version__"]
