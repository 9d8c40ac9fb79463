"""Pictures for the env pages: a shielded episode next to the same episode unshielded, and one frame.

For every env, its moving named scenario (paper-moving; the free flyer's inspection) is run
twice from the same seed under the adversarial
policy (full force toward the region of least g): once through ``CBFShield``, once without it.
Every ``STRIDE``-th control step of both runs is drawn side by side, and the frames are written
as ``docs/_static/envs/<Env>.gif``.  The unshielded run's frame at its first violating step is
written as ``docs/_static/envs/<Env>-violation.png``, at the env's own frame size::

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
WIDTH = 320  # pixels per panel; the height keeps the frame's aspect
LABEL = 18  # pixels of the band under each panel that names its run


def frames(env_id: str, shielded: bool) -> tuple[list[Image.Image], np.ndarray | None]:
    """The frames of one run, each labelled with the run's kind and its violations so far, and
    the full-size frame of its first violating step (None if it has none)."""
    env = gym.make(env_id, scenario=geocbf_gym.scenario_names(env_id)[-2], render_mode="rgb_array")
    if shielded:
        env = CBFShield(env)
    env.reset(seed=0)
    policy = Adversarial(0)
    steps = round(SECONDS / env.unwrapped.control_period)
    pictures, violations, first_violation = [], 0, None
    for step in range(steps):
        *_, info = env.step(policy(env))
        violations += info["violation"]
        if info["violation"] and first_violation is None:
            first_violation = env.render()
        if step % STRIDE == 0:
            frame = Image.fromarray(env.render())
            height = round(WIDTH * frame.height / frame.width)
            picture = Image.new("RGB", (WIDTH, height + LABEL), "white")
            picture.paste(frame.resize((WIDTH, height), Image.LANCZOS), (0, 0))
            label = f"{'shielded' if shielded else 'unshielded'}: {violations} violating steps"
            ImageDraw.Draw(picture).text((8, height + 3), label, fill=(200, 0, 0) if violations else (0, 110, 0))
            pictures.append(picture)
    env.close()
    return pictures, first_violation


def main() -> None:
    OUTPUT.mkdir(parents=True, exist_ok=True)
    for env_id in geocbf_gym.ENV_IDS:
        name = env_id.split("/")[1].removesuffix("-v0")
        (shielded, _), (unshielded, violation) = frames(env_id, True), frames(env_id, False)
        combined = []
        for left, right in zip(shielded, unshielded):
            frame = Image.new("RGB", (2 * left.width, left.height), "white")
            frame.paste(left, (0, 0))
            frame.paste(right, (left.width, 0))
            combined.append(frame.convert("P", palette=Image.ADAPTIVE, colors=64))
        path = OUTPUT / f"{name}.gif"
        combined[0].save(path, save_all=True, append_images=combined[1:], duration=200, loop=0, optimize=True)
        print(f"wrote {path} ({path.stat().st_size / 1e3:.0f} kB, {len(combined)} frames)")
        if violation is None:
            raise RuntimeError(f"the unshielded {env_id} run did not violate in {SECONDS} s; nothing to show")
        still = OUTPUT / f"{name}-violation.png"
        Image.fromarray(violation).save(still, optimize=True)
        print(f"wrote {still} ({still.stat().st_size / 1e3:.0f} kB)")


if __name__ == "__main__":
    np.seterr(all="ignore")  # an unshielded body may leave the picture; that is the point
    main()
