"""The Gymnasium contract of every env id × scenario (its documented observation, info and reward)."""

import copy
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import geocbf_gym
from geocbf_gym.control import Adversarial
from geocbf_gym.envs.rendering import FRAME_SIZE

from .helpers import ENV_CASE_IDS as IDS
from .helpers import ENV_CASES as CASES
from .helpers import moving_scenario, static_scenario


def make(env_id, scenario, **kwargs):
    return gym.make(env_id, scenario=scenario, **kwargs)


@pytest.mark.parametrize(("env_id", "scenario"), CASES, ids=IDS)
def test_gymnasium_and_sb3_checkers_pass_without_warnings(env_id, scenario):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = make(env_id, scenario)
        gym_check_env(env.unwrapped, skip_render_check=True)
        sb3_check_env(make(env_id, scenario), warn=True)
        gym_check_env(make(env_id, scenario, render_mode="rgb_array").unwrapped)


@pytest.mark.parametrize(("env_id", "scenario"), CASES, ids=IDS)
def test_same_seed_gives_identical_data_at_every_step(env_id, scenario):
    envs = [make(env_id, scenario) for _ in range(2)]
    for env in envs:
        env.action_space.seed(123)
    first = [env.reset(seed=42) for env in envs]
    np.testing.assert_array_equal(first[0][0], first[1][0])
    for _ in range(300):
        actions = [env.action_space.sample() for env in envs]
        results = [env.step(a) for env, a in zip(envs, actions)]
        (o1, r1, te1, tr1, i1), (o2, r2, te2, tr2, i2) = results
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2 and te1 == te2 and tr1 == tr2
        for key in ("g", "g_min", "u"):
            np.testing.assert_array_equal(i1[key], i2[key])
        assert i1["t"] == i2["t"] and i1["violation"] == i2["violation"]


@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_random_scenarios_differ_between_seeds(env_id):
    env = make(env_id, "random")
    observations = {env.reset(seed=seed)[0].tobytes() for seed in range(10)}
    assert len(observations) == 10


@pytest.mark.parametrize(("env_id", "scenario"), CASES, ids=IDS)
def test_info_keys_and_observation(env_id, scenario):
    env = make(env_id, scenario)
    obs, info = env.reset(seed=0)
    k = len(env.unwrapped.scenario.regions)
    slots = env.unwrapped.max_regions  # one rule for every scenario of an env: unused slots +inf (envs/base.py)
    assert set(info) == {"g", "t"} and info["g"].shape == (slots,) and info["t"] == 0.0
    assert np.all(np.isfinite(info["g"][:k])) and np.all(info["g"][k:] == np.inf)
    assert obs in env.observation_space and obs.dtype == np.float32
    obs, reward, _terminated, _truncated, info = env.step(env.action_space.sample())
    assert set(info) >= {"g", "g_min", "violation", "cost", "u", "t"}
    assert info["g"].shape == info["g_min"].shape == (slots,)
    assert np.all(info["g_min"][:k] <= info["g"][:k])
    assert info["violation"] == bool(np.any(info["g_min"][:k] < 0)) and info["cost"] == float(info["violation"])
    assert info["t"] == pytest.approx(env.unwrapped.control_period)
    assert isinstance(reward, float) and reward <= 0.0
    assert obs in env.observation_space


def test_reward_is_the_documented_tracking_cost():
    env = make("geocbf/Pendulum3D-v0", "paper-moving").unwrapped
    env.reset(seed=0)
    action = np.array([0.5, -0.2, 0.1], dtype=np.float32)
    obs, reward, *_ = env.step(action)
    q, v = env.state
    kin = env.system.error_kinematics(q, v, env.scenario.reference.sample(env.time))
    # The observation carries the same tracking errors after the state and the reference (12 + 12).
    np.testing.assert_allclose(obs[24:31], np.r_[kin.psi, kin.e_q, kin.e_v], rtol=1e-6, atol=1e-6)
    a = action.astype(float)
    expected = -(kin.psi + 0.1 * kin.e_v @ kin.e_v + 0.01 * a @ a) * env.control_period
    assert reward == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize(("env_id", "scenario"), CASES, ids=IDS)
def test_episode_truncates_at_the_scenario_horizon(env_id, scenario):
    env = make(env_id, scenario)
    env.reset(seed=1)
    expected = round(env.unwrapped.scenario.horizon / env.unwrapped.control_period)
    steps, truncated = 0, False
    zero = np.zeros(env.action_space.shape, dtype=np.float32)
    while not truncated:
        *_, terminated, truncated, info = env.step(zero)
        steps += 1
        assert not terminated
    assert steps == expected and info["t"] == pytest.approx(env.unwrapped.scenario.horizon)


def test_violation_is_reported_and_can_terminate():
    # Full force at the keep-out sphere centred at [0, 0, 0.5] from q0 = [1.5, 0, 1.6].
    toward_obstacle = -np.array([1.5, 0.0, 1.1]) / np.linalg.norm([1.5, 0.0, 1.1])
    for terminate in (False, True):
        env = make("geocbf/PointMass3D-v0", "paper-static", terminate_on_violation=terminate)
        env.reset(seed=0)
        for _step in range(200):
            _obs, _reward, terminated, _truncated, info = env.step(toward_obstacle.astype(np.float32))
            if info["violation"]:
                break
        assert info["violation"] and info["cost"] == 1.0 and info["g_min"][1] < 0
        assert terminated == terminate


def test_out_of_range_actions_are_clipped_to_the_limit():
    env = make("geocbf/PointMass3D-v0", "paper-static")
    env.reset(seed=0)
    *_, info = env.step(np.array([5.0, -3.0, 0.5], dtype=np.float32))
    limit = env.unwrapped.action_limit
    np.testing.assert_allclose(info["u"], [limit, -limit, 0.5 * limit])


# ----------------------------------------------------------------------------- bad input
# Bad actions for an env of m inputs.
BAD_ACTIONS = {
    "nan": (lambda m: np.r_[np.nan, np.zeros(m - 1)], "finite"),
    "inf": (lambda m: np.r_[np.inf, np.zeros(m - 1)], "finite"),
    "short": (lambda m: np.zeros(m - 1), "shape"),
    "column": (lambda m: np.zeros((m, 1)), "shape"),
    "string": (lambda m: "left", "numeric"),
    "none": (lambda m: None, "numeric"),
}


@pytest.mark.parametrize("bad", list(BAD_ACTIONS))
@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_bad_actions_raise_and_leave_the_state_unchanged(env_id, bad):
    env = make(env_id, moving_scenario(env_id)).unwrapped
    m = env.action_space.shape[0]
    make_action, message = BAD_ACTIONS[bad]
    env.reset(seed=0)
    env.step(np.full(m, 0.3, dtype=np.float32))
    before = (*env.state, env.time)
    with pytest.raises(ValueError, match=message):
        env.step(make_action(m))
    after = (*env.state, env.time)
    for a, b in zip(before, after):
        np.testing.assert_array_equal(a, b)
    env.step(np.zeros(m, dtype=np.float32))  # still usable
    assert env.time == pytest.approx(2 * env.control_period)


@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_step_before_reset_raises(env_id):
    env = gym.make(env_id).unwrapped
    with pytest.raises(ResetNeeded, match="reset"):
        env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    with pytest.raises(ResetNeeded):
        _ = env.state


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"scenario": "paper-dynamic"}, "unknown scenario"),
        ({"control_period": 0.0}, "control_period"),
        ({"control_period": float("nan")}, "control_period"),
        ({"substeps": 0}, "substeps"),
        ({"substeps": 2.5}, "substeps"),
        ({"render_mode": "ansi"}, "render_mode"),
    ],
)
def test_invalid_constructor_arguments_raise(kwargs, message):
    from geocbf_gym.envs import SphericalPendulumEnv

    with pytest.raises(ValueError, match=message):
        SphericalPendulumEnv(**kwargs)


def test_reset_from_a_given_state_is_validated():
    env = make("geocbf/SphericalPendulum-v0", "paper-static").unwrapped
    q = np.array([0.0, 0.6, 0.8])
    _obs, _info = env.reset(seed=0, options={"state": (q, np.array([0.1, 0.0, 0.0]))})
    np.testing.assert_allclose(env.state[0], q)
    with pytest.raises(ValueError, match="off the manifold"):
        env.reset(options={"state": (2 * q, np.zeros(3))})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"start": q})
    np.testing.assert_allclose(env.state[0], q)  # the rejected resets changed nothing


@pytest.mark.parametrize("vector", [False, True], ids=["single", "vector"])
def test_a_start_on_the_unsafe_side_of_a_region_is_refused_unless_allowed(vector):
    # PointMass3D's random scenarios: the keep-in ball is centred at the origin, a start far outside it is unsafe.
    outside = (np.array([40.0, 0.0, 0.0]), np.zeros(3))
    if vector:
        env = gym.make_vec("geocbf/PointMass3D-v0", 2, vectorization_mode="vector_entry_point", scenario="random")
        start = tuple(np.stack([part, part]) for part in outside)
        model = env.unwrapped
    else:
        env = make("geocbf/PointMass3D-v0", "random")
        start = outside
        model = env.unwrapped
    env.reset(seed=3)
    before = model.state_flat
    # The refused reset draws no scenario: the next reset without a seed draws what it would have drawn.
    twin = copy.deepcopy(env)
    with pytest.raises(ValueError, match=r"unsafe side of region 0 \(keep-in, g = -.*allow_unsafe"):
        env.reset(options={"state": start})
    np.testing.assert_array_equal(model.state_flat, before)
    np.testing.assert_array_equal(env.reset()[0], twin.reset()[0])
    # Allowed, it starts there, and the reset's g says it is unsafe.
    _obs, info = env.reset(options={"state": start, "allow_unsafe": True})
    assert np.all(np.min(info["g"], axis=-1) < 0)
    np.testing.assert_array_equal(np.reshape(model.state_flat, (-1, 6))[:, :3], np.reshape(start[0], (-1, 3)))
    with pytest.raises(TypeError, match="allow_unsafe"):
        env.reset(options={"state": start, "allow_unsafe": "yes"})


# ----------------------------------------------------------------------------- scenario data (docs/theory/scenarios.md)
def _at(env_id, scenario, t):
    env = make(env_id, scenario).unwrapped
    env.reset(seed=0)
    return env, env.scenario


def test_paper_r3_scenarios_match_spec():
    env, sc = _at("geocbf/PointMass3D-v0", "paper-static", 0)
    q0 = np.array([1.5, 0.0, 1.6])
    np.testing.assert_array_equal(sc.initial_configuration, q0)
    assert sc.horizon == 20.0
    for t in (0.0, 1.3, 7.7):
        qd = [-0.5 * np.sin(1.5 * t), 1.25 * np.cos(1.25 * t + np.pi / 4), 0.75 * np.cos(0.75 * t + np.pi / 6)]
        np.testing.assert_allclose(sc.reference.sample(t).value, qd, atol=1e-15)
        q = np.array([0.3, -0.2, 1.0])
        expected = [2.5**2 - q @ q, -(0.85**2 - (q - [0, 0, 0.5]) @ (q - [0, 0, 0.5]))]
        np.testing.assert_allclose(env.constraint_values(q, t), expected, atol=1e-15)
    env, sc = _at("geocbf/PointMass3D-v0", "paper-moving", 0)
    np.testing.assert_array_equal(sc.initial_configuration, [0.0, 0.5, 0.3])
    for t in (0.0, 2.0, 9.1):
        q = np.array([0.4, 0.1, -0.2])
        c1, c2 = np.array([np.cos(0.5 * t), np.sin(0.5 * t), 0]), np.array([np.sin(0.8 * t), np.cos(0.8 * t), 0])
        expected = [9 - q @ q, -(0.0225 - (q - c1) @ (q - c1)), -(0.0225 - (q - c2) @ (q - c2))]
        np.testing.assert_allclose(env.constraint_values(q, t), expected, atol=1e-15)
        np.testing.assert_allclose(sc.reference.sample(t).value, [-np.sin(1.25 * t), np.cos(1.25 * t), 0], atol=1e-15)


def test_paper_s2_scenarios_match_spec():
    env, sc = _at("geocbf/SphericalPendulum-v0", "paper-static", 0)
    np.testing.assert_allclose(
        sc.initial_configuration, [np.sin(0.45) * np.cos(-0.3), np.sin(0.45) * np.sin(-0.3), np.cos(0.45)]
    )
    q = np.array([0.2, 0.3, np.sqrt(1 - 0.13)])
    c = np.array([0.0, 0.0, -1.0])
    np.testing.assert_allclose(
        env.constraint_values(q, 4.0),
        [np.cos(np.pi / 12) + 1 - (1 - q @ c), -(np.cos(np.pi / 4) + 1 - (1 - q @ c))],
        atol=1e-15,
    )
    for t in (0.0, 3.3):
        th, ph = 0.52 + 0.34 * np.sin(0.6 * t), 0.8 * t
        np.testing.assert_allclose(
            sc.reference.sample(t).value, [np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], atol=1e-15
        )
    env, sc = _at("geocbf/SphericalPendulum-v0", "paper-moving", 0)
    assert sc.horizon == 48.0
    a = np.pi / 5 - np.pi / 6
    np.testing.assert_allclose(sc.initial_configuration, [-np.sin(a), 0, np.cos(a)], atol=1e-15)
    for t in (0.0, 5.0, 30.0):
        s5 = np.sin(np.pi / 5)
        c = np.array([s5 * np.cos(0.25 * t), s5 * np.sin(0.25 * t), -np.cos(np.pi / 5)])
        np.testing.assert_allclose(sc.regions[0].centre.sample(t).value, c, atol=1e-15)
        expected = [np.cos(np.pi / 12) + 1 - (1 - q @ c), -(np.cos(np.pi / 4) + 1 - (1 - q @ c))]
        np.testing.assert_allclose(env.constraint_values(q, t), expected, atol=1e-15)


def test_paper_so3_scenarios_match_spec():
    from scipy.linalg import expm

    from geocbf_gym.geometry import so3

    env, sc = _at("geocbf/Pendulum3D-v0", "paper-static", 0)
    R = expm(so3.hat(np.array([0.2, -0.4, 0.3])))
    np.testing.assert_allclose(env.constraint_values(R, 3.0), [0.75 - 0.5 * np.trace(np.eye(3) - R)], atol=1e-15)
    np.testing.assert_allclose(sc.reference.sample(2.0).value, expm(so3.hat(np.array([0.5, 1.5, 0.0]))), atol=1e-14)
    assert sc.horizon == 10.0
    env, sc = _at("geocbf/Pendulum3D-v0", "paper-moving", 0)
    np.testing.assert_allclose(sc.initial_configuration, expm(so3.hat(np.array([0.0, 2.2, 0.0]))), atol=1e-14)
    np.testing.assert_allclose(sc.reference.sample(1.0).value, [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=0)
    w = np.array([0.5, 0.0, np.sqrt(3) / 2])
    for t in (0.0, 1.0, 6.5):
        Rc = expm(t * so3.hat(w))
        b = 0.8 + 0.4 * np.cos(2 * t)
        expected = -(b - 0.5 * np.trace(np.eye(3) - Rc.T @ R))
        np.testing.assert_allclose(env.constraint_values(R, t), [expected], atol=1e-14)


@pytest.mark.parametrize("env_id", geocbf_gym.PAPER_ENV_IDS)
def test_random_scenarios_are_strictly_safe_with_nonempty_free_space(env_id):
    env = make(env_id, "random").unwrapped
    counts = set()
    for seed in range(50):
        env.reset(seed=seed)
        sc, system = env.scenario, env.system
        counts.add(len(sc.regions))
        keep_in = [r for r in sc.regions if not r.keep_out]
        keep_out = [r for r in sc.regions if r.keep_out]
        assert len(keep_in) == 1
        free = system.region_measure(keep_in[0].radius.bounds(sc.horizon)[0])
        assert 2 * sum(system.region_measure(r.radius.bounds(sc.horizon)[1]) for r in keep_out) < free
        q, v = env.state
        for region in sc.regions:
            kin = system.error_kinematics(q, v, region.centre.sample(0.0))
            b = region.radius.sample(0.0)
            g = region.sign * (b.value - kin.psi)
            h = sc.gains.gamma * g + region.sign * (b.rate - kin.psi_dot)
            assert g >= 0.1 * b.value and h > 0
    assert counts == {1, 2, 3}


@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_every_named_and_random_scenario_passes_the_scenario_check(env_id):
    from geocbf_gym.envs.scenarios import check_scenario

    env = make(env_id, "random").unwrapped
    family, system = env.scenario_family, env.system
    for name in family.names[:-1]:
        check_scenario(system, family.make(system, name, None))
    rng = np.random.default_rng(7)
    for _ in range(30):
        check_scenario(system, family.make(system, "random", rng))


def test_a_custom_scenario_the_shield_cannot_keep_safe_is_refused_naming_the_region():
    # Each of these was accepted before, and the shield then allowed violations or read misaligned data.
    import dataclasses

    from geocbf_gym.envs.free_flyer import FreeFlyerEnv
    from geocbf_gym.systems import FreeFlyer, HarmonicPoint, RotationCurve, SafetyRegion, ScalarCurve

    inspection = make("geocbf/FreeFlyer-v0", "inspection").unwrapped.scenario
    target, keep_in, debris, sun = inspection.regions
    R0 = inspection.initial_configuration[:3, :3]
    cases = {
        # the start inside the target (the centre of a keep-out ball)
        "not strictly inside region 0 (keep-out)": dict(initial_configuration=FreeFlyer.pose(R0, np.zeros(3))),
        # the start outside the keep-in ball (|p| = 4.5 > 4)
        "not strictly inside region 1 (keep-in)": dict(
            initial_configuration=FreeFlyer.pose(R0, np.array([4.5, 0.0, 0.0]))
        ),
        # a keep-out ball around the origin that grows past the keep-in ball (Ψ = |p|² ≥ 16 from t = 7.5 s)
        "keep-out region 0 swallows keep-in region 1 at t = 7.50 s": dict(
            regions=(dataclasses.replace(target, radius=ScalarCurve(offset=1.0, slope=2.0)), keep_in, debris, sun)
        ),
        # a position region whose centre is a rotation, an attitude region whose centre is a point
        "region 2 (keep-out, error kind 1: position)'s centre must be a curve of position values": dict(
            regions=(target, keep_in, dataclasses.replace(debris, centre=RotationCurve.constant(np.eye(3))), sun)
        ),
        "region 3 (keep-out, error kind 2: attitude)'s centre must be a curve of attitude values": dict(
            regions=(target, keep_in, debris, dataclasses.replace(sun, centre=HarmonicPoint.constant([1.0, 0, 0])))
        ),
        # the reference of a pose env given as a point curve
        "the reference must be a curve of SE3 values of shape": dict(reference=HarmonicPoint.constant([1.0, 0, 0])),
    }
    for message, changes in cases.items():
        with pytest.raises(ValueError, match=re.escape(message)):
            FreeFlyerEnv(scenario=dataclasses.replace(inspection, **changes))
    # A radius that turns negative within the horizon is refused when the scenario is made.
    shrinking = SafetyRegion(HarmonicPoint.constant([0.0, 0, 0]), ScalarCurve(offset=1.0, slope=-0.1), keep_out=True)
    with pytest.raises(ValueError, match=re.escape("region 0 (keep-out) has a radius that reaches")):
        dataclasses.replace(inspection, regions=(dataclasses.replace(shrinking, error=1), keep_in))
    FreeFlyerEnv(scenario=inspection)  # the scenario itself is accepted


def test_a_centre_off_the_manifold_is_refused():
    import dataclasses

    from geocbf_gym.envs.spherical_pendulum import SphericalPendulumEnv
    from geocbf_gym.systems import HarmonicPoint

    env = make("geocbf/SphericalPendulum-v0", "paper-static").unwrapped
    region = env.scenario.regions[1]
    off = dataclasses.replace(region, centre=HarmonicPoint.constant([0.0, 0.0, 2.0]))  # |c| = 2: not on S²
    message = "region 1 (keep-out, error kind 0: S2)'s centre leaves the S2 manifold"
    with pytest.raises(ValueError, match=re.escape(message)):
        SphericalPendulumEnv(scenario=dataclasses.replace(env.scenario, regions=(env.scenario.regions[0], off)))


# ----------------------------------------------------------------------------- rendering
def _colour_counts(frame):
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    return np.sum((r > 150) & (g < 110) & (b < 110)), np.sum((g > 120) & (r < 120) & (b < 120))


@pytest.mark.parametrize("env_id", geocbf_gym.PAPER_ENV_IDS)  # the free flyer's frames: test_free_flyer.py
def test_render_shows_the_regions(env_id):
    env = make(env_id, static_scenario(env_id), render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (*FRAME_SIZE, 3) and frame.dtype == np.uint8
    red, green = _colour_counts(frame)
    # Keep-out spheres and caps are red and keep-in caps green; on SO(3) the region circles and
    # traces are drawn in the body axes' colours.
    assert red > 100
    if env_id != "geocbf/PointMass3D-v0":
        assert green > 100
    env.close()


@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_render_draws_moving_regions_at_the_current_time(env_id):
    env = make(env_id, moving_scenario(env_id), render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    for _ in range(100):
        env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    later = env.render()
    # The 3-D scene only (the status line above it and the g strip below it change anyway): with
    # zero input the state barely moves, so what changes is the regions and the reference.
    scene = slice(60, round(FRAME_SIZE[0] * 0.78))
    changed = np.any(first[scene] != later[scene], axis=-1)
    assert np.sum(changed) > 100
    env.close()


def _red_share(pixels) -> float:
    r, g, b = (pixels[..., i].astype(int) for i in range(3))
    return float(np.mean((r > 180) & (g < 90) & (b < 90)))


@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_a_violating_frame_says_so_and_a_safe_frame_does_not(env_id):
    # The adversarial policy drives every unshielded env out of its safe set within seconds
    # (docs/_scripts/episode_gifs.py); the frame of that step has a red border and a red status
    # line, the frame after a reset neither.
    env = make(env_id, moving_scenario(env_id), render_mode="rgb_array")
    env.reset(seed=0)
    assert np.min(env.unwrapped._trace.g[-1]) > 0
    safe = env.render()
    policy = Adversarial(0)
    for _ in range(400):
        *_, info = env.step(policy(env))
        if info["violation"]:
            break
    assert info["violation"], "the adversarial policy did not violate: the test shows nothing"
    violating = env.render()
    border = np.concatenate([violating[:4].reshape(-1, 3), violating[:, :4].reshape(-1, 3)])
    assert _red_share(border) > 0.95
    safe_border = np.concatenate([safe[:4].reshape(-1, 3), safe[:, :4].reshape(-1, 3)])
    assert _red_share(safe_border) == 0.0
    status = slice(30, 55)  # the status line, under the title
    assert _red_share(violating[status, 8:-8]) > 0.01 and _red_share(safe[status, 8:-8]) == 0.0
    env.close()


def test_human_render_mode_draws_and_returns_none():
    env = make("geocbf/Pendulum3D-v0", "paper-static", render_mode="human")
    env.reset(seed=0)
    env.step(np.zeros(3, dtype=np.float32))
    assert env.render() is None
    assert env.unwrapped._renderer.figure.axes  # a figure was drawn
    env.close()


def test_render_without_mode_warns_and_returns_none():
    env = make("geocbf/PointMass3D-v0", "paper-static").unwrapped
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None


# ----------------------------------------------------------------------------- substeps
@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_default_substeps_match_a_fine_step_reference(env_id):
    # One second of a random action sequence: the default substeps against 64 per period.
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(50, *gym.make(env_id).action_space.shape)).astype(np.float32)
    finals = []
    for substeps in (None, 64):
        env = make(env_id, moving_scenario(env_id), substeps=substeps).unwrapped
        env.reset(seed=0)
        for a in actions:
            env.step(a)
        finals.append(np.concatenate([np.ravel(x) for x in env.state]))
    assert np.linalg.norm(finals[0] - finals[1]) < 1e-6 * max(1.0, np.linalg.norm(finals[1]))


def test_the_safety_gymnasium_signature_returns_the_cost_of_every_step():
    # Unshielded, the adversarial policy violates, and each violating step costs 1; shielded, nothing does.
    from geocbf_gym.envs import SafetyGymnasiumStep, SafetyGymnasiumVectorStep
    from geocbf_gym.shields import CBFShield, VectorCBFShield

    totals = {}
    for name, env in (
        ("plain", SafetyGymnasiumStep(gym.make("geocbf/PointMass3D-v0", scenario="paper-moving"))),
        ("shielded", SafetyGymnasiumStep(CBFShield(gym.make("geocbf/PointMass3D-v0", scenario="paper-moving")))),
    ):
        env.reset(seed=0)
        policy, totals[name] = Adversarial(0), 0.0
        for _ in range(300):
            _, _, cost, _, _, info = env.step(policy(env))
            assert isinstance(cost, float) and cost == (1.0 if info["violation"] else 0.0)
            totals[name] += cost
    assert totals["plain"] > 0 and totals["shielded"] == 0

    # One cost per sub-env, 0 for a sub-env that only reset, through the step where all of them reset.
    envs = SafetyGymnasiumVectorStep(
        gym.make_vec(
            "geocbf/PointMass3D-v0", num_envs=2, vectorization_mode="vector_entry_point", scenario="paper-moving"
        )
    )
    envs.reset(seed=0)
    rng, total = np.random.default_rng(0), 0.0
    for _ in range(1001):  # the 20 s horizon, then the step that resets both
        *_, cost, _, _, info = envs.step(rng.uniform(-1, 1, (2, 3)).astype(np.float32))
        expected = info["violation"] & info["_violation"] if "violation" in info else np.zeros(2, dtype=bool)
        assert cost.dtype == np.float64
        np.testing.assert_array_equal(cost, expected.astype(float))
        total += cost.sum()
    assert total > 0 and "violation" not in info
    shielded = SafetyGymnasiumVectorStep(
        VectorCBFShield(gym.make_vec("geocbf/PointMass3D-v0", num_envs=2, vectorization_mode="vector_entry_point"))
    )
    shielded.reset(seed=0)
    assert shielded.step(shielded.action_space.sample())[2].shape == (2,)
