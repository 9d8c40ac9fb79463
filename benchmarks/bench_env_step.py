"""Env step cost per system and scenario, next to gymnasium's Pendulum-v1 measured in the same run.

Every env is made with ``gym.make`` (so it carries the same wrappers as Pendulum-v1) and stepped
with seeded random actions, resetting at episode ends.  The ratio ``ours / Pendulum-v1`` is the
number to read (target <= 5); absolute times vary with the machine's load.  A second table shows
why the envs step a scalar float path: one physics substep through the batched numpy code versus
the float code (systems/base.py).

    python benchmarks/bench_env_step.py [--steps N] [--output results/benchmarks/env_step.md]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import geocbf_gym
from geocbf_gym.envs.scenarios import SCENARIO_NAMES


def time_env(env_id: str, steps: int, repeats: int = 3, zero_actions: bool = False, **kwargs) -> float:
    """Median over ``repeats`` of the mean seconds per step (seeded random actions, or zeros)."""
    env = gym.make(env_id, **kwargs)
    env.action_space.seed(0)
    actions = [env.action_space.sample() * (0 if zero_actions else 1) for _ in range(steps)]
    results = []
    for _ in range(repeats):
        env.reset(seed=0)
        start = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
        results.append((time.perf_counter() - start) / steps)
    return float(np.median(results))


def time_call(f, n: int = 20_000) -> float:
    start = time.perf_counter()
    for _ in range(n):
        f()
    return (time.perf_counter() - start) / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--output", type=Path, default=None, help="also write the tables to this Markdown file")
    args = parser.parse_args()

    pendulum = time_env("Pendulum-v1", args.steps)
    lines = [
        f"Pendulum-v1 (gym.make, same run): {pendulum * 1e6:.1f} µs/step, {1 / pendulum:,.0f} steps/s",
        "",
        "Random actions spin the S² and SO(3) bodies up over an episode, and above 5 rad/s the env",
        "takes extra substeps (no substep turns more than 0.1 rad); the zero-action column shows the",
        "cost without that.",
        "",
        "| env | scenario | µs/step | steps/s | ratio to Pendulum-v1 | zero actions: µs/step | ratio |",
        "|---|---|---|---|---|---|---|",
    ]
    for env_id in geocbf_gym.ENV_IDS:
        for scenario in SCENARIO_NAMES:
            t = time_env(env_id, args.steps, scenario=scenario)
            t0 = time_env(env_id, args.steps, zero_actions=True, scenario=scenario)
            lines.append(
                f"| {env_id} | {scenario} | {t * 1e6:.1f} | {1 / t:,.0f} | {t / pendulum:.2f} "
                f"| {t0 * 1e6:.1f} | {t0 / pendulum:.2f} |"
            )
    # Re-measure the baseline at the end: a drifting machine load shows up as a difference.
    lines.append(f"\nPendulum-v1 re-measured after the table: {time_env('Pendulum-v1', args.steps) * 1e6:.1f} µs/step")

    lines += ["", "| system | numpy RK4 step (µs) | float RK4 step (µs) | speed-up |", "|---|---|---|---|"]
    rng = np.random.default_rng(0)
    for env_id in geocbf_gym.ENV_IDS:
        system = gym.make(env_id).unwrapped.system
        q = system.random_configuration(rng)
        v = rng.normal(size=3)
        if system.manifold == "S2":
            v -= (v @ q) * q
        u = rng.normal(size=3)
        x, u_flat = system.flatten_state(q, v), tuple(u)
        t_numpy = time_call(lambda s=system, q=q, v=v, u=u: s.step(q, v, u, 0.01))
        t_flat = time_call(lambda s=system, x=x, u=u_flat: s.step_flat(x, u, 0.01))
        lines.append(f"| {system.manifold} | {t_numpy * 1e6:.1f} | {t_flat * 1e6:.1f} | {t_numpy / t_flat:.1f}x |")
    report = "\n".join(lines)
    print(report)
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text("# Env step cost\n\n" + report + "\n")


if __name__ == "__main__":
    main()
