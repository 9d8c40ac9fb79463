"""``geocbf benchmark``: the performance budget (the report's first table), measured side by side in one run.

Every number that is compared is measured in the same run, and the report gives ratios (these
machines are noisy; absolute times move with the load).  Sections:

1. **One QP**: instances recorded from shielded episodes (random and adversarial proposals,
   paper and random scenarios of every env) solved by our exact solver, by cvxpy + Clarabel
   (parametrised, reused) and by quadprog (an established active-set library, when installed);
   medians, ratios and agreement.
   Our solver is timed twice: inside the compiled kernel (each instance solved 50 times in one
   kernel call, on prebuilt arrays: the fair comparison with quadprog's solve on prebuilt arrays)
   and as a whole call from Python (``qp.solve``: arrays, kernel, result object).  The same
   instances with one more row out of the box's reach time the least-violation rule.
2. **Batched QP**: the same instances drawn N at a time (N = 1, 64, 1024, 8192) and solved by
   ``qp.solve_batch`` (the same kernel per instance); time per QP and agreement with ``qp.solve``.
3. **Env step** of every env and scenario against gymnasium's Pendulum-v1 (``gym.make`` for
   both, seeded random actions), in rounds interleaved with Pendulum-v1's (as section 4).
4. **Shield cost**: shielded against unshielded step, single env and vector env (N = 1024), in
   interleaved rounds (the ratio is the median of the rounds' ratios), and what a Python call
   of the shield kernel costs above the kernel's own work.
5. **Vector env**: time per sub-env step at N = 1024 against a Pendulum-v1 step, interleaved.
6. **PPO throughput**: env steps per second of shielded against unshielded PPO training, through
   the native vector env (64 sub-envs) and through SB3's DummyVecEnv (8 envs, the default), in
   interleaved rounds.
7. **Manifold drift** after 10⁶ integrator steps (the compiled RK4 step the envs take).
8. **Start-up**: a fresh Python process imports the package, makes a shielded env and takes its
   first step: each env alone with an empty numba cache (``NUMBA_CACHE_DIR`` set to an empty
   folder: every kernel it needs compiles), all four envs with their vector shields on one
   empty cache, and one env again on that filled cache (the median of three starts); with the
   compile seconds of the slowest kernels (``benchmarks/compile_times.py`` lists them all).  On
   an empty cache the QP solver compiles in a helper process beside the first shield's
   (``systems.compilation.compile_beside``), as it does for a user.

``--quick`` shrinks every size and times only the filled-cache start (a smoke run; its numbers
are not the budget's).
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np

import geocbf_gym
from geocbf_gym.control import qp
from geocbf_gym.control.policies import filter_for
from geocbf_gym.control.qp import QPBatch, solve_batch
from geocbf_gym.control.qp.exact import batch_arrays, solve_many
from geocbf_gym.shields import CBFShield, VectorCBFShield
from geocbf_gym.shields.core import report_row
from geocbf_gym.systems import FreeFlyer, RigidBodyPendulum, SphericalPendulum
from geocbf_gym.systems.regions import region_rows
from geocbf_gym.train.rollout import rollout
from geocbf_gym.train.safety_eval import POLICIES, hostile_policy

__all__ = ["Sizes", "run"]


@dataclasses.dataclass(frozen=True)
class Sizes:
    """How much each section measures (the defaults are the budget's; ``quick`` for smoke runs)."""

    record_steps: int = 300  # shielded steps per env × scenario × policy when recording QPs
    env_steps: int = 20_000  # steps per single-env timing, over all its rounds
    vector_envs: int = 1024
    vector_steps: int = 60
    shield_rounds: int = 10  # interleaved rounds of each shielded / unshielded pair (section 4)
    batch_sizes: tuple[int, ...] = (1, 64, 1024, 8192)
    ppo_steps: int = 32_768
    drift_steps: int = 1_000_000
    cold_start: bool = True  # time start-up with empty numba caches (each compiles every kernel)

    @classmethod
    def quick(cls) -> Sizes:
        """Small sizes for a smoke run (not the budget's numbers), and no cold start."""
        return cls(20, 300, 64, 5, 3, (1, 64), 1024, 2_000, cold_start=False)


def machine() -> str:
    """CPU model, cores and the versions the numbers depend on."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import gymnasium

    versions = f"Python {platform.python_version()}, numpy {np.__version__}, gymnasium {gymnasium.__version__}"
    return f"{cpu}; {os.cpu_count()} cores; {platform.system()} {platform.release()}; {versions}"


# ----------------------------------------------------------------------------- 1, 2: the QP
def record_instances(steps: int) -> list[qp.QPProblem]:
    """QP problems the shield actually solves, captured through the solver's problem hook."""
    captured: list[qp.QPProblem] = []

    def recording(problem, _result):
        captured.append(problem)

    qp.problem_hooks.append(recording)
    try:
        for env_id in geocbf_gym.ENV_IDS:
            for scenario in geocbf_gym.scenario_names(env_id):
                for policy in POLICIES:
                    env = CBFShield(gym.make(env_id, scenario=scenario))
                    rollout(env, hostile_policy(policy, 1), 1, max_steps=steps)
    finally:
        qp.problem_hooks.remove(recording)
    return captured


def _each(f, items) -> np.ndarray:
    times = np.empty(len(items))
    for i, item in enumerate(items):
        start = time.perf_counter()
        f(item)
        times[i] = time.perf_counter() - start
    return times


def _relative(u, reference) -> float:
    return float(np.linalg.norm(u - reference) / max(1.0, np.linalg.norm(reference)))


def qp_section(problems: list[qp.QPProblem]) -> tuple[list[str], dict[str, float]]:
    exact = [qp.solve(p) for p in problems]
    active = np.array([len(r.active) > 0 for r in exact])
    for p in problems[:50]:  # build and warm every cached cvxpy problem shape
        qp.solve_cvxpy(p)
    t_ours = _kernel_times(problems)
    t_call = _each(qp.solve, problems)
    t_cvxpy = _each(qp.solve_cvxpy, problems)
    rows = [
        ("ours, inside the compiled kernel", t_ours),
        ("ours, a whole qp.solve call from Python", t_call),
        ("cvxpy + Clarabel", t_cvxpy),
    ]
    worst_cvxpy, unsolved = 0.0, 0
    for problem, mine in zip(problems, exact):
        reference, _ = qp.solve_cvxpy(problem)
        if reference is None:
            unsolved += 1
        else:
            worst_cvxpy = max(worst_cvxpy, _relative(mine.u, reference.u))
    try:
        import quadprog
    except ImportError:
        t_quadprog = None
    else:
        # quadprog's own solve on prebuilt arrays (building them in numpy costs more than the solve).
        arrays = [qp.quadprog_arrays(p) for p in problems]
        usable = [a for a in arrays if a is not None]
        t_quadprog = _each(lambda a: quadprog.solve_qp(*a), usable)
        rows.append(("quadprog (Goldfarb–Idnani in Fortran; its solve only)", t_quadprog))
        references = [qp.solve_quadprog(p) for p in problems]
        worst_quadprog = max(
            (_relative(mine.u, ref[0]) for mine, ref in zip(exact, references) if ref is not None), default=0.0
        )
        active_quadprog = np.array([act for act, a in zip(active, arrays) if a is not None])
    lines = [
        f"{len(problems)} instances recorded from shielded episodes ({active.mean():.0%} need a correction).",
        "",
        "| solver | median µs | 90th percentile µs | median µs, corrected instances | ours is faster by |",
        "|---|---|---|---|---|",
    ]
    for name, t in rows:
        corrected = t[active_quadprog] if t is t_quadprog else t[active]
        lines.append(
            f"| {name} | {np.median(t) * 1e6:.1f} | {np.percentile(t, 90) * 1e6:.1f} "
            f"| {np.median(corrected) * 1e6:.1f} | {np.median(t) / np.median(t_ours):.1f}x |"
        )
    lines += [
        "",
        f"Agreement: max |u − u_cvxpy| / max(1, |u|) = {worst_cvxpy:.1e} where Clarabel reports solved "
        f"(it did not on {unsolved} of {len(problems)})"
        + (f"; against quadprog {worst_quadprog:.1e}." if t_quadprog is not None else "; quadprog not installed."),
    ]
    return lines, {
        "qp_median_us": np.median(t_ours) * 1e6,
        "qp_call_median_us": np.median(t_call) * 1e6,
        "qp_speedup": np.median(t_cvxpy) / np.median(t_ours),
        "qp_vs_quadprog": np.median(t_quadprog) / np.median(t_ours) if t_quadprog is not None else float("nan"),
    }


def out_of_reach(problems: list[qp.QPProblem], seed: int = 0) -> list[qp.QPProblem]:
    """Each recorded instance with one more barrier row that no input in the box can satisfy
    (a·u ≥ 2 Σ_j |a_j| ū_j, a random): the QPs the least-violation rule answers."""
    rng = np.random.default_rng(seed)
    made = []
    for problem in problems:
        m = len(problem.u_proposed)
        a = rng.normal(size=m)
        reach = float(np.abs(a) @ np.broadcast_to(problem.limit, (m,)))
        made.append(
            dataclasses.replace(
                problem,
                cbf_a=np.vstack([np.reshape(problem.cbf_a, (-1, m)), a]),
                cbf_b=np.append(problem.cbf_b, -2.0 * reach),
                cbf_labels=None,
            )
        )
    return made


def infeasible_section(paper: list[qp.QPProblem], six: list[qp.QPProblem]) -> tuple[list[str], dict[str, float]]:
    """The least-violation rule inside the kernel, on recorded instances made infeasible."""
    lines = [
        "Recorded instances with one more row out of the box's reach (a·u ≥ 2 Σ_j |a_j| ū_j), so",
        "that the least-violation rule answers (both of its active-set stages):",
        "",
        "| inputs | instances | median µs | 90th percentile µs | max µs |",
        "|---|---|---|---|---|",
    ]
    numbers = {}
    for name, problems in (("3", paper), ("6", six)):
        chosen = out_of_reach(problems[:: max(1, len(problems) // 500)])
        assert not any(qp.solve(p).feasible for p in chosen)
        t = _kernel_times(chosen) * 1e6
        lines.append(f"| {name} | {len(chosen)} | {np.median(t):.1f} | {np.percentile(t, 90):.1f} | {t.max():.1f} |")
        numbers[f"infeasible_{name}_median_us"] = float(np.median(t))
    return lines, numbers


def _kernel_times(problems: list[qp.QPProblem], repeats: int = 50) -> np.ndarray:
    """Seconds per solve of each instance inside the kernel: one kernel call solves ``repeats``
    copies of it from prebuilt arrays (the call's own overhead is spread over the copies)."""
    times = np.empty(len(problems))
    for i, problem in enumerate(problems):
        copies = _stacked([problem] * repeats, problem.H, problem.slack_weight, problem.clf_a is not None)
        arrays = batch_arrays(copies)
        u = np.empty((repeats, len(problem.u_proposed)))
        active = np.empty((repeats, len(copies.labels)), dtype=bool)
        solve_many(*arrays, u, active)  # compiled already; this warms the caches
        start = time.perf_counter()
        solve_many(*arrays, u, active)
        times[i] = (time.perf_counter() - start) / repeats
    return times


def _stacked(problems: list[qp.QPProblem], H=None, slack_weight: float = 100.0, use_clf: bool = False) -> QPBatch:
    """Instances of 1–4 hard rows as one batch: rows padded to the widest, masked off (the CLF
    row, H and λ of the first, shared by all)."""
    k = max(len(p.cbf_b) for p in problems)
    n, m = len(problems), len(problems[0].u_proposed)
    cbf_a, cbf_b, mask = np.zeros((n, k, m)), np.zeros((n, k)), np.zeros((n, k), dtype=bool)
    for i, p in enumerate(problems):
        cbf_a[i, : len(p.cbf_b)], cbf_b[i, : len(p.cbf_b)], mask[i, : len(p.cbf_b)] = p.cbf_a, p.cbf_b, True
    return QPBatch(
        u_proposed=np.array([p.u_proposed for p in problems]),
        cbf_a=cbf_a,
        cbf_b=cbf_b,
        limit=np.array([np.broadcast_to(p.limit, (m,)) for p in problems]),
        cbf_mask=mask,
        clf_a=np.array([p.clf_a for p in problems]) if use_clf else None,
        clf_b=np.array([p.clf_b for p in problems]) if use_clf else None,
        H=H,
        slack_weight=slack_weight,
    )


def batch_section(problems: list[qp.QPProblem], sizes: tuple[int, ...]) -> tuple[list[str], dict[str, float]]:
    rng = np.random.default_rng(0)
    lines = [
        "| N | µs per batch (median of 5) | µs per QP | max |u − u_single| / max(1, |u|) |",
        "|---|---|---|---|",
    ]
    per_qp = {}
    for n in sizes:
        chosen = [problems[i] for i in rng.integers(0, len(problems), n)]
        batch = _stacked(chosen)
        result = solve_batch(batch)
        times = []
        for _ in range(5):
            start = time.perf_counter()
            solve_batch(batch)
            times.append(time.perf_counter() - start)
        t = float(np.median(times))
        worst = max(_relative(result.u[i], qp.solve(p).u) for i, p in enumerate(chosen))
        per_qp[n] = t / n * 1e6
        lines.append(f"| {n} | {t * 1e6:,.0f} | {t / n * 1e6:.2f} | {worst:.1e} |")
    return lines, {"batch_us_per_qp": per_qp.get(1024, per_qp[max(per_qp)])}


# ----------------------------------------------------------------------------- 3–5: env steps
def env_runner(env_id: str, steps: int, shielded: bool = False, **kwargs) -> Callable[[], float]:
    """A function that resets a fresh env (``gym.make(env_id, **kwargs)``, with ``CBFShield`` if
    ``shielded``) with seed 0 and runs ``steps`` seeded random actions through it; it returns the
    mean seconds per step (resets at episode ends included, the first one not)."""
    env = gym.make(env_id, **kwargs)
    if shielded:
        env = CBFShield(env)
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(steps)]

    def run() -> float:
        env.reset(seed=0)
        start = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
        return (time.perf_counter() - start) / steps

    return run


def vector_runner(
    env_id: str, n: int, steps: int, shielded: bool = False, zero_actions: bool = False, **kwargs
) -> Callable[[], float]:
    """A function that runs ``steps`` steps of a native vector env of ``n`` sub-envs (with
    ``VectorCBFShield`` if ``shielded``; seeded random actions, or zeros, cycled through 10) and
    returns the seconds per sub-env step (the env is reset once, and stepped twice, before)."""
    envs = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", **kwargs)
    if shielded:
        envs = VectorCBFShield(envs)
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    scale = 0.0 if zero_actions else 1.0
    shape = envs.action_space.shape
    actions = [scale * rng.uniform(-1, 1, size=shape).astype(np.float32) for _ in range(min(steps, 10))]
    for a in actions[:2]:
        envs.step(a)

    def run() -> float:
        start = time.perf_counter()
        for i in range(steps):
            envs.step(actions[i % len(actions)])
        return (time.perf_counter() - start) / (steps * n)

    return run


def interleaved_ratio(reference: Callable[[], float], measured: Callable[[], float], rounds: int) -> tuple[float, ...]:
    """The medians of ``reference()`` and ``measured()`` (an unshielded and a shielded run, or
    Pendulum-v1 and an env) over ``rounds`` rounds that run one and then the other, and the
    median of the rounds' ratios measured / reference: each ratio compares two runs a few
    milliseconds apart, so the machine's drift (tens of percent within minutes here) cancels."""
    times = np.array([(reference(), measured()) for _ in range(rounds)])
    return float(np.median(times[:, 0])), float(np.median(times[:, 1])), float(np.median(times[:, 1] / times[:, 0]))


def time_shield_call(env_id: str, repeats: int) -> tuple[float, float]:
    """Seconds per call of the shield kernel from Python for one state of ``env_id`` (at its
    first named scenario's start, a random proposal), and its own work per state: the same
    call on a batch of 1000 copies, divided by 1000 (the best of three rounds each)."""
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    safety_filter = filter_for(env, use_clf=False)
    proposal = np.random.default_rng(0).uniform(-1, 1, env.action_space.shape) * env.action_limit
    timings = []
    for n, calls in ((1, repeats), (1000, max(3, repeats // 1000))):
        batch = safety_filter.batch(n, env.max_regions)
        batch.X[:] = env.state_flat
        batch.regions[:] = region_rows(env.scenario.regions, env.max_regions)
        batch.references[:] = env.scenario.reference.row
        batch.limit[:] = env.action_limit
        batch.u_proposed[:] = proposal
        safety_filter.run(batch)  # binds (and compiles) the kernel
        call = batch.call
        best = np.inf
        for _ in range(3):
            start = time.perf_counter()
            for _ in range(calls):
                call()
            best = min(best, (time.perf_counter() - start) / calls)
        timings.append(best / n)
    return timings[0], timings[1]


def time_step_parts(env_id: str, repeats: int) -> dict[str, float]:
    """Where a single shielded step of ``env_id`` spends its time, in seconds per step (the best
    of three rounds), all from one state (its first named scenario after 100 seeded random
    steps, restored before every call) and one random action: the whole step through
    ``gym.make`` with and without the shield, the env's own step kernel and the shielded-step
    kernel (QP and step in one call) called directly, and the report the shield builds and
    counts from the kernel's outputs."""
    shield, plain = CBFShield(gym.make(env_id)), gym.make(env_id)
    shield.action_space.seed(0)
    shield.reset(seed=0)
    plain.reset(seed=0)
    for _ in range(100):
        shield.step(shield.action_space.sample())
    action = shield.action_space.sample()
    model, core = shield.unwrapped, shield._core
    state, steps = model.kernels.X.copy(), model.kernels.steps.copy()

    def best(call) -> float:
        rounds = []
        for _ in range(3):
            start = time.perf_counter()
            for _ in range(repeats):
                call()
            rounds.append((time.perf_counter() - start) / repeats)
        return min(rounds)

    def restarted(env, call):
        """``call`` from the saved state (the restored state is never at the episode's end)."""
        envs = env.unwrapped.kernels

        def run() -> None:
            envs.X[:] = state
            envs.steps[:] = steps
            envs.A[0] = action  # the shielded kernel replaces it by the answer
            env.unwrapped._episode_over = False
            call()

        return run

    envs = model.kernels
    envs.U[0] = model.action_limit * action  # the env kernel's input
    restart = best(restarted(shield, lambda: None))
    period, substeps = model.control_period, model.substeps
    return {
        "step": best(restarted(plain, lambda: plain.step(action))) - restart,
        "shielded_step": best(restarted(shield, lambda: shield.step(action))) - restart,
        "kernel": best(restarted(shield, lambda: envs.step(period, substeps))) - restart,
        "shielded_kernel": best(
            restarted(shield, lambda: core.filter.step_envs(core.batch, envs, period, substeps, True))
        )
        - restart,
        "report": best(lambda: core.count_one(report_row(core.live_report(), 0, core.batch.labels))),
    }


def time_random_reset(env_id: str, n: int) -> tuple[float, int]:
    """Seconds per sub-env of a reset of ``n`` sub-envs of the native vector env in the random
    scenario (each draws its regions, reference and start and checks them), the best of three
    seeds; and the steps of that scenario's episode."""
    envs = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", scenario="random")
    envs.reset(seed=0)
    best = np.inf
    for seed in (1, 2, 3):
        start = time.perf_counter()
        envs.reset(seed=seed)
        best = min(best, (time.perf_counter() - start) / n)
    model = envs.unwrapped
    return best, round(model.scenarios[0].horizon / model.control_period)


def env_sections(sizes: Sizes) -> tuple[list[str], list[str], list[str], dict[str, float]]:
    rounds = sizes.shield_rounds
    steps, vector_steps = max(1, sizes.env_steps // rounds), max(1, sizes.vector_steps // 3)
    # Every ratio to Pendulum-v1 is measured in rounds interleaved with its own Pendulum-v1 runs
    # (interleaved_ratio): the machine's speed moves by tens of percent within a run.
    pendulum = env_runner("Pendulum-v1", steps)
    pendulum_times, rows, vector_rows = [], [], []
    worst_env, worst_vector = 0.0, 0.0
    for env_id in geocbf_gym.ENV_IDS:
        for scenario in geocbf_gym.scenario_names(env_id):
            reference, t, ratio = interleaved_ratio(pendulum, env_runner(env_id, steps, scenario=scenario), rounds)
            pendulum_times.append(reference)
            worst_env = max(worst_env, ratio)
            rows.append(f"| {env_id} | {scenario} | {t * 1e6:.1f} | {ratio:.2f} |")
            random_actions, zero_actions = (
                interleaved_ratio(
                    pendulum,
                    vector_runner(env_id, sizes.vector_envs, vector_steps, zero_actions=zero, scenario=scenario),
                    rounds,
                )
                for zero in (False, True)
            )
            worst_vector = max(worst_vector, random_actions[2])
            vector_rows.append(
                f"| {env_id} | {scenario} | {random_actions[1] * 1e6:.2f} | {random_actions[2]:.3f} "
                f"| {zero_actions[1] * 1e6:.2f} | {zero_actions[2]:.3f} |"
            )
    slowest, fastest = max(pendulum_times) * 1e6, min(pendulum_times) * 1e6
    pendulum_line = (
        f"Pendulum-v1 (gym.make, same run): {float(np.median(pendulum_times)) * 1e6:.1f} µs/step, the median over "
        f"the rows (from {fastest:.1f} to {slowest:.1f}: the machine's drift during the run).  Each ratio is the "
        f"median of {rounds} rounds' ratios, each round an env's run beside a Pendulum-v1 run."
    )
    env_lines = [pendulum_line, "", "| env | scenario | µs/step | ratio to Pendulum-v1 |", "|---|---|---|---|", *rows]
    vector_lines = [
        f"N = {sizes.vector_envs} sub-envs.  {pendulum_line}  Random torques spin "
        "the S² and SO(3) bodies up without bound (no friction), and above 5 rad/s every sub-env takes extra "
        "RK4 substeps (none turns more than 0.1 rad); the zero-action columns show the cost at the base "
        "substep count.",
        "",
        "| env | scenario | random actions: µs per sub-env step | ratio to Pendulum-v1 | zero actions: µs | ratio |",
        "|---|---|---|---|---|---|",
        *vector_rows,
    ]
    shield_lines = [
        "Seeded random proposals, paper-moving (the free flyer: inspection) and random scenarios.  "
        f"Each pair is measured in {sizes.shield_rounds} interleaved rounds (unshielded, then shielded, "
        "in turn): the times are medians over the rounds and the ratio is the median of the rounds' "
        "ratios, so that the machine's drift between the two does not enter it.",
        "",
        "| env | scenario | single env: unshielded µs | shielded µs | ratio "
        f"| vector env (N = {sizes.vector_envs}): unshielded µs/sub-env | shielded | ratio |",
        "|---|---|---|---|---|---|---|---|",
    ]
    worst_shield = worst_vector_shield = 0.0
    for env_id in geocbf_gym.ENV_IDS:
        for scenario in geocbf_gym.scenario_names(env_id)[-2:]:  # the moving named one, random
            steps = max(1, sizes.env_steps // (4 * sizes.shield_rounds))
            plain, shielded, ratio = interleaved_ratio(
                env_runner(env_id, steps, scenario=scenario),
                env_runner(env_id, steps, shielded=True, scenario=scenario),
                sizes.shield_rounds,
            )
            vector = [
                vector_runner(env_id, sizes.vector_envs, max(1, sizes.vector_steps // 3), shielded, scenario=scenario)
                for shielded in (False, True)
            ]
            vplain, vshielded, vratio = interleaved_ratio(*vector, sizes.shield_rounds)
            worst_shield, worst_vector_shield = max(worst_shield, ratio), max(worst_vector_shield, vratio)
            shield_lines.append(
                f"| {env_id} | {scenario} | {plain * 1e6:.1f} | {shielded * 1e6:.1f} | {ratio:.2f} "
                f"| {vplain * 1e6:.2f} | {vshielded * 1e6:.2f} | {vratio:.2f} |"
            )
    shield_lines += [
        "",
        "The shield kernel called from Python (`SafetyFilter.run`'s bound entry point) for one state, "
        "against its own work per state (a call on 1000 copies of the state, divided by 1000): the "
        "difference is what a call costs above the work (numba's entry point unboxing the one packed "
        "struct of arrays it is given, `kernels.pack`, and the kernel's per-call set-up).",
        "",
        "| env | one state: µs per call | own work: µs per state | call overhead µs |",
        "|---|---|---|---|",
    ]
    worst_overhead = 0.0
    for env_id in geocbf_gym.ENV_IDS:
        one, work = time_shield_call(env_id, repeats=max(200, sizes.env_steps))
        worst_overhead = max(worst_overhead, one - work)
        shield_lines.append(f"| {env_id} | {one * 1e6:.2f} | {work * 1e6:.2f} | {(one - work) * 1e6:.2f} |")
    shield_lines += [
        "",
        "Where a single shielded step's time goes (µs per step, one state and one random action, "
        "restored before every call): the whole step with and without the shield, the env's step "
        "kernel and the shielded-step kernel (the QP and the step in one compiled call) called "
        "directly, and the report the shield builds and counts.  The QP's share is the difference "
        "of the kernels; what the shield's Python adds is the rest of the difference of the steps.",
        "",
        "| env | unshielded step | shielded step | env kernel | shielded kernel | QP's share | report "
        "| shield's Python, report included |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for env_id in geocbf_gym.ENV_IDS:
        parts = {key: value * 1e6 for key, value in time_step_parts(env_id, max(200, sizes.env_steps)).items()}
        qp_share = parts["shielded_kernel"] - parts["kernel"]
        python = parts["shielded_step"] - parts["step"] - qp_share
        shield_lines.append(
            f"| {env_id} | {parts['step']:.1f} | {parts['shielded_step']:.1f} | {parts['kernel']:.1f} "
            f"| {parts['shielded_kernel']:.1f} | {qp_share:.1f} | {parts['report']:.1f} | {python:.1f} |"
        )
    vector_lines += [
        "",
        "Starting an episode of a random scenario: the reset draws the regions, the reference and the "
        "start and checks them (in Python), per sub-env, the best of three resets of "
        f"{sizes.vector_envs // 16} sub-envs; spread over the episode's steps it is what each sub-env step "
        "of a long run pays for its episode starts, beside the step columns above, which have none.",
        "",
        "| env | ms per sub-env reset | steps per episode | µs per sub-env step, spread |",
        "|---|---|---|---|",
    ]
    for env_id in geocbf_gym.ENV_IDS:
        reset, steps = time_random_reset(env_id, max(4, sizes.vector_envs // 16))
        vector_lines.append(f"| {env_id} | {reset * 1e3:.2f} | {steps} | {reset / steps * 1e6:.2f} |")
    numbers = {
        "env_ratio": worst_env,
        "vector_ratio": worst_vector,
        "shield_ratio": worst_shield,
        "vector_shield_ratio": worst_vector_shield,
        "shield_call_overhead_us": worst_overhead * 1e6,
    }
    return env_lines, shield_lines, vector_lines, numbers


# ----------------------------------------------------------------------------- 6: PPO
def ppo_section(steps: int, rounds: int = 3) -> tuple[list[str], dict[str, float]]:
    from geocbf_gym.train.rl import TrainConfig, train

    lines = [
        f"PPO, {rounds} rounds of {steps // rounds:,} env steps unshielded then shielded, on "
        "geocbf/SphericalPendulum-v0 random scenarios, the training defaults otherwise (env steps and "
        "gradient updates both counted); the rates are medians over the rounds and the ratio is the median "
        "of the rounds' ratios, as in section 4.  Violations are summed over the rounds.",
        "",
        "| envs | unshielded steps/s | shielded steps/s | shielded / unshielded | violations (shielded, unshielded) |",
        "|---|---|---|---|---|",
    ]
    ratio = None
    with tempfile.TemporaryDirectory() as folder:
        for vectorization, n_envs in (("native", 64), ("dummy", 8)):

            def trained(shielded: bool, round_: int, vectorization=vectorization, n_envs=n_envs) -> dict:
                config = TrainConfig(
                    total_timesteps=steps // rounds,
                    n_envs=n_envs,
                    shielded=shielded,
                    vectorization=vectorization,
                    checkpoint_every=0,
                    output=folder,
                    name=f"{vectorization}-{shielded}-{round_}",
                )
                return train(config, progress_bar=False)

            runs = [(trained(False, r), trained(True, r)) for r in range(rounds)]
            rates = np.array([[run["steps_per_second"] for run in pair] for pair in runs])
            violations = [sum(pair[k]["violations"] for pair in runs) for k in (0, 1)]
            median_ratio = float(np.median(rates[:, 1] / rates[:, 0]))
            lines.append(
                f"| {vectorization}, {n_envs} envs | {np.median(rates[:, 0]):,.0f} | {np.median(rates[:, 1]):,.0f} "
                f"| {median_ratio:.2f} | {violations[1]}, {violations[0]} |"
            )
            if vectorization == "native":
                ratio = median_ratio
    return lines, {"ppo_ratio": ratio}


# ----------------------------------------------------------------------------- 7: drift
def drift(system, steps: int, dt: float = 0.01) -> tuple[float, float, float]:
    """(final drift, worst sampled drift, seconds) of a fast motion (|v| ≈ 3 rad/s) under an input
    that flips sign every second, stepped by the envs' compiled RK4 step (``kernels.rk4_step``)."""
    rng = np.random.default_rng(0)
    q = system.random_configuration(rng)
    q, v = system.project(q, 3.0 * rng.normal(size=system.velocity_dim) / np.sqrt(3))  # v tangent at q
    worst = 0.0
    start = time.perf_counter()
    u = np.resize([0.5, -0.3, 0.2], system.input_dim)  # the free flyer: a force and that torque
    for i in range(steps):
        sign = 1.0 if (i // 100) % 2 == 0 else -1.0
        q, v = system.step(q, v, sign * u, dt)
        if i % 1000 == 0:
            worst = max(worst, float(system.manifold_drift(q, v)))
    final = float(system.manifold_drift(q, v))
    return final, max(worst, final), time.perf_counter() - start


def drift_section(steps: int) -> tuple[list[str], dict[str, float]]:
    lines = ["| system | steps | final drift | worst drift (every 1000 steps) | seconds |", "|---|---|---|---|---|"]
    worst = 0.0
    for system in (SphericalPendulum(), RigidBodyPendulum(), FreeFlyer()):
        final, worst_i, elapsed = drift(system, steps)
        worst = max(worst, worst_i)
        lines.append(f"| {system.manifold} | {steps:,} | {final:.1e} | {worst_i:.1e} | {elapsed:.0f} |")
    lines.append("| R3 | — | no manifold constraint (the point mass integrates exactly) | | |")
    return lines, {"drift": worst}


# ----------------------------------------------------------------------------- 8: start-up
# A fresh process: for each env id given, make a shielded env, reset and step (then, with
# "--vector", a shielded native vector env too); it prints the seconds since it started at each
# env and the compile seconds of each kernel numba compiled, its own (without the kernels it
# called that compiled inside it), from numba's compile events.
_FIRST_STEPS = r"""
import json, sys, time
start = time.perf_counter()
from numba.core import event

class Recorder(event.Listener):
    def __init__(self):
        self.stack, self.seconds = [], {}
    def on_start(self, ev):
        self.stack.append([time.perf_counter(), 0.0])
    def on_end(self, ev):
        t0, nested = self.stack.pop()
        total = time.perf_counter() - t0
        if self.stack:
            self.stack[-1][1] += total
        name = ev.data["dispatcher"].py_func.__qualname__
        self.seconds[name] = self.seconds.get(name, 0.0) + total - nested

recorder = Recorder()
event.register("numba:compile", recorder)
import gymnasium as gym
import geocbf_gym
from geocbf_gym.shields import CBFShield, VectorCBFShield
from geocbf_gym.shields.core import report_row
vector = "--vector" in sys.argv
marks = {}
for env_id in (a for a in sys.argv[1:] if a != "--vector"):
    env = CBFShield(gym.make(env_id))
    env.reset(seed=0)
    env.step(env.action_space.sample())
    if vector:
        envs = VectorCBFShield(gym.make_vec(env_id, num_envs=4, vectorization_mode="vector_entry_point"))
        envs.reset(seed=0)
        envs.step(envs.action_space.sample())
    marks[env_id] = time.perf_counter() - start
print(json.dumps({"marks": marks, "kernels": recorder.seconds}))
"""


def first_steps(env_ids, cache: str | None, vector: bool = False) -> dict:
    """A fresh process's first shielded steps of ``env_ids`` (with their vector envs if
    ``vector``) on the numba cache folder ``cache`` (None: the default one): ``wall`` seconds
    from start to exit, ``marks`` the seconds at each env's step, ``kernels`` each compiled
    kernel's own compile seconds."""
    environment = dict(os.environ)
    if cache is not None:
        environment["NUMBA_CACHE_DIR"] = cache
    start = time.perf_counter()
    command = [sys.executable, "-c", _FIRST_STEPS, *env_ids, *(["--vector"] if vector else [])]
    out = subprocess.run(command, env=environment, capture_output=True, text=True, check=True)
    report = json.loads(out.stdout.strip().splitlines()[-1])
    report["wall"] = time.perf_counter() - start
    return report


# Fresh processes timed on a filled cache: a start takes about a second, and one start can take
# half as long again in a slow phase of a shared machine.
STARTS = 3


def _median_start(env_ids, cache: str | None) -> dict:
    """:func:`first_steps` ``STARTS`` times on a filled cache: the report of the median start,
    with ``walls``, every start's seconds as text."""
    reports = sorted((first_steps(env_ids, cache) for _ in range(STARTS)), key=lambda report: report["wall"])
    return reports[STARTS // 2] | {"walls": ", ".join(f"{report['wall']:.2f}" for report in reports)}


def startup_section(cold: bool = True) -> tuple[list[str], dict[str, float]]:
    """Seconds from starting a Python process to its first shielded step: each env alone on an
    empty numba cache, all four with their vector shields on one empty cache, and then on that
    filled cache.  ``cold=False`` (quick runs) measures the filled-cache start only, on the
    default cache."""
    ids = list(geocbf_gym.ENV_IDS)
    lines = [
        "Fresh processes: import geocbf_gym, make a shielded env, reset, one step (numba cache folder "
        "as named; its own compile seconds for the slowest kernels, where the kernel that first calls the QP "
        "solver counts the wait for the helper process compiling it, systems.compilation.compile_beside).",
        "",
        "| numba cache | env(s) | seconds to the first shielded step | slowest kernels to compile (s) |",
        "|---|---|---|---|",
    ]
    numbers = {}
    if cold:
        alone = []
        for env_id in ids:
            with tempfile.TemporaryDirectory() as cache:
                report = first_steps([env_id], cache)
            alone.append(report["wall"])
            slowest = sorted(report["kernels"].items(), key=lambda kv: -kv[1])[:4]
            kernels = ", ".join(f"{name} {seconds:.1f}" for name, seconds in slowest)
            lines.append(f"| empty | {env_id} | {report['wall']:.1f} | {kernels} |")
        with tempfile.TemporaryDirectory() as cache:
            together = first_steps(ids, cache, vector=True)
            warm = _median_start(ids[:1], cache)
        lines.append(f"| empty | all four, with their vector shields | {together['wall']:.1f} | |")
        numbers |= {"startup_cold_s": max(alone), "startup_all_s": together["wall"]}
    else:
        first_steps(ids[:1], None)  # fills the default cache, if it was not
        warm = _median_start(ids[:1], None)
    lines.append(f"| filled | {ids[0]} | {warm['wall']:.2f} (median of {STARTS}: {warm['walls']}) | |")
    return lines, numbers | {"startup_warm_s": warm["wall"]}


# ----------------------------------------------------------------------------- the report
def _targets(numbers: dict[str, float]) -> list[str]:
    def row(name, budget, value, met, fmt):
        return (name, budget, fmt.format(value), met)

    quadprog = numbers["qp_vs_quadprog"]
    rows = [
        row(
            "one QP inside the kernel, median",
            "≤ 1 µs",
            numbers["qp_median_us"],
            numbers["qp_median_us"] <= 1,
            "{:.2f} µs",
        ),
        row(
            "one qp.solve call from Python, median",
            "≤ 5 µs",
            numbers["qp_call_median_us"],
            numbers["qp_call_median_us"] <= 5,
            "{:.1f} µs",
        ),
        row(
            "one infeasible QP inside the kernel (least violation), median, 3 inputs",
            "≤ 5 µs",
            numbers["infeasible_3_median_us"],
            numbers["infeasible_3_median_us"] <= 5,
            "{:.1f} µs",
        ),
        row(
            "one infeasible QP inside the kernel (least violation), median, 6 inputs",
            "≤ 20 µs",
            numbers["infeasible_6_median_us"],
            numbers["infeasible_6_median_us"] <= 20,
            "{:.1f} µs",
        ),
        row("one QP vs cvxpy + Clarabel", "≥ 500x", numbers["qp_speedup"], numbers["qp_speedup"] >= 500, "{:.0f}x"),
        row("one QP vs quadprog's solve on prebuilt arrays", "> 1x", quadprog, quadprog > 1, "{:.1f}x"),
        row(
            "batched QP at N = 1024, per QP",
            "≤ 0.2 µs",
            numbers["batch_us_per_qp"],
            numbers["batch_us_per_qp"] <= 0.2,
            "{:.2f} µs",
        ),
        row("env step / Pendulum-v1 (worst env)", "≤ 1.5", numbers["env_ratio"], numbers["env_ratio"] <= 1.5, "{:.2f}"),
        row(
            "shielded / unshielded step, single env (worst)",
            "≤ 1.3",
            numbers["shield_ratio"],
            numbers["shield_ratio"] <= 1.3,
            "{:.2f}",
        ),
        row(
            "shielded / unshielded step, vector env N = 1024 (worst)",
            "≤ 1.15",
            numbers["vector_shield_ratio"],
            numbers["vector_shield_ratio"] <= 1.15,
            "{:.2f}",
        ),
        row(
            "vector env sub-env step / Pendulum-v1 (worst)",
            "≤ 0.05",
            numbers["vector_ratio"],
            numbers["vector_ratio"] <= 0.05,
            "{:.3f}",
        ),
        row(
            "shielded / unshielded PPO throughput",
            "≥ 0.95",
            numbers["ppo_ratio"],
            numbers["ppo_ratio"] >= 0.95,
            "{:.2f}",
        ),
        row(
            "a Python call of the shield kernel above its own work (worst env)",
            "≤ 0.5 µs",
            numbers["shield_call_overhead_us"],
            numbers["shield_call_overhead_us"] <= 0.5,
            "{:.2f} µs",
        ),
        row("manifold drift after the steps above", "≤ 1e-12", numbers["drift"], numbers["drift"] <= 1e-12, "{:.1e}"),
        *(
            [
                row(
                    "first shielded step of a fresh process, empty numba cache (slowest env)",
                    "≤ 20 s",
                    numbers["startup_cold_s"],
                    numbers["startup_cold_s"] <= 20,
                    "{:.1f} s",
                ),
                row(
                    "all four envs, shields and vector shields in a fresh process, empty cache",
                    "≤ 60 s",
                    numbers["startup_all_s"],
                    numbers["startup_all_s"] <= 60,
                    "{:.1f} s",
                ),
            ]
            if "startup_cold_s" in numbers
            else []
        ),
        row(
            "import + make + first shielded step of a fresh process, filled cache (median of 3)",
            "≤ 1.5 s",
            numbers["startup_warm_s"],
            numbers["startup_warm_s"] <= 1.5,
            "{:.2f} s",
        ),
    ]
    lines = ["| target | budget | measured | met |", "|---|---|---|---|"]
    lines += [
        f"| {name} | {budget} | {measured} | {'yes' if met else '**no**'} |" for name, budget, measured, met in rows
    ]
    return lines


def run(sizes: Sizes, progress=print) -> str:
    """Run every section and return the Markdown report."""
    started = time.perf_counter()
    numbers: dict[str, float] = {}
    progress("recording QP instances from shielded episodes ...")
    problems = record_instances(sizes.record_steps)
    # The targets are stated for the paper's 3-input QPs; the free flyer's 6-input ones (one
    # bound per input) are timed apart, in the same sections.
    paper = [p for p in problems if len(p.u_proposed) == 3]
    six = [p for p in problems if len(p.u_proposed) == 6]
    progress("timing one QP: ours, cvxpy + Clarabel, quadprog ...")
    qp_lines, n = qp_section(paper)
    numbers |= n
    qp_six_lines, n = qp_section(six)
    numbers |= {f"{key}_six_inputs": value for key, value in n.items()}
    progress("timing infeasible QPs (the least-violation rule) ...")
    infeasible_lines, n = infeasible_section(paper, six)
    numbers |= n
    progress("timing batched QPs ...")
    batch_lines, n = batch_section(paper, sizes.batch_sizes)
    numbers |= n
    batch_six_lines, n = batch_section(six, sizes.batch_sizes)
    numbers |= {f"{key}_six_inputs": value for key, value in n.items()}
    progress("timing env steps, the shield and the vector envs ...")
    env_lines, shield_lines, vector_lines, n = env_sections(sizes)
    numbers |= n
    progress("timing PPO training, shielded and unshielded ...")
    ppo_lines, n = ppo_section(sizes.ppo_steps)
    numbers |= n
    progress("integrating 10^6 steps for the drift ...")
    drift_lines, n = drift_section(sizes.drift_steps)
    numbers |= n
    progress("timing start-up in fresh processes, empty and filled numba cache ...")
    startup_lines, n = startup_section(cold=sizes.cold_start)
    numbers |= n
    sections = [
        "# Benchmarks",
        "",
        f"`geocbf benchmark`, {time.strftime('%Y-%m-%d')}, {time.perf_counter() - started:.0f} s.",
        f"Machine: {machine()}.",
        "Every ratio compares numbers measured in this one run.",
        "",
        "## Targets",
        "",
        *_targets(numbers),
        "",
        "## 1. One QP",
        "",
        "The paper's three systems (3 inputs):",
        "",
        *qp_lines,
        "",
        "The free flyer (6 inputs, one bound per input: 30 N, 4 N·m):",
        "",
        *qp_six_lines,
        "",
        *infeasible_lines,
        "",
        "## 2. Batched QP (qp.solve_batch: the same kernel per instance)",
        "",
        "The paper's three systems:",
        "",
        *batch_lines,
        "",
        "The free flyer:",
        "",
        *batch_six_lines,
        "",
        "## 3. Env step against Pendulum-v1",
        "",
        *env_lines,
        "",
        "## 4. Shield cost",
        "",
        *shield_lines,
        "",
        "## 5. Native vector env",
        "",
        *vector_lines,
        "",
        "## 6. PPO training throughput",
        "",
        *ppo_lines,
        "",
        "## 7. Manifold drift",
        "",
        *drift_lines,
        "",
        "## 8. Start-up",
        "",
        *startup_lines,
    ]
    return "\n".join(sections) + "\n"
