"""``geocbf/FreeFlyer-v0``: a free-flying rigid body on SE(3) among position and attitude regions."""

from __future__ import annotations

import numpy as np

from geocbf_gym.envs.base import ManifoldSafetyEnv
from geocbf_gym.envs.rendering import AXIS_COLOURS, SceneView, cap_angle, draw_ball, space_axes
from geocbf_gym.envs.scenarios.free_flyer import SCENARIOS
from geocbf_gym.envs.vector import ManifoldSafetyVectorEnv
from geocbf_gym.systems.free_flyer import ATTITUDE, POSITION, FreeFlyer

__all__ = ["FreeFlyerEnv", "FreeFlyerVectorEnv"]

_AXES_ALONG_PATH = 8  # body frames drawn along a path
_AXIS_LENGTH = 0.6  # m


class PoseView(SceneView):
    """A pose's path in space among the position balls (keep-in a green wireframe, keep-out solid
    red, a moving centre's path dotted over ``history``), the body axes R e_k (red, green, blue)
    drawn at intervals along the path, and each attitude keep-out ball read through the body's
    x axis (the inspection's sensor): the direction R_c e_x as an arrow with the cone of angle
    arccos(1 − b) about it, drawn at the body's current (or last) position.  The body's x axis
    inside the cone is the warning sign; the region itself bounds the whole attitude."""

    one_path_per_panel = False

    def __init__(self) -> None:
        self._attitude_regions: list = []
        self._time = 0.0

    def scene(self, ax, regions, t, history=None):
        """The position regions at ``t``; the attitude ones are kept for :meth:`path`."""
        self._attitude_regions = [region for region in regions if region.error == ATTITUDE]
        self._time = t
        balls = [draw_ball(ax, region, t, history) for region in regions if region.error == POSITION]
        space_axes(ax, max([1.0, *balls]))

    def path(self, ax, configurations, colour, label=None, current=False):
        """The positions of the poses, their body axes at intervals, and the attitude cones at the end."""
        poses = np.asarray(configurations)
        positions = poses[:, :3, 3]
        ax.plot(*positions.T, color=colour, linewidth=1.5, label=label)
        step = max(1, len(poses) // _AXES_ALONG_PATH)
        for pose in (*poses[::step], poses[-1]) if len(poses) > 1 else poses:
            for k, axis_colour in enumerate(AXIS_COLOURS):
                ax.quiver(*pose[:3, 3], *(_AXIS_LENGTH * pose[:3, k]), color=axis_colour, linewidth=1.0)
        if current:
            ax.scatter(*positions[-1], color=colour, s=30)
        for region in self._attitude_regions:
            self._cone(ax, positions[-1], region)

    def reference(self, ax, reference, times):
        """The reference positions: a star at a single time, a dashed path over several."""
        points = np.array([reference.sample(t).value[:3, 3] for t in times])
        if len(points) == 1:
            ax.scatter(*points[0], color="tab:orange", marker="*", s=120, label="reference")
        else:
            ax.plot(*points.T, color="black", linestyle="--", linewidth=1.0, label="reference")

    def region_name(self, region, slot):
        """:class:`SceneView`'s name, with what the region bounds (the position or the attitude)."""
        return f"{super().region_name(region, slot)} ({'attitude' if region.error == ATTITUDE else 'position'})"

    def legend(self, regions, t):
        """:class:`SceneView`'s entries for the position balls, the body axes, and the cone of an
        attitude keep-out region."""
        from matplotlib.lines import Line2D

        positions = [region for region in regions if region.error == POSITION]
        handles = super().legend(positions, t)
        handles.append(Line2D([], [], color=AXIS_COLOURS[0], label="body axes x, y, z (red, green, blue)"))
        if any(region.error == ATTITUDE for region in regions):
            cone = "attitude keep-out: x axis out of the cone"
            handles.append(Line2D([], [], color="goldenrod", linestyle="--", label=cone))
        return handles

    def _cone(self, ax, apex, region) -> None:
        direction = region.centre.sample(self._time).value[:, 0]  # R_c e_x
        angle = cap_angle(region.radius.sample(self._time).value)
        length = 1.5
        helper = np.array([1.0, 0.0, 0.0]) if abs(direction[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = np.cross(direction, helper)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(direction, e1)
        phi = np.linspace(0.0, 2.0 * np.pi, 40)
        rim = apex + length * (
            np.cos(angle) * direction + np.sin(angle) * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
        )
        style = "--" if region.keep_out else "-"
        ax.plot(*rim.T, color="goldenrod", linestyle=style, linewidth=1.0)
        for i in range(0, len(phi), 10):
            ax.plot(*np.array([apex, rim[i]]).T, color="goldenrod", linestyle=style, linewidth=0.6)
        ax.quiver(*apex, *(1.2 * length * direction), color="goldenrod", linewidth=2.0)


class FreeFlyerEnv(ManifoldSafetyEnv):
    """
    ## Description

    A rigid body (m = 2.5 kg, J = diag(0.1, 0.2, 0.5)) flies freely under a body-frame force
    and a body torque: ṗ = v, m v̇ = R f, Ṙ = R hat(Ω), J Ω̇ = JΩ × Ω + τ (docs/theory/systems.md).
    It should track a reference pose (p_d(t), R_d(t)) while keeping position constraints
    g = s (b − |p − c(t)|²) ≥ 0 (a target to stay clear of, a keep-in ball, moving debris) and
    attitude constraints g = s (b − ½ tr(I − R_c(t)ᵀR)) ≥ 0 (a sensor that must not face the sun).
    The thrust acts in the body frame, so every position constraint depends on the attitude.

    ## Action Space

    `Box(-1, 1, (6,), float32)`, scaled to the body-frame force `f = 30 · a[:3]` N and torque
    `τ = 4 · a[3:]` N·m (`info["u"]` is (f, τ) as applied).

    | Num | Action         | Min | Max |
    |-----|----------------|-----|-----|
    | 0   | force, body x  | -1  | 1   |
    | 1   | force, body y  | -1  | 1   |
    | 2   | force, body z  | -1  | 1   |
    | 3   | torque, body x | -1  | 1   |
    | 4   | torque, body y | -1  | 1   |
    | 5   | torque, body z | -1  | 1   |

    ## Observation Space

    `Box(-inf, inf, (166,), float32)`: the pose (16, the 4×4 matrix row-major), (v, Ω) (6), the
    reference pose (16) and its rate (ṗ_d, Ω_d) (6), Ψ, e_q, e_v (13), then for each of 4 region
    slots the centre (16: a position centre's 3 or an attitude centre's 9 entries, zero-padded),
    its rate (6, padded likewise), b_i, ḃ_i, s_i, active, g_i, and t/T (see `envs/base.py`;
    "inf" is float32's largest value).

    ## Rewards

    `−(Ψ + 0.1 |e_v|² + 0.01 |a|²) · Δ` per step, with the pose error
    Ψ = |p − p_d|² + 0.4 · ½ tr(I − R_dᵀR) and e_v = (v − ṗ_d, Ω − RᵀR_d Ω_d).

    ## Starting State

    `inspection`: p = p_d(0) + [0, 0.2, 0], R = R_d(0), at rest; `random`: strictly safe, at
    rest, near the reference's start.

    ## Episode End

    Truncation at the horizon (20 s).  Termination only on a violation with
    `terminate_on_violation=True`.

    ## Arguments

    ```python
    env = gym.make("geocbf/FreeFlyer-v0", scenario="inspection")
    ```

    `scenario` (`"inspection"`, `"random"` or a `Scenario`), `control_period` (0.02 s),
    `substeps` (2), `terminate_on_violation`, `render_mode`,
    `disturbance` (a `Disturbance`) and `model_scale` (1.0): a plant that differs from the shield's
    model ([sampled-data safety](../theory/sampled-data.md#disturbances-and-model-error)).

    ## Version History

    * v0: initial version.
    """

    max_regions = 4
    default_substeps = 2
    scenario_family = SCENARIOS
    view = PoseView()

    def _make_system(self) -> FreeFlyer:
        return FreeFlyer()


class FreeFlyerVectorEnv(ManifoldSafetyVectorEnv):
    """N sub-envs of :class:`FreeFlyerEnv` on one batch axis (``envs/vector.py``)::

    envs = gym.make_vec("geocbf/FreeFlyer-v0", num_envs=1024, vectorization_mode="vector_entry_point")
    """

    single_env_class = FreeFlyerEnv
