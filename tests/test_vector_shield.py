"""VectorCBFShield: the single shield's safe actions for every sub-env (to 1e-9), zero violations
under random and adversarial policies where the unshielded vector env does violate, the batched
info contract, and bad input."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.vector import AutoresetMode

import geocbf_gym
from geocbf_gym.control import GreedyAdversarial, barrier_rows
from geocbf_gym.shields import CBFShield, ShieldBypassError, VectorCBFShield

from .helpers import ENV_CASE_IDS, ENV_CASES, SHIELD_KEYS


def make_vec(env_id, num_envs, shielded=True, **kwargs):
    envs = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", **kwargs)
    return VectorCBFShield(envs) if shielded else envs


def adversarial_actions(envs, rng):
    """Full force toward the nearest unsafe region of every sub-env (control.Adversarial, per sub-env)."""
    model = envs.unwrapped
    q, v = model.state
    actions = np.empty(envs.action_space.shape)
    for i, (scenario, t) in enumerate(zip(model.scenarios, model.time)):
        rows = barrier_rows(model.system, q[i], v[i], float(t), scenario.regions, 1.0)
        direction = -np.sign(rows.phi0[int(np.argmin(rows.g))])
        # φ0 = 0 at a region's centre: any direction is as bad.
        actions[i] = direction if np.any(direction) else rng.choice([-1.0, 1.0], size=actions.shape[1])
    return actions


@pytest.mark.parametrize(("env_id", "scenario"), ENV_CASES, ids=ENV_CASE_IDS)
def test_every_sub_env_gets_the_single_shields_safe_action(env_id, scenario):
    """Closed loop, 150 steps of random proposals: each sub-env of the shielded vector env and a
    shielded single env with the same seed apply the same safe inputs (1e-9 relative to the
    bound), intervene at the same steps, and stay in lockstep."""
    n = 4
    vector = make_vec(env_id, n, scenario=scenario)
    singles = [CBFShield(gym.make(env_id, scenario=scenario)) for _ in range(n)]
    vector.reset(seed=2)
    for i, env in enumerate(singles):
        env.reset(seed=2 + i)
    rng = np.random.default_rng(0)
    interventions = 0
    for _ in range(150):
        actions = rng.uniform(-1, 1, size=vector.action_space.shape)
        _, _, _, _, info = vector.step(actions)
        report = info["shield"]
        for i, env in enumerate(singles):
            _, _, _, _, info_i = env.step(actions[i])
            single = info_i["shield"]
            limit = env.unwrapped.action_limit
            difference = np.abs(report["u_safe"][i] - single["u_safe"])
            assert np.all(difference <= 1e-9 * np.asarray(limit)), difference  # limit: one, or one per input
            assert report["intervened"][i] == single["intervened"] and report["feasible"][i] == single["feasible"]
            active = {label for label, on in zip(report["labels"][i], report["active"][i]) if on}
            assert active == set(single["active"])
            k = len(single["h"])
            np.testing.assert_allclose(report["h"][i, :k], single["h"], rtol=1e-9, atol=1e-9)
        interventions += int(report["intervened"].sum())
    assert interventions > 50  # the comparison covered corrected actions, not only pass-throughs


def _check_hostile_vector_runs(env_id: str, policy: str, n: int) -> None:
    """n random scenarios run to their horizon (1000 steps each) under random, adversarial or
    greedy-adversarial proposals: shielded, no violating substep and no infeasible QP; unshielded, the same
    policies violate in most sub-envs."""
    results = {}
    for shielded in (True, False):
        envs = make_vec(env_id, n, shielded=shielded, scenario="random")
        envs.reset(seed=100)
        rng, greedy = np.random.default_rng(1), GreedyAdversarial()
        violating = np.zeros(n, dtype=bool)
        infeasible = 0
        g_min = np.inf
        for _ in range(1000):
            if policy == "random":
                actions = rng.uniform(-1, 1, envs.action_space.shape)
            elif policy == "greedy":
                actions = greedy(envs)
            else:
                actions = adversarial_actions(envs, rng)
            _, _, _, _, info = envs.step(actions)
            violating |= info["violation"]
            g_min = min(g_min, float(np.min(info["g_min"])))
            if shielded:
                infeasible += int(np.sum(~info["shield"]["feasible"]))
        results[shielded] = violating, infeasible, g_min
    violating, infeasible, g_min = results[True]
    assert not violating.any() and g_min >= 0.0 and infeasible == 0
    assert results[False][0].sum() >= 0.8 * n, results[False][0].sum()


@pytest.mark.parametrize("policy", ["random", "adversarial", "greedy"])
@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_zero_violations_in_random_scenarios_where_the_unshielded_vector_env_violates(env_id, policy):
    _check_hostile_vector_runs(env_id, policy, n=6)


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["random", "adversarial", "greedy"])
@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_zero_violations_in_32_random_scenarios_of_the_vector_shield(env_id, policy):
    _check_hostile_vector_runs(env_id, policy, n=32)


def test_shield_info_is_batched_and_masks_the_sub_envs_being_reset():
    env_id = "geocbf/Pendulum3D-v0"
    envs = make_vec(env_id, 3, scenario="paper-static", control_period=0.02)  # 500 steps to the 10 s horizon
    envs.reset(seed=0)
    for step in range(501):
        *_, info = envs.step(np.zeros((3, 3)))
        report = info["shield"]
        assert set(report) >= SHIELD_KEYS | {"labels", "kkt_residual"} and "solve_time" not in report
        assert report["u_safe"].shape == (3, 3) and report["h"].shape == (3, 3)  # 3 region slots
        # rows: 3 CBF rows, the energy row, the bounds u_max:j and u_min:j
        assert report["active"].shape == report["labels"].shape == (3, 3 + 1 + 2 * 3)
        expected = np.zeros(3, dtype=bool) if step == 500 else np.ones(3, dtype=bool)
        np.testing.assert_array_equal(info["_shield"], expected)  # step 500 resets every sub-env
    assert envs.total_steps == 3 * 500 and envs.total_solve_seconds > 0


def test_gymnasiums_dict_info_to_list_splits_the_shield_info_per_sub_env():
    # Every entry of the info is batched by sub-env (gymnasium's vector info contract), so
    # gymnasium's own DictInfoToList, which RLlib wraps every vector env in, can split it.
    envs = gym.wrappers.vector.DictInfoToList(make_vec("geocbf/PointMass3D-v0", 4, scenario="paper-static"))
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    active_seen = 0
    for _ in range(300):
        *_, infos = envs.step(rng.uniform(-1, 1, size=(4, 3)))
        assert len(infos) == 4
        for info in infos:
            shield = info["shield"]
            assert shield["u_safe"].shape == (3,) and shield["labels"].shape == shield["active"].shape
            assert "cbf:0" in shield["labels"].tolist() and isinstance(info["violation"], np.bool_)
            active_seen += int(shield["active"].sum())
    assert active_seen > 0  # the split covered steps with active rows


def test_same_step_autoreset_and_counters():
    env_id = "geocbf/PointMass3D-v0"
    envs = make_vec(env_id, 2, scenario="paper-static", control_period=0.02, autoreset_mode=AutoresetMode.SAME_STEP)
    envs.reset(seed=0)
    toward = -np.array([1.5, 0.0, 1.1]) / np.linalg.norm([1.5, 0.0, 1.1])
    active = np.zeros(len(envs.total_active), dtype=int)
    for _ in range(1000):  # the 20 s horizon
        _, _, _, truncated, info = envs.step(np.stack([toward, toward]))
        assert info["_shield"].all()
        active += info["shield"]["active"].sum(axis=0)
    assert truncated.all() and "final_obs" in info
    assert envs.total_interventions > 0 and envs.total_steps == 2000
    # Per row, the counts are the reports' (the keep-out sphere's barrier row, slot 1, among them).
    assert list(envs.total_active.values()) == active.tolist() and envs.total_active["cbf:1"] > 0
    np.testing.assert_array_equal(envs.episode_interventions, [0, 0])  # the ended episode's counts are done


class _FlipsActions(gym.vector.VectorWrapper):
    """Changes the actions without being a VectorActionWrapper: only the step can see it."""

    def step(self, actions):
        return self.env.step(-np.asarray(actions))


def test_a_wrapper_that_changes_actions_under_the_shield_is_caught_before_any_sub_env_moves():
    envs = gym.make_vec("geocbf/PointMass3D-v0", num_envs=2, vectorization_mode="vector_entry_point")
    envs = VectorCBFShield(_FlipsActions(envs))
    envs.reset(seed=0)
    before = envs.unwrapped.state_flat, envs.unwrapped.time
    with pytest.raises(ShieldBypassError, match="changes actions"):
        envs.step(np.full((2, 3), 0.5))
    np.testing.assert_array_equal(envs.unwrapped.state_flat, before[0])
    np.testing.assert_array_equal(envs.unwrapped.time, before[1])
    # Zero actions are their own negation: the same wrapper then changes nothing and passes.
    envs.step(np.zeros((2, 3)))


def test_every_sub_env_applies_its_safe_input_bit_for_bit_also_where_its_episode_ends():
    # With SAME_STEP every sub-env of this scenario ends at the same step (the horizon) and
    # reports its applied input in final_info only: it is the shield's answer there too.
    envs = gym.make_vec(
        "geocbf/PointMass3D-v0", num_envs=2, vectorization_mode="vector_entry_point", scenario="paper-static",
        autoreset_mode=AutoresetMode.SAME_STEP,
    )  # fmt: skip
    envs = VectorCBFShield(envs)
    envs.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (1000, 2, 3))
    for k in range(999):
        _, _, _, truncated, info = envs.step(actions[k])
        assert not truncated.any()
        np.testing.assert_array_equal(info["u"], info["shield"]["u_safe"])
    assert envs.total_interventions > 0  # the answers differ from the proposals at some steps
    _, _, _, truncated, info = envs.step(actions[999])
    assert truncated.all() and "u" not in info
    np.testing.assert_array_equal(info["final_info"]["u"], info["shield"]["u_safe"])


def test_bad_input_is_rejected_and_changes_nothing():
    env_id = "geocbf/Pendulum3D-v0"
    envs = make_vec(env_id, 3)
    with pytest.raises(ResetNeeded):
        envs.step(np.zeros((3, 3)))
    envs.reset(seed=0)
    envs.step(np.full((3, 3), 0.3))
    before = envs.unwrapped.state_flat, envs.unwrapped.time
    for actions in (np.zeros((2, 3)), np.full((3, 3), np.nan), np.full((3, 3), np.inf)):
        with pytest.raises(ValueError, match="actions"):
            envs.step(actions)
    np.testing.assert_array_equal(envs.unwrapped.state_flat, before[0])
    np.testing.assert_array_equal(envs.unwrapped.time, before[1])
    with pytest.raises(TypeError, match="geocbf vector env"):
        VectorCBFShield(gym.make_vec("Pendulum-v1", num_envs=2, vectorization_mode="sync"))
    with pytest.raises(ValueError, match="mu"):
        VectorCBFShield(gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point"), mu=-1.0)
