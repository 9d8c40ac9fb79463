"""CBFShield: the info contract, wrappers, bad input, and zero violations against hostile policies
where the unshielded runs of the same scenarios do violate."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import geocbf_gym
from geocbf_gym.control import CBFCLFQP, Adversarial, qp
from geocbf_gym.control.qp import reference as reference_backend
from geocbf_gym.shields import CBFShield
from geocbf_gym.train.safety_eval import run_episode, scenario_runs

from .helpers import SHIELD_KEYS


def _check_hostile_runs(env_id: str, policy: str, random_seeds: int) -> None:
    """Zero violations shielded over the env's named scenarios and ``random_seeds`` random ones,
    where the same policy without the shield violates in (almost) every run."""
    runs = scenario_runs(random_seeds, env_id)
    shielded = [run_episode(env_id, sc, seed, policy, shielded=True) for sc, seed in runs]
    unshielded = [run_episode(env_id, sc, seed, policy, shielded=False) for sc, seed in runs]
    assert sum(r.violations for r in shielded) == 0, [(run, r) for run, r in zip(runs, shielded) if r.violations]
    assert min(r.g_min for r in shielded) >= 0.0
    # The same policies without the shield violate in (almost) every run: the test can fail.
    violating_runs = sum(r.violations > 0 for r in unshielded)
    assert violating_runs >= 0.8 * len(runs), violating_runs
    # Infeasible steps are reported, not hidden; they are rare (target 0).
    assert sum(r.infeasible for r in shielded) <= 0.001 * sum(r.steps for r in shielded)


@pytest.mark.parametrize("policy", ["random", "adversarial", "greedy"])
@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_zero_violations_under_hostile_policies_where_unshielded_runs_violate(env_id, policy):
    _check_hostile_runs(env_id, policy, random_seeds=4)


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["random", "adversarial", "greedy"])
@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_zero_violations_under_hostile_policies_over_fifty_random_scenarios(env_id, policy):
    _check_hostile_runs(env_id, policy, random_seeds=50)


def test_shield_info_and_intervention_semantics():
    env = CBFShield(gym.make("geocbf/PointMass3D-v0", scenario="paper-static"))
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(3, dtype=np.float32))  # at rest, well inside: safe as is
    report = info["shield"]
    assert set(report) >= SHIELD_KEYS
    assert not report["intervened"] and report["correction"] == 0.0 and report["feasible"]
    np.testing.assert_array_equal(report["u_safe"], info["u"])
    # Full force at the keep-out sphere, many times: the shield must step in.
    toward = -np.array([1.5, 0.0, 1.1]) / np.linalg.norm([1.5, 0.0, 1.1])
    interventions, active = 0, dict.fromkeys(env.total_active, 0)
    for _ in range(100):
        *_, info = env.step(toward)
        interventions += info["shield"]["intervened"]
        np.testing.assert_allclose(info["u"], info["shield"]["u_safe"], atol=1e-12)
        if info["shield"]["intervened"]:
            assert info["shield"]["correction"] > 0 and info["shield"]["active"]
        for label in info["shield"]["active"]:
            active[label] += 1
    assert interventions > 10 and env.total_interventions == interventions
    assert env.total_infeasible == 0
    # Per row: the keep-out sphere's barrier row (slot 1) did the work; the counts are the reports'.
    assert env.total_active == active and active["cbf:1"] >= 10 and active["cbf:0"] == 0


def test_shield_with_clf_and_proposal_uff_is_the_papers_qp():
    # No margin, no energy cap, no linear term: the shield around u_ff equals eq. 20.
    env = CBFShield(
        gym.make("geocbf/SphericalPendulum-v0", scenario="paper-moving"),
        use_clf=True,
        margin=0.0,
        energy_limit=math.inf,
        linear_rate=0.0,
        unsafe_ok=True,
    )
    env.reset(seed=0)
    policy = CBFCLFQP()
    model = env.unwrapped
    for _ in range(200):
        action = policy(model)
        u_ff = policy.last_result.feedforward
        safe, _ = env.shield(u_ff / model.action_limit)
        np.testing.assert_allclose(safe, action, atol=1e-9)
        env.step(action)


@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_options_weaker_than_the_measured_ones_are_refused_and_do_void_the_guarantee(env_id):
    # A margin of 0 is refused by name; accepted with unsafe_ok=True, every report says
    # guaranteed=False.  Without the verified hold the adversarial policy then violates in the
    # same episode in which the default shield does not; with it (the rule of
    # docs/theory/sampled-data.md), the zero margin is still safe there.
    from geocbf_gym.shields import VectorCBFShield
    from geocbf_gym.train.rollout import rollout

    with pytest.raises(ValueError, match=r"margin=0\.0 \(below the declared .*unsafe_ok=True"):
        CBFShield(gym.make(env_id, scenario="random"), margin=0.0)
    envs = gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point")
    with pytest.raises(ValueError, match=r"energy_limit=inf \(above the declared"):
        VectorCBFShield(envs, energy_limit=math.inf)
    with pytest.raises(ValueError, match=r"linear_rate=0\.0 \(below the default"):
        CBFShield(gym.make(env_id, scenario="random"), linear_rate=0.0)
    with pytest.raises(ValueError, match=r"verify_hold=False \(the held input is not verified"):
        CBFShield(gym.make(env_id, scenario="random"), verify_hold=False)
    stricter = CBFShield(gym.make(env_id, scenario="random"), margin=0.05, linear_rate=30.0)
    stricter.reset(seed=1)
    assert stricter.step(stricter.action_space.sample())[4]["shield"]["guaranteed"] is True

    violations, tightened = {}, {}
    for case, options in {
        "default": {},
        "no margin": {"margin": 0.0, "unsafe_ok": True},
        "no margin, no verified hold": {"margin": 0.0, "verify_hold": False, "unsafe_ok": True},
    }.items():
        env = CBFShield(gym.make(env_id, scenario="random"), **options)
        reports = []
        episode = rollout(env, Adversarial(1), 1, observe=lambda env, info, reports=reports: reports.append(info))
        assert {info["shield"]["guaranteed"] for info in reports[1:]} == {not options}
        violations[case] = episode.violations
        tightened[case] = sum(info["shield"]["tightened"] for info in reports[1:])
    assert violations["default"] == violations["no margin"] == 0, violations
    assert violations["no margin, no verified hold"] > 100, violations
    # The zero margin is held by the verified hold's re-solves, which the unverified shield has none of.
    assert tightened["no margin"] > 0 and tightened["no margin, no verified hold"] == 0, tightened


def test_cvxpy_backend_agrees_with_the_exact_solver():
    envs = [
        CBFShield(gym.make("geocbf/Pendulum3D-v0", scenario="paper-static"), backend=b) for b in ("active-set", "cvxpy")
    ]
    for env in envs:
        env.reset(seed=0)
    adversary = Adversarial(0)
    for _ in range(40):
        # Inside the box: a proposal exactly on a bound is a degenerate QP (the bound is active
        # with zero multiplier), where an interior-point method only reaches about 1e-5.
        action = 0.8 * adversary(envs[0])
        safe = [env.shield(action)[0] for env in envs]
        # Clarabel (tightened tolerances) reaches ~1e-6 relative on these instances, where the
        # exact solver matches quadprog to 1e-15 (tests/test_qp.py); 1e-5 checks the plumbing.
        np.testing.assert_allclose(safe[1], safe[0], atol=1e-5)
        for env in envs:
            env.step(safe[0])


@pytest.mark.parametrize("cap", [None, "held-input"], ids=["uncapped", "capped"])
def test_cvxpy_backend_solves_the_free_flyers_qps_and_never_calls_a_failure_infeasible(monkeypatch, cap):
    # With the paper's CLF row, Clarabel at 1e-12 raises SolverError on about a quarter of these
    # QPs, and the shield flagged them infeasible; at the tolerances it can meet it solves them
    # all.  With the capped row (Huber's cost) it agrees as well.  Both envs take the exact
    # answer, unshielded, so that they stay in the same state.
    envs = [
        CBFShield(gym.make("geocbf/FreeFlyer-v0"), use_clf=True, backend=b, clf_multiplier_limit=cap)
        for b in ("active-set", "cvxpy")
    ]
    rng = np.random.default_rng(0)
    for env in envs:
        env.reset(seed=3)

    def shield_both():
        action = rng.uniform(-1, 1, size=6)
        (safe, report), (reference, reference_report) = (env.shield(action) for env in envs)
        for env in envs:
            env.env.step(safe)
        return safe, report, reference, reference_report

    problems = []
    monkeypatch.setattr(qp, "problem_hooks", [lambda problem, _result: problems.append(problem)])
    for _ in range(150):
        safe, report, reference, reference_report = shield_both()
        assert report["feasible"] and reference_report["feasible"]
        np.testing.assert_allclose(reference, safe, atol=1e-4)
    assert envs[1].total_backend_failures == 0
    capped = [problem for problem in problems if problem.clf_multiplier_limit < np.inf]
    assert len(capped) == (len(problems) if cap else 0)
    # At the tightest tolerance alone Clarabel fails on some of the paper's QPs (those of the
    # CBF-CLF-QP controller, whose class-K term is not capped at the held-input rate as the
    # shield's is: its rows reach larger offsets): the retry is needed.
    if not cap:
        paper = gym.make("geocbf/FreeFlyer-v0")
        paper.reset(seed=3)
        controller, problems = CBFCLFQP(clf_multiplier_limit=None), []
        for _ in range(60):
            paper.step(controller(paper.unwrapped))
        monkeypatch.setattr(reference_backend, "CVXPY_TOLERANCES", reference_backend.CVXPY_TOLERANCES[:1])
        assert sum(qp.solve_cvxpy(problem)[0] is None for problem in problems) > 0
    monkeypatch.undo()
    # A numerical failure of Clarabel (forced here) keeps the exact answer with its own verdict.
    monkeypatch.setattr(qp, "solve_cvxpy", lambda problem, **options: (None, "error: SolverError"))
    with pytest.warns(RuntimeWarning, match="cvxpy backend failed"):
        for _ in range(5):
            safe, report, reference, reference_report = shield_both()
            assert reference_report["feasible"] == report["feasible"]
            np.testing.assert_array_equal(reference, safe)
    assert envs[1].total_backend_failures == 5


def test_shield_works_inside_gymnasium_wrappers(tmp_path):
    env = gym.make("geocbf/PointMass3D-v0", scenario="paper-moving", render_mode="rgb_array")
    env = gym.wrappers.RecordEpisodeStatistics(gym.wrappers.TimeLimit(env, max_episode_steps=15))
    env = CBFShield(env)
    env = gym.wrappers.RecordVideo(
        env, str(tmp_path / "videos"), episode_trigger=lambda episode: episode == 0, disable_logger=True
    )
    env.reset(seed=0)
    done = False
    while not done:
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        done = terminated or truncated
    assert "episode" in info and info["episode"]["l"] == 15 and "shield" in info
    env.close()
    assert list((tmp_path / "videos").glob("*.mp4"))


def test_sb3_check_env_accepts_the_shielded_env():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_check_env(CBFShield(gym.make("geocbf/SphericalPendulum-v0", scenario="random")), warn=True)


# ----------------------------------------------------------------------------- bad input
def test_nan_proposed_action_raises_and_changes_nothing():
    env = CBFShield(gym.make("geocbf/Pendulum3D-v0", scenario="paper-moving"))
    env.reset(seed=0)
    before = env.unwrapped.state
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0, 0.0]))
    for a, b in zip(before, env.unwrapped.state):
        np.testing.assert_array_equal(a, b)


def test_env_without_the_model_is_rejected():
    with pytest.raises(TypeError, match="geocbf env"):
        CBFShield(gym.make("Pendulum-v1"))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"gamma": 0.0}, "gamma"),
        ({"mu": -1.0}, "mu"),
        ({"slack_weight": 0.0}, "slack_weight"),
        ({"H": np.diag([1.0, -1.0, 1.0])}, "positive definite"),
        ({"H": np.array([[1.0, 2.0, 0], [0, 1.0, 0], [0, 0, 1.0]])}, "symmetric"),
        ({"H": np.eye(2)}, "3x3"),
        ({"margin": -0.1}, "margin"),
        ({"energy_limit": -1.0}, "energy_limit"),
        ({"backend": "osqp"}, "backend"),
    ],
)
def test_invalid_gains_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CBFShield(gym.make("geocbf/PointMass3D-v0"), **kwargs)


def test_sync_vector_env_of_shielded_random_envs_batches_the_reports():
    """Random draws have 1–3 regions; the per-region entries (g, g_min, h) are padded to 3 slots
    with +inf, so gymnasium's SyncVectorEnv of shielded single envs batches their infos."""
    envs = gym.make_vec(
        "geocbf/SphericalPendulum-v0", num_envs=4, vectorization_mode="sync", wrappers=[CBFShield], scenario="random"
    )
    envs.reset(seed=3)
    for _ in range(20):
        *_, info = envs.step(envs.action_space.sample())
    assert info["g"].shape == info["g_min"].shape == info["shield"]["h"].shape == (4, 3)
    counts = [len(env.unwrapped.scenario.regions) for env in envs.envs]
    assert min(counts) < 3  # the batch mixes draws with different numbers of regions
    for i, k in enumerate(counts):
        assert np.all(np.isfinite(info["shield"]["h"][i, :k])) and np.all(info["shield"]["h"][i, k:] == np.inf)


def test_at_the_longest_period_the_verified_hold_keeps_episodes_safe_that_violate_without_it():
    # MAX_CONTROL_PERIOD rests on the sampled-data rule (docs/theory/sampled-data.md): the same
    # greedy-adversarial free-flyer episodes at that period, with the verified hold and without
    # it (which violated in 15 of 21 such episodes, the paper's inspection and 20 random ones).
    from geocbf_gym.control import GreedyAdversarial
    from geocbf_gym.shields import MAX_CONTROL_PERIOD
    from geocbf_gym.train.rollout import rollout

    violations, tightened = {}, {}
    for verify in (True, False):
        violations[verify] = tightened[verify] = 0
        for seed in (1, 2):
            env = CBFShield(
                gym.make("geocbf/FreeFlyer-v0", scenario="random", control_period=MAX_CONTROL_PERIOD),
                verify_hold=verify,
                unsafe_ok=not verify,
            )
            reports = []
            episode = rollout(env, GreedyAdversarial(), seed, observe=lambda env, info, r=reports: r.append(info))
            violations[verify] += episode.violations
            tightened[verify] += sum(info["shield"]["tightened"] for info in reports[1:])
    assert violations[True] == 0 and tightened[True] > 0, (violations, tightened)
    assert violations[False] > 0 and tightened[False] == 0, (violations, tightened)
