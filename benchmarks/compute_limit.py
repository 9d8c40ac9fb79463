"""The compute limit of a vector env's step, and how close the env comes to it.

The limit is a minimal kernel, written for one case only, that does the work of one step of
``geocbf/PointMass3D-v0``'s paper-moving scenario: the same RK4 substeps (the env's default 4),
every region's constraint at every substep (the two obstacles' centres move on circles, so each
sample takes sines and cosines), the observation of the same layout and the reward.  It knows
the system, the curve kind and the layout in advance, so it has no dispatch, no generic curve
sampling and no calls.  It is checked to give the env's own states, observations, g and rewards
(to rounding), then timed against the env's step kernel (``EnvKernels.step``) and the whole
vector step (``envs.step``), N = 1024 sub-envs, µs per sub-env, the best of seven rounds that
time the three in turn::

    python benchmarks/compute_limit.py

The issue's budget: a sub-env step within 1.5× of this limit (or ≤ 0.05× a Pendulum-v1 step).
"""

from __future__ import annotations

import math
import time

import gymnasium as gym
import numba
import numpy as np

import geocbf_gym  # noqa: F401  (registers the envs)
from geocbf_gym.envs.base import TRACKING_WEIGHTS
from geocbf_gym.systems import kernels

N = 1024
CENTRE, RADIUS, SIGN = kernels.REGION_CENTRE, kernels.REGION_RADIUS, kernels.REGION_SIGN


@numba.njit(inline="always")
def _axis(row, t, k):
    """Value and rate of axis k of a harmonic curve row (offset + amplitude sin(frequency t + phase))."""
    offset, amplitude, frequency, phase = row[1 + 5 * k], row[3 + 5 * k], row[4 + 5 * k], row[5 + 5 * k]
    if amplitude == 0.0:
        return offset, 0.0
    angle = frequency * t + phase
    return offset + amplitude * math.sin(angle), amplitude * frequency * math.cos(angle)


@numba.njit(inline="always")
def _ball(row, t, x):
    """g = s (b − |q − c(t)|²) of a ball region row with a harmonic centre, and c(t), ċ(t)."""
    c0, r0 = _axis(row[CENTRE:], t, 0)
    c1, r1 = _axis(row[CENTRE:], t, 1)
    c2, r2 = _axis(row[CENTRE:], t, 2)
    d0, d1, d2 = x[0] - c0, x[1] - c1, x[2] - c2
    return row[SIGN] * (row[RADIUS + 1] - (d0 * d0 + d1 * d1 + d2 * d2)), c0, c1, c2, r0, r1, r2


@numba.njit
def limit_step(X, U, A, regions, references, steps, horizon, obs, g_min, g, reward, period, n, mass, weights):
    """One step of every sub-env: the point mass, harmonic centres, constant radii, 3 regions."""
    limit_rows(X, U, A, regions, references, steps, horizon, obs, g_min, g, reward, period, n, mass, weights,
               0, X.shape[0])  # fmt: skip


@numba.njit(parallel=True)
def limit_step_threads(X, U, A, regions, references, steps, horizon, obs, g_min, g, reward, period, n, mass, weights):
    """:func:`limit_step` with the sub-envs split between the threads (``prange``), each with its
    own work arrays."""
    envs, chunks = X.shape[0], numba.get_num_threads()
    for c in numba.prange(chunks):
        limit_rows(X, U, A, regions, references, steps, horizon, obs, g_min, g, reward, period, n, mass, weights,
                   c * envs // chunks, (c + 1) * envs // chunks)  # fmt: skip


@numba.njit
def limit_rows(X, U, A, regions, references, steps, horizon, obs, g_min, g, reward, period, n, mass, weights, first,
               last):  # fmt: skip
    """The step of sub-envs first, ..., last − 1."""
    stage, k1, k2, k3, k4, x = np.empty(6), np.empty(6), np.empty(6), np.empty(6), np.empty(6), np.empty(6)
    dt = period / n
    for i in range(first, last):
        for j in range(6):
            x[j] = X[i, j]
        a0, a1, a2 = U[i, 0] / mass, U[i, 1] / mass, U[i, 2] / mass
        for r in range(regions.shape[1]):
            g_min[i, r] = np.inf
        for s in range(1, n + 1):
            for j in range(3):
                k1[j] = x[3 + j]
            k1[3], k1[4], k1[5] = a0, a1, a2
            for j in range(6):
                stage[j] = x[j] + 0.5 * dt * k1[j]
            for j in range(3):
                k2[j] = stage[3 + j]
            k2[3], k2[4], k2[5] = a0, a1, a2
            for j in range(6):
                stage[j] = x[j] + 0.5 * dt * k2[j]
            for j in range(3):
                k3[j] = stage[3 + j]
            k3[3], k3[4], k3[5] = a0, a1, a2
            for j in range(6):
                stage[j] = x[j] + dt * k3[j]
            for j in range(3):
                k4[j] = stage[3 + j]
            k4[3], k4[4], k4[5] = a0, a1, a2
            for j in range(6):
                x[j] += dt / 6.0 * (k1[j] + 2.0 * (k2[j] + k3[j]) + k4[j])
            t = steps[i] * period + s * dt
            for r in range(regions.shape[1]):
                g_min[i, r] = min(g_min[i, r], _ball(regions[i, r], t, x)[0])
        for j in range(6):
            X[i, j] = x[j]
        steps[i] += 1
        t = steps[i] * period
        o = obs[i]
        for j in range(6):
            o[j] = x[j]
        psi = speed = 0.0
        for k in range(3):
            c, c_rate = _axis(references[i], t, k)
            o[6 + k], o[9 + k] = c, c_rate
            e, e_v = x[k] - c, x[3 + k] - c_rate
            psi += e * e
            speed += e_v * e_v
            o[13 + k], o[16 + k] = 2.0 * e, e_v
        o[12] = psi
        at = 19
        for r in range(regions.shape[1]):
            row = regions[i, r]
            g[i, r], c0, c1, c2, r0, r1, r2 = _ball(row, t, x)
            o[at], o[at + 1], o[at + 2], o[at + 3], o[at + 4], o[at + 5] = c0, c1, c2, r0, r1, r2
            o[at + 6], o[at + 7], o[at + 8], o[at + 9], o[at + 10] = row[RADIUS + 1], 0.0, row[SIGN], 1.0, g[i, r]
            at += 11
        o[at] = t / horizon[i]
        effort = 0.0
        for j in range(3):
            effort += A[i, j] * A[i, j]
        reward[i] = -(weights[0] * psi + weights[1] * speed + weights[2] * effort) * period


def measure(n_envs: int) -> dict[str, float]:
    """µs per sub-env step of the limit kernel (serial and over the threads), the env's step
    kernel and the whole vector step, N = ``n_envs``; the limit checked to give the env's numbers."""
    envs = gym.make_vec(
        "geocbf/PointMass3D-v0", num_envs=n_envs, vectorization_mode="vector_entry_point", scenario="paper-moving"
    )
    envs.reset(seed=0)
    env = envs.unwrapped.kernels
    period, substeps = envs.unwrapped.control_period, envs.unwrapped.substeps
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=env.A.shape).astype(np.float32)
    env.A[:] = actions
    env.U[:] = env.limit * actions
    state, steps = env.X.copy(), env.steps.copy()
    mine = {name: np.zeros_like(getattr(env, name)) for name in ("obs", "g_min", "g", "reward")}
    X, my_steps = state.copy(), steps.copy()
    arguments = (X, env.U, env.A, env.regions, env.references, my_steps, env.horizon, mine["obs"], mine["g_min"],
                 mine["g"], mine["reward"], period, substeps, 2.5, TRACKING_WEIGHTS)  # fmt: skip
    env.step(period, substeps)
    for kernel in (limit_step, limit_step_threads):
        X[:], my_steps[:] = state, steps
        kernel(*arguments)
        gaps = {"state": np.abs(X - env.X).max(), **{k: np.abs(v - getattr(env, k)).max() for k, v in mine.items()}}
        assert max(gaps.values()) < 1e-12, gaps
    agreement = ", ".join(f"{k} {v:.1e}" for k, v in gaps.items())
    print(f"N = {n_envs}: the limit kernels give the env's numbers: {agreement}")

    repeats = max(20, 300_000 // n_envs)

    def seconds(call) -> float:
        env.X[:], env.steps[:], X[:], my_steps[:] = state, steps, state, steps
        start = time.perf_counter()
        for _ in range(repeats):
            call()
        return (time.perf_counter() - start) / repeats / n_envs

    calls = {
        "limit": lambda: limit_step(*arguments),
        "limit, threads": lambda: limit_step_threads(*arguments),
        "kernel": lambda: env.step(period, substeps),
        "whole": lambda: envs.step(actions),
    }
    # Seven rounds, each timing the calls in turn, so that the machine's drift over the run
    # reaches all alike; the best round of each.
    rounds = [{name: seconds(call) for name, call in calls.items()} for _ in range(7)]
    return {name: min(r[name] for r in rounds) * 1e6 for name in calls}


def main() -> None:
    for n_envs in (N, 64):
        t = measure(n_envs)
        limit = t["limit"]
        print(f"µs per sub-env step (N = {n_envs}): compute limit {limit:.3f} ({t['limit, threads']:.3f} over "
              f"{numba.get_num_threads()} threads, {limit / t['limit, threads']:.2f}x faster), the env's step kernel "
              f"{t['kernel']:.3f} ({t['kernel'] / limit:.2f}x the limit), the whole vector step {t['whole']:.3f} "
              f"({t['whole'] / limit:.2f}x)")  # fmt: skip


if __name__ == "__main__":
    main()
