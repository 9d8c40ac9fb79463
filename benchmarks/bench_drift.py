"""Manifold drift after 10⁶ integrator steps: |‖q‖ − 1| (and |q·q̇|) on S², ‖RᵀR − I‖ on SO(3).

The motion is fast (|v| ≈ 3 rad/s) under a strong input that flips sign every second, at the
envs' substep dt = 0.01 s; the float path (the one the envs step) is used.  Without the
projection the same RK4 would drift steadily (tests/test_systems.py shows it).

    python benchmarks/bench_drift.py [--steps 1000000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from geocbf_gym.systems import RigidBodyPendulum, SphericalPendulum


def run(system, steps: int, dt: float = 0.01) -> tuple[float, float, float]:
    rng = np.random.default_rng(0)
    q = system.random_configuration(rng)
    v = 3.0 * rng.normal(size=3) / np.sqrt(3)
    if system.manifold == "S2":
        v -= (v @ q) * q
    x = system.flatten_state(q, v)
    worst = 0.0
    start = time.perf_counter()
    for i in range(steps):
        sign = 1.0 if (i // 100) % 2 == 0 else -1.0
        x = system.step_flat(x, (0.5 * sign, -0.3 * sign, 0.2 * sign), dt)
        if i % 1000 == 0:
            worst = max(worst, float(system.manifold_drift(*system.unflatten_state(x))))
    elapsed = time.perf_counter() - start
    final = float(system.manifold_drift(*system.unflatten_state(x)))
    return final, max(worst, final), elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1_000_000)
    args = parser.parse_args()
    print("| system | steps | final drift | worst drift (sampled every 1000 steps) | seconds |")
    print("|---|---|---|---|---|")
    for system in (SphericalPendulum(), RigidBodyPendulum()):
        final, worst, elapsed = run(system, args.steps)
        print(f"| {system.manifold} | {args.steps:,} | {final:.2e} | {worst:.2e} | {elapsed:.1f} |")
    print("| R3 | — | no manifold constraint (the point mass integrates exactly) | | |")


if __name__ == "__main__":
    main()
