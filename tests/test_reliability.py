"""Never wrong silently: one regression test per reachable failure of the envs, the shield, the
QP and the command line (extreme states, long control periods, hostile wrappers, bad files).

Each test reproduces an input that used to make the library report something false, hang or
crash, and asserts the documented behaviour instead; rejected calls must leave the env exactly
as it was (state, time and RNG compared before and after).
"""

import json
import math
import os
import subprocess
import sys
import time
import warnings

import gymnasium as gym
import numba
import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import geocbf_gym
from geocbf_gym.control.qp import QPBatch, QPProblem, solve, solve_batch
from geocbf_gym.shields import (
    MAX_CONTROL_PERIOD,
    MAX_ROBUST_CONTROL_PERIOD,
    CBFShield,
    ShieldBypassError,
    VectorCBFShield,
)
from geocbf_gym.systems import MAX_SUBSTEPS, IntegrationError
from geocbf_gym.train import cli
from geocbf_gym.train.rl import NORMALIZATION_FILE, load_agent, load_normalization
from geocbf_gym.train.safety_eval import run_episode

from .helpers import ENV_CASE_IDS, ENV_CASES

SCENARIOS = ("paper-static", "paper-moving", "random")


def _snapshot(env):
    """Everything a rejected call must leave alone: state, time, scenario and the RNG's state."""
    model = env.unwrapped
    state = model.state_flat.tolist() if model._was_reset else None
    return state, model.time, model.scenario, json.dumps(model.np_random.bit_generator.state, default=str)


# ----------------------------------------------------------------------------- 1. blow-up reported as safe
def test_long_period_keeps_the_rotation_on_so3_and_never_reports_a_lost_state_as_safe():
    env = gym.make("geocbf/Pendulum3D-v0", control_period=0.5)
    env.reset(seed=0)
    steps = 0
    with pytest.raises(IntegrationError, match="MAX_SUBSTEPS"):
        while True:
            before = env.unwrapped.state_flat
            env.step(np.ones(3))
            R = env.unwrapped.state[0]
            assert np.linalg.norm(R.T @ R - np.eye(3)) <= 1e-12  # was 3.5e120 after one step
            steps += 1
    assert steps >= 2  # the first steps integrate (they used to blow up at once)
    np.testing.assert_array_equal(env.unwrapped.state_flat, before)  # the failed step left the state as it was


def _lossy(env_id: str, trigger: float):
    """``env_id``'s env with an integrator that loses the state (NaN) in every RK4 stage whose
    held input has u_0 = ``trigger``: the system's own kernels, but a derivative that turns NaN
    there, so the loss happens inside the compiled step, as a real blow-up would."""
    env_class = type(gym.make(env_id).unwrapped)
    base = env_class._make_system(None)
    derivative = base.kernels.derivative

    @numba.njit
    def lossy_derivative(x, u, p, out):
        derivative(x, u, p, out)
        if u[0] == trigger:
            out[0] = math.nan

    system_class = type(
        "Lossy" + type(base).__name__, (type(base),), {"kernels": base.kernels._replace(derivative=lossy_derivative)}
    )
    lossy_env = type("Lossy" + env_class.__name__, (env_class,), {"_make_system": lambda self: system_class()})
    return lossy_env


@pytest.mark.parametrize("env_id", geocbf_gym.PAPER_ENV_IDS)
def test_non_finite_state_is_an_error_and_not_a_safe_step(env_id):
    # A lost state (NaN from the integrator) used to give violation=False, cost=0.0.
    env = _lossy(env_id, trigger=0.5 * gym.make(env_id).unwrapped.scenario_action_limit)()
    env.reset(seed=0)
    env.step(np.zeros(3))
    before = _snapshot(env)
    with pytest.raises(IntegrationError, match="non-finite"):
        env.step(np.array([0.5, 0.0, 0.0]))
    assert _snapshot(env) == before


def test_states_beyond_the_float32_observation_are_rejected_at_reset():
    env = gym.make("geocbf/PointMass3D-v0")
    env.reset(seed=0)
    before = _snapshot(env)
    with pytest.raises(ValueError, match="float32"):
        env.reset(options={"state": (np.zeros(3), np.array([1e39, 0.0, 0.0]))})
    assert _snapshot(env) == before


# ----------------------------------------------------------------------------- 2. hangs
@pytest.mark.parametrize("period", [1.0, 2.0])
def test_long_period_on_s2_returns_or_raises_within_milliseconds(period):
    env = gym.make("geocbf/SphericalPendulum-v0", control_period=period)
    env.reset(seed=0)
    for step in range(6):
        start = time.perf_counter()
        try:
            env.step(np.ones(3))
        except IntegrationError:
            pass
        # Used to hang (substeps from a rate of 1.5e95); the first step may compile its path.
        assert step == 0 or time.perf_counter() - start < 0.5


def test_too_fast_states_are_rejected_at_reset_and_leave_the_env_unchanged():
    env = gym.make("geocbf/Pendulum3D-v0")
    env.reset(seed=4)
    before = _snapshot(env)
    start = time.perf_counter()
    with pytest.raises(ValueError, match="too fast to integrate"):
        env.reset(options={"state": (np.eye(3), np.array([1e9, 0.0, 0.0]))})
    assert time.perf_counter() - start < 0.5 and _snapshot(env) == before  # no hang
    # The documented bound: MAX_SUBSTEPS substeps of at most 0.1 rad per control period.
    slow = (MAX_SUBSTEPS * 0.1 / env.unwrapped.control_period) / 4
    env.reset(options={"state": (np.eye(3), np.array([slow, 0.0, 0.0]))})  # accepted, and it steps
    env.step(np.zeros(3))


def test_vector_env_names_the_sub_env_that_cannot_be_integrated_and_changes_none():
    # The Pendulum3D integrator made lossy at u_0 = 2 N·m (action 0.5 × 4 N·m).
    lossy = _lossy("geocbf/Pendulum3D-v0", trigger=2.0)
    vector_class = type("LossyVector", (geocbf_gym.envs.Pendulum3DVectorEnv,), {"single_env_class": lossy})
    envs = vector_class(3)
    envs.reset(seed=0)
    envs.step(np.full((3, 3), 0.3))
    # Too fast: sub-env 1 set spinning at 6000 rad/s (reset would refuse it; 1200 substeps needed).
    q, v = envs.state
    v[1] = [6000.0, 0.0, 0.0]
    envs._core.X[1] = envs.system.flatten_state(q[1], v[1])
    before = envs.state_flat, envs.time
    envs.system.substeps_for(np.zeros_like(before[0]), np.zeros((3, 3)), envs.control_period, 1)  # compile it first
    start = time.perf_counter()
    with pytest.raises(IntegrationError, match=r"sub-envs \[1\]"):
        envs.step(np.ones((3, 3)))
    assert time.perf_counter() - start < 0.5  # refused before integrating, not after 1200 substeps
    np.testing.assert_array_equal(envs.state_flat, before[0])
    envs._core.X[1] = envs.system.flatten_state(q[1], np.zeros(3))
    before = envs.state_flat, envs.time
    # Lost: the integrator returns NaN for sub-env 2 only.
    with pytest.raises(IntegrationError, match=r"sub-envs \[2\]: the state became non-finite"):
        envs.step(np.array([[0.25, 0, 0], [0.25, 0, 0], [0.5, 0, 0]]))
    np.testing.assert_array_equal(envs.state_flat, before[0])
    np.testing.assert_array_equal(envs.time, before[1])


def test_a_state_beyond_the_state_bound_is_refused_and_every_observation_before_it_is_finite():
    from geocbf_gym.systems.kernels import STATE_BOUND

    env = gym.make("geocbf/PointMass3D-v0", scenario="paper-static")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="STATE_BOUND"):
        env.reset(seed=0, options={"state": (np.zeros(3), np.array([1e30, 0.0, 0.0]))})
    # Half the bound: accepted, and it runs away at 1e16 m per period until a step would leave
    # the bound; that step is refused and every observation until then is finite.
    start = (np.zeros(3), np.array([0.5 * STATE_BOUND, 0.0, 0.0]))  # in the obstacle: allowed, it runs away
    obs, _ = env.reset(seed=0, options={"state": start, "allow_unsafe": True})
    steps = 0
    with pytest.raises(IntegrationError, match="STATE_BOUND"):
        while True:
            assert env.observation_space.contains(obs) and np.all(np.isfinite(obs)), steps
            before = env.unwrapped.state_flat
            obs, *_ = env.step(np.zeros(3))
            steps += 1
    assert 90 <= steps <= 110  # about STATE_BOUND / (0.5 STATE_BOUND · 20 ms) periods
    np.testing.assert_array_equal(env.unwrapped.state_flat, before)
    assert np.max(np.abs(before)) <= STATE_BOUND
    # The vector env refuses the same step for the one sub-env that makes it, and no sub-env moves.
    envs = gym.make_vec("geocbf/PointMass3D-v0", num_envs=2, vectorization_mode="vector_entry_point")
    q, v = np.zeros((2, 3)), np.zeros((2, 3))
    q[1, 0], v[1, 0] = 0.999 * STATE_BOUND, 0.5 * STATE_BOUND
    envs.reset(seed=0, options={"state": (q, v), "allow_unsafe": True})
    before = envs.unwrapped.state_flat
    with pytest.raises(IntegrationError, match=r"sub-envs \[1\]: one control period leaves STATE_BOUND"):
        envs.step(np.zeros((2, 3)))
    np.testing.assert_array_equal(envs.unwrapped.state_flat, before)


# ----------------------------------------------------------------------------- 3. the shield crashes
def test_shield_with_huge_gains_flags_instead_of_crashing():
    env = CBFShield(gym.make("geocbf/PointMass3D-v0"), gamma=1e5)
    env.reset(seed=0)
    for _ in range(60):  # used to raise "least-violation problem was infeasible" at step 13
        *_, info = env.step(np.ones(3))
        assert np.all(np.isfinite(info["shield"]["u_safe"]))


def test_shield_from_a_fast_initial_state_flags_instead_of_crashing():
    env = CBFShield(gym.make("geocbf/PointMass3D-v0"))
    env.reset(seed=0, options={"state": (np.array([1.5, 0.0, 1.6]), np.array([1000.0, 0.0, 0.0]))})
    infeasible = 0
    for _ in range(20):
        *_, info = env.step(np.zeros(3))
        infeasible += not info["shield"]["feasible"]
        assert np.all(np.abs(info["shield"]["u_safe"]) <= env.unwrapped.action_limit)
    assert infeasible > 0 and env.total_infeasible == infeasible  # flagged and counted


def test_one_fast_sub_env_does_not_abort_the_vector_shield_step():
    envs = VectorCBFShield(gym.make_vec("geocbf/PointMass3D-v0", num_envs=3, vectorization_mode="vector_entry_point"))
    envs.reset(seed=0)
    q, v = envs.unwrapped.state
    v[1] = [1000.0, 0.0, 0.0]
    envs.reset(options={"state": (q, v), "reset_mask": np.array([False, True, False])})
    infeasible = np.zeros(3, dtype=int)
    for _ in range(10):
        *_, info = envs.step(np.zeros((3, 3)))
        assert np.all(np.isfinite(info["shield"]["u_safe"]))
        infeasible += ~info["shield"]["feasible"]
    assert infeasible[1] > 0 and infeasible[0] == infeasible[2] == 0  # flagged where it happened only


def test_qp_with_large_right_hand_sides_is_solved_not_raised():
    rng = np.random.default_rng(0)
    for _ in range(200):
        a = rng.normal(size=(3, 3))
        b = rng.normal(size=3) * 10.0 ** rng.uniform(6, 16)
        result = solve(QPProblem(rng.normal(size=3) * 30, a, b, 30.0))
        assert np.all(np.isfinite(result.u)) and np.all(np.abs(result.u) <= 30.0)


def test_one_hostile_instance_does_not_abort_a_batch():
    rng = np.random.default_rng(1)
    n = 8
    a = rng.normal(size=(n, 3, 3))
    b = rng.normal(size=(n, 3))
    u_p = rng.normal(size=(n, 3))
    # Instance 3: right-hand sides of 1e14, where the old absolute tolerance raised.
    a[3] = [
        [0.1257302210933933, -0.1321048632913019, 0.6404226504432821],
        [0.10490011715303971, -0.535669373161111, 0.36159505490948474],
        [1.3040000451301372, 0.9470809631292422, -0.7037352358069926],
    ]
    b[3] = [-474545615291367.8, -233734111588675.84, 15497652557329.152]
    u_p[3] = [-6.563749917976372, -37.377328417591954, -21.96802064110355]
    batch = QPBatch(u_p, a, b, np.full(n, 30.0))
    result = solve_batch(batch)
    assert not result.feasible[3] and np.all(np.isfinite(result.u)) and np.all(np.abs(result.u) <= 30.0)
    for i in range(n):
        np.testing.assert_allclose(result.u[i], solve(batch.problem(i)).u, atol=1e-9 * 30)


# ----------------------------------------------------------------------------- 4. least violation
# (tests/test_qp.py: test_least_violation_agrees_with_an_independent_two_stage_solver and
# test_least_violation_with_offsets_near_1e12_is_the_minimiser)


# ----------------------------------------------------------------------------- 5. NaN passes as feasible
@pytest.mark.parametrize("where", ["cbf_a", "cbf_b", "u_proposed"])
def test_non_finite_qp_data_raise_in_the_single_and_the_batched_solver(where):
    parts = {"u_proposed": np.zeros(3), "cbf_a": np.array([[1.0, 0.0, 0.0]]), "cbf_b": np.array([5.0])}
    parts[where] = parts[where].copy()
    parts[where].flat[0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        solve(QPProblem(parts["u_proposed"], parts["cbf_a"], parts["cbf_b"], 10.0))
    batch = QPBatch(parts["u_proposed"][None], parts["cbf_a"][None], parts["cbf_b"][None], np.array([10.0]))
    with pytest.raises(ValueError, match=r"finite.*\[0\]"):
        solve_batch(batch)


# ----------------------------------------------------------------------------- 6. a wrapper defeats the shield
def test_action_wrappers_under_the_shield_are_refused():
    inner = gym.wrappers.TransformAction(
        gym.make("geocbf/SphericalPendulum-v0", scenario="paper-moving"),
        lambda a: -a,
        gym.spaces.Box(-1, 1, (3,), np.float32),
    )
    with pytest.raises(TypeError, match="TransformAction"):
        CBFShield(inner)
    with pytest.raises(TypeError, match="ActionWrapper"):
        CBFShield(
            gym.wrappers.RescaleAction(gym.make("geocbf/SphericalPendulum-v0"), np.float32(-1.0), np.float32(1.0))
        )


def test_action_wrappers_are_refused_by_the_wrapper_message_and_under_the_vector_shield_at_construction():
    # ClipAction and RescaleAction (which change the space too) were refused with a message about
    # the action space; a vector TransformAction was accepted and failed only at the first step.
    for wrapper in (gym.wrappers.ClipAction, lambda env: gym.wrappers.RescaleAction(env, -2.0, 2.0)):
        with pytest.raises(TypeError, match="put action wrappers outside the shield"):
            CBFShield(wrapper(gym.make("geocbf/SphericalPendulum-v0")))
    envs = gym.make_vec("geocbf/SphericalPendulum-v0", num_envs=2, vectorization_mode="vector_entry_point")
    flipped = gym.wrappers.vector.TransformAction(envs, lambda a: -a)
    with pytest.raises(TypeError, match=r"TransformAction.*put action wrappers outside the shield"):
        VectorCBFShield(flipped)


def test_numpy_integer_seeds_are_taken_alike_by_the_single_and_the_vector_env():
    single, vector = gym.make("geocbf/PointMass3D-v0"), gym.make_vec("geocbf/PointMass3D-v0", num_envs=1)
    obs, _ = single.reset(seed=np.int64(7))
    np.testing.assert_array_equal(obs, single.reset(seed=7)[0])
    np.testing.assert_array_equal(vector.reset(seed=np.int64(7))[0][0], obs)
    for bad in (True, np.bool_(True), -1, np.int64(-1), 1.5):
        with pytest.raises((ValueError, gym.error.Error)):
            single.reset(seed=bad)


def test_the_residual_policy_refuses_an_infinite_learner_action():
    # +inf passed the clip as a full-force proposal (NaN was already refused).
    from geocbf_gym.train.residual import ResidualAction

    env = ResidualAction(CBFShield(gym.make("geocbf/PointMass3D-v0")), 0.5)
    env.reset(seed=0)
    for bad in (np.array([np.inf, 0.0, 0.0]), np.array([0.0, -np.inf, 0.0]), np.array([np.nan, 0.0, 0.0])):
        with pytest.raises(ValueError, match="finite"):
            env.step(bad)
    env.step(np.array([0.3, 0.0, -0.2]))


class _FlipsActions(gym.Wrapper):
    """Changes the action without being an ActionWrapper: only the step can see it."""

    def step(self, action):
        return self.env.step(-np.asarray(action))


class _RepeatsLastStep(gym.Wrapper):
    """Returns the first step's result again without stepping the env."""

    def step(self, action):
        if not hasattr(self, "last"):
            self.last = self.env.step(action)
        return self.last


def test_a_wrapper_that_changes_the_action_or_skips_the_step_is_caught_before_the_env_moves():
    make = lambda: gym.make("geocbf/SphericalPendulum-v0", scenario="paper-moving")  # noqa: E731
    env = CBFShield(_FlipsActions(make()))
    env.reset(seed=0)
    before = env.unwrapped.state_flat
    with pytest.raises(ShieldBypassError, match="changes actions"):
        env.step(np.array([0.5, -0.2, 0.3]))
    np.testing.assert_array_equal(env.unwrapped.state_flat, before)
    env = CBFShield(_RepeatsLastStep(make()))
    env.reset(seed=0)
    env.step(np.array([0.5, -0.2, 0.3]))
    with pytest.raises(ShieldBypassError, match="did not run through the shield"):
        env.step(np.array([0.5, -0.2, 0.3]))
    # Without the wrappers the same steps pass, and the env applies u_safe exactly.
    env = CBFShield(make())
    env.reset(seed=0)
    for _ in range(5):
        _, _, _, _, info = env.step(np.array([0.5, -0.2, 0.3]))
        np.testing.assert_array_equal(info["u"], info["shield"]["u_safe"])


# ----------------------------------------------------------------------------- 7. state changed by a rejected call
def test_rejected_resets_change_nothing_in_a_single_env():
    env = gym.make("geocbf/SphericalPendulum-v0", scenario="random")
    env.reset(seed=5)
    env.step(env.action_space.sample())
    before = _snapshot(env)
    off_manifold = (np.array([1.0, 1.0, 0.0]), np.zeros(3))
    for kwargs in ({"options": {"state": off_manifold}}, {"seed": 123, "options": {"foo": 1}}, {"seed": -1}):
        with pytest.raises((ValueError, TypeError, gym.error.Error)):
            env.reset(**kwargs)
        assert _snapshot(env) == before, kwargs


def test_rejected_vector_reset_with_a_bad_seed_resets_no_sub_env():
    envs = gym.make_vec("geocbf/PointMass3D-v0", num_envs=3, vectorization_mode="vector_entry_point").unwrapped
    envs.reset(seed=0)
    envs.step(np.full((3, 3), 0.4))
    before = envs.state_flat, envs.time, [rng.bit_generator.state for rng in envs._rngs]
    with pytest.raises(ValueError, match=r"sub-envs \[2\]"):
        envs.reset(seed=[1, 2, -1])
    np.testing.assert_array_equal(envs.state_flat, before[0])
    np.testing.assert_array_equal(envs.time, before[1])
    assert [rng.bit_generator.state for rng in envs._rngs] == before[2]


# ----------------------------------------------------------------------------- 8. sampled-data safety
@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_the_shield_refuses_periods_it_does_not_support_by_name(env_id):
    for period in (MAX_CONTROL_PERIOD + 0.005, 0.1):
        with pytest.raises(ValueError, match=f"up to {MAX_CONTROL_PERIOD * 1e3:g} ms"):
            CBFShield(gym.make(env_id, control_period=period))
        with pytest.raises(ValueError, match="MAX_CONTROL_PERIOD"):
            VectorCBFShield(
                gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point", control_period=period)
            )
    CBFShield(gym.make(env_id, control_period=MAX_CONTROL_PERIOD))  # the limit itself is accepted
    # A shield robust to a declared plant error has the robust rows' measured limit.
    longer = MAX_ROBUST_CONTROL_PERIOD + 0.005
    with pytest.raises(ValueError, match="MAX_ROBUST_CONTROL_PERIOD"):
        CBFShield(gym.make(env_id, control_period=longer), model_scale=(0.8, 1.25))
    CBFShield(gym.make(env_id, control_period=longer))


# The SO(3) pendulum's case (8 s, its substeps at 5 ms) is in the slow checks.
@pytest.mark.parametrize(
    "env_id",
    [
        pytest.param(env_id, marks=pytest.mark.slow) if env_id == "geocbf/Pendulum3D-v0" else env_id
        for env_id in geocbf_gym.PAPER_ENV_IDS
    ],
)
def test_zero_violations_at_short_periods_and_violations_past_the_limit(env_id):
    # Accepted periods, the longest included: safe under the adversarial policy (20 ms is the
    # default that tests/test_shield.py covers with 52 episodes per env and policy).
    for period in (0.005, 0.01, MAX_CONTROL_PERIOD):
        for scenario, seed in (("paper-moving", 0), ("random", 1)):
            result = run_episode(env_id, scenario, seed, "adversarial", True, control_period=period)
            assert result.violations == 0 and result.g_min >= 0.0, (period, scenario, result)
    if env_id == "geocbf/PointMass3D-v0":
        return  # the point mass holds at 100 ms too (results/shield/): the limit is the other systems'
    # Past the limit (measured with it lifted) the same shield does violate: the refusal is needed.
    scenarios = [("paper-static", 0), ("paper-moving", 0)] + [("random", seed) for seed in range(6)]
    violations = sum(
        run_episode(env_id, sc, seed, "adversarial", True, beyond_limit=True, control_period=0.1).violations
        for sc, seed in scenarios
    )
    assert violations > 0


# ----------------------------------------------------------------------------- 9. gymnasium's checker
@pytest.mark.parametrize(("env_id", "scenario"), ENV_CASES, ids=ENV_CASE_IDS)
def test_gymnasium_and_sb3_checkers_pass_on_the_shielded_env(env_id, scenario):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gym_check_env(CBFShield(gym.make(env_id, scenario=scenario)), skip_render_check=True)
        sb3_check_env(CBFShield(gym.make(env_id, scenario=scenario)), warn=True)
    # The only warning is gymnasium's generic note that a wrapped env is being checked.
    messages = [str(w.message) for w in caught]
    assert all("different from the unwrapped version" in m for m in messages), messages
    env = CBFShield(gym.make(env_id, scenario=scenario))
    env.reset(seed=0)
    *_, info = env.step(env.action_space.sample())
    assert "solve_time" not in info["shield"] and env.total_solve_seconds > 0.0


# ----------------------------------------------------------------------------- 10. loading a run
def _fake_run(tmp_path, algorithm="ppo"):
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(DummyVecEnv([lambda: gym.make("geocbf/SphericalPendulum-v0")]))
    venv.reset()
    for _ in range(20):
        venv.step(np.array([venv.action_space.sample()]))
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=16, policy_kwargs={"net_arch": [8]}, device="cpu")
    run = tmp_path / "run"
    run.mkdir()
    model.save(run / "model.zip")
    (run / "config.json").write_text(json.dumps({"algorithm": algorithm, "env_id": "geocbf/SphericalPendulum-v0"}))
    from geocbf_gym.train.rl import save_normalization

    save_normalization(venv, run / NORMALIZATION_FILE)
    return run, venv


def test_normalisation_is_plain_versioned_data_equal_to_vecnormalize(tmp_path):
    run, venv = _fake_run(tmp_path)
    data = json.loads((run / NORMALIZATION_FILE).read_text())
    assert data["format_version"] == 1 and not list(run.glob("*.pkl"))
    _, normalise = load_agent(run)
    venv.training = False
    obs = np.random.default_rng(0).normal(size=(5, venv.observation_space.shape[0])).astype(np.float32)
    np.testing.assert_allclose(normalise(obs), venv.normalize_obs(obs), rtol=1e-6, atol=1e-6)


def test_missing_or_corrupt_run_files_are_clear_errors(tmp_path):
    run, _ = _fake_run(tmp_path)
    (run / NORMALIZATION_FILE).write_text("{not json")
    with pytest.raises(ValueError, match="not a valid normalisation file"):
        load_agent(run)
    (run / NORMALIZATION_FILE).write_text(
        json.dumps({"format_version": 99, "mean": [], "var": [], "epsilon": 1, "clip_obs": 1})
    )
    with pytest.raises(ValueError, match="format_version"):
        load_agent(run)
    (run / NORMALIZATION_FILE).unlink()
    with pytest.raises(FileNotFoundError, match=NORMALIZATION_FILE):
        load_agent(run)  # used to evaluate silently without normalisation
    (run / "model.zip").unlink()
    with pytest.raises(FileNotFoundError, match=r"model\.zip is missing"):
        load_agent(run)
    with pytest.raises(ValueError, match="shape"):
        (tmp_path / "n.json").write_text(
            json.dumps({"format_version": 1, "mean": [0.0], "var": [1.0], "epsilon": 1e-8, "clip_obs": 10.0})
        )
        load_normalization(tmp_path / "n.json", 3)


# ----------------------------------------------------------------------------- 11. the command line
@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["evaluate", "--agents", "/nonexistent"], "does not exist"),
        (["train", "--intervention-penalty", "nan"], "intervention_penalty"),
        (["train", "--scenario", "nope"], "scenario"),
    ],
)
def test_bad_command_lines_exit_non_zero_with_one_line_and_write_nothing(argv, message, tmp_path, capsys):
    output = ["--output", str(tmp_path / "out")]
    assert cli.main(argv + output) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_zero_episodes_is_an_argument_error():
    result = subprocess.run(
        [sys.executable, "-m", "geocbf_gym", "evaluate", "--episodes", "0"], capture_output=True, text=True
    )
    assert result.returncode == 2 and "at least 1" in result.stderr and "KeyError" not in result.stderr


# ----------------------------------------------------------------------------- 12. loose validation
@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"terminate_on_violation": "no"}, TypeError, "terminate_on_violation"),
        ({"terminate_on_violation": 1}, TypeError, "terminate_on_violation"),
        ({"control_period": True}, ValueError, "control_period"),
        ({"control_period": "0.02"}, ValueError, "control_period"),
        ({"substeps": True}, ValueError, "substeps"),
        ({"substeps": MAX_SUBSTEPS + 1}, ValueError, "substeps"),
    ],
)
def test_wrong_argument_types_are_rejected_at_construction(kwargs, error, message):
    with pytest.raises(error, match=message):
        gym.make("geocbf/PointMass3D-v0", **kwargs)


def test_numpy_scalars_are_numbers():
    env = gym.make("geocbf/PointMass3D-v0", control_period=np.float32(0.02), terminate_on_violation=np.bool_(True))
    assert env.unwrapped.control_period == pytest.approx(0.02) and env.unwrapped.terminate_on_violation is True


@pytest.mark.parametrize(
    "action", [np.array([1j, 0, 0]), np.array(["a", "b", "c"]), np.array([True, False, True]), [None, 0.0, 0.0]]
)
def test_complex_string_bool_and_object_actions_are_rejected(action):
    env = gym.make("geocbf/Pendulum3D-v0")
    env.reset(seed=0)
    before = _snapshot(env)
    with pytest.raises(ValueError, match="real numeric"):
        env.step(action)
    assert _snapshot(env) == before
    shielded = CBFShield(gym.make("geocbf/Pendulum3D-v0"))
    shielded.reset(seed=0)
    with pytest.raises(ValueError, match="real numeric"):
        shielded.step(action)


def test_bad_shield_gains_with_random_scenarios_fail_at_construction():
    inner = gym.make("geocbf/SphericalPendulum-v0", scenario="random")
    with pytest.raises(ValueError, match="gamma"):
        CBFShield(inner, gamma=-1.0)
    assert not inner.unwrapped._was_reset  # the inner env was never reset
    with pytest.raises(ValueError, match="mu"):
        VectorCBFShield(
            gym.make_vec("geocbf/SphericalPendulum-v0", 2, vectorization_mode="vector_entry_point", scenario="random"),
            mu=0.0,
        )


def test_nearly_symmetric_H_is_rejected_beyond_rounding():
    H = 100.0 * np.eye(3)
    H[0, 1], H[1, 0] = 10.0, 10.00005  # within np.allclose's default rtol = 1e-5, but not symmetric
    with pytest.raises(ValueError, match="symmetric"):
        CBFShield(gym.make("geocbf/PointMass3D-v0"), H=H)
    M = np.random.default_rng(0).normal(size=(3, 3))
    CBFShield(gym.make("geocbf/PointMass3D-v0"), H=M @ M.T + np.eye(3))  # symmetric to rounding: fine


def test_stepping_after_the_episode_ended_raises():
    env = gym.make("geocbf/Pendulum3D-v0", scenario="paper-static", terminate_on_violation=True)
    env.reset(seed=0)
    terminated = truncated = False
    while not (terminated or truncated):
        _, _, terminated, truncated, _ = env.step(np.ones(3))
    with pytest.raises(ResetNeeded, match="ended"):
        env.step(np.zeros(3))
    env.reset(seed=0)
    env.step(np.zeros(3))  # a reset starts a new episode


HEADLESS = """
import json, warnings
import gymnasium as gym
from gymnasium.utils.env_checker import check_env
import geocbf_gym

refusals = []
for _ in range(2):  # the same answer every time, not only before matplotlib chose its fallback
    try:
        gym.make("geocbf/Pendulum3D-v0", render_mode="human")
        refusals.append(None)
    except RuntimeError as exc:
        refusals.append(str(exc))
modes = {}
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    for env_id in geocbf_gym.ENV_IDS:
        env = gym.make(env_id)
        check_env(env.unwrapped)  # builds the env in every mode it lists
        modes[env_id] = env.metadata["render_modes"]
print(json.dumps({"refusals": refusals, "modes": modes, "warnings": [str(w.message) for w in caught]}))
"""


def _without_display() -> dict:
    return {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "MPLBACKEND", "WAYLAND_DISPLAY")}


def test_a_headless_machine_refuses_human_mode_every_time_and_passes_check_env(tmp_path):
    # A fresh interpreter with no display and matplotlib left to choose its backend.
    result = subprocess.run(
        [sys.executable, "-c", HEADLESS], capture_output=True, text=True, env=_without_display(), cwd=tmp_path
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert len(report["refusals"]) == 2
    assert all(r is not None and "render_mode='human' needs a display" in r for r in report["refusals"])
    assert all(modes == ["rgb_array"] for modes in report["modes"].values()), report["modes"]
    # None from the checker (Gymnasium's logger marks its warnings "WARN:"); a parallel test
    # process writing the shared kernel cache may add a CacheWarning, which is not the checker's.
    assert [w for w in report["warnings"] if "WARN:" in w] == [], report["warnings"]


def test_a_backend_chosen_by_the_user_keeps_human_mode_on_a_headless_machine(tmp_path):
    code = "import gymnasium as gym, geocbf_gym\nprint(gym.make('geocbf/PointMass3D-v0').metadata['render_modes'])"
    env = _without_display() | {"MPLBACKEND": "Agg"}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert result.stdout.strip() == "['human', 'rgb_array']", result.stdout + result.stderr


# ----------------------------------------------------------------------------- 13. one rule for info["g"]
@pytest.mark.parametrize("env_id", geocbf_gym.PAPER_ENV_IDS)  # the free flyer's 4 slots: test_free_flyer.py
def test_every_scenario_reports_three_region_slots_so_infos_batch_across_scenarios(env_id):
    infos = []
    for scenario in SCENARIOS:
        env = gym.make(env_id, scenario=scenario)
        obs, info = env.reset(seed=2)
        k = len(env.unwrapped.scenario.regions)
        _, _, _, _, step_info = env.step(np.zeros(3))
        for values in (info["g"], step_info["g"], step_info["g_min"]):
            assert values.shape == (3,) and np.all(np.isfinite(values[:k])) and np.all(values[k:] == math.inf)
        infos.append(step_info["g"])
        # The observation shows unused slots as zeros with active flag 0 (finite for a learner).
        system = env.unwrapped.system
        slot = system.configuration_size + system.velocity_dim + 5  # c, ċ, b, ḃ, s, active, g
        start = obs.shape[0] - 1 - 3 * slot
        for i in range(k, 3):
            assert np.all(obs[start + i * slot : start + (i + 1) * slot] == 0.0)
    assert np.stack(infos).shape == (3, 3)  # batches across the three scenarios
