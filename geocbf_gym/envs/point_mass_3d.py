"""``geocbf/PointMass3D-v0``: a point mass in R³ among spherical safety regions."""

from __future__ import annotations

from geocbf_gym.envs.base import ManifoldSafetyEnv
from geocbf_gym.envs.rendering import PointView, draw_ball, space_axes
from geocbf_gym.envs.scenarios.point_mass_3d import SCENARIOS
from geocbf_gym.envs.vector import ManifoldSafetyVectorEnv
from geocbf_gym.systems import PointMass

__all__ = ["PointMass3DEnv", "PointMass3DVectorEnv"]


class SpaceView(PointView):
    """The point mass's path in space among the safety balls at the current time
    (``rendering.draw_ball``: keep-in a green wireframe, keep-out solid red, the centres' paths
    dotted over ``history``); the legend is :class:`SceneView`'s."""

    def scene(self, ax, regions, t, history=None):
        space_axes(ax, max([1.0, *(draw_ball(ax, region, t, history) for region in regions)]))


class PointMass3DEnv(ManifoldSafetyEnv):
    """
    ## Description

    A point mass (m = 2.5 kg) moves in R³ under a force, q̈ = u/m (docs/theory/systems.md).  It should
    track a moving reference q_d(t) while staying inside a ball and outside (moving) spherical
    obstacles: g_i = s_i (b_i(t) − |q − c_i(t)|²) ≥ 0.

    ## Action Space

    `Box(-1, 1, (3,), float32)`, scaled to a force `u = action_limit · a` (30 N in every
    scenario, per component; `info["u"]` is the force applied).  Finite actions outside the
    box are clipped.

    | Num | Action  | Min | Max |
    |-----|---------|-----|-----|
    | 0   | force x | -1  | 1   |
    | 1   | force y | -1  | 1   |
    | 2   | force z | -1  | 1   |

    ## Observation Space

    `Box(-inf, inf, (53,), float32)`: q (3), q̇ (3), q_d (3), q̇_d (3), Ψ = |q − q_d|²,
    e_q = 2(q − q_d) (3), e_v = q̇ − q̇_d (3), then for each of 3 region slots c_i (3), ċ_i (3),
    b_i, ḃ_i, s_i, active, g_i, and t/T (see `envs/base.py`; "inf" is float32's largest value).

    ## Rewards

    `−(|q − q_d|² + 0.1 |q̇ − q̇_d|² + 0.01 |a|²) · Δ` per step.  `info["cost"]` is 1 on a
    violation (any g_i < 0 at any physics substep).

    ## Starting State

    `paper-static`: q = [1.5, 0, 1.6], `paper-moving`: q = [0, 0.5, 0.3], at rest (docs/theory/scenarios.md).
    `random`: drawn at rest with every g_i and h_i = γ g_i + ġ_i strictly positive.

    ## Episode End

    Truncation at the scenario horizon (20 s, 1000 steps at Δ = 0.02 s).  Termination only on a
    violation, and only with `terminate_on_violation=True`.

    ## Arguments

    ```python
    import gymnasium as gym
    import geocbf_gym

    env = gym.make("geocbf/PointMass3D-v0", scenario="paper-moving", render_mode="rgb_array")
    ```

    `scenario` ("paper-static", "paper-moving", "random" or a `Scenario`), `control_period`
    (0.02 s), `substeps` (4), `terminate_on_violation` (False), `render_mode`,
    `disturbance` (a `Disturbance`) and `model_scale` (1.0): a plant that differs from the shield's
    model ([sampled-data safety](../theory/sampled-data.md#disturbances-and-model-error)).

    ## Version History

    * v0: initial version.
    """

    # The integration is exact for q̈ = const, so substeps only set how finely violations are
    # checked; 4 per 20 ms resolves obstacles of radius 0.15 m at speeds up to several m/s.
    default_substeps = 4
    scenario_family = SCENARIOS
    view = SpaceView()

    def _make_system(self) -> PointMass:
        return PointMass()


class PointMass3DVectorEnv(ManifoldSafetyVectorEnv):
    """N sub-envs of :class:`PointMass3DEnv` on one batch axis (``envs/vector.py``)::

    envs = gym.make_vec("geocbf/PointMass3D-v0", num_envs=1024, vectorization_mode="vector_entry_point")
    """

    single_env_class = PointMass3DEnv
