"""Pictures of an episode, in the style of the paper's figures (matplotlib, drawn off-screen).

* R³: the path of the point mass, the safety spheres at the current time (keep-in green,
  keep-out red), the current position and the reference.
* S²: the unit sphere, the path on it, and the boundary circles of the cones
  {q : 1 − q·c(t) = b(t)} (keep-in green, keep-out red, hatched on the unsafe side), the
  current point and the reference.
* SO(3): the three body axes R e_k traced on the unit sphere (red, green, blue), the reference
  axes R_d e_k (stars), and for every attitude region the circles of angle θ_b = arccos(1 − b)
  about the centre's axes R_c e_k: within a keep-in region every body axis stays inside its
  circle; a keep-out region forbids all three being inside at once.

``rgb_array`` frames are ``(height, width, 3)`` uint8 arrays of ``FRAME_SIZE``.
"""

from __future__ import annotations

import numpy as np

FRAME_SIZE = (480, 480)  # height, width in pixels
_DPI = 80
AXIS_COLOURS = ("tab:red", "tab:green", "tab:blue")


def circle_on_sphere(centre: np.ndarray, angle: float, n: int = 90) -> np.ndarray:
    """Points at geodesic angle ``angle`` from the unit vector ``centre``, shape (n, 3)."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(centre[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(centre, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(centre, e1)
    phi = np.linspace(0.0, 2.0 * np.pi, n)
    return np.cos(angle) * centre[None, :] + np.sin(angle) * (
        np.cos(phi)[:, None] * e1[None, :] + np.sin(phi)[:, None] * e2[None, :]
    )


def sphere_mesh(n: int = 24):
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, n), np.linspace(0, np.pi, n // 2))
    return np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)


def require_interactive_backend() -> None:
    """Raise RuntimeError if ``render_mode="human"`` would silently show nothing.

    Left to choose its backend, matplotlib falls back to a non-interactive one where there is no
    display, and a human-mode env would draw nothing and say nothing; the env refuses at
    construction instead.  A backend chosen explicitly (``MPLBACKEND=Agg``, ``matplotlib.use``)
    is the user's decision and is kept (the tests draw human-mode frames off-screen that way)."""
    import matplotlib

    if matplotlib.rcParams._get_backend_or_none() is not None:
        return  # chosen explicitly
    import matplotlib.pyplot as plt
    from matplotlib.backends import BackendFilter, backend_registry

    backend = plt.get_backend().lower()
    if backend in backend_registry.list_builtin(BackendFilter.NON_INTERACTIVE):
        raise RuntimeError(
            f"render_mode='human' needs a display, but matplotlib found none and fell back to {backend!r}; "
            "use render_mode='rgb_array' (and show or save the frames), or choose a backend explicitly"
        )


class Renderer:
    """Draws an env's current picture; one figure reused across frames."""

    def __init__(self, manifold: str, human: bool = False) -> None:
        self.manifold = manifold
        self.human = human
        height, width = FRAME_SIZE
        size = (width / _DPI, height / _DPI)
        if human:
            import matplotlib.pyplot as plt

            self._plt = plt
            self.figure = plt.figure(figsize=size, dpi=_DPI)
        else:
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            self.figure = Figure(figsize=size, dpi=_DPI)
            FigureCanvasAgg(self.figure)
        self.axes = self.figure.add_subplot(projection="3d")

    def draw(self, env) -> np.ndarray:
        ax = self.axes
        ax.clear()
        t = env.time
        trace = np.array(env._trace)
        getattr(self, f"_draw_{self.manifold.lower()}")(ax, env, t, trace)
        ax.set_title(f"{env.system.manifold} · {env.scenario.name} · t = {t:5.2f} s", fontsize=11)
        self.figure.canvas.draw()
        frame = np.asarray(self.figure.canvas.buffer_rgba())[..., :3].copy()
        if self.human:
            self._plt.pause(1.0 / env.metadata["render_fps"])
        return frame

    def close(self) -> None:
        if self.human:
            self._plt.close(self.figure)

    # ------------------------------------------------------------------ per manifold
    def _draw_r3(self, ax, env, t, trace):
        xs, ys, zs = sphere_mesh()
        extent = 1.0
        for region in env.scenario.regions:
            c = region.centre.sample(t).value
            r = np.sqrt(max(region.radius.sample(t).value, 0.0))
            extent = max(extent, np.abs(c).max() + r)
            if region.keep_out:
                ax.plot_surface(c[0] + r * xs, c[1] + r * ys, c[2] + r * zs, color="tab:red", alpha=0.45, linewidth=0)
            else:
                ax.plot_wireframe(
                    c[0] + r * xs, c[1] + r * ys, c[2] + r * zs, color="tab:green", alpha=0.25, linewidth=0.5
                )
        ax.plot(trace[:, 0], trace[:, 1], trace[:, 2], color="black", linewidth=1.5, label="path")
        ax.scatter(*trace[-1], color="black", s=30)
        ref = env.scenario.reference.sample(t).value
        ax.scatter(*ref, color="tab:orange", marker="*", s=120, label="reference")
        ax.set_xlim(-extent, extent)
        ax.set_ylim(-extent, extent)
        ax.set_zlim(-extent, extent)
        ax.set_box_aspect((1, 1, 1))
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_zlabel("z")
        ax.legend(loc="upper left", fontsize=8)

    def _unit_sphere(self, ax):
        xs, ys, zs = sphere_mesh()
        ax.plot_wireframe(xs, ys, zs, color="0.8", linewidth=0.4)
        ax.set_xlim(-1, 1)
        ax.set_ylim(-1, 1)
        ax.set_zlim(-1, 1)
        ax.set_box_aspect((1, 1, 1))
        ax.set_axis_off()

    def _draw_s2(self, ax, env, t, trace):
        self._unit_sphere(ax)
        for region in env.scenario.regions:
            c = region.centre.sample(t).value
            angle = np.arccos(np.clip(1.0 - region.radius.sample(t).value, -1.0, 1.0))
            colour = "tab:red" if region.keep_out else "tab:green"
            ax.plot(*circle_on_sphere(c, angle).T, color=colour, linewidth=2.0)
            # Hatch the unsafe side of the boundary: inside a keep-out cap, outside a keep-in one.
            unsafe_side = -1.0 if region.keep_out else 1.0
            for k in (1, 2, 3):
                hatch = np.clip(angle + unsafe_side * np.deg2rad(3.0 * k), 0.0, np.pi)
                ax.plot(*circle_on_sphere(c, hatch).T, color=colour, linewidth=0.8, alpha=0.5 - 0.12 * k)
        ax.plot(*trace.T, color="black", linewidth=1.5)
        ax.scatter(*trace[-1], color="black", s=30)
        ax.scatter(*env.scenario.reference.sample(t).value, color="tab:orange", marker="*", s=120)

    def _draw_so3(self, ax, env, t, trace):
        self._unit_sphere(ax)
        R_d = env.scenario.reference.sample(t).value
        for region in env.scenario.regions:
            R_c = region.centre.sample(t).value
            angle = np.arccos(np.clip(1.0 - region.radius.sample(t).value, -1.0, 1.0))
            for k, colour in enumerate(AXIS_COLOURS):
                style = "--" if region.keep_out else "-"
                ax.plot(*circle_on_sphere(R_c[:, k], angle).T, color=colour, linestyle=style, linewidth=1.2, alpha=0.7)
        for k, colour in enumerate(AXIS_COLOURS):
            axis_path = trace[:, :, k]
            ax.plot(*axis_path.T, color=colour, linewidth=1.8)
            ax.scatter(*axis_path[-1], color=colour, s=30)
            ax.scatter(*R_d[:, k], color=colour, marker="*", s=120, edgecolor="black")
