"""``geocbf/Pendulum3D-v0``: a 3D rigid-body pendulum on SO(3) with attitude constraints."""

from __future__ import annotations

import numpy as np

from geocbf_gym.envs.base import ManifoldSafetyEnv
from geocbf_gym.envs.rendering import AXIS_COLOURS, SceneView, cap_angle, circle_on_sphere, draw_unit_sphere
from geocbf_gym.envs.scenarios.pendulum_3d import SCENARIOS
from geocbf_gym.envs.vector import ManifoldSafetyVectorEnv
from geocbf_gym.systems import RigidBodyPendulum

__all__ = ["Pendulum3DEnv", "Pendulum3DVectorEnv"]


class AttitudeView(SceneView):
    """An attitude R drawn as its three body axes R e_k on the unit sphere (red, green, blue),
    the reference's axes R_d e_k starred, and for every attitude region the circles of angle
    arccos(1 − b) about the centre's axes R_c e_k: within a keep-in region every body axis stays
    inside its circle (solid); a keep-out region (dashed) forbids all three inside at once."""

    one_path_per_panel = True

    def scene(self, ax, regions, t, history=None):
        draw_unit_sphere(ax)
        for region in regions:
            R_c, angle = region.centre.sample(t).value, cap_angle(region.radius.sample(t).value)
            style = "--" if region.keep_out else "-"
            for k, colour in enumerate(AXIS_COLOURS):
                ax.plot(*circle_on_sphere(R_c[:, k], angle).T, color=colour, linestyle=style, linewidth=1.2, alpha=0.7)

    def path(self, ax, configurations, colour, label=None, current=False):
        for k, axis_colour in enumerate(AXIS_COLOURS):
            axis_path = configurations[:, :, k]
            ax.plot(*axis_path.T, color=axis_colour, linewidth=1.6)
            if current:
                ax.scatter(*axis_path[-1], color=axis_colour, s=30)

    def reference(self, ax, reference, times):
        R_d = np.array([reference.sample(t).value for t in times])
        for k, colour in enumerate(AXIS_COLOURS):
            if len(times) > 1:
                ax.plot(*R_d[:, :, k].T, color=colour, linestyle=":", linewidth=0.8)
            ax.scatter(*R_d[-1, :, k], color=colour, marker="*", s=120, edgecolor="black")


class Pendulum3DEnv(ManifoldSafetyEnv):
    """
    ## Description

    A rigid body with inertia J = diag(0.1, 0.2, 0.5) turns under a body torque:
    Ṙ = R hat(Ω), J Ω̇ = JΩ × Ω + τ (docs/theory/systems.md).  It should track a reference attitude R_d(t)
    while keeping (moving) attitude constraints g_i = s_i (b_i(t) − ½ tr(I − R_c(t)ᵀ R)) ≥ 0.

    ## Action Space

    `Box(-1, 1, (3,), float32)`, scaled to a torque `τ = 4 · a` N·m per body axis.

    | Num | Action   | Min | Max |
    |-----|----------|-----|-----|
    | 0   | torque 1 | -1  | 1   |
    | 1   | torque 2 | -1  | 1   |
    | 2   | torque 3 | -1  | 1   |

    ## Observation Space

    `Box(-inf, inf, (83,), float32)`: R (9, row-major), Ω (3), R_d (9), Ω_d (3), Ψ, e_R, e_Ω (7),
    then for each of 3 region slots R_c (9), Ω_c (3), b_i, ḃ_i, s_i, active, g_i, and t/T (see
    `envs/base.py`; rotation entries are bounded by ±1, "inf" is float32's largest value).

    ## Rewards

    `−(½ tr(I − R_dᵀR) + 0.1 |e_Ω|² + 0.01 |a|²) · Δ` per step, e_Ω = Ω − RᵀR_d Ω_d.

    ## Starting State

    R = I (`paper-static`) or R = exp(hat([0, 2.2, 0])) (`paper-moving`), Ω = 0;
    `random`: strictly safe, at rest.

    ## Episode End

    Truncation at the horizon (10 s for `paper-static`, 20 s otherwise).  Termination only on
    a violation with `terminate_on_violation=True`.

    ## Arguments

    ```python
    env = gym.make("geocbf/Pendulum3D-v0", scenario="paper-static")
    ```

    `scenario`, `control_period` (0.02 s), `substeps` (2), `terminate_on_violation`, `render_mode`.

    ## Version History

    * v0: initial version.
    """

    default_substeps = 2
    scenario_family = SCENARIOS
    view = AttitudeView()

    def _make_system(self) -> RigidBodyPendulum:
        return RigidBodyPendulum()


class Pendulum3DVectorEnv(ManifoldSafetyVectorEnv):
    """N sub-envs of :class:`Pendulum3DEnv` on one batch axis (``envs/vector.py``)::

    envs = gym.make_vec("geocbf/Pendulum3D-v0", num_envs=1024, vectorization_mode="vector_entry_point")
    """

    single_env_class = Pendulum3DEnv
