"""QP solve time against cvxpy + Clarabel, and the cost of a shielded env step, in one run.

1. QP instances recorded from shielded episodes (random and adversarial policies, paper and
   random scenarios of every env) are solved by the exact active-set solver and by the same
   problem through cvxpy + Clarabel (parametrised, reused).  Reported: median µs of each, their
   ratio, agreement (max relative difference where Clarabel reports solved) and how many
   instances Clarabel did not solve.
2. Env step cost with and without ``CBFShield`` under the same seeded random actions.

    python benchmarks/bench_shield.py [--output results/benchmarks/shield.md]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import geocbf_gym
from geocbf_gym.control import Adversarial, qp
from geocbf_gym.shields import CBFShield


def record_instances(steps: int = 300) -> list[qp.QPProblem]:
    """QP problems the shield actually solves, captured by wrapping the solver."""
    captured: list[qp.QPProblem] = []
    original = qp.solve

    def recording(problem):
        captured.append(problem)
        return original(problem)

    qp.solve = recording
    try:
        for env_id in geocbf_gym.ENV_IDS:
            for scenario in ("paper-static", "paper-moving", "random"):
                for policy in ("random", "adversarial"):
                    env = CBFShield(gym.make(env_id, scenario=scenario))
                    env.reset(seed=1)
                    env.action_space.seed(1)
                    adversary = Adversarial(1)
                    for _ in range(steps):
                        env.step(env.action_space.sample() if policy == "random" else adversary(env))
    finally:
        qp.solve = original
    return captured


def time_each(f, items) -> np.ndarray:
    times = []
    for item in items:
        start = time.perf_counter()
        f(item)
        times.append(time.perf_counter() - start)
    return np.array(times)


def time_steps(env_id: str, shielded: bool, steps: int) -> float:
    env = gym.make(env_id, scenario="paper-moving")
    if shielded:
        env = CBFShield(env)
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(steps)]
    env.reset(seed=0)
    start = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    return (time.perf_counter() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=None)
    parser.add_argument("--steps", type=int, default=5000)
    args = parser.parse_args()

    problems = record_instances()
    exact = [qp.solve(p) for p in problems]
    for p in problems[:20]:  # build and warm every cached cvxpy problem shape
        qp.solve_cvxpy(p)
    t_exact = time_each(qp.solve, problems)
    t_cvxpy = time_each(qp.solve_cvxpy, problems)
    worst, unsolved, beyond = 0.0, 0, 0
    for problem, mine in zip(problems, exact):
        reference, _ = qp.solve_cvxpy(problem)
        if reference is None:
            unsolved += 1
            continue
        error = np.linalg.norm(reference.u - mine.u) / max(1.0, np.linalg.norm(mine.u))
        worst = max(worst, error)
        beyond += error > 1e-6
    active = np.array([len(r.active) > 0 for r in exact])
    lines = [
        f"{len(problems)} QP instances recorded from shielded episodes ({active.mean():.0%} with an active row).",
        "",
        "| solver | median µs | 90th percentile µs | median µs, active rows only |",
        "|---|---|---|---|",
        f"| exact active-set | {np.median(t_exact) * 1e6:.1f} | {np.percentile(t_exact, 90) * 1e6:.1f} "
        f"| {np.median(t_exact[active]) * 1e6:.1f} |",
        f"| cvxpy + Clarabel | {np.median(t_cvxpy) * 1e6:.1f} | {np.percentile(t_cvxpy, 90) * 1e6:.1f} "
        f"| {np.median(t_cvxpy[active]) * 1e6:.1f} |",
        "",
        f"Speed-up (median): {np.median(t_cvxpy) / np.median(t_exact):.0f}x.  Agreement where Clarabel reports "
        f"solved: max relative difference {worst:.1e}; {beyond} instances beyond 1e-6; Clarabel did not solve "
        f"{unsolved} of {len(problems)}.",
        "",
        "| env (paper-moving, random actions) | unshielded µs/step | shielded µs/step | ratio |",
        "|---|---|---|---|",
    ]
    for env_id in geocbf_gym.ENV_IDS:
        plain, shielded = time_steps(env_id, False, args.steps), time_steps(env_id, True, args.steps)
        lines.append(f"| {env_id} | {plain * 1e6:.1f} | {shielded * 1e6:.1f} | {shielded / plain:.2f} |")
    report = "\n".join(lines)
    print(report)
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text("# Shield cost\n\n`python benchmarks/bench_shield.py`\n\n" + report + "\n")


if __name__ == "__main__":
    main()
