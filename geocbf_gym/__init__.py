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

#: The envs of the paper's three systems (scenarios "paper-static", "paper-moving", "random").
PAPER_ENV_IDS = ("geocbf/PointMass3D-v0", "geocbf/SphericalPendulum-v0", "geocbf/Pendulum3D-v0")
#: Every env: the paper's and the free flyer on SE(3) (scenarios "inspection", "random").
ENV_IDS = (*PAPER_ENV_IDS, "geocbf/FreeFlyer-v0")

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
register(
    id=ENV_IDS[3],
    entry_point="geocbf_gym.envs.free_flyer:FreeFlyerEnv",
    vector_entry_point="geocbf_gym.envs.free_flyer:FreeFlyerVectorEnv",
)


def scenario_names(env_id: str) -> tuple[str, ...]:
    """The scenario names ``env_id`` accepts, without making the env: its family's named
    scenarios (the paper's two; the free flyer's ``"inspection"``), then ``"random"``."""
    from gymnasium import spec
    from gymnasium.envs.registration import load_env_creator

    return load_env_creator(spec(env_id).entry_point).scenario_family.names


__all__ = ["ENV_IDS", "PAPER_ENV_IDS", "__version__", "scenario_names"]
