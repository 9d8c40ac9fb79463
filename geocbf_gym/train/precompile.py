"""Fill the kernel cache ahead of time: ``geocbf compile [--env ID ...]`` (docs: the start-up guide).

The first use of a system compiles its kernels (``systems/compilation.py``) and caches them on
disk; a CI image, a cluster node or a Ray worker that runs this once starts every later
process in about a second.  Each env is exercised as a user reaches it: the single env and
the native vector env through their shields, and the baseline and adversarial policies.

numba compiles in one thread per process, so the envs are compiled in worker processes, one
per core (``workers``), each on another system: with two cores all four shipped envs take about
the time of two, plus the system-independent kernels (which both workers may compile at once at
the start; the cache takes either copy).
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import time
from collections.abc import Callable, Iterable

import gymnasium as gym

import geocbf_gym
from geocbf_gym.control import CBFCLFQP, Adversarial, CLFMinNorm, GeometricPD
from geocbf_gym.shields import CBFShield, VectorCBFShield
from geocbf_gym.systems.compilation import cache_directory

__all__ = ["compile_envs"]


def _exercise(env_id: str) -> None:
    """One reset and step of every object a user makes for ``env_id``."""
    env = CBFShield(gym.make(env_id))
    env.reset(seed=0)
    env.step(env.action_space.sample())
    for policy in (CLFMinNorm(), GeometricPD(), CBFCLFQP(), Adversarial()):
        env.unwrapped.step(policy(env))
    envs = VectorCBFShield(gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point"))
    envs.reset(seed=0)
    envs.step(envs.action_space.sample())
    env.close()
    envs.close()


def _timed_exercise(env_id: str) -> float:
    """:func:`_exercise` in a worker process; its seconds."""
    start = time.perf_counter()
    _exercise(env_id)
    return time.perf_counter() - start


def compile_envs(
    env_ids: Iterable[str], report: Callable[[str], None] = print, workers: int | None = None
) -> dict[str, float]:
    """Compile (or load from the cache) every kernel the given envs use, in ``workers`` processes
    (default: one per core; 1 compiles here); the seconds each env took.

    ``report`` receives one line per env, as each is ready, and a last line naming the cache
    folder."""
    env_ids = list(env_ids)
    for env_id in env_ids:
        if env_id not in geocbf_gym.ENV_IDS:
            raise ValueError(f"unknown env id {env_id!r}, expected one of {list(geocbf_gym.ENV_IDS)}")
    workers = min(len(env_ids), workers or os.cpu_count() or 1)
    seconds = {}
    if workers <= 1:
        for env_id in env_ids:
            seconds[env_id] = _timed_exercise(env_id)
            report(f"{env_id}: ready in {seconds[env_id]:.1f} s")
    else:
        context = multiprocessing.get_context("spawn")  # a fresh process: nothing compiled, nothing inherited
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context) as pool:
            futures = {pool.submit(_timed_exercise, env_id): env_id for env_id in env_ids}
            for future in concurrent.futures.as_completed(futures):
                env_id = futures[future]
                seconds[env_id] = future.result()
                report(f"{env_id}: ready in {seconds[env_id]:.1f} s (in a worker process)")
    folder = cache_directory()
    report(f"kernel cache: {folder}" if folder else "kernel cache: none (compiled in memory; see the warning above)")
    return {env_id: seconds[env_id] for env_id in env_ids}
