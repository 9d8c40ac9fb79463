"""A short tour of the environments: one episode per env × paper scenario, a table and frames.

Each episode runs a fixed, seeded random policy (no controller: the shield and baselines come
with ``control/``), records min g over all substeps, violations and the episode return, and
saves a rendered frame of each env's paper-moving episode at t = 4 s to ``<output>/frames/``
(later the random walk of the policy fills the picture).
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

import geocbf_gym

SCENARIOS = ("paper-static", "paper-moving", "random")


FRAME_TIME = 4.0  # seconds into the episode at which the frame is taken


def run_episode(env_id: str, scenario: str, seed: int, render: bool = False):
    env = gym.make(env_id, scenario=scenario, render_mode="rgb_array" if render else None)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    g_min = np.inf
    violations = steps = 0
    episode_return = 0.0
    done = False
    frame = None
    frame_step = round(FRAME_TIME / env.unwrapped.control_period)
    while not done:
        _, reward, terminated, truncated, info = env.step(0.3 * env.action_space.sample())
        g_min = min(g_min, float(np.min(info["g_min"])))
        violations += info["violation"]
        episode_return += reward
        steps += 1
        done = terminated or truncated
        if render and steps == frame_step:
            frame = env.render()
    env.close()
    return {"steps": steps, "g_min": g_min, "violations": violations, "return": episode_return}, frame


def main(output: Path, seed: int = 0, progress=None) -> str:
    """Run the tour; return the Markdown table (also written to ``output/demo.md``)."""
    frames_dir = output / "frames"
    frames_dir.mkdir(parents=True, exist_ok=True)
    rows = [
        "| env | scenario | steps | min g (all substeps) | violating steps | return |",
        "|---|---|---|---|---|---|",
    ]
    cases = [(env_id, scenario) for env_id in geocbf_gym.ENV_IDS for scenario in SCENARIOS]
    for env_id, scenario in progress(cases) if progress else cases:
        render = scenario == "paper-moving"
        stats, frame = run_episode(env_id, scenario, seed, render=render)
        rows.append(
            f"| {env_id} | {scenario} | {stats['steps']} | {stats['g_min']:+.3f} | {stats['violations']} "
            f"| {stats['return']:.2f} |"
        )
        if frame is not None:
            import matplotlib.image

            matplotlib.image.imsave(frames_dir / f"{env_id.split('/')[1]}.png", frame)
    table = "\n".join(rows)
    intro = (
        "# Environment tour\n\nOne episode per env and scenario under a seeded random policy "
        f"(uniform actions scaled by 0.3, seed {seed}); no safety filter, so violations are expected.\n"
        f"Frames: each paper-moving episode at t = {FRAME_TIME:g} s, in `frames/`.\n\n"
    )
    (output / "demo.md").write_text(intro + table + "\n")
    return table
