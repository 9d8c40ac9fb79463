"""Cold-cache start-up, kernel by kernel: seconds from a fresh process to the first shielded step
of each env on an empty numba cache, with the compile seconds of every kernel compiled on the
way (each kernel's own, without the kernels it calls), then all four envs with their vector
shields on one empty cache, and one env on that filled cache.  The measurement is
``geocbf_gym.train.benchmark.first_steps`` (section 8 of ``geocbf benchmark``); this lists more.

    python benchmarks/compile_times.py                 # all four envs, then all together
    python benchmarks/compile_times.py --env geocbf/Pendulum3D-v0 --kernels 40 --skip-together
"""

from __future__ import annotations

import argparse
import json
import tempfile

import geocbf_gym
from geocbf_gym.train.benchmark import first_steps


def main() -> None:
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
            report = first_steps([env_id], cache)
        slowest = sorted(report["kernels"].items(), key=lambda kv: -kv[1])[: args.kernels]
        kernels = ", ".join(f"{name} {seconds:.1f}" for name, seconds in slowest)
        print(f"| {env_id} | {report['wall']:.1f} | {kernels} |", flush=True)
    if args.skip_together:
        return
    with tempfile.TemporaryDirectory() as cache:
        cold = first_steps(ids, cache, vector=True)
        warm = first_steps(ids[:1], cache)
    marks = json.dumps({k: round(v, 1) for k, v in cold["marks"].items()})
    print(f"\nall envs with their vector shields, empty cache: {cold['wall']:.1f} s (cumulative: {marks})")
    print(f"filled cache, import + make + first shielded step of {ids[0]}: {warm['wall']:.2f} s")


if __name__ == "__main__":
    main()
