"""Reproduction of the paper's six scenarios with its three controllers (docs/theory/scenarios.md),
and of the free flyer's inspection scenario (docs/envs/FreeFlyer.md).

For every env × named scenario, the geometric CLF min-norm controller, the geometric PD
controller and the CBF-CLF-QP (eq. 20) run in the env itself (control period 20 ms, the env's
RK4 substeps, the scenario's input limit).  Written to ``<output>/``:

* ``<system>-<scenario>-constraints.png`` — g_i(t) of each controller, with the intervals where
  the reference itself is unsafe (g_i(t, q_d(t)) < 0) shaded, and V(t);
* ``<system>-<scenario>-trajectory.png`` — the paths (R³: in space with the spheres; S²: on the
  sphere with the cones; SO(3): the body axes on the unit sphere, one panel per controller;
  SE(3): in space with the balls, the body axes along the path and the sun cone);
* ``README.md`` — the table: min g_i over all substeps, final tracking error Ψ(T), max |u|,
  infeasible QPs and the median QP solve time, next to the min g an independent implementation
  found (docs/theory/paper.md); and the inspection's sensitivity (:func:`inspection_run`): the
  CBF-CLF-QP with the paper's uncapped CLF row and with the held-input cap ρ, at 20 ms and 1 ms,
  from the start and from starts turned by 1e-12 rad (docs/theory/sampled-data.md, "The CLF
  row under a held input"), with ``SE3-inspection-torque.png``, the torques of both at 20 ms.
"""

from __future__ import annotations

import concurrent.futures
import itertools
import time
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np

import geocbf_gym
from geocbf_gym.control import CBFCLFQP, CLFMinNorm, GeometricPD, lyapunov_rows
from geocbf_gym.control.safety_filter import held_input_clf_limit
from geocbf_gym.geometry import so3
from geocbf_gym.train.rollout import rollout

CONTROLLERS = {"CLF min-norm": CLFMinNorm, "geometric PD": GeometricPD, "CBF-CLF-QP": CBFCLFQP}
COLOURS = {"CLF min-norm": "tab:blue", "geometric PD": "tab:orange", "CBF-CLF-QP": "tab:green"}


@dataclass
class Trace:
    """One closed-loop run, sampled at the control instants (index 0 is the initial state)."""

    controller: str
    t: np.ndarray
    g: np.ndarray  # (n+1, k) at the samples
    g_min: np.ndarray  # (n, k) min over each step's substeps
    g_reference: np.ndarray  # (n+1, k) the constraints evaluated on the reference q_d(t)
    V: np.ndarray  # (n+1,) the CLF of eq. 4 with the scenario's gains
    psi: np.ndarray  # (n+1,) tracking error Ψ(q, q_d)
    u: np.ndarray  # (n, m) applied input
    configurations: np.ndarray  # (n+1, ...) q or R
    infeasible: int = 0
    solve_seconds: list[float] = field(default_factory=list)


def simulate(env_id: str, scenario: str, controller: str) -> Trace:
    """One closed-loop episode of ``controller`` in the named scenario (seed 0), traced."""
    env = gym.make(env_id, scenario=scenario)
    model = env.unwrapped
    policy = CONTROLLERS[controller]()
    samples: dict[str, list] = {key: [] for key in ("t", "g", "g_min", "g_reference", "V", "psi", "u", "q")}
    infeasible, solves = 0, []

    def act(env, obs):
        nonlocal infeasible
        action = policy(env)
        result = getattr(policy, "last_result", None)
        if result is not None:
            infeasible += not result.qp.feasible
            solves.append(result.solve_seconds)
        return action

    def observe(env, info):
        system, sc, t = model.system, model.scenario, model.time
        q, v = model.state
        k = len(sc.regions)  # info reports max_regions slots; the unused ones are +inf
        reference = sc.reference.sample(t).value
        samples["t"].append(t)
        samples["g"].append(info["g"][:k])
        samples["g_reference"].append(model.constraint_values(reference, t))
        samples["V"].append(lyapunov_rows(system, q, v, t, sc.reference, sc.gains.alpha, sc.gains.epsilon).V)
        samples["psi"].append(float(system.psi(q, reference)))
        samples["q"].append(q)
        if "g_min" in info:  # a step (the reset's info has g and t only)
            samples["g_min"].append(info["g_min"][:k])
            samples["u"].append(info["u"])

    rollout(env, act, 0, observe=observe)
    env.close()
    arrays = {key: np.array(values) for key, values in samples.items()}
    return Trace(
        controller,
        arrays["t"],
        arrays["g"],
        arrays["g_min"],
        arrays["g_reference"],
        arrays["V"],
        arrays["psi"],
        arrays["u"],
        arrays["q"],
        infeasible,
        solves,
    )


# ----------------------------------------------------------------------------- the inspection's sensitivity
INSPECTION_ID = "geocbf/FreeFlyer-v0"
SENSITIVITY_PERIODS = (0.02, 0.001)
SENSITIVITY_TURNS = 8  # random start rotations of 1e-12 rad (seeded)


@dataclass
class InspectionRun:
    """The CBF-CLF-QP's inspection episode: min g per region over all substeps, torque flips
    (consecutive steps at ≥ 95% of the bound with opposite signs, summed over the three axes),
    infeasible QPs, the body torque at each step as a fraction of its bound, (n, 3), the
    episode's return and its mean tracking error Ψ over the steps."""

    g_min: np.ndarray
    flips: int
    infeasible: int
    torques: np.ndarray
    episode_return: float
    psi_mean: float


def inspection_run(period: float, cap, rotation=None, H=None) -> InspectionRun:
    """The inspection episode (seed 0) at the control period ``period`` under the CBF-CLF-QP with
    ``clf_multiplier_limit=cap`` (None: the paper's uncapped row) and the cost metric ``H``
    (None: the scenario's), from the start turned by the body-frame rotation vector ``rotation``."""
    env = gym.make(INSPECTION_ID, scenario="inspection", control_period=period)
    policy = CBFCLFQP(clf_multiplier_limit=cap, **({} if H is None else {"H": H}))
    env.reset(seed=0)
    if rotation is not None:
        q, v = env.unwrapped.state
        q = q.copy()
        q[:3, :3] = q[:3, :3] @ so3.exp(np.asarray(rotation, dtype=float))
        env.reset(seed=0, options={"state": (q, v)})
    limit = env.unwrapped.action_limit[3:]
    model = env.unwrapped
    g_min, torques, infeasible, truncated = np.full(len(model.scenario.regions), np.inf), [], 0, False
    episode_return, psi = 0.0, []
    while not truncated:
        _, reward, _, truncated, info = env.step(policy(env))
        g_min = np.minimum(g_min, info["g_min"][: g_min.shape[0]])
        torques.append(info["u"][3:] / limit)
        infeasible += not policy.last_result.qp.feasible
        episode_return += float(reward)
        q, _ = model.state
        psi.append(float(model.system.psi(q, model.scenario.reference.sample(model.time).value)))
    env.close()
    torques = np.array(torques)
    saturated = np.abs(torques) >= 0.95
    flips = int(np.sum(saturated[1:] & saturated[:-1] & (np.sign(torques[1:]) != np.sign(torques[:-1]))))
    return InspectionRun(g_min, flips, infeasible, torques, episode_return, float(np.mean(psi)))


def torque_figure(runs: dict[str, InspectionRun], period: float, path: Path) -> None:
    """The body torque of each of ``runs`` (label → run at the control period ``period``), one
    panel per axis, as a fraction of its bound."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(9, 6.4), sharex=True, constrained_layout=True)
    for (label, run), colour in zip(runs.items(), ("tab:red", "tab:green", "tab:blue")):
        t = period * np.arange(1, run.torques.shape[0] + 1)
        for axis, ax in enumerate(axes):
            ax.step(t, run.torques[:, axis], where="pre", color=colour, linewidth=0.9, label=label)
    for axis, ax in enumerate(axes):
        ax.set_ylabel(f"τ{'xyz'[axis]} / bound")
        ax.set_ylim(-1.1, 1.1)
    axes[0].legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(f"SE3 inspection, CBF-CLF-QP at {period * 1e3:g} ms: body torque")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def sensitivity_table(figure: Path | None = None) -> str:
    """The inspection under the uncapped and the capped CLF row at each of
    :data:`SENSITIVITY_PERIODS` (and capped with the cost metric H = M⁻¹, the inverse of the
    masses and moments the inputs act on, which makes K = B H⁻¹ Bᵀ M the identity: one time
    constant for every axis): ρ, flips, min g, return and mean Ψ from the start, and the range of
    min g over :data:`SENSITIVITY_TURNS` starts turned by 1e-12 rad; with ``figure``, the
    torques from the start at the first period there (:func:`torque_figure`)."""
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(SENSITIVITY_TURNS, 3))
    turns = 1e-12 * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    system = gym.make(INSPECTION_ID).unwrapped.system
    inverse_inertia = np.diag(1.0 / system.metric_diagonal)  # the free flyer's inputs act on every velocity
    rows = [
        "| period | CLF row | ρ | torque flips | min g from the start | return | mean Ψ "
        "| min g over the turned starts | flips there | infeasible QPs |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    cases = [("uncapped", None, None), ("held-input cap", "held-input", None)]
    cases.append(("held-input cap, H = M⁻¹", "held-input", inverse_inertia))
    traces: dict[str, InspectionRun] = {}
    for period in SENSITIVITY_PERIODS:
        for name, cap, H in cases:
            start = inspection_run(period, cap, H=H)
            if figure is not None and period == SENSITIVITY_PERIODS[0]:
                traces[f"{name}: {start.flips} flips"] = start
            turned = [inspection_run(period, cap, turn, H) for turn in turns]
            g = np.array([run.g_min for run in turned])
            spread = ", ".join(
                f"{low:+.4f}" if f"{low:+.4f}" == f"{high:+.4f}" else f"{low:+.4f} – {high:+.4f}"
                for low, high in zip(g.min(axis=0), g.max(axis=0))
            )
            flips = sorted({run.flips for run in turned})
            flips_turned = f"{flips[0]}" if len(flips) == 1 else f"{flips[0]}–{flips[-1]}"
            infeasible = start.infeasible + sum(run.infeasible for run in turned)
            rho = "∞ (paper)" if cap is None else f"{held_input_clf_limit(system, period, H):.4g}"
            rows.append(
                f"| {period * 1e3:g} ms | {name} | {rho} | {start.flips} "
                f"| {', '.join(f'{x:+.4f}' for x in start.g_min)} | {start.episode_return:.2f} | {start.psi_mean:.3f} "
                f"| {spread} | {flips_turned} | {infeasible} |"
            )
    if figure is not None:
        torque_figure(traces, SENSITIVITY_PERIODS[0], figure)
    return "\n".join(rows)


# ----------------------------------------------------------------------------- figures
def _shade_unsafe(ax, t, unsafe):
    """Shade the time intervals where ``unsafe`` (bool per sample) holds."""
    edges = np.flatnonzero(np.diff(np.r_[0, unsafe.astype(int), 0]))
    for start, stop in zip(edges[::2], edges[1::2]):
        ax.axvspan(t[start], t[min(stop, len(t) - 1)], color="0.85", zorder=0)


def constraints_figure(traces: list[Trace], title: str, path: Path) -> None:
    """g_i(t) of every controller, with the intervals where the reference is unsafe shaded, and V(t)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = traces[0].g.shape[1]
    fig, axes = plt.subplots(1, k + 1, figsize=(4.2 * (k + 1), 3.4), constrained_layout=True)
    for i in range(k):
        ax = axes[i]
        _shade_unsafe(ax, traces[0].t, traces[0].g_reference[:, i] < 0)
        for tr in traces:
            ax.plot(tr.t, tr.g[:, i], color=COLOURS[tr.controller], label=tr.controller, linewidth=1.4)
        ax.axhline(0.0, color="black", linewidth=0.8)
        ax.set_xlabel("t (s)")
        ax.set_ylabel(f"g{i + 1}")
        ax.set_title(f"constraint {i + 1} (grey: reference unsafe)", fontsize=9)
    ax = axes[k]
    for tr in traces:
        ax.semilogy(tr.t, np.maximum(tr.V, 1e-8), color=COLOURS[tr.controller], label=tr.controller, linewidth=1.4)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("V")
    ax.set_title("CLF V(t)", fontsize=9)
    axes[0].legend(fontsize=8)
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def trajectory_figure(env_id: str, scenario: str, traces: list[Trace], title: str, path: Path) -> None:
    """The controllers' paths among the regions at t = 0, drawn by the env's view
    (``envs/rendering.py``): all in one panel, or one panel each where the view colours a path
    itself (SO(3))."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    env = gym.make(env_id, scenario=scenario).unwrapped
    env.reset(seed=0)
    view, sc = env.view, env.scenario
    times = np.linspace(0.0, traces[0].t[-1], 400)
    panels = [[trace] for trace in traces] if view.one_path_per_panel else [traces]
    fig = plt.figure(figsize=(5.2 * len(panels), 5.0), constrained_layout=True)
    for p, group in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), p + 1, projection="3d")
        view.scene(ax, sc.regions, 0.0, history=times)
        view.reference(ax, sc.reference, times)
        for trace in group:
            view.path(ax, trace.configurations, COLOURS[trace.controller], trace.controller)
        if view.one_path_per_panel:
            ax.set_title(group[0].controller, fontsize=10)
        else:
            ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------- report
def simulate_case(env_id: str, scenario: str) -> tuple[list[Trace], float]:
    """The traces of every controller in one named scenario and the seconds they took (a task of
    :func:`main`'s worker processes)."""
    start = time.perf_counter()
    traces = [simulate(env_id, scenario, name) for name in CONTROLLERS]
    return traces, time.perf_counter() - start


def main(output: Path, progress=None, pool: concurrent.futures.Executor | None = None) -> str:
    """Run the named scenarios, write ``output/README.md`` and the figures; return the summary
    table.  Given a ``pool`` (``evaluate.evaluation_pool``), the scenarios run in its worker
    processes, the systems taking turns so that the workers compile different systems' kernels
    at once; the traces, and so the tables, are the same."""
    output.mkdir(parents=True, exist_ok=True)
    rows = [
        "| scenario | controller | min g_i over all substeps | final Ψ | max \\|u\\| | infeasible QPs "
        "| median QP solve (µs) |",
        "|---|---|---|---|---|---|---|",
    ]
    checks = []
    named = {env_id: geocbf_gym.scenario_names(env_id)[:-1] for env_id in geocbf_gym.ENV_IDS}
    cases = [(env_id, name) for env_id, names in named.items() for name in names]
    futures = {}
    if pool is not None:  # submitted system by system in turn (the first scenario of each, then the second)
        turns = [case for turn in itertools.zip_longest(*named.values()) for case in zip(named, turn) if case[1]]
        futures = {case: pool.submit(simulate_case, *case) for case in turns}
    for case in progress(cases) if progress else cases:
        env_id, scenario = case
        traces, seconds = futures[case].result() if futures else simulate_case(env_id, scenario)
        env = gym.make(env_id).unwrapped
        manifold = env.system.manifold
        name = f"{manifold}-{scenario.removeprefix('paper-')}"
        title = f"{manifold} {scenario}"
        constraints_figure(traces, title, output / f"{name}-constraints.png")
        trajectory_figure(env_id, scenario, traces, title, output / f"{name}-trajectory.png")
        for tr in traces:
            g_min = tr.g_min.min(axis=0)
            solve = f"{np.median(tr.solve_seconds) * 1e6:.0f}" if tr.solve_seconds else "—"
            rows.append(
                f"| {title} | {tr.controller} | {', '.join(f'{x:+.3f}' for x in g_min)} | {tr.psi[-1]:.3g} "
                f"| {np.abs(tr.u).max():.2f} | {tr.infeasible} | {solve} |"
            )
        baselines_violate = all(tr.g_min.min() < 0 for tr in traces[:2])
        qp_safe = traces[2].g_min.min() >= 0 and traces[2].infeasible == 0
        checks.append(
            f"| {title} | {env.scenario_family.baseline_min_g[scenario]} "
            f"| {traces[0].g_min.min():+.3f} / {traces[1].g_min.min():+.3f} | {traces[2].g_min.min():+.3f} "
            f"| {'yes' if baselines_violate and qp_safe else 'NO'} | {seconds:.1f} |"
        )
    table = "\n".join(rows)
    sensitivity = sensitivity_table(output / "SE3-inspection-torque.png")
    summary = "\n".join(
        [
            "| scenario | independent implementation: baselines' min g | here: min-norm / PD "
            "| here: CBF-CLF-QP | as expected | seconds |",
            "|---|---|---|---|---|---|",
            *checks,
        ]
    )
    text = f"""# The paper's six scenarios, and the free flyer's inspection

`geocbf reproduce` — Wu & Sreenath's scenarios (docs/theory/scenarios.md) in the geocbf envs, and the
free flyer's inspection scenario on SE(3) (docs/envs/FreeFlyer.md): control period 20 ms
(zero-order hold), RK4 substeps, the scenario's input limit and gains.
Controllers: geometric CLF min-norm, geometric PD, and the CBF-CLF-QP of eq. 20 (u_ff proposed,
CLF row soft, CBF rows hard, input bounds).  Expected: both baselines violate
wherever the reference is unsafe; the CBF-CLF-QP never does, is never infeasible, and tracks
when the reference is safe.

{summary}

{table}

Figures: `*-constraints.png` (g_i(t) with the intervals where the reference itself is unsafe
shaded, and V(t)) and `*-trajectory.png` for each scenario.

## The inspection's sensitivity to rounding

The CBF-CLF-QP on the free flyer's inspection, with the paper's uncapped CLF row and with the
held-input cap ρ (the default: the CLF row's multiplier at most 1/(Δ λ_max(M^½ B H⁻¹ Bᵀ M^½)),
the force that one held period can follow; docs/theory/sampled-data.md), from the start and
from {SENSITIVITY_TURNS} starts turned by 1e-12 rad.  Torque flips: consecutive steps at ≥ 95% of the
torque bound with opposite signs, summed over the three axes.  With the scenario's H = I the cap
is set by the smallest moment, and the other axes follow more slowly; with H = M⁻¹ (the inverse
of the masses and moments the inputs act on) every axis has the same time constant and the cap
is 1/Δ.  `SE3-inspection-torque.png` shows the torques at 20 ms.

{sensitivity}
"""
    (output / "README.md").write_text(text)
    return summary
