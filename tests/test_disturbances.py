"""A plant that differs from the model (``envs/disturbances.py``) and the robust shield's rows
(``control/safety_filter.py``, "Robust rows"): the options change nothing when they are nominal,
the mass scale is the heavier body, the disturbance stays in its box, the robust rows are the
nominal ones tightened by exactly Σ|a_j|(c ū_j + d̄_j/s_min), and the robust shield keeps safe a
plant on which the nominal shield violates."""

import gymnasium as gym
import numpy as np
import pytest

import geocbf_gym
from geocbf_gym.control import SafetyFilter
from geocbf_gym.envs import Disturbance, FreeFlyerEnv, Pendulum3DEnv, PointMass3DEnv
from geocbf_gym.shields import CBFShield, VectorCBFShield
from geocbf_gym.systems import FreeFlyer, IntegrationError, PointMass, RigidBodyPendulum, kernels
from geocbf_gym.train.rollout import rollout
from geocbf_gym.train.safety_eval import adversarial_disturbance, hostile_policy


def _actions(env, steps: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (steps, *env.action_space.shape))


@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_a_zero_disturbance_and_unit_scale_leave_the_env_bit_for_bit(env_id):
    plain = gym.make(env_id, scenario="random")
    nominal = gym.make(env_id, scenario="random", disturbance=Disturbance(0.0, "random"), model_scale=1.0)
    assert np.array_equal(plain.reset(seed=5)[0], nominal.reset(seed=5)[0])
    for action in _actions(plain, 60):
        a, b = plain.step(action), nominal.step(action)
        assert np.array_equal(a[0], b[0]) and a[1] == b[1]
        np.testing.assert_array_equal(b[4]["disturbance"], 0.0)


def _heavier(env_class, system):
    return type("Heavier", (env_class,), {"_make_system": lambda self: system})


@pytest.mark.parametrize(
    ("env_class", "heavy_system"),
    [
        (PointMass3DEnv, PointMass(mass=2.5 * 1.7)),
        (Pendulum3DEnv, RigidBodyPendulum(inertia=(0.17, 0.34, 0.85))),
        (FreeFlyerEnv, FreeFlyer(mass=2.5 * 1.7, inertia=(0.17, 0.34, 0.85))),
    ],
)
def test_model_scale_is_the_body_with_its_mass_and_inertia_scaled(env_class, heavy_system):
    # The model under (u + d)/s is the body s times as heavy under u + d (docs/theory/sampled-data.md).
    scaled = env_class("random", model_scale=1.7, disturbance=Disturbance(0.2, "random"))
    heavy = _heavier(env_class, heavy_system)("random", disturbance=Disturbance(0.2, "random"))
    model = env_class("random", disturbance=Disturbance(0.2, "random"))
    for env in (scaled, heavy, model):
        env.reset(seed=2)
    for action in _actions(scaled, 100):
        for env in (scaled, heavy, model):
            env.step(action)
    np.testing.assert_allclose(scaled.state_flat, heavy.state_flat, rtol=0, atol=1e-11)
    assert np.max(np.abs(scaled.state_flat - model.state_flat)) > 1e-3  # the scale does move the body


def test_the_disturbance_modes_stay_in_their_box_and_repeat_with_the_seed():
    bound = np.array([0.5, 0.1, 0.0, 0.2, 0.3, 0.4])
    env_id = "geocbf/FreeFlyer-v0"
    plain = gym.make(env_id, scenario="random")
    plain.reset(seed=7)
    seen = {}
    for mode in ("constant", "random", lambda env, rng: np.full(6, 10.0)):
        env = gym.make(env_id, scenario="random", disturbance=Disturbance(bound, mode))
        env.reset(seed=7)
        # The disturbance has its own generator: the scenario is the undisturbed env's.
        assert env.unwrapped.scenario.horizon == plain.unwrapped.scenario.horizon
        np.testing.assert_array_equal(env.unwrapped.state_flat, plain.unwrapped.state_flat)
        draws = np.array([env.step(np.zeros(6))[4]["disturbance"] for _ in range(20)])
        assert np.all(np.abs(draws) <= bound)
        seen[mode if isinstance(mode, str) else "callable"] = draws
        env.reset(seed=7)
        again = np.array([env.step(np.zeros(6))[4]["disturbance"] for _ in range(20)])
        np.testing.assert_array_equal(draws, again)
    assert np.all(seen["constant"] == seen["constant"][0]) and np.any(seen["constant"][0] != 0)
    assert len(np.unique(seen["random"][:, 0])) == 20 and np.all(seen["random"][:, 2] == 0)
    np.testing.assert_array_equal(seen["callable"], np.broadcast_to(bound, (20, 6)))  # clipped to the box


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"disturbance": Disturbance(-1.0)}, "non-negative"),
        ({"disturbance": Disturbance(np.nan)}, "non-negative"),
        ({"disturbance": Disturbance((1.0, 2.0))}, "one per input"),
        ({"disturbance": Disturbance(1.0, "gusty")}, "mode"),
        ({"disturbance": 0.5}, "Disturbance"),
        ({"model_scale": 0.0}, "model_scale"),
        ({"model_scale": -2.0}, "model_scale"),
        ({"model_scale": np.inf}, "model_scale"),
        ({"model_scale": True}, "model_scale"),
    ],
)
def test_a_bad_plant_option_is_refused_by_name(options, message):
    with pytest.raises(ValueError, match=message):
        gym.make("geocbf/PointMass3D-v0", **options)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"disturbance_bound": -0.1}, "disturbance_bound"),
        ({"disturbance_bound": (1.0, 2.0)}, "disturbance_bound"),
        ({"model_scale": (2.0, 1.0)}, "s_min <= s_max"),
        ({"model_scale": (0.5, 1.0, 2.0)}, "range"),
        ({"model_scale": 0.0}, "model_scale"),
    ],
)
def test_a_bad_robustness_option_is_refused_by_name(options, message):
    with pytest.raises(ValueError, match=message):
        CBFShield(gym.make("geocbf/PointMass3D-v0"), **options)


def test_a_disturbance_callable_that_returns_garbage_is_an_error_naming_it():
    env = gym.make("geocbf/PointMass3D-v0", disturbance=Disturbance(1.0, lambda env, rng: np.array([np.nan] * 3)))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="disturbance callable"):
        env.step(np.zeros(3))


@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_the_robust_rows_are_the_nominal_ones_tightened_by_what_the_declared_plant_can_take(env_id):
    env = gym.make(env_id, scenario="random").unwrapped
    env.reset(seed=3)
    gains = env.scenario.gains
    options = dict(gamma=gains.gamma, mu=gains.mu, alpha=gains.alpha, epsilon=gains.epsilon, energy_limit=1.0)
    m = env.system.input_dim
    bound = np.linspace(0.1, 0.4, m)
    nominal = SafetyFilter(env.system, **options)
    robust = SafetyFilter(env.system, **options, disturbance_bound=bound, model_scale=(0.8, 1.25))
    batches = []
    for safety_filter in (nominal, robust):
        batch = safety_filter.batch(1, env.max_regions)
        batch.replace(
            X=env.kernels.X, regions=env.kernels.regions, references=env.kernels.references, limit=env.kernels.limit
        )
        batch.u_proposed[:] = 0.0
        safety_filter.run(batch)
        batches.append(batch)
    nominal_batch, robust_batch = batches
    np.testing.assert_array_equal(robust_batch.cbf_a, nominal_batch.cbf_a)
    c = max(abs(1 / 0.8 - 1), abs(1 / 1.25 - 1))
    error = c * env.kernels.limit[0] + bound / 0.8
    present = nominal_batch.present[0]
    expected = nominal_batch.cbf_b[0] - np.abs(nominal_batch.cbf_a[0]) @ error
    np.testing.assert_allclose(robust_batch.cbf_b[0][present], expected[present], rtol=1e-13, atol=1e-12)
    moving = present & np.any(nominal_batch.cbf_a[0] != 0, axis=1)  # a row with a = 0 (at rest) cannot be pushed
    assert np.any(moving) and np.all(robust_batch.cbf_b[0][moving] < nominal_batch.cbf_b[0][moving])


def _violations(env_id: str, env_options: dict, shield_options: dict, seeds=range(4), steps: int = 300) -> tuple:
    episodes = []
    for seed in seeds:
        env = CBFShield(gym.make(env_id, scenario="random", **env_options), **shield_options)
        episodes.append(rollout(env, hostile_policy("adversarial", seed), seed, max_steps=steps))
    return sum(e.violations for e in episodes), min(e.g_min for e in episodes)


@pytest.mark.parametrize("env_id", ["geocbf/PointMass3D-v0", "geocbf/FreeFlyer-v0"])
def test_the_robust_shield_keeps_a_disturbed_plant_safe_where_the_nominal_shield_does_not(env_id):
    bound = 0.3 * np.asarray(gym.make(env_id).unwrapped.scenario_action_limit, dtype=float)
    plant = {"disturbance": Disturbance(bound, adversarial_disturbance(0))}
    nominal, _ = _violations(env_id, plant, {})
    robust, g_min = _violations(env_id, plant, {"disturbance_bound": bound})
    assert nominal > 0, "the disturbance must be able to break the nominal shield, or this test shows nothing"
    assert robust == 0 and g_min > 0


def test_the_robust_shield_keeps_a_heavier_plant_safe_where_the_nominal_shield_does_not():
    env_id = "geocbf/PointMass3D-v0"
    nominal, _ = _violations(env_id, {"model_scale": 2.0}, {})
    robust, g_min = _violations(env_id, {"model_scale": 2.0}, {"model_scale": (0.5, 2.0)})
    assert nominal > 0 and robust == 0 and g_min > 0


@pytest.mark.parametrize("mode", ["constant", "random"])
def test_a_vector_env_with_a_disturbance_and_a_mass_scale_is_n_single_envs_with_them(mode):
    env_id = "geocbf/Pendulum3D-v0"
    plant = {"model_scale": 1.3, "disturbance": Disturbance((0.1, 0.2, 0.3), mode)}
    declared = {"model_scale": 1.3, "disturbance_bound": (0.1, 0.2, 0.3)}
    made = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point", scenario="random", **plant)
    vector = VectorCBFShield(made, **declared)
    singles = [CBFShield(gym.make(env_id, scenario="random", **plant), **declared) for _ in range(3)]
    vector.reset(seed=[0, 1, 2])
    for i, single in enumerate(singles):
        single.reset(seed=i)
    for a in np.random.default_rng(0).uniform(-1, 1, (40, 3, 3)):
        obs, _, _, _, info = vector.step(a)
        for i, single in enumerate(singles):
            single_obs, _, _, _, single_info = single.step(a[i])
            np.testing.assert_array_equal(single_obs, obs[i])
            np.testing.assert_array_equal(single_info["disturbance"], info["disturbance"][i])
    assert np.any(info["disturbance"] != 0)


def test_a_vector_env_refuses_a_disturbance_that_reads_a_single_env():
    with pytest.raises(ValueError, match="callable"):
        gym.make_vec(
            "geocbf/PointMass3D-v0",
            num_envs=2,
            vectorization_mode="vector_entry_point",
            disturbance=Disturbance(1.0, adversarial_disturbance(0)),
        )


def test_a_step_that_cannot_be_integrated_puts_the_disturbance_and_its_generator_back():
    env = gym.make("geocbf/PointMass3D-v0", disturbance=Disturbance(1.0, "random")).unwrapped
    env.reset(seed=0)
    env.step(np.zeros(3))
    held, generator = env.kernels.D.copy(), env._disturbance_rng.bit_generator.state
    integrate = env.kernels.step

    def failing(period, minimum):  # the kernel's verdict on a period it could not integrate
        integrate(period, minimum)
        env.kernels.status[0] = kernels.STEP_NONFINITE

    env.kernels.step = failing
    with pytest.raises(IntegrationError):
        env.step(np.zeros(3))
    np.testing.assert_array_equal(env.kernels.D, held)
    assert env._disturbance_rng.bit_generator.state == generator


def test_the_verified_hold_checks_the_model_and_never_reads_the_plant_s_error():
    # A nominal shield at the longest period on a free flyer with a constant input disturbance:
    # at every step its answer (and its re-solves) equal those of an exact copy of the env whose
    # plant is the model, so the verified hold integrated the model, not the plant it steps.
    import copy

    from geocbf_gym.control import GreedyAdversarial
    from geocbf_gym.shields import MAX_CONTROL_PERIOD

    env = CBFShield(
        gym.make(
            "geocbf/FreeFlyer-v0",
            scenario="random",
            control_period=MAX_CONTROL_PERIOD,
            disturbance=Disturbance(np.array([3.0, 3.0, 3.0, 0.4, 0.4, 0.4]), "constant"),
        )
    )
    env.reset(seed=6)
    assert np.all(env.unwrapped.kernels.D != 0.0)
    policy, tightened = GreedyAdversarial(), 0
    for _ in range(120):
        action = policy(env)
        twin = copy.deepcopy(env)
        twin.unwrapped.kernels.D[:] = 0.0  # the twin's plant is the model
        *_, info = env.step(action)
        *_, twin_info = twin.step(action)
        np.testing.assert_array_equal(info["shield"]["u_safe"], twin_info["shield"]["u_safe"])
        assert info["shield"]["tightened"] == twin_info["shield"]["tightened"]
        tightened += info["shield"]["tightened"]
    assert tightened > 0  # the hold re-solved on the way: the case the claim is about
