"""Pictures of an episode, in the style of the paper's figures (matplotlib, drawn off-screen).

Each env draws its scene through its ``view``, a :class:`SceneView` defined in the env's file:
the frame and the safety regions at a time, a path of configurations, and the reference.  The
env's frames (:class:`Renderer`) and the reproduction's trajectory figures
(``train/reproduce.py``) both draw through it, so a system's picture is written once.  Colours:
keep-in regions green, keep-out red, the reference orange (or starred).

``rgb_array`` frames are ``(height, width, 3)`` uint8 arrays of ``FRAME_SIZE``.
"""

from __future__ import annotations

import os
import sys

import numpy as np
from typing_extensions import override

FRAME_SIZE = (560, 480)  # height, width in pixels
_DPI = 80
AXIS_COLOURS = ("tab:red", "tab:green", "tab:blue")
# Keep-in regions and a safe status are green; keep-out regions, what is forbidden and a
# violation are red.
KEEP_IN_COLOUR, KEEP_OUT_COLOUR = "tab:green", "tab:red"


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


def cap_mesh(centre: np.ndarray, start: float, stop: float, rings: int = 12, n: int = 48) -> np.ndarray:
    """The band of the unit sphere between geodesic angles ``start`` and ``stop`` from the unit
    vector ``centre`` (a cap when ``start`` = 0 or ``stop`` = π), as (rings, n, 3) points."""
    return np.stack([circle_on_sphere(centre, angle, n) for angle in np.linspace(start, stop, rings)])


def sphere_mesh(n: int = 24):
    """The unit sphere as ``(x, y, z)`` grids of ``n`` × ``n // 2`` points, for surface plots."""
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, n), np.linspace(0, np.pi, n // 2))
    return np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)


# The backend matplotlib fell back to when this module let it choose (None: never asked).  Once
# resolved, matplotlib reports the fallback as if it had been chosen; remembering it keeps the
# answer of ``require_interactive_backend`` the same on every call.
_automatic_choice: str | None = None


def _display_present() -> bool:
    """Whether a window can open: on Linux and the BSDs an X or Wayland display (the variables
    matplotlib looks at first); macOS and Windows sessions have a desktop."""
    if sys.platform.startswith(("linux", "freebsd", "openbsd", "netbsd")):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def _chosen_backend() -> str | None:
    """The matplotlib backend the user chose (``MPLBACKEND``, ``matplotlib.use``, a matplotlibrc),
    or None where matplotlib is left to choose."""
    import matplotlib

    backend = matplotlib.rcParams._get_backend_or_none()
    if backend is None or backend.lower() == _automatic_choice:
        return None
    return backend


def human_mode_available() -> bool:
    """Whether ``render_mode="human"`` can be offered: a display is there, or the user chose a
    matplotlib backend (the user's decision, kept: the tests draw human-mode frames off-screen
    with ``MPLBACKEND=Agg``).  An env lists ``"human"`` in its ``metadata["render_modes"]``
    only then, so that checkers which build an env in every listed mode (Gymnasium's
    ``check_env``) pass on a headless machine.  Cheap: matplotlib is never imported for it (before
    matplotlib is imported, only ``MPLBACKEND`` can have chosen a backend; importing it here
    would add a quarter of a second to every env's start)."""
    if _display_present() or os.environ.get("MPLBACKEND"):
        return True
    return "matplotlib" in sys.modules and _chosen_backend() is not None


def require_interactive_backend() -> None:
    """Raise RuntimeError if ``render_mode="human"`` would silently show nothing, the same on
    every call.

    Left to choose its backend, matplotlib falls back to a non-interactive one where there is no
    display, and a human-mode env would draw nothing and say nothing; the env refuses at
    construction instead.  A backend chosen explicitly (``MPLBACKEND=Agg``, ``matplotlib.use``)
    is the user's decision and is kept (the tests draw human-mode frames off-screen that way)."""
    global _automatic_choice
    if _chosen_backend() is not None:
        return
    import matplotlib.pyplot as plt
    from matplotlib.backends import BackendFilter, backend_registry

    backend = plt.get_backend().lower()
    if backend in backend_registry.list_builtin(BackendFilter.NON_INTERACTIVE):
        _automatic_choice = backend
        raise RuntimeError(
            f"render_mode='human' needs a display, but matplotlib found none and fell back to {backend!r}; "
            "use render_mode='rgb_array' (and show or save the frames), or choose a backend explicitly"
        )


class SceneView:
    """How one system's scene is drawn on a matplotlib 3-D axes (module docstring).

    ``regions`` are :class:`~geocbf_gym.systems.SafetyRegion` objects and ``reference`` a
    :class:`~geocbf_gym.systems.MovingPoint`; configurations are arrays with a leading time axis.
    """

    #: True when a path is drawn in the view's own colours (SO(3): one per body axis), so that
    #: several paths need one panel each.
    one_path_per_panel: bool = False

    def scene(self, ax, regions, t: float, history: np.ndarray | None = None) -> None:
        """The frame and the regions at time ``t``; ``history`` (times) may show how they move."""
        raise NotImplementedError

    def path(self, ax, configurations: np.ndarray, colour: str, label: str | None = None, current=False) -> None:
        """A path of configurations; ``current`` marks its last point."""
        raise NotImplementedError

    def reference(self, ax, reference, times: np.ndarray) -> None:
        """The reference over ``times``: a marker at a single time, a dashed path over several."""
        raise NotImplementedError

    def now(self, ax, regions, configuration: np.ndarray, reference, t: float) -> None:
        """Marks a frame adds for the current instant (the figures of a whole run do not): none
        by default."""

    def region_name(self, region, slot: int) -> str:
        """A region's name in a frame's g strip: its side and its slot (1-based, as in ``info["g"]``)."""
        return f"{'keep-out' if region.keep_out else 'keep-in'} {slot + 1}"

    def legend(self, regions, t: float) -> list:
        """The frame's legend entries: what the path, the reference and each kind of region look
        like, and which side of a region is allowed."""
        from matplotlib.lines import Line2D
        from matplotlib.patches import Patch

        handles = [
            Line2D([], [], color="black", label="path"),
            Line2D([], [], color="tab:orange", marker="*", linestyle="", markersize=10, label="reference"),
        ]
        if any(not region.keep_out for region in regions):
            handles.append(Patch(facecolor="none", edgecolor=KEEP_IN_COLOUR, label="keep-in: stay inside"))
        if any(region.keep_out for region in regions):
            handles.append(Patch(facecolor=KEEP_OUT_COLOUR, alpha=0.5, label="keep-out: stay outside"))
        return handles


class PointView(SceneView):
    """A scene of points in R³ (``unit_sphere`` = False) or on the unit sphere (True): the path
    and reference are points, the regions are drawn by :meth:`region`."""

    unit_sphere: bool = False

    @override
    def scene(self, ax, regions, t, history=None):
        if self.unit_sphere:
            draw_unit_sphere(ax)
        for region in regions:
            self.region(ax, region, t, history)

    def region(self, ax, region, t, history) -> None:
        """Draw one region at time ``t`` (and, given ``history``, how it moves)."""
        raise NotImplementedError

    @override
    def path(self, ax, configurations, colour, label=None, current=False):
        ax.plot(*np.asarray(configurations).T, color=colour, linewidth=1.5, label=label)
        if current:
            ax.scatter(*configurations[-1], color=colour, s=30)

    @override
    def reference(self, ax, reference, times):
        points = np.array([reference.sample(t).value for t in times])
        if len(points) == 1:
            ax.scatter(*points[0], color="tab:orange", marker="*", s=120, label="reference")
        else:
            ax.plot(*points.T, color="black", linestyle="--", linewidth=1.0, label="reference")


def draw_unit_sphere(ax) -> None:
    """A light wireframe of the unit sphere, equal axes, no box."""
    xs, ys, zs = sphere_mesh()
    ax.plot_wireframe(xs, ys, zs, color="0.8", linewidth=0.4)
    ax.set_xlim(-1, 1)
    ax.set_ylim(-1, 1)
    ax.set_zlim(-1, 1)
    ax.set_box_aspect((1, 1, 1))
    ax.set_axis_off()


def draw_ball(ax, region, t: float, history: np.ndarray | None) -> float:
    """A position ball {|p − c(t)|² ≤ b(t)} of R³ at time ``t``: keep-in a green wireframe, keep-out
    a solid red ball with its centre's path dotted over ``history`` (times); its extent
    max |c| + r, for the axes' limits."""
    xs, ys, zs = sphere_mesh()
    c, r = region.centre.sample(t).value, np.sqrt(max(region.radius.sample(t).value, 0.0))
    surface = (c[0] + r * xs, c[1] + r * ys, c[2] + r * zs)
    if not region.keep_out:
        ax.plot_wireframe(*surface, color=KEEP_IN_COLOUR, alpha=0.45, linewidth=0.6)
    else:
        ax.plot_surface(*surface, color=KEEP_OUT_COLOUR, alpha=0.4, linewidth=0)
        if history is not None:
            centres = np.array([region.centre.sample(time).value for time in history])
            ax.plot(*centres.T, color=KEEP_OUT_COLOUR, linestyle=":", linewidth=0.8)
    return float(np.abs(c).max() + r)


def space_axes(ax, extent: float) -> None:
    """Equal x, y, z axes over [−extent, extent], labelled."""
    for axis in "xyz":
        getattr(ax, f"set_{axis}lim")(-extent, extent)
        getattr(ax, f"set_{axis}label")(axis)
    ax.set_box_aspect((1, 1, 1))


def cap_angle(b: float) -> float:
    """The angular radius arccos(1 − b) of a region {Ψ ≤ b} with Ψ = 1 − cos(angle)."""
    return float(np.arccos(np.clip(1.0 - b, -1.0, 1.0)))


class Trace:
    """What an env's frames show of the episode so far: the times, the configurations and the
    constraint values g (one row of region slots per time; +inf in unused slots)."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self.configurations: list[np.ndarray] = []
        self.g: list[np.ndarray] = []

    def start(self, t: float, configuration: np.ndarray, g: np.ndarray) -> None:
        """A new episode, at its first time."""
        self.times, self.configurations, self.g = [], [], []
        self.append(t, configuration, g)

    def append(self, t: float, configuration: np.ndarray, g: np.ndarray) -> None:
        """The state at the episode's next time."""
        self.times.append(t)
        self.configurations.append(configuration)
        self.g.append(g)


# Region line styles in the g strip, one per slot, so that two keep-out regions differ.
_SLOT_STYLES = ("-", "--", "-.", ":")


class Renderer:
    """Draws an env's current frame; one figure reused across frames.

    A frame has three parts: the scene (the env's ``view``: the regions, the path so far, the
    reference, and a legend of what each mark means, including which side of each region is
    allowed), a status line (the time, the current min g, and safe or VIOLATION in green or red,
    with a red border around a violating frame), and a strip of each region's g over the
    episode so far, below zero shaded red.  A frame takes about 0.2–0.4 s to draw (matplotlib's
    3-D axes, measured on the shipped envs): record every k-th step, not every step, for videos
    of long episodes.
    """

    def __init__(self, view: SceneView, human: bool = False) -> None:
        self.view = view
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
        self.axes = self.figure.add_axes((0.0, 0.22, 1.0, 0.69), projection="3d")
        self.strip = self.figure.add_axes((0.13, 0.055, 0.58, 0.15))

    def draw(self, env, trace: Trace) -> np.ndarray:
        """The frame of ``env`` now: its regions, the path ``trace`` so far, the reference, the
        safety status and the g strip (class docstring)."""
        ax = self.axes
        ax.clear()
        t = env.time
        regions = env.scenario.regions
        self.view.scene(ax, regions, t)
        self.view.path(ax, np.asarray(trace.configurations), "black", "path", current=True)
        self.view.reference(ax, env.scenario.reference, np.array([t]))
        self.view.now(ax, regions, trace.configurations[-1], env.scenario.reference, t)
        ax.legend(handles=self.view.legend(regions, t), loc="upper left", fontsize=7, framealpha=0.85)
        g_now = np.asarray(trace.g[-1])[: len(regions)]
        g_min = float(g_now.min()) if len(g_now) else np.inf
        violating = g_min < 0.0
        colour = KEEP_OUT_COLOUR if violating else KEEP_IN_COLOUR
        status = "VIOLATION" if violating else "safe"
        figure = self.figure
        figure.texts.clear()
        title = f"{env.system.manifold} · {env.scenario.name} · t = {t:5.2f} s"
        figure.text(0.5, 0.965, title, ha="center", fontsize=11)
        figure.text(
            0.5, 0.925, f"{status}: min g = {g_min:+.4f}", ha="center", fontsize=11, color=colour, fontweight="bold"
        )
        figure.patch.set_edgecolor(KEEP_OUT_COLOUR if violating else "white")
        figure.patch.set_linewidth(8 if violating else 0)
        self._strip(trace, regions)
        figure.canvas.draw()
        frame = np.asarray(figure.canvas.buffer_rgba())[..., :3].copy()
        if self.human:
            self._plt.pause(1.0 / env.metadata["render_fps"])
        return frame

    def _strip(self, trace: Trace, regions) -> None:
        """Each region's g over the episode so far (symmetric-log scale, so that a small
        violation shows next to a large margin), zero marked, below zero shaded red."""
        strip = self.strip
        strip.clear()
        times = np.asarray(trace.times)
        values = np.asarray(trace.g)[:, : len(regions)]
        for slot, region in enumerate(regions):
            colour = KEEP_OUT_COLOUR if region.keep_out else KEEP_IN_COLOUR
            strip.plot(
                times,
                values[:, slot],
                color=colour,
                linestyle=_SLOT_STYLES[slot % 4],
                linewidth=1.2,
                label=self.view.region_name(region, slot),
            )
        strip.axhline(0.0, color="black", linewidth=0.8)
        strip.set_yscale("symlog", linthresh=0.1)
        low, high = strip.get_ylim()
        low = min(low, -0.1)
        strip.axhspan(low, 0.0, color=KEEP_OUT_COLOUR, alpha=0.12, linewidth=0)
        strip.set_ylim(low, high)
        strip.set_xlim(times[0], max(times[-1], times[0] + 1e-9))
        strip.set_xlabel("t (s)", fontsize=8, labelpad=1)
        strip.set_ylabel("g (< 0: unsafe)", fontsize=8)
        strip.tick_params(labelsize=7)
        strip.legend(loc="upper left", bbox_to_anchor=(1.01, 1.05), fontsize=7, frameon=False)

    def close(self) -> None:
        """Close the window of a human-mode renderer."""
        if self.human:
            self._plt.close(self.figure)
