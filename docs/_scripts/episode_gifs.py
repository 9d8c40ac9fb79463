"""Animated pictures for the env pages: a shielded episode next to the same episode unshielded.

For every env, its moving named scenario (paper-moving; the free flyer's inspection) is run
twice from the same seed under the adversarial
policy (full force toward the region of least g): once through ``CBFShield``, once without it.
Every ``STRIDE``-th control step of both runs is drawn side by side, and the frames are written
as ``docs/_static/envs/<Env>.gif``::

    python docs/_scripts/episode_gifs.py

The pictures are committed; rerun this after a change to the rendering or the scenarios.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
from PIL import Image, ImageDraw

import geocbf_gym
from geocbf_gym.control import Adversarial
from geocbf_gym.shields import CBFShield

OUTPUT = Path(__file__).resolve().parents[1] / "_static" / "envs"
SECONDS = 6.0  # of each episode shown
STRIDE = 10  # control steps between frames (0.2 s at 20 ms)
SIZE = 320  # pixels per panel


def frames(env_id: str, shielded: bool) -> list[Image.Image]:
    """The frames of one run, each labelled with the run's kind and its violations so far."""
    env = gym.make(env_id, scenario=geocbf_gym.scenario_names(env_id)[-2], render_mode="rgb_array")
    if shielded:
        env = CBFShield(env)
    env.reset(seed=0)
    policy = Adversarial(0)
    steps = round(SECONDS / env.unwrapped.control_period)
    pictures, violations = [], 0
    for step in range(steps):
        *_, info = env.step(policy(env))
        violations += info["violation"]
        if step % STRIDE == 0:
            picture = Image.fromarray(env.render()).resize((SIZE, SIZE), Image.LANCZOS)
            label = f"{'shielded' if shielded else 'unshielded'}: {violations} violating steps"
            ImageDraw.Draw(picture).text((8, SIZE - 18), label, fill=(200, 0, 0) if violations else (0, 110, 0))
            pictures.append(picture)
    env.close()
    return pictures


def main() -> None:
    OUTPUT.mkdir(parents=True, exist_ok=True)
    for env_id in geocbf_gym.ENV_IDS:
        pairs = zip(frames(env_id, True), frames(env_id, False))
        combined = []
        for left, right in pairs:
            frame = Image.new("RGB", (2 * SIZE, SIZE), "white")
            frame.paste(left, (0, 0))
            frame.paste(right, (SIZE, 0))
            combined.append(frame.convert("P", palette=Image.ADAPTIVE, colors=64))
        path = OUTPUT / f"{env_id.split('/')[1].removesuffix('-v0')}.gif"
        combined[0].save(path, save_all=True, append_images=combined[1:], duration=200, loop=0, optimize=True)
        print(f"wrote {path} ({path.stat().st_size / 1e3:.0f} kB, {len(combined)} frames)")


if __name__ == "__main__":
    np.seterr(all="ignore")  # an unshielded body may leave the picture; that is the point
    main()
