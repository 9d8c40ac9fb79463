"""The env pages of the docs, written from the envs themselves: ``docs/envs/<Env>.md``.

Each page is the env class's docstring (the Gymnasium env-page sections), with the animated
picture and the violating frame of ``episode_gifs.py`` on top, a table of every observation slot computed from the env's
system, and its scenarios from the scenario file's docstring.  So the page cannot drift from the
code: ``tests/test_docs.py`` fails when a committed page differs from what this writes::

    python docs/_scripts/env_pages.py
"""

from __future__ import annotations

import importlib
import inspect
import re
from pathlib import Path

import gymnasium as gym

import geocbf_gym

PAGES = Path(__file__).resolve().parents[1] / "envs"


def _links(text: str) -> str:
    """Mentions of a theory page become links (the pages sit one folder below docs/)."""
    return re.sub(r"docs/theory/([\w-]+)\.md", lambda m: f"[theory: {m.group(1)}](../theory/{m.group(1)}.md)", text)


def observation_rows(env) -> list[tuple[str, str, str]]:
    """(indices, content, bounds) of every observation slot, in the layout of ``envs/base.py``."""
    system = env.system
    nq, nv = system.state_size - system.velocity_dim, system.velocity_dim
    rows, at = [], 0

    def add(size: int, content: str, bounds: str) -> None:
        nonlocal at
        indices = f"{at}" if size == 1 else f"{at}–{at + size - 1}"
        rows.append((indices, content, bounds))
        at += size

    q_bounds = "±∞" if system.configuration_bound is None else f"±{system.configuration_bound:g}"
    # How each slot is written: for a point, a rotation or a pose of SE(3).
    kind = {(3,): "point", (3, 3): "rotation", (4, 4): "pose"}[system.configuration_shape]
    texts = {
        "point": (
            "configuration q",
            "velocity v = q̇",
            "reference q_d(t)",
            "reference rate q̇_d",
            "centre c(t)",
            "centre rate ċ",
        ),
        "rotation": (
            "configuration R, row-major",
            "velocity v (the body rate Ω)",
            "reference R_d(t), row-major",
            "reference body rate Ω_d",
            "centre R_c(t), row-major",
            "centre body rate Ω_c",
        ),
        "pose": (
            "configuration: the pose [[R, p], [0, 1]], row-major",
            "velocity (v, Ω): v inertial, Ω body",
            "reference pose at t, row-major",
            "reference rate (ṗ_d, Ω_d)",
            "centre: a point (3 entries) or a rotation (9), zero-padded",
            "centre rate (3 entries), zero-padded",
        ),
    }[kind]
    q_text, v_text, reference_text, reference_rate_text, centre_text, centre_rate_text = texts
    add(nq, q_text, q_bounds)
    add(nv, v_text, "±∞")
    add(nq, reference_text, q_bounds)
    add(nv, reference_rate_text, "±∞")
    add(1, "tracking error Ψ(q, q_d)", "[0, ∞)")
    add(nv, "position error e_q", "±∞")
    add(nv, "velocity error e_v", "±∞")
    for slot in range(env.max_regions):
        add(nq, f"region {slot}: {centre_text}", q_bounds)
        add(nv, f"region {slot}: {centre_rate_text}", "±∞")
        add(1, f"region {slot}: b(t)", "±∞")
        add(1, f"region {slot}: ḃ(t)", "±∞")
        add(1, f"region {slot}: side s (+1 keep-in, −1 keep-out)", "[−1, 1]")
        add(1, f"region {slot}: active flag (1 if the scenario has this region)", "[0, 1]")
        add(1, f"region {slot}: g = s (b − Ψ(q, c))", "±∞")
    add(1, "t / horizon", "[0, ∞)")
    assert at == env.observation_space.shape[0]
    return rows


def page(env_id: str) -> str:
    env = gym.make(env_id).unwrapped
    cls = type(env)
    name = env_id.split("/")[1].removesuffix("-v0")
    doc = _links(inspect.cleandoc(cls.__doc__))
    table = "\n".join(
        ["| index | content | bounds |", "|---|---|---|"]
        + [f"| {i} | {content} | {bounds} |" for i, content, bounds in observation_rows(env)]
    )
    slots = (
        f"\n\n### Every slot\n\nUnused region slots (a scenario has 1 to {env.max_regions} regions) are all "
        'zero, active flag included, so every entry is finite.  `info["g"]` and `info["g_min"]` '
        "hold one value per slot, +inf in the unused ones.  ±∞ stands for float32's largest value.\n\n" + table
    )
    family = importlib.import_module(env.scenario_family.random_parts.__module__)
    scenarios = _links(inspect.cleandoc(family.__doc__).split("\n", 1)[1].strip())
    names = env.scenario_family.names
    named = names[:-1]
    origin = (
        "`paper-static` and `paper-moving` are the paper's"
        if named == ("paper-static", "paper-moving")
        else " and ".join(f"`{name}`" for name in named) + " is this env's own"
    )
    scenarios = (
        f"## Scenarios\n\n{origin} "
        f'([theory: scenarios](../theory/scenarios.md)); `{names[0]}` is the default (`gym.make("{env_id}")`), '
        "and `random` draws a new scenario at every reset.  "
        + scenarios
        + "\n\nEvery random draw is strictly safe at the start and safely controllable within the input "
        "limit; [theory: scenarios](../theory/scenarios.md) states the guarantees.\n\n"
    )
    sections = doc.split("\n## ")
    out = []
    for section in sections:
        heading = section.split("\n", 1)[0].lstrip("# ").strip()
        if heading == "Arguments":
            out.append(scenarios.rstrip() + "\n")
        out.append("## " + section.lstrip("# ") + (slots if heading == "Observation Space" else ""))
    picture = (
        f"![A shielded and an unshielded episode](../_static/envs/{name}.gif)\n\n"
        f"*The {named[-1]} scenario under the adversarial policy (full force toward the nearest boundary), "
        "through `CBFShield` (left) and without it (right), from the same seed; "
        "written by `docs/_scripts/episode_gifs.py`.*\n\n"
        f"![The unshielded run's frame at its first violating step](../_static/envs/{name}-violation.png)\n\n"
        "*One `rgb_array` frame: the unshielded run at its first violating step.  The legend names every "
        "mark and the allowed side of each region, the status line gives min g (safe or VIOLATION), a "
        "violating frame has a red border, and the strip shows each region's g over the episode so far.*\n\n"
    )
    return f"# {env_id}\n\n{picture}" + "\n\n".join(part.strip() for part in out) + "\n"


def main() -> None:
    PAGES.mkdir(exist_ok=True)
    for env_id in geocbf_gym.ENV_IDS:
        path = PAGES / f"{env_id.split('/')[1].removesuffix('-v0')}.md"
        path.write_text(page(env_id))
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
