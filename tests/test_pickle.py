"""Envs, shields, vector envs and vector shields pickle (pickle and cloudpickle), fresh and
mid-episode, and the copy continues bit for bit: what multiprocessing, Ray actors and saving an
env mid-episode need.  The compiled kernels' entry points are dropped and bound again."""

import pickle

import cloudpickle
import gymnasium as gym
import numpy as np
import pytest

import geocbf_gym
from geocbf_gym.shields import CBFShield, VectorCBFShield

PICKLERS = {"pickle": pickle, "cloudpickle": cloudpickle}


def _single(env_id: str, shielded: bool):
    env = gym.make(env_id, scenario="random")
    return CBFShield(env) if shielded else env


def _vector(env_id: str, shielded: bool):
    envs = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point", scenario="random")
    return VectorCBFShield(envs) if shielded else envs


def _same(a, b) -> None:
    """Equal step or reset results: observations, rewards, flags and the info's arrays."""
    for x, y in zip(a, b):
        if isinstance(x, dict):
            assert x.keys() == y.keys()
            for key in x:
                _same((x[key],), (y[key],))
        elif isinstance(x, np.ndarray) or np.isscalar(x):
            np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("pickler", list(PICKLERS))
@pytest.mark.parametrize("shielded", [False, True], ids=["plain", "shielded"])
@pytest.mark.parametrize("make", [_single, _vector], ids=["single", "vector"])
@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_a_pickled_env_continues_bit_for_bit(env_id, make, shielded, pickler):
    dumps, loads = PICKLERS[pickler].dumps, PICKLERS[pickler].loads
    env = make(env_id, shielded)
    fresh = loads(dumps(env))  # before any reset
    _same(env.reset(seed=7), fresh.reset(seed=7))
    rng = np.random.default_rng(0)
    for _ in range(4):
        action = rng.uniform(-1, 1, env.action_space.shape)
        _same(env.step(action), fresh.step(action))
    copy = loads(dumps(env))  # mid-episode
    for _ in range(6):
        action = rng.uniform(-1, 1, env.action_space.shape)
        _same(env.step(action), copy.step(action))
    env.close()


def test_an_unpickled_shield_runs_the_kernels_already_compiled():
    # The shield's settings hold the library's cached read-only constants (the metric, T); an
    # unpickled shield holds writable copies.  Both reach the kernels as read-only views, so the
    # copy runs the compiled kernels instead of compiling them again (18-54 s per env before).
    from geocbf_gym.control import safety_filter
    from geocbf_gym.systems import kernels

    env = CBFShield(gym.make("geocbf/PointMass3D-v0"))
    env.reset(seed=0)
    env.step(np.full(3, 0.5))
    compiled = {kernel: set(kernel.signatures) for kernel in (safety_filter.shielded_step, kernels.step)}
    copy = pickle.loads(pickle.dumps(env))
    assert copy._core.filter.system.metric_diagonal.flags.writeable  # the copy's constants are writable
    copy.step(np.full(3, 0.5))
    assert {kernel: set(kernel.signatures) for kernel in compiled} == compiled
