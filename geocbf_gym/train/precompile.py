"""Fill the kernel cache ahead of time: ``geocbf compile [--env ID ...]`` (docs: the start-up guide).

The first use of a system compiles its kernels (``systems/compilation.py``) and caches them on
disk; a CI image, a cluster node or a Ray worker that runs this once starts every later
process in about a second.  Each env is exercised as a user reaches it: the single env and
the native vector env through their shields, and the baseline and adversarial policies.
"""

from __future__ import annotations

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


def compile_envs(env_ids: Iterable[str], report: Callable[[str], None] = print) -> dict[str, float]:
    """Compile (or load from the cache) every kernel the given envs use; the seconds each took.

    ``report`` receives one line per env and a last line naming the cache folder."""
    seconds = {}
    for env_id in env_ids:
        if env_id not in geocbf_gym.ENV_IDS:
            raise ValueError(f"unknown env id {env_id!r}, expected one of {list(geocbf_gym.ENV_IDS)}")
    for env_id in env_ids:
        start = time.perf_counter()
        _exercise(env_id)
        seconds[env_id] = time.perf_counter() - start
        report(f"{env_id}: ready in {seconds[env_id]:.1f} s")
    folder = cache_directory()
    report(f"kernel cache: {folder}" if folder else "kernel cache: none (compiled in memory; see the warning above)")
    return seconds
