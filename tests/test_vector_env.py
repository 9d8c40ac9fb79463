"""Native vector envs (envs/vector.py): the same trajectories as N single envs, Gymnasium 1.x
autoreset semantics, batched info keys, and bad input rejected without touching the state."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.vector import AutoresetMode

import geocbf_gym
from geocbf_gym.envs import ManifoldSafetyVectorEnv
from geocbf_gym.envs.scenarios import SCENARIO_NAMES

from .helpers import moving_scenario

N = 5
STEP_KEYS = ("g_min", "violation", "cost", "u")


def make_vec(env_id, num_envs=N, **kwargs):
    return gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", **kwargs)


def short_scenario(env_id, horizon=0.5):
    """The env's moving named scenario cut to ``horizon`` seconds, so that tests cross several autoresets."""
    env = gym.make(env_id).unwrapped
    return dataclasses.replace(env.scenario_family.make(env.system, moving_scenario(env_id), None), horizon=horizon)


def assert_close(actual, expected, what):
    """Equal to 1e-12 relative (the states are bit-identical; observations and infos may differ
    in the last bit where numpy's sine differs from Python's)."""
    actual, expected = np.asarray(actual, dtype=float), np.asarray(expected, dtype=float)
    assert actual.shape == expected.shape, what
    equal = actual == expected  # also the +inf padding of unused region slots
    finite = ~equal
    scale = np.maximum(1.0, np.abs(expected[finite]))
    difference = np.abs(actual[finite] - expected[finite])
    assert np.all(difference <= 1e-12 * scale), f"{what}: max diff {np.max(difference)}"


def assert_same_info(vector_info, sync_info, what):
    assert set(vector_info) == set(sync_info), f"{what}: keys {sorted(vector_info)} vs {sorted(sync_info)}"
    for key, value in sync_info.items():
        if isinstance(value, dict):
            assert_same_info(vector_info[key], value, f"{what}[{key}]")
        elif key.startswith("_"):
            np.testing.assert_array_equal(vector_info[key], value, err_msg=f"{what}: mask {key}")
        elif key == "final_obs":
            for mine, theirs in zip(vector_info[key], value):
                assert (mine is None) == (theirs is None)
                if theirs is not None:
                    assert_close(mine, theirs, f"{what}: final_obs")
        else:
            assert vector_info[key].dtype == value.dtype, f"{what}: dtype of {key}"
            assert_close(vector_info[key], value, f"{what}: {key}")


@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_make_vec_builds_the_native_vector_env_with_batched_spaces(env_id):
    m = gym.make(env_id).action_space.shape[0]  # inputs: 3, or 6 for the free flyer
    envs = make_vec(env_id, num_envs=7)
    single = gym.make(env_id)
    assert isinstance(envs.unwrapped, ManifoldSafetyVectorEnv)
    assert envs.single_observation_space == single.observation_space
    assert envs.single_action_space == single.action_space
    assert envs.observation_space.shape == (7, *single.observation_space.shape)
    assert envs.action_space.shape == (7, m)
    assert envs.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    obs, info = envs.reset(seed=0)
    assert obs.dtype == np.float32 and envs.observation_space.contains(obs)
    k = len(envs.unwrapped.scenarios[0].regions)
    slots = single.unwrapped.max_regions  # the same slots in every scenario of an env
    assert info["g"].shape == (7, slots) and info["t"].shape == (7,)
    assert np.all(np.isfinite(info["g"][:, :k])) and np.all(info["g"][:, k:] == np.inf)


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_vector_env_reproduces_sync_vector_env_of_single_envs(env_id, mode):
    """Same seeds and actions: the native vector env returns what gymnasium's SyncVectorEnv of N
    single envs returns, through several autoresets (a 1 s horizon) and with terminations
    (terminate_on_violation under random actions biased to push the body out), every info key
    and mask included."""
    m = gym.make(env_id).action_space.shape[0]  # inputs: 3, or 6 for the free flyer
    kwargs = dict(scenario=short_scenario(env_id, horizon=1.0), terminate_on_violation=True)
    native = make_vec(env_id, autoreset_mode=mode, **kwargs)
    sync = gym.make_vec(env_id, num_envs=N, vectorization_mode="sync", vector_kwargs={"autoreset_mode": mode}, **kwargs)
    obs_native, info_native = native.reset(seed=11)
    obs_sync, info_sync = sync.reset(seed=11)
    assert_close(obs_native, obs_sync, "reset obs")
    assert_same_info(info_native, info_sync, "reset info")
    rng = np.random.default_rng(3)
    ended = terminated_any = 0
    for step in range(150):
        actions = rng.uniform(0.0, 1.5, size=(N, m)).astype(np.float32)
        native_out, sync_out = native.step(actions), sync.step(actions)
        for name, mine, theirs in zip(("obs", "reward", "terminated", "truncated"), native_out, sync_out):
            assert_close(mine, theirs, f"step {step} {name}")
        assert_same_info(native_out[4], sync_out[4], f"step {step} info")
        ended += int(np.sum(native_out[2] | native_out[3]))
        terminated_any += int(np.sum(native_out[2]))
        q, v = native.unwrapped.state
        for i, env in enumerate(sync.envs):
            q_i, v_i = env.unwrapped.state
            np.testing.assert_array_equal(q[i], q_i)  # the states: bit for bit
            np.testing.assert_array_equal(v[i], v_i)
    assert ended >= 2 * N and terminated_any > 0  # the comparison crossed autoresets and terminations


@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_random_scenarios_match_single_envs_seeded_s_plus_i(env_id):
    """Each sub-env draws its random scenarios (1–3 regions) from its own generator, as a single
    env seeded s + i does, including the scenarios drawn at autoresets; unused region slots of
    g are +inf in both.  A 0.1 s control period crosses an episode end in 210 steps."""
    m = gym.make(env_id).action_space.shape[0]  # inputs: 3, or 6 for the free flyer
    native = make_vec(env_id, scenario="random", control_period=0.1)
    singles = [gym.make(env_id, scenario="random", control_period=0.1) for _ in range(N)]
    obs, info = native.reset(seed=5)
    for i, env in enumerate(singles):
        obs_i, info_i = env.reset(seed=5 + i)
        assert_close(obs[i], obs_i, "reset obs")
        k = len(env.unwrapped.scenario.regions)
        np.testing.assert_array_equal(info["g"][i, k:], info_i["g"][k:])  # the same +inf padding
        assert_close(info["g"][i, :k], info_i["g"][:k], "reset g")
        assert np.all(info["g"][i, k:] == np.inf)
    counts = {len(s.regions) for s in native.unwrapped.scenarios}
    pending = [False] * N
    resets = 0
    rng = np.random.default_rng(8)
    for step in range(210):
        actions = rng.uniform(-1, 1, size=(N, m))
        obs, reward, terminated, truncated, info = native.step(actions)
        for i, env in enumerate(singles):
            if pending[i]:
                obs_i, info_i = env.reset()
                reward_i, ended_i = 0.0, False
                assert "_g_min" not in info or not info["_g_min"][i]  # a reset reports only g and t
            else:
                obs_i, reward_i, term_i, trunc_i, info_i = env.step(actions[i])
                ended_i = term_i or trunc_i
                k = len(env.unwrapped.scenario.regions)
                assert_close(info["g_min"][i, :k], info_i["g_min"][:k], "g_min")
                assert info["violation"][i] == info_i["violation"] and info["cost"][i] == info_i["cost"]
                assert_close(info["u"][i], info_i["u"], "u")
            pending[i] = ended_i
            assert bool(truncated[i] or terminated[i]) == ended_i
            assert_close(obs[i], obs_i, f"step {step} obs")
            assert_close(reward[i], reward_i, f"step {step} reward")
            assert_close(info["t"][i], info_i["t"], "t")
            k = len(env.unwrapped.scenario.regions)
            assert_close(info["g"][i, :k], info_i["g"][:k], "g")
        counts |= {len(s.regions) for s in native.unwrapped.scenarios}
        resets += sum(pending)
    assert resets >= N  # every sub-env crossed an autoreset
    assert len(counts) >= 2  # sub-envs with different numbers of regions were batched together


def test_uneven_substeps_hold_finished_sub_envs():
    """A fast-spinning sub-env takes more RK4 substeps than one at rest (no substep turns more
    than 0.1 rad); the batch holds the finished rows, and each sub-env still equals its single env."""
    env_id = "geocbf/Pendulum3D-v0"
    native = make_vec(env_id, num_envs=3)
    q0 = gym.make(env_id).unwrapped.scenario.initial_configuration
    speeds = np.array([[0.0, 0.0, 0.0], [12.0, -3.0, 5.0], [0.0, 40.0, 0.0]])
    native.reset(seed=0, options={"state": (np.stack([q0] * 3), speeds)})
    singles = [gym.make(env_id) for _ in range(3)]
    for env, v in zip(singles, speeds):
        env.reset(seed=0, options={"state": (q0, v)})
    rate = np.linalg.norm(speeds, axis=1)
    assert len(set(np.maximum(2, np.ceil(rate * 0.02 / 0.1)))) == 3
    rng = np.random.default_rng(0)
    for _ in range(50):
        actions = rng.uniform(-1, 1, size=(3, 3))
        obs, *_ = native.step(actions)
        q, v = native.unwrapped.state
        for i, env in enumerate(singles):
            obs_i, *_ = env.step(actions[i])
            np.testing.assert_array_equal(q[i], env.unwrapped.state[0])
            np.testing.assert_array_equal(v[i], env.unwrapped.state[1])
            assert_close(obs[i], obs_i, "obs")


def test_disabled_autoreset_needs_a_masked_reset():
    env_id = "geocbf/SphericalPendulum-v0"
    scenario = short_scenario(env_id, horizon=0.1)
    envs = make_vec(env_id, num_envs=3, scenario=scenario, autoreset_mode=AutoresetMode.DISABLED)
    envs.reset(seed=0)
    zeros = np.zeros((3, 3))
    for _ in range(5):
        obs, _, _, truncated, _ = envs.step(zeros)
    assert truncated.all()
    with pytest.raises(ResetNeeded, match="reset_mask"):
        envs.step(zeros)
    mask = np.array([True, False, True])
    obs_reset, info = envs.reset(options={"reset_mask": mask})
    np.testing.assert_array_equal(info["_g"], mask)
    np.testing.assert_array_equal(obs_reset[1], obs[1])  # the unmasked sub-env is untouched
    np.testing.assert_array_equal(envs.unwrapped.time, [0.0, 0.1, 0.0])
    with pytest.raises(ResetNeeded):
        envs.step(zeros)  # sub-env 1 still has to be reset
    envs.reset(options={"reset_mask": ~mask})
    envs.step(zeros)


@pytest.mark.parametrize("scenario", SCENARIO_NAMES)
def test_same_seed_same_trajectory_and_other_seeds_differ(scenario):
    env_id = "geocbf/SphericalPendulum-v0"
    runs = []
    for seed in (3, 3, 4):
        envs = make_vec(env_id, scenario=scenario)
        obs, _ = envs.reset(seed=seed)
        rng = np.random.default_rng(0)
        trace = [obs]
        for _ in range(60):
            trace.append(envs.step(rng.uniform(-1, 1, size=(N, 3)))[0])
        runs.append(np.array(trace))
    np.testing.assert_array_equal(runs[0], runs[1])
    if scenario == "random":
        assert not np.array_equal(runs[0], runs[2])


def test_bad_input_is_rejected_and_leaves_the_state_unchanged():
    env_id = "geocbf/PointMass3D-v0"
    with pytest.raises(ValueError, match="num_envs"):
        make_vec(env_id, num_envs=0)
    with pytest.raises(ValueError, match="render"):
        make_vec(env_id, render_mode="rgb_array")
    with pytest.raises(ValueError, match="autoreset_mode"):
        make_vec(env_id, autoreset_mode="sometimes")
    with pytest.raises(ValueError, match="scenario"):
        make_vec(env_id, scenario="nowhere")
    envs = make_vec(env_id)
    with pytest.raises(ResetNeeded):
        envs.step(np.zeros((N, 3)))
    envs.reset(seed=0)
    envs.step(np.full((N, 3), 0.5))
    before = envs.unwrapped.state, envs.unwrapped.time
    bad_actions = [np.zeros((N - 1, 3)), np.zeros((N, 2)), None, "fast", np.where(np.eye(N, 3) > 0, np.nan, 0.0)]
    for actions in bad_actions:
        with pytest.raises(ValueError, match="actions"):
            envs.step(actions)
    with pytest.raises(ValueError, match="sub-envs \\[0, 1, 2\\]"):
        envs.step(np.where(np.eye(N, 3) > 0, np.inf, 0.0))
    with pytest.raises(ValueError, match="reset options"):
        envs.reset(options={"teleport": True})
    with pytest.raises(ValueError, match="reset_mask"):
        envs.reset(options={"reset_mask": np.ones(N)})
    with pytest.raises(ValueError, match="seed"):
        envs.reset(seed=[1, 2])
    with pytest.raises(ValueError, match="shape"):
        envs.reset(options={"state": (np.zeros((N, 2)), np.zeros((N, 3)))})
    after = envs.unwrapped.state, envs.unwrapped.time
    for b, a in zip((*before[0], before[1]), (*after[0], after[1])):
        np.testing.assert_array_equal(b, a)


@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_random_scenarios_reproduce_sync_vector_env_info_for_info(env_id):
    """With the +inf padding of random scenarios, gymnasium's SyncVectorEnv batches the single
    envs' infos too, and the native vector env returns the same, key for key, through an autoreset."""
    m = gym.make(env_id).action_space.shape[0]  # inputs: 3, or 6 for the free flyer
    kwargs = dict(scenario="random", control_period=0.1)
    native = make_vec(env_id, **kwargs)
    sync = gym.make_vec(env_id, num_envs=N, vectorization_mode="sync", **kwargs)
    obs_native, info_native = native.reset(seed=21)
    obs_sync, info_sync = sync.reset(seed=21)
    assert_close(obs_native, obs_sync, "reset obs")
    assert_same_info(info_native, info_sync, "reset info")
    rng = np.random.default_rng(4)
    for step in range(205):
        actions = rng.uniform(-1, 1, size=(N, m))
        native_out, sync_out = native.step(actions), sync.step(actions)
        for name, mine, theirs in zip(("obs", "reward", "terminated", "truncated"), native_out, sync_out):
            assert_close(mine, theirs, f"step {step} {name}")
        assert_same_info(native_out[4], sync_out[4], f"step {step} info")


def test_the_guides_violation_count_holds_on_the_step_where_every_sub_env_resets():
    # NEXT_STEP: when all sub-envs end together, the next step only resets them, and its info
    # has the reset's keys alone (docs/guides/vector.md gives the counting idiom for it).
    envs = gym.make_vec(
        "geocbf/PointMass3D-v0", num_envs=2, vectorization_mode="vector_entry_point", scenario="paper-moving"
    )
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    violations, counted, reset_steps = 0, 0, 0
    horizon = round(envs.unwrapped.scenarios[0].horizon / envs.unwrapped.control_period)
    for _ in range(horizon + 1):
        *_, info = envs.step(rng.uniform(-1, 1, (2, 3)).astype(np.float32))
        if "violation" not in info:
            reset_steps += 1
            assert set(info) == {"g", "_g", "t", "_t"}
        else:
            counted += int(np.sum(info["violation"][info["_violation"]]))
        violations += int(np.sum(info.get("violation", False) & info.get("_violation", False)))
    assert reset_steps == 1 and violations == counted > 0  # random forces do hit the moving obstacles
