"""How many RK4 substeps per control period: accuracy against a fine-step reference, and cost.

For each env (paper-moving scenario) the same seeded random action sequence (2 s, actions
uniform in [-1, 1]³) is run with 1, 2, 4 and 8 substeps per 20 ms period and with 256 as the
reference.  Reported: the final state's distance from the reference, how far the min of g over
the substeps overestimates the reference's min (a violation between substeps would hide in that
gap), and the cost per step.

    python benchmarks/bench_substeps.py
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np

import geocbf_gym
from geocbf_gym.train.rollout import rollout

COUNTS = (1, 2, 4, 8)
REFERENCE = 256


def run(env_id: str, substeps: int, actions: np.ndarray):
    env = gym.make(env_id, scenario="paper-moving", substeps=substeps)
    steps = iter(actions)
    start = time.perf_counter()
    episode = rollout(env, lambda env, obs: next(steps), 0, max_steps=len(actions))
    elapsed = (time.perf_counter() - start) / episode.steps
    state = np.concatenate([np.ravel(x) for x in env.unwrapped.state])
    # The start counts too: only what lies between samples is missed.
    return state, min(episode.g_start, episode.g_min), elapsed


def main() -> None:
    actions = np.random.default_rng(0).uniform(-1, 1, size=(100, 3)).astype(np.float32)
    print("| env | substeps | state error vs 256 substeps | min g overestimate | µs/step |")
    print("|---|---|---|---|---|")
    for env_id in geocbf_gym.ENV_IDS:
        ref_state, ref_g, _ = run(env_id, REFERENCE, actions)
        default = gym.make(env_id).unwrapped.default_substeps
        for n in COUNTS:
            state, g_min, elapsed = run(env_id, n, actions)
            mark = " (default)" if n == default else ""
            print(
                f"| {env_id} | {n}{mark} | {np.linalg.norm(state - ref_state):.1e} | {g_min - ref_g:.1e} "
                f"| {elapsed * 1e6:.0f} |"
            )


if __name__ == "__main__":
    main()
