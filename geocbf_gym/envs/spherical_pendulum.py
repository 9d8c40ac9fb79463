"""``geocbf/SphericalPendulum-v0``: a spherical pendulum on S² between two cones."""

from __future__ import annotations

import numpy as np

from geocbf_gym.envs.base import ManifoldSafetyEnv
from geocbf_gym.envs.rendering import (
    KEEP_IN_COLOUR,
    KEEP_OUT_COLOUR,
    PointView,
    cap_angle,
    cap_mesh,
    circle_on_sphere,
)
from geocbf_gym.envs.scenarios.spherical_pendulum import SCENARIOS
from geocbf_gym.envs.vector import ManifoldSafetyVectorEnv
from geocbf_gym.systems import SphericalPendulum

__all__ = ["SphericalPendulumEnv", "SphericalPendulumVectorEnv"]


class SphereView(PointView):
    """The pendulum's path on the unit sphere and the caps {q : 1 − q·c(t) ≤ b(t)}: each
    boundary circle (green for keep-in, red for keep-out), and the forbidden side of it shaded
    red (the cap of a keep-out region, the rest of the sphere for a keep-in one), so the allowed
    band is the part left unshaded."""

    unit_sphere = True

    def region(self, ax, region, t, history):
        c, angle = region.centre.sample(t).value, cap_angle(region.radius.sample(t).value)
        colour = KEEP_OUT_COLOUR if region.keep_out else KEEP_IN_COLOUR
        ax.plot(*circle_on_sphere(c, angle).T, color=colour, linewidth=2.0)
        forbidden = cap_mesh(c, 0.0, angle) if region.keep_out else cap_mesh(c, angle, np.pi)
        ax.plot_surface(*forbidden.transpose(2, 0, 1), color=KEEP_OUT_COLOUR, alpha=0.18, linewidth=0, shade=False)

    def legend(self, regions, t):
        """The path and the reference, the boundary colours, and the shading of the forbidden side."""
        from matplotlib.lines import Line2D
        from matplotlib.patches import Patch

        handles = super().legend([], t)
        if any(not region.keep_out for region in regions):
            handles.append(Line2D([], [], color=KEEP_IN_COLOUR, linewidth=2, label="keep-in cap boundary"))
        if any(region.keep_out for region in regions):
            handles.append(Line2D([], [], color=KEEP_OUT_COLOUR, linewidth=2, label="keep-out cap boundary"))
        handles.append(Patch(facecolor=KEEP_OUT_COLOUR, alpha=0.3, label="forbidden (shaded)"))
        return handles


class SphericalPendulumEnv(ManifoldSafetyEnv):
    """
    ## Description

    A unit spherical pendulum q ∈ S² driven by a normalised input, q̈ = −|q̇|² q + P_q u
    (docs/theory/systems.md).  It should track a reference curve q_d(t) on the sphere while staying in
    the safe set of (moving) caps: g_i = s_i (b_i(t) − 1 + q·c_i(t)) ≥ 0.  In the paper
    scenarios the safe set is the band between two cones about c (15°–45° from +z).

    ## Action Space

    `Box(-1, 1, (3,), float32)`, scaled to `u = 20 · a` per component; only the part of u
    tangent to the sphere acts.

    | Num | Action | Min | Max |
    |-----|--------|-----|-----|
    | 0   | u_x    | -1  | 1   |
    | 1   | u_y    | -1  | 1   |
    | 2   | u_z    | -1  | 1   |

    ## Observation Space

    `Box(-inf, inf, (53,), float32)`: q (3), q̇ (3), q_d (3), q̇_d (3), Ψ, e_q, e_v (7), then for
    each of 3 region slots c_i (3), ċ_i (3), b_i, ḃ_i, s_i, active, g_i, and t/T (see
    `envs/base.py`; points of S² are bounded by ±1, "inf" is float32's largest value).

    ## Rewards

    `−((1 − q·q_d) + 0.1 |e_v|² + 0.01 |a|²) · Δ` per step, e_v = q̇ − (q_d × q̇_d) × q.

    ## Starting State

    At rest at polar angle 0.45, azimuth −0.3 (`paper-static`) or at
    [−sin(π/5 − π/6), 0, cos(π/5 − π/6)] (`paper-moving`); `random`: strictly safe, at rest.

    ## Episode End

    Truncation at the horizon (20 s; 48 s for `paper-moving`).  Termination only on a violation
    with `terminate_on_violation=True`.

    ## Arguments

    ```python
    env = gym.make("geocbf/SphericalPendulum-v0", scenario="paper-moving")
    ```

    `scenario`, `control_period` (0.02 s), `substeps` (2), `terminate_on_violation`, `render_mode`,
    `disturbance` (a `Disturbance`) and `model_scale` (1.0): a plant that differs from the shield's
    model ([sampled-data safety](../theory/sampled-data.md#disturbances-and-model-error)).

    ## Version History

    * v0: initial version.
    """

    default_substeps = 2
    scenario_family = SCENARIOS
    view = SphereView()

    def _make_system(self) -> SphericalPendulum:
        return SphericalPendulum()


class SphericalPendulumVectorEnv(ManifoldSafetyVectorEnv):
    """N sub-envs of :class:`SphericalPendulumEnv` on one batch axis (``envs/vector.py``)::

    envs = gym.make_vec("geocbf/SphericalPendulum-v0", num_envs=1024, vectorization_mode="vector_entry_point")
    """

    single_env_class = SphericalPendulumEnv
