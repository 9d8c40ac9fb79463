"""Hostile-policy evaluation of the shield: the runs behind tests/test_shield.py and results/shield/.

``run_episode`` plays one episode of a policy ("random": seeded uniform actions; "adversarial":
:class:`~geocbf_gym.control.Adversarial`, full force at the nearest unsafe region; "greedy":
:class:`~geocbf_gym.control.GreedyAdversarial`, the corner of the input box that brings the least
g lowest one period ahead) with or without the shield and returns what a safety claim needs:
violating steps (any g_i < 0 at any substep), min g over all substeps, interventions and
infeasible QPs.

``geocbf safety --env module:attribute`` runs the same hostile table for an env of one's own
(:func:`load_env`: an env class or a function that returns a geocbf env, e.g. one of the
adding-a-system guide): its episodes from seeds 0, 1, ..., shielded and not.
"""

from __future__ import annotations

import math
from pathlib import Path

import gymnasium as gym
import numpy as np

import geocbf_gym
from geocbf_gym.control import Adversarial, GreedyAdversarial
from geocbf_gym.envs import Disturbance
from geocbf_gym.shields import MAX_CONTROL_PERIOD, CBFShield
from geocbf_gym.train.rollout import Episode, rollout

POLICIES = ("random", "adversarial", "greedy")
PERIODS = (0.005, 0.01, 0.02, 0.04, 0.05, 0.1)  # control periods of the period table (s)


class _UnverifiedPeriodShield(CBFShield):
    """The shield with its period limit lifted, only to *measure* what happens past
    ``MAX_CONTROL_PERIOD`` (the period table); it makes no safety claim there."""

    max_control_period = math.inf


def adversarial_disturbance(seed: int = 0):
    """A :class:`~geocbf_gym.envs.Disturbance` mode: at every sample, the disturbance at its
    bound toward the region of least g (``control.Adversarial``'s direction, d = d̄ ⊙ direction)."""
    push = Adversarial(seed)

    def mode(env, rng):
        return push(env) * env.disturbance_bound

    return mode


def hostile_policy(policy: str, seed: int):
    """The policy named ``policy`` as a rollout policy (``rollout.py``): "random" samples the
    (seeded) action space, "adversarial" is :class:`~geocbf_gym.control.Adversarial` seeded,
    "greedy" :class:`~geocbf_gym.control.GreedyAdversarial` (deterministic)."""
    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
    if policy == "random":
        return lambda env, obs: env.action_space.sample()
    return Adversarial(seed) if policy == "adversarial" else GreedyAdversarial()


def run_episode(
    env_id: str, scenario: str, seed: int, policy: str, shielded: bool, beyond_limit: bool = False, **env_kwargs
) -> Episode:
    """One episode; ``beyond_limit=True`` shields past ``MAX_CONTROL_PERIOD`` (measurement only)."""
    env = gym.make(env_id, scenario=scenario, **env_kwargs)
    return hostile_episode(env, seed, policy, shielded, beyond_limit)


def hostile_episode(env: gym.Env, seed: int, policy: str, shielded: bool, beyond_limit: bool = False) -> Episode:
    """One episode of the hostile ``policy`` in the unshielded geocbf env ``env`` (closed after),
    under the shield if ``shielded``."""
    act = hostile_policy(policy, seed)
    if shielded:
        env = (_UnverifiedPeriodShield if beyond_limit else CBFShield)(env)
    try:
        return rollout(env, act, seed)
    finally:
        env.close()


def load_env(spec: str):
    """The env factory named by ``spec`` = ``"module:attribute"`` (the module importable from the
    current folder or the path): an env class or a function that returns an unshielded geocbf env
    when called without arguments.  A ValueError names what is wrong."""
    import importlib
    import sys

    module_name, _, attribute = spec.partition(":")
    if not module_name or not attribute:
        raise ValueError(f"--env must be 'module:attribute' (e.g. my_envs:make_env), got {spec!r}")
    if "" not in sys.path and "." not in sys.path:  # a console script does not put the current folder there
        sys.path.insert(0, "")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"--env {spec!r}: cannot import {module_name!r} ({exc})") from None
    factory = getattr(module, attribute, None)
    if not callable(factory):
        raise ValueError(f"--env {spec!r}: {module_name} has no callable {attribute!r}")
    probe = factory()
    model = getattr(probe, "unwrapped", probe)
    if not (isinstance(probe, gym.Env) and hasattr(model, "kernels") and hasattr(model, "scenario_gains")):
        raise ValueError(f"--env {spec!r} made a {type(model).__name__}, not a geocbf env (ManifoldSafetyEnv)")
    probe.close()
    return factory


def scenario_runs(random_seeds: int, env_id: str = geocbf_gym.PAPER_ENV_IDS[0]) -> list[tuple[str, int]]:
    """The env's named scenarios and ``random_seeds`` random ones: (scenario, seed) pairs."""
    named = geocbf_gym.scenario_names(env_id)[:-1]
    return [(name, 0) for name in named] + [("random", seed) for seed in range(random_seeds)]


# ----------------------------------------------------------------------------- report
def _aggregate(results: list[Episode]) -> dict:
    steps = sum(r.steps for r in results)
    return {
        "episodes": len(results),
        "steps": steps,
        "violating_episodes": sum(r.violations > 0 for r in results),
        "violating_steps": sum(r.violations for r in results),
        "g_min": min(r.g_min for r in results),
        "intervention_rate": sum(r.interventions for r in results) / steps,
        "infeasible": sum(r.infeasible for r in results),
    }


_HOSTILE_HEADER = [
    "| env | policy | episodes | shielded: violating steps | shielded: min g | intervention rate "
    "| infeasible QPs | unshielded: violating episodes | unshielded: min g |",
    "|---|---|---|---|---|---|---|---|---|",
]


def _hostile_row(label: str, policy: str, shielded: list[Episode], unshielded: list[Episode]) -> str:
    shielded, unshielded = _aggregate(shielded), _aggregate(unshielded)
    return (
        f"| {label} | {policy} | {shielded['episodes']} | {shielded['violating_steps']} "
        f"| {shielded['g_min']:+.4f} | {shielded['intervention_rate']:.2f} | {shielded['infeasible']} "
        f"| {unshielded['violating_episodes']} / {unshielded['episodes']} | {unshielded['g_min']:+.3g} |"
    )


def env_report(spec: str, output: Path, episodes: int = 50, progress=None) -> str:
    """Write ``output/README.md``: the hostile table of the env of ``spec`` (:func:`load_env`),
    ``episodes`` episodes per policy (seeds 0, 1, ...), shielded and not; return the table."""
    factory = load_env(spec)
    output.mkdir(parents=True, exist_ok=True)
    rows = list(_HOSTILE_HEADER)
    for policy in progress(POLICIES) if progress else POLICIES:
        runs = {shielded: [hostile_episode(factory(), seed, policy, shielded) for seed in range(episodes)]
                for shielded in (True, False)}  # fmt: skip
        rows.append(_hostile_row(f"`{spec}`", policy, runs[True], runs[False]))
    table = "\n".join(rows)
    text = f"""# The shield against hostile policies: `{spec}`

`geocbf safety --env {spec}` — {episodes} episodes per policy (seeds 0–{episodes - 1}), full
episodes, the env's own control period.  Policies: `random` (seeded uniform actions),
`adversarial` (full force toward the region of least g) and `greedy` (the corner of the input
box that brings the least g lowest one period ahead).  A violation is g_i < 0 at any physics
substep.  The shield runs with its defaults, the constants the system declares.

{table}
"""
    (output / "README.md").write_text(text)
    return table


def main(output: Path, random_seeds: int = 50, period_seeds: int = 50, progress=None) -> str:
    """Write ``output/README.md``: hostile policies with and without the shield, and min g
    against the control period."""
    output.mkdir(parents=True, exist_ok=True)
    rows = list(_HOSTILE_HEADER)
    cases = [(env_id, policy) for env_id in geocbf_gym.ENV_IDS for policy in POLICIES]
    for env_id, policy in progress(cases) if progress else cases:
        runs = scenario_runs(random_seeds, env_id)
        shielded = [run_episode(env_id, sc, seed, policy, True) for sc, seed in runs]
        unshielded = [run_episode(env_id, sc, seed, policy, False) for sc, seed in runs]
        rows.append(_hostile_row(env_id, policy, shielded, unshielded))
    period_rows = [
        "| env | control period (ms) | accepted | policy | episodes | violating steps | min g | infeasible QPs |",
        "|---|---|---|---|---|---|---|---|",
    ]
    cases = [(env_id, period, policy) for env_id in geocbf_gym.ENV_IDS for period in PERIODS for policy in POLICIES]
    for env_id, period, policy in progress(cases) if progress else cases:
        accepted = period <= MAX_CONTROL_PERIOD
        period_runs = scenario_runs(period_seeds, env_id)
        agg = _aggregate(
            [
                run_episode(env_id, sc, seed, policy, True, beyond_limit=not accepted, control_period=period)
                for sc, seed in period_runs
            ]
        )
        period_rows.append(
            f"| {env_id} | {period * 1e3:g} | {'yes' if accepted else 'refused'} | {policy} | {agg['episodes']} "
            f"| {agg['violating_steps']} | {agg['g_min']:+.4f} | {agg['infeasible']} |"
        )
    from geocbf_gym.shields import DEFAULT_LINEAR_RATE

    systems = [gym.make(env_id).unwrapped.system for env_id in geocbf_gym.ENV_IDS]
    margins = {system.manifold: system.shield_margin for system in systems}
    energy_limits = {system.manifold: system.shield_energy_limit for system in systems}

    text = f"""# The shield against hostile policies

`geocbf safety` — every env, its named scenarios (the paper's two; the free flyer's
inspection) and {random_seeds} random scenarios (seeds 0–{random_seeds - 1}), full episodes,
control period 20 ms.  Policies: `random` (seeded uniform actions), `adversarial` (full force
toward the region of least g, a = −sign(φ0)) and `greedy` (of the 2ᵐ corners of the input box,
the one whose held input brings the least g lowest one period ahead, predicted to second order:
`control.GreedyAdversarial`).  A violation is g_i < 0 at any physics substep.
Shield defaults: margin {margins}, energy cap {energy_limits} (on ½vᵀMv; the free flyer's on
½vᵀWv, which caps speed and spin apart), linear class-K rate κ = {DEFAULT_LINEAR_RATE}/s
and the sampled-data rule: the class-K rate capped at 1/Δ and the held input verified over
each period (docs/theory/sampled-data.md, `geocbf_gym/shields/cbf_shield.py`).

{chr(10).join(rows)}

## Violations and min g against the control period

The shield accepts control periods up to `MAX_CONTROL_PERIOD` = {MAX_CONTROL_PERIOD * 1e3:g} ms and
refuses longer ones at construction.  The three policies, shielded with the same defaults, on the
named scenarios and {period_seeds} random ones (seeds 0–{period_seeds - 1}); the rows marked
*refused* were measured with the limit lifted, to show why it is there:

{chr(10).join(period_rows)}
"""
    (output / "README.md").write_text(text)
    return "\n".join(rows) + "\n\n" + "\n".join(period_rows)


#: The plant errors of the disturbance table: the disturbance as a fraction of the input bound
#: ū, and the mass and inertia scales of the plant, within the range the robust shield declares.
DISTURBANCE_FRACTION = 0.3
MODEL_SCALES = (0.8, 1.25)


def plant_errors(env_id: str) -> list[tuple[str, dict, dict]]:
    """The disturbance table's plants for ``env_id``: (label, env options, the robust shield's
    declared bounds), the disturbance a fraction ``DISTURBANCE_FRACTION`` of the env's input bound."""
    bound = DISTURBANCE_FRACTION * np.asarray(gym.make(env_id).unwrapped.scenario_action_limit, dtype=float)
    declared_disturbance = {"disturbance_bound": bound}
    declared_scale = {"model_scale": MODEL_SCALES}
    percent = f"{DISTURBANCE_FRACTION:.0%} of ū"
    return [
        (
            f"disturbance {percent}, adversarial",
            {"disturbance": Disturbance(bound, adversarial_disturbance(0))},
            declared_disturbance,
        ),
        (f"disturbance {percent}, random", {"disturbance": Disturbance(bound, "random")}, declared_disturbance),
        *((f"mass and inertia ×{scale:g}", {"model_scale": scale}, declared_scale) for scale in MODEL_SCALES),
    ]


def disturbance_report(output: Path, seeds: int = 8, max_steps: int = 500, progress=None) -> str:
    """Write ``output/disturbances.md``: each env's plant errors (:func:`plant_errors`) under the
    hostile policies, unshielded, with the nominal shield and with the robust one."""
    rows = [
        "| env | plant | policy | shield | episodes | violating steps | min g | infeasible QPs | intervention rate |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    cases = [
        (env_id, plant, policy)
        for env_id in geocbf_gym.ENV_IDS
        for plant in plant_errors(env_id)
        for policy in POLICIES
    ]
    for env_id, (label, env_options, declared), policy in progress(cases) if progress else cases:
        for shield, options in (("none", None), ("nominal", {}), ("robust", declared)):
            episodes = []
            for seed in range(seeds):
                env = gym.make(env_id, scenario="random", **env_options)
                if options is not None:
                    env = CBFShield(env, **options)
                episodes.append(rollout(env, hostile_policy(policy, seed), seed, max_steps=max_steps))
                env.close()
            agg = _aggregate(episodes)
            rate = "" if options is None else f"{agg['intervention_rate']:.2f}"
            infeasible = "" if options is None else agg["infeasible"]
            rows.append(
                f"| {env_id} | {label} | {policy} | {shield} | {agg['episodes']} | {agg['violating_steps']} "
                f"| {agg['g_min']:+.4f} | {infeasible} | {rate} |"
            )
    table = "\n".join(rows)
    low, high = MODEL_SCALES
    text = f"""# The shield on a plant that differs from its model

`geocbf safety --disturbances` — every env, random scenarios (seeds 0–{seeds - 1}), the first
{max_steps} steps (10 s at 20 ms), the hostile policies of the main table.  The plant differs from
the shield's model (`geocbf_gym/envs/disturbances.py`): an input disturbance of up to
{DISTURBANCE_FRACTION:.0%} of the input bound ū on every input (`adversarial`: at each sample, at its bound
toward the region of least g; `random`: uniform in the box, drawn every period), or a mass and
inertia {low:g} or {high:g} times the model's.  Shields: `nominal`, the defaults (the model's
rows); `robust`, the same with the declared error (`disturbance_bound` = {DISTURBANCE_FRACTION:.0%} of ū, or
`model_scale=({low:g}, {high:g})`), whose every hard row asks for the most such a plant can take
from it (`geocbf_gym/control/safety_filter.py`, "Robust rows").  A violation is g_i < 0 at any
physics substep.

{table}
"""
    output.mkdir(parents=True, exist_ok=True)
    (output / "disturbances.md").write_text(text)
    return table
