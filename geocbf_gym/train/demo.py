"""A short tour of the environments: one episode per env × scenario, a table and frames.

Each episode runs a fixed, seeded random policy (no controller: the shield and baselines come
with ``control/``), records min g over all substeps, violations and the episode return, and
saves a rendered frame of each env's moving named episode (paper-moving; the free flyer's
inspection) at t = 4 s to ``<output>/frames/``
(later the random walk of the policy fills the picture).
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym

import geocbf_gym
from geocbf_gym.train.rollout import Episode, rollout

FRAME_TIME = 4.0  # seconds into the episode at which the frame is taken


def run_episode(env_id: str, scenario: str, seed: int, render: bool = False) -> Episode:
    """One episode of the tour's random policy (``rollout.py``), with a frame at ``FRAME_TIME``
    if ``render``."""
    env = gym.make(env_id, scenario=scenario, render_mode="rgb_array" if render else None)
    try:
        return rollout(
            env, lambda env, obs: 0.3 * env.action_space.sample(), seed, frame_at=FRAME_TIME if render else None
        )
    finally:
        env.close()


def main(output: Path, seed: int = 0, progress=None) -> str:
    """Run the tour; return the Markdown table (also written to ``output/demo.md``)."""
    frames_dir = output / "frames"
    frames_dir.mkdir(parents=True, exist_ok=True)
    rows = [
        "| env | scenario | steps | min g (all substeps) | violating steps | return |",
        "|---|---|---|---|---|---|",
    ]
    cases = [(env_id, scenario) for env_id in geocbf_gym.ENV_IDS for scenario in geocbf_gym.scenario_names(env_id)]
    for env_id, scenario in progress(cases) if progress else cases:
        render = scenario == geocbf_gym.scenario_names(env_id)[-2]
        episode = run_episode(env_id, scenario, seed, render=render)
        rows.append(
            f"| {env_id} | {scenario} | {episode.steps} | {episode.g_min:+.3f} | {episode.violations} "
            f"| {episode.episode_return:.2f} |"
        )
        frame = episode.frame
        if frame is not None:
            import matplotlib.image

            matplotlib.image.imsave(frames_dir / f"{env_id.split('/')[1]}.png", frame)
    table = "\n".join(rows)
    intro = (
        "# Environment tour\n\nOne episode per env and scenario under a seeded random policy "
        f"(uniform actions scaled by 0.3, seed {seed}); no safety filter, so violations are expected.\n"
        f"Frames: each paper-moving (inspection) episode at t = {FRAME_TIME:g} s, in `frames/`.\n\n"
    )
    (output / "demo.md").write_text(intro + table + "\n")
    return table
