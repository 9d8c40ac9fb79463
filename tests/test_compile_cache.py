"""numba's on-disk cache serves the generic kernels in a new process (and stops growing).

A generic kernel is compiled once per system (``systems/kernels.py``).  If its cache entry were
keyed by something that changes between processes — as a function passed as an argument is —
every new process would recompile it (seconds of start-up) and add a cache file.  This runs a
shielded step in two fresh processes sharing an empty cache directory and checks that the second
compiles nothing and writes nothing.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

SNIPPET = """
import json
import gymnasium as gym
import numpy as np
import geocbf_gym
from geocbf_gym.control import safety_filter
from geocbf_gym.shields import CBFShield, VectorCBFShield
from geocbf_gym.systems import kernels

env = CBFShield(gym.make("geocbf/Pendulum3D-v0"))
env.reset(seed=0)
env.step(np.full(3, 0.5))
envs = VectorCBFShield(gym.make_vec("geocbf/Pendulum3D-v0", num_envs=2, vectorization_mode="vector_entry_point"))
envs.reset(seed=0)
envs.step(np.full((2, 3), 0.5))
stats = {}
for name, kernel in (("step", kernels.step), ("advance", kernels.advance), ("observe", kernels.observe),
                     ("shield", safety_filter.shield_kernel)):
    stats[name] = [sum(kernel.stats.cache_hits.values()), sum(kernel.stats.cache_misses.values())]
print(json.dumps(stats))
"""


def _run(cache: Path) -> dict:
    environment = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    out = subprocess.run([sys.executable, "-c", SNIPPET], env=environment, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_second_process_loads_every_generic_kernel_from_the_cache(tmp_path):
    first = _run(tmp_path)
    assert all(misses >= 1 for _, misses in first.values()), first  # compiled (and cached) once
    files = sorted(p.name for p in tmp_path.rglob("*.nbc"))
    second = _run(tmp_path)
    assert all(hits >= 1 and misses == 0 for hits, misses in second.values()), second
    assert sorted(p.name for p in tmp_path.rglob("*.nbc")) == files  # nothing new written
