"""Baseline policies and the reproduction of the paper's scenarios (docs/theory/scenarios.md)."""

import gymnasium as gym
import numpy as np
import pytest

import geocbf_gym
from geocbf_gym.control import (
    CBFCLFQP,
    Adversarial,
    CLFMinNorm,
    GeometricPD,
    GreedyAdversarial,
    barrier_rows,
    lyapunov_rows,
)
from geocbf_gym.control.safety_filter import held_input_clf_limit
from geocbf_gym.envs.scenarios import PAPER_SCENARIOS
from geocbf_gym.train.reproduce import simulate
from geocbf_gym.train.rollout import rollout

from .helpers import random_state

CASES = [(env_id, scenario) for env_id in geocbf_gym.PAPER_ENV_IDS for scenario in PAPER_SCENARIOS]


@pytest.mark.parametrize(("env_id", "scenario"), CASES)
def test_baselines_violate_where_the_cbf_clf_qp_stays_safe(env_id, scenario):
    # docs/theory/scenarios.md: both baselines violate wherever the reference is unsafe; the CBF-CLF-QP never
    # does and is never infeasible, at the envs' 20 ms zero-order hold.
    min_norm, pd, qp = (simulate(env_id, scenario, name) for name in ("CLF min-norm", "geometric PD", "CBF-CLF-QP"))
    assert np.any(min_norm.g_reference < 0)  # the reference is unsafe somewhere
    assert min_norm.g_min.min() < -0.01 and pd.g_min.min() < -0.01
    assert qp.g_min.min() > 0.0 and qp.infeasible == 0


def test_clf_min_norm_matches_its_closed_form_when_the_bounds_are_inactive():
    # With H = I and no CBF rows: v = −c ψ0 / (|ψ0|² + 1/λ) if c = ψ0·u_ff + ψ1 + ηV > 0, else 0.
    env = gym.make("geocbf/SphericalPendulum-v0", scenario="paper-moving").unwrapped
    env.reset(seed=0)
    policy = CLFMinNorm()
    gains = env.scenario.gains
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(50):
        q, v = random_state(env.system, rng, speed=0.5)
        env.reset(options={"state": (q, v), "allow_unsafe": True})  # the CLF ignores the regions
        action = policy(env)
        ref = env.scenario.reference.sample(0.0)
        row = lyapunov_rows(env.system, q, v, 0.0, env.scenario.reference, gains.alpha, gains.epsilon)
        u_ff = env.system.error_kinematics(q, v, ref).feedforward
        c = row.psi0 @ u_ff + row.psi1 + gains.eta * row.V
        u = u_ff - max(c, 0.0) * row.psi0 / (row.psi0 @ row.psi0 + 1.0 / gains.slack_weight)
        if np.all(np.abs(u) < env.action_limit):
            np.testing.assert_allclose(action * env.action_limit, u, atol=1e-9)
            checked += 1
    assert checked >= 40


def test_geometric_pd_is_the_documented_law():
    env = gym.make("geocbf/Pendulum3D-v0", scenario="paper-static").unwrapped
    env.reset(seed=0)
    env.step(np.array([0.2, -0.1, 0.3]))
    q, v = env.state
    kin = env.system.error_kinematics(q, v, env.scenario.reference.sample(env.time))
    gains = env.scenario.gains
    expected = kin.feedforward - gains.kp * kin.e_q - gains.kd * kin.e_v
    np.testing.assert_allclose(GeometricPD()(env) * env.action_limit, np.clip(expected, -4, 4), atol=1e-12)


@pytest.mark.parametrize("policy", [CLFMinNorm(), GeometricPD(), CBFCLFQP(), Adversarial(0)], ids=type)
def test_every_baseline_runs_in_the_rollout_loop_as_it_is(policy):
    # One policy convention: policy(env, obs) for every loop; the baselines ignore obs.
    env = gym.make("geocbf/PointMass3D-v0")
    episode = rollout(env, policy, 3, max_steps=20)
    env.reset(seed=3)
    assert episode.steps == 20
    np.testing.assert_array_equal(policy(env, env.observation_space.sample()), policy(env))


@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
@pytest.mark.parametrize("shielded", [False, True], ids=["plain", "shielded"])
def test_a_vector_rollout_gives_each_sub_env_the_single_envs_episode_exactly(env_id, shielded):
    # The QP controllers on a vector env solve every sub-env's QP in one call; sub-env i's episode is the single
    # env's with its seed, bit for bit (Episode equality: returns, min g, tracking, interventions, active rows).
    # Full force on every input makes the shield intervene, so its counts are compared too.
    from geocbf_gym.shields import CBFShield, VectorCBFShield
    from geocbf_gym.train.rollout import rollouts

    def full_force(env, obs):
        return np.ones(np.shape(obs)[:-1] + env.unwrapped.kernels.A.shape[1:])

    seeds = [10_000, 10_001, 10_002]
    interventions = 0
    for policy in (CLFMinNorm, CBFCLFQP, lambda: full_force):
        envs = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point", scenario="random")
        envs = VectorCBFShield(envs) if shielded else envs
        batched = rollouts(envs, policy(), seeds, max_steps=150)
        single = []
        for seed in seeds:
            env = gym.make(env_id, scenario="random")
            single.append(rollout(CBFShield(env) if shielded else env, policy(), seed, max_steps=150))
        assert batched == single, policy
        assert all(episode.steps == 150 for episode in batched)
        interventions += sum(episode.interventions for episode in single)
    assert (interventions > 0) == shielded


def test_a_qp_controller_on_a_vector_env_returns_every_sub_envs_single_env_action():
    envs = gym.make_vec("geocbf/Pendulum3D-v0", num_envs=4, vectorization_mode="vector_entry_point")
    envs.reset(seed=5)
    singles = [gym.make("geocbf/Pendulum3D-v0") for _ in range(4)]
    for i, env in enumerate(singles):
        env.reset(seed=5 + i)
    for policy_type in (CLFMinNorm, CBFCLFQP):
        batched, alone = policy_type(), policy_type()
        actions = batched(envs)
        assert actions.shape == (4, 3) and batched.last_result is None
        for i, env in enumerate(singles):
            np.testing.assert_array_equal(actions[i], alone(env))
            assert alone.last_result.qp.feasible


def test_rollouts_refuses_a_seed_list_of_another_length_and_another_autoreset_mode():
    from geocbf_gym.train.rollout import rollouts

    envs = gym.make_vec("geocbf/PointMass3D-v0", num_envs=2, vectorization_mode="vector_entry_point")
    with pytest.raises(ValueError, match="one seed per sub-env"):
        rollouts(envs, CLFMinNorm(), [1, 2, 3])
    same_step = gym.make_vec(
        "geocbf/PointMass3D-v0",
        num_envs=2,
        vectorization_mode="vector_entry_point",
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    with pytest.raises(ValueError, match="NEXT_STEP"):
        rollouts(same_step, CLFMinNorm(), [1, 2])


def _inertias(system) -> np.ndarray:
    """The masses and moments the inputs act on, one per velocity coordinate (unit for S²)."""
    if hasattr(system, "mass") and hasattr(system, "inertia"):  # the free flyer: (f, τ)
        return np.r_[np.full(3, system.mass), system.inertia]
    if hasattr(system, "inertia"):
        return np.asarray(system.inertia, dtype=float)
    return np.full(3, getattr(system, "mass", 1.0))


@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_the_held_input_cap_makes_the_stiffest_axis_deadbeat(env_id):
    # With inputs acting on the velocity coordinates through a rotation, K = B H⁻¹ Bᵀ M has the
    # eigenvalues 1/(h_j M_j) for a diagonal H: ρ = 1/(Δ max_j 1/(h_j M_j)); H = I gives the
    # smallest mass or moment over Δ.  On S² B is the tangent projection, which mixes the
    # inputs of an anisotropic H: there H is a multiple of I.
    system = gym.make(env_id).unwrapped.system
    inertias = _inertias(system)
    h = np.full(3, 1.7) if system.manifold == "S2" else np.linspace(0.5, 2.0, system.input_dim)
    for period in (0.005, 0.02, 0.05):
        assert held_input_clf_limit(system, period) == pytest.approx(inertias.min() / period, rel=1e-12)
        expected = 1.0 / (period * np.max(1.0 / (h * inertias[: system.input_dim])))
        assert held_input_clf_limit(system, period, np.diag(h)) == pytest.approx(expected, rel=1e-12)
    with pytest.raises(ValueError, match="period must be a positive"):
        held_input_clf_limit(system, 0.0)
    with pytest.raises(ValueError, match="must be a positive number, 'held-input' or None"):
        CBFCLFQP(clf_multiplier_limit="tight")(gym.make(env_id))


def _predicted_g(model, rows, action) -> np.ndarray:
    """g one control period ahead under the held ``action``, to second order (GreedyAdversarial's)."""
    period, gamma = model.control_period, model.scenario.gains.gamma
    u = action * model.action_limit
    return rows.g + period * rows.g_dot + 0.5 * period**2 * (rows.phi0 @ u + rows.phi1 - gamma * rows.g_dot)


@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_the_greedy_adversary_takes_the_input_that_brings_the_least_g_lowest_one_period_ahead(env_id):
    # Its prediction g + Δġ + ½Δ²g̈ is the held input's motion to second order: one step of the
    # env lands within O(Δ³) of it (the first-order g + Δġ misses that bound by 1.4–10x).  And
    # no input in the box is predicted to do worse than its corner (the prediction is linear in
    # u for each region).
    env = gym.make(env_id, scenario="random")
    env.reset(seed=2)
    model = env.unwrapped
    policy, rng = GreedyAdversarial(), np.random.default_rng(0)
    k = len(model.scenario.regions)
    for _ in range(40):
        q, v = model.state
        rows = barrier_rows(model.system, q, v, model.time, model.scenario.regions, model.scenario.gains.gamma)
        action = policy(env)
        assert set(np.abs(action)) == {1.0}
        others = rng.uniform(-1, 1, size=(200, action.shape[0]))
        least = _predicted_g(model, rows, action).min()
        assert all(least <= _predicted_g(model, rows, other).min() + 1e-12 for other in others)
        *_, info = env.step(action)
        drift = np.abs(info["g"][:k] - _predicted_g(model, rows, action))
        scale = max(1.0, np.abs(rows.phi0).max() * np.max(model.action_limit))
        assert drift.max() <= 100 * model.control_period**3 * scale, drift


@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_the_greedy_adversary_acts_on_a_vector_env_as_on_its_sub_envs(env_id):
    envs = gym.make_vec(env_id, 3, vectorization_mode="vector_entry_point", scenario="random")
    envs.reset(seed=0)
    singles = [gym.make(env_id, scenario="random") for _ in range(3)]
    for i, env in enumerate(singles):
        env.reset(seed=i)  # sub-env i of a vector env reset with seed s is the single env with seed s + i
    policy = GreedyAdversarial()
    for _ in range(20):
        actions = policy(envs)
        np.testing.assert_array_equal(actions, [policy(env) for env in singles])
        envs.step(actions)
        for env, action in zip(singles, actions):
            env.step(action)
