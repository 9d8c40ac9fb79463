"""Cold-cache start-up: seconds from a fresh process to the first shielded step, per env, and
the compile time of each kernel numba compiled on the way (docs: the benchmark guide).

Each env runs in its own process with an empty ``NUMBA_CACHE_DIR``; a last process runs all
four envs with their shields and vector envs in turn, and a second process on that filled
cache times import + make + first shielded step.  Per-kernel seconds come from numba's
``numba:compile`` events (each kernel's own seconds, without those of the kernels it calls).

    python benchmarks/compile_times.py            # all four envs, then all together
    python benchmarks/compile_times.py --env geocbf/Pendulum3D-v0
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

CHILD = r"""
import json, sys, time
start = time.perf_counter()
from numba.core import event

class Recorder(event.Listener):
    # Compiles nest (a kernel compiles the kernels it calls first): each one's own seconds are
    # its time less that of the compiles nested in it.
    def __init__(self):
        self.stack, self.seconds = [], {}
    def on_start(self, ev):
        self.stack.append([time.perf_counter(), 0.0])
    def on_end(self, ev):
        t0, nested = self.stack.pop()
        total = time.perf_counter() - t0
        if self.stack:
            self.stack[-1][1] += total
        name = ev.data["dispatcher"].py_func.__qualname__
        self.seconds[name] = self.seconds.get(name, 0.0) + total - nested

recorder = Recorder()
event.register("numba:compile", recorder)
import gymnasium as gym, numpy as np
import geocbf_gym
from geocbf_gym.shields import CBFShield, VectorCBFShield
ids = sys.argv[1:]
marks = {}
for env_id in ids:
    env = CBFShield(gym.make(env_id))
    env.reset(seed=0)
    env.step(env.action_space.sample())
    marks[env_id] = time.perf_counter() - start
    if len(ids) > 1:
        envs = VectorCBFShield(gym.make_vec(env_id, num_envs=4, vectorization_mode="vector_entry_point"))
        envs.reset(seed=0)
        envs.step(envs.action_space.sample())
        marks[env_id + " +vector"] = time.perf_counter() - start
print(json.dumps({"marks": marks, "kernels": recorder.seconds}))
"""


def run(ids: list[str], cache: str) -> dict:
    """The child's report for ``ids`` on the cache folder ``cache``, with its wall time."""
    start = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-c", CHILD, *ids],
        env=os.environ | {"NUMBA_CACHE_DIR": cache},
        capture_output=True,
        text=True,
        check=True,
    )
    report = json.loads(out.stdout.strip().splitlines()[-1])
    report["wall"] = time.perf_counter() - start
    return report


def main() -> None:
    import geocbf_gym

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", action="append", help="env id (repeatable; default: all four)")
    parser.add_argument("--skip-together", action="store_true", help="skip the all-envs process")
    parser.add_argument("--kernels", type=int, default=6, help="how many of the slowest kernels to list")
    args = parser.parse_args()
    ids = args.env or list(geocbf_gym.ENV_IDS)
    print("| env | empty cache: first shielded step (s) | slowest kernels (s) |")
    print("|---|---|---|")
    for env_id in ids:
        with tempfile.TemporaryDirectory() as cache:
            report = run([env_id], cache)
        slowest = sorted(report["kernels"].items(), key=lambda kv: -kv[1])[: args.kernels]
        kernels = ", ".join(f"{name} {seconds:.1f}" for name, seconds in slowest)
        print(f"| {env_id} | {report['wall']:.1f} | {kernels} |", flush=True)
    if args.skip_together:
        return
    with tempfile.TemporaryDirectory() as cache:
        cold = run(ids, cache)
        warm = run(ids[:1], cache)
    print()
    print(f"all envs, shields and vector envs, empty cache: {cold['wall']:.1f} s ({json.dumps(cold['marks'])})")
    print(f"filled cache, import + make + first shielded step of {ids[0]}: {warm['wall']:.2f} s")


if __name__ == "__main__":
    main()
