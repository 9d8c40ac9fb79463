"""``geocbf/Pendulum3D-v0``: a 3D rigid-body pendulum on SO(3) with attitude constraints."""

from __future__ import annotations

import numpy as np

from geocbf_gym.envs.base import ManifoldSafetyEnv
from geocbf_gym.envs.rendering import (
    AXIS_COLOURS,
    KEEP_IN_COLOUR,
    KEEP_OUT_COLOUR,
    SceneView,
    cap_angle,
    circle_on_sphere,
    draw_unit_sphere,
)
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

    def now(self, ax, regions, configuration, reference, t):
        """The attitudes themselves, as boxes at the sphere's centre: the body (grey, its axes
        drawn out to their points on the sphere), the reference (orange outline) and each
        region's centre attitude R_c(t) (red for keep-out, green outline for keep-in).  A region
        bounds the angle of the rotation from the body's box to its centre's box."""
        draw_box(ax, configuration, face="0.6", edge="black", alpha=0.45)
        for k, colour in enumerate(AXIS_COLOURS):
            ax.plot(*np.array([np.zeros(3), configuration[:, k]]).T, color=colour, linewidth=2.0)
        draw_box(ax, reference.sample(t).value, face="none", edge="tab:orange")
        for region in regions:
            if region.keep_out:
                draw_box(ax, region.centre.sample(t).value, face=KEEP_OUT_COLOUR, edge=KEEP_OUT_COLOUR, alpha=0.25)
            else:
                draw_box(ax, region.centre.sample(t).value, face="none", edge=KEEP_IN_COLOUR)

    def legend(self, regions, t):
        """The body's axes and box, the reference's stars and box, and for each region the angle
        the body must keep from its centre's box (the circles: that angle about each of the
        centre's axes, solid for keep-in, dashed for keep-out)."""
        from matplotlib.lines import Line2D
        from matplotlib.patches import Patch

        handles = [
            Patch(facecolor="0.6", edgecolor="black", label="body; axes x, y, z red, green, blue"),
            Patch(facecolor="none", edgecolor="tab:orange", label="reference (its axes: stars)"),
        ]
        for slot, region in enumerate(regions):
            degrees = np.degrees(cap_angle(region.radius.sample(t).value))
            if region.keep_out:
                label, patch = (
                    f"keep-out {slot + 1}: stay over {degrees:.0f}° from red box",
                    dict(facecolor=KEEP_OUT_COLOUR, alpha=0.4),
                )
            else:
                label, patch = (
                    f"keep-in {slot + 1}: stay within {degrees:.0f}° of green box",
                    dict(facecolor="none", edgecolor=KEEP_IN_COLOUR),
                )
            handles.append(Patch(label=label, **patch))
        handles.append(Line2D([], [], color="0.4", linestyle="--", label="region circles: - keep-in, -- keep-out"))
        return handles


# Half-lengths (body x, y, z) of the box that shows an attitude: three different sides, so that
# every axis can be told apart.
_BOX = np.array([0.5, 0.32, 0.14])


def draw_box(ax, R: np.ndarray, face, edge, alpha: float = 1.0) -> None:
    """A box of half-lengths ``_BOX`` at the origin, rotated by the attitude R."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    corners = (signs * _BOX) @ R.T
    faces = [[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]]
    ax.add_collection3d(
        Poly3DCollection([corners[f] for f in faces], facecolors=face, edgecolors=edge, linewidths=0.8, alpha=alpha)
    )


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

    `scenario`, `control_period` (0.02 s), `substeps` (2), `terminate_on_violation`, `render_mode`,
    `disturbance` (a `Disturbance`) and `model_scale` (1.0): a plant that differs from the shield's
    model ([sampled-data safety](../theory/sampled-data.md#disturbances-and-model-error)).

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
