"""Fill the kernel cache ahead of time: ``geocbf compile [--env ID ...]`` (docs: the start-up guide).

The first use of a system compiles its kernels (``systems/compilation.py``) and caches them on
disk; a CI image, a cluster node or a Ray worker that runs this once starts every later
process in about a second.  Each env is exercised as a user reaches it: the single env and
the native vector env through their shields, and the baseline and adversarial policies.

numba compiles in one thread per process, so the work runs in worker processes, one per core
(``workers``), in an order that keeps every core busy and compiles nothing twice: first the
system-independent QP solver beside each env's unshielded kernels (its env step, vector env and
the baselines that need no QP), then each env's shielded kernels, which load the solver from
the cache by then.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import time
from collections.abc import Callable, Iterable

import gymnasium as gym

import geocbf_gym
from geocbf_gym.control import CBFCLFQP, Adversarial, CLFMinNorm, GeometricPD, qp
from geocbf_gym.shields import CBFShield, VectorCBFShield
from geocbf_gym.systems.compilation import HELPER_VARIABLE, cache_directory

__all__ = ["compile_envs"]


def _unshielded(env_id: str) -> None:
    """One reset and step of the env and its native vector env, a step of the baselines that
    solve no QP, and a reset in each of the env's named scenarios (drawing a random one checks
    its regions and start with kernels of its own)."""
    for scenario in geocbf_gym.scenario_names(env_id):
        gym.make(env_id, scenario=scenario).reset(seed=0)
    env = gym.make(env_id)
    env.reset(seed=0)
    env.step(env.action_space.sample())
    for policy in (GeometricPD(), Adversarial()):
        env.unwrapped.step(policy(env))
    envs = gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point")
    envs.reset(seed=0)
    envs.step(envs.action_space.sample())
    env.close()
    envs.close()


def _shielded(env_id: str) -> None:
    """One reset and step of the env and its vector env through their shields, and a step of the
    QP baselines."""
    env = CBFShield(gym.make(env_id))
    env.reset(seed=0)
    env.step(env.action_space.sample())
    for policy in (CLFMinNorm(), CBFCLFQP()):
        env.unwrapped.step(policy(env))
    envs = VectorCBFShield(gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point"))
    envs.reset(seed=0)
    envs.step(envs.action_space.sample())
    env.close()
    envs.close()


def _without_helpers() -> None:
    """A worker's set-up: its shields start no helper process (``compilation.compile_beside``),
    since the solver is one of the parts scheduled here."""
    os.environ[HELPER_VARIABLE] = "0"


def _timed(part: Callable, *arguments) -> float:
    """``part(*arguments)`` (in a worker process); its seconds."""
    start = time.perf_counter()
    part(*arguments)
    return time.perf_counter() - start


def compile_envs(
    env_ids: Iterable[str], report: Callable[[str], None] = print, workers: int | None = None
) -> dict[str, float]:
    """Compile (or load from the cache) every kernel the given envs use, in ``workers`` processes
    (default: one per core; 1 compiles here); the seconds each env's two parts took (the
    system-independent kernels are not counted in any env's).

    ``report`` receives one line per env, as each is ready, and a last line naming the cache
    folder."""
    env_ids = list(env_ids)
    for env_id in env_ids:
        if env_id not in geocbf_gym.ENV_IDS:
            raise ValueError(f"unknown env id {env_id!r}, expected one of {list(geocbf_gym.ENV_IDS)}")
    # (part, its arguments) in the order of the module docstring; an env is ready once both its parts are.
    parts = [(qp.compile_solver, ()), *((_unshielded, (e,)) for e in env_ids), *((_shielded, (e,)) for e in env_ids)]
    workers = min(len(parts), workers or os.cpu_count() or 1)
    seconds = dict.fromkeys(env_ids, 0.0)

    def done(part, arguments, elapsed: float, where: str) -> None:
        if arguments:
            seconds[arguments[0]] += elapsed
            if part is _shielded:
                report(f"{arguments[0]}: ready in {seconds[arguments[0]]:.1f} s{where}")

    if workers <= 1:
        for part, arguments in parts:
            done(part, arguments, _timed(part, *arguments), "")
    else:
        context = multiprocessing.get_context("spawn")  # a fresh process: nothing compiled, nothing inherited
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context, initializer=_without_helpers) as pool:
            futures = {pool.submit(_timed, part, *arguments): (part, arguments) for part, arguments in parts}
            for future in concurrent.futures.as_completed(futures):
                done(*futures[future], future.result(), " (in worker processes)")
    folder = cache_directory()
    report(f"kernel cache: {folder}" if folder else "kernel cache: none (compiled in memory; see the warning above)")
    return {env_id: seconds[env_id] for env_id in env_ids}
