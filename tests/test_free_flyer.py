"""The free flyer on SE(3) (geocbf/FreeFlyer-v0): the fourth system, built from the generic core.

Independent numpy statements of its formulas (docs/theory/systems.md: the free flyer) are the oracle: the pose,
position and attitude errors, the CBF rows ġ, φ0, φ1 of a position and an attitude region and
the CLF V = V_p + V_R with separate position and attitude gains, all compared with the
library's kernels and with finite differences along trajectories driven by random inputs.
Then what is particular to SE(3): its spaces, info and observation layout, the manifold drift,
the inspection scenario's outcome, the random scenarios' region kinds and bad poses and
scenarios.  The generic contract (checkers, bad actions, vector ≡ single, pickling, zero
violations under hostile policies) is tested for every env id by the env, vector and shield
tests.
"""

import warnings

import gymnasium as gym
import numpy as np
import pytest

import geocbf_gym
from geocbf_gym.control import CBFCLFQP, CLFMinNorm, GeometricPD
from geocbf_gym.control.certificates import barrier_rows, lyapunov_rows
from geocbf_gym.envs.base import EnvKernels
from geocbf_gym.envs.rendering import FRAME_SIZE
from geocbf_gym.envs.scenarios import Scenario
from geocbf_gym.geometry import so3
from geocbf_gym.systems import (
    FreeFlyer,
    HarmonicPoint,
    ModulatedPoint,
    PoseCurve,
    RotationCurve,
    SafetyRegion,
    ScalarCurve,
    kernels,
)
from geocbf_gym.systems.free_flyer import ATTITUDE, POSITION
from geocbf_gym.train.reproduce import inspection_run

from .helpers import derivatives, rel_err
from .oracles import scalar_curve

ENV_ID = "geocbf/FreeFlyer-v0"
SYSTEM = FreeFlyer()
M, J, KAPPA = 2.5, np.array([0.1, 0.2, 0.5]), 0.4


# ----------------------------------------------------------------------------- oracle
def _modulated(curve: ModulatedPoint, t):
    """c_k = A_k B_k by the product rule, from the curve's fields."""
    value, rate, accel = np.empty(3), np.empty(3), np.empty(3)
    for k in range(3):
        a, a_d, a_dd = scalar_curve(curve.envelope[k], t)
        b, b_d, b_dd = scalar_curve(curve.carrier[k], t)
        value[k], rate[k], accel[k] = a * b, a_d * b + a * b_d, a_dd * b + 2 * a_d * b_d + a * b_dd
    return value, rate, accel


def _rotation(curve: RotationCurve, t):
    th, th_d, th_dd = scalar_curve(curve.angle, t)
    return curve.initial @ so3.exp(th * curve.axis), th_d * curve.axis, th_dd * curve.axis


def _split(q, v):
    return q[:3, :3], q[:3, 3], v[:3], v[3:]


def _attitude_terms(R, W, R_c, W_c, W_c_dot):
    """SPEC's SO(3) errors of R w.r.t. R_c: Ψ, e_R, e_Ω, C and the drift of ė_Ω."""
    Rt = R_c.T @ R
    e_R = 0.5 * so3.vee(Rt - Rt.T)
    e_W = W - Rt.T @ W_c
    C = 0.5 * (np.trace(Rt) * np.eye(3) - Rt.T)
    drift = np.cross(J * W, W) / J + np.cross(W, Rt.T @ W_c) - Rt.T @ W_c_dot
    return 0.5 * np.trace(np.eye(3) - Rt), e_R, e_W, C, drift


def oracle_barrier(q, v, region: SafetyRegion, t, gamma):
    """(g, ġ, φ0, φ1) of a position or attitude region, the closed forms of docs/theory/systems.md, the free flyer."""
    R, p, vel, W = _split(q, v)
    s = region.sign
    b, b_d, b_dd = scalar_curve(region.radius, t)
    if region.error == POSITION:
        c, c_d, c_dd = (
            region.centre.sample(t) if not isinstance(region.centre, HarmonicPoint) else _harmonic(region.centre, t)
        )
        r, r_d = p - c, vel - c_d
        g = s * (b - r @ r)
        g_dot = s * (b_d - 2 * r @ r_d)
        phi0 = np.r_[-(2 * s / M) * R.T @ r, np.zeros(3)]
        phi1 = gamma * g_dot + s * (b_dd - 2 * r_d @ r_d + 2 * r @ c_dd)
        return g, g_dot, phi0, phi1
    R_c, W_c, W_c_dot = _rotation(region.centre, t)
    psi, e_R, e_W, C, drift = _attitude_terms(R, W, R_c, W_c, W_c_dot)
    g = s * (b - psi)
    g_dot = s * (b_d - e_R @ e_W)
    phi0 = np.r_[np.zeros(3), -s * e_R / J]
    phi1 = gamma * g_dot + s * (b_dd - e_W @ C @ e_W - e_R @ drift)
    return g, g_dot, phi0, phi1


def _harmonic(curve: HarmonicPoint, t):
    arg = curve.frequency * t + curve.phase
    return (
        curve.offset + curve.amplitude * np.sin(arg),
        curve.amplitude * curve.frequency * np.cos(arg),
        -curve.amplitude * curve.frequency**2 * np.sin(arg),
    )


def oracle_lyapunov(q, v, reference: PoseCurve, t, alpha_p, eps_p, alpha_r, eps_r):
    """(V, ψ0, ψ1, u_ff) of V = V_p + V_R with separate position and attitude gains."""
    R, p, vel, W = _split(q, v)
    p_d, p_d_dot, p_d_ddot = _modulated(reference.position, t)
    R_d, W_d, W_d_dot = _rotation(reference.attitude, t)
    e, e_v = p - p_d, vel - p_d_dot
    psi_r, e_R, e_W, C, drift = _attitude_terms(R, W, R_d, W_d, W_d_dot)
    V = 0.5 * M * e_v @ e_v + 0.5 * alpha_p * e @ e + eps_p * e @ e_v
    V += 0.5 * e_W @ (J * e_W) + alpha_r * psi_r + eps_r * e_R @ e_W
    psi0 = np.r_[R.T @ (e_v + (eps_p / M) * e), e_W + eps_r * e_R / J]
    psi1 = alpha_p * e @ e_v + eps_p * e_v @ e_v - (M * e_v + eps_p * e) @ p_d_ddot
    # SO(3): V̇_R = (e_Ω + ε J⁻¹e_R)·τ + (J e_Ω + ε e_R)·drift + α e_R·e_Ω + ε e_Ωᵀ C e_Ω.
    psi1 += (J * e_W + eps_r * e_R) @ drift + alpha_r * e_R @ e_W + eps_r * e_W @ C @ e_W
    u_ff = np.r_[M * R.T @ p_d_ddot, -J * drift]
    return V, psi0, psi1, u_ff


# ----------------------------------------------------------------------------- fixtures
def _reference() -> PoseCurve:
    rho = ScalarCurve(offset=1.5, amplitude=0.7, frequency=0.7, phase=np.pi / 2)
    position = ModulatedPoint(
        (rho, rho, ScalarCurve(offset=1.0)),
        (
            ScalarCurve(amplitude=1.0, frequency=0.5, phase=np.pi / 2),
            ScalarCurve(amplitude=1.0, frequency=0.5),
            ScalarCurve(offset=0.2, slope=0.1, amplitude=0.3, frequency=0.5),
        ),
    )
    attitude = RotationCurve(
        angle=ScalarCurve(slope=0.3, amplitude=0.8, frequency=0.9),
        axis=[0.6, 0.0, 0.8],
        initial=so3.exp([0.3, -0.2, 1]),
    )
    return PoseCurve(position, attitude)


REGIONS = (
    SafetyRegion(
        HarmonicPoint(offset=[0.2, 0, 1], amplitude=[1, 0.5, 0.3], frequency=[0.4, 1, 0.7]),
        ScalarCurve(offset=0.5, amplitude=0.1, frequency=1.3),
        keep_out=True,
        error=POSITION,
    ),
    SafetyRegion(HarmonicPoint.constant([0.0, 0.0, 0.0]), ScalarCurve.constant(16.0), error=POSITION),
    SafetyRegion(
        RotationCurve(angle=ScalarCurve(slope=0.4, amplitude=0.5, frequency=1.1), axis=[0, 0.6, 0.8]),
        ScalarCurve(offset=0.3, amplitude=0.05, frequency=0.8),
        keep_out=True,
        error=ATTITUDE,
    ),
)


def _trajectory_points(rng, count=6):
    """States along a trajectory under piecewise-constant random inputs (force and torque)."""
    q = FreeFlyer.pose(so3.exp(rng.normal(size=3)), rng.normal(size=3))
    v = rng.normal(size=6)
    t = 0.0
    for _ in range(count):
        u = rng.normal(size=6) * np.array([10, 10, 10, 1, 1, 1])
        for _ in range(30):
            q, v = SYSTEM.step(q, v, u, 0.01)
            t += 0.01
        yield q, v, u, t


# ----------------------------------------------------------------------------- the mathematics
def test_curves_match_their_closed_forms_and_finite_differences():
    reference = _reference()
    for t in (0.0, 0.7, 3.1):
        sample = reference.sample(t)
        p, p_d, p_dd = _modulated(reference.position, t)
        R, W, W_dot = _rotation(reference.attitude, t)
        np.testing.assert_allclose(sample.value, FreeFlyer.pose(R, p), atol=1e-14)
        np.testing.assert_allclose(sample.rate, np.r_[p_d, W], atol=1e-14)
        np.testing.assert_allclose(sample.accel, np.r_[p_dd, W_dot], atol=1e-14)
        rate, accel = derivatives(lambda dt, t=t: (reference.sample(t + dt).value, reference.sample(t + dt).rate))
        assert rel_err(rate[:3, 3], sample.rate[:3]) < 1e-9
        assert rel_err(accel[:3], sample.accel[:3]) < 1e-9
        # The body rate: Ṙ = R hat(Ω).
        assert rel_err(so3.vee(sample.value[:3, :3].T @ rate[:3, :3]), sample.rate[3:]) < 1e-9


@pytest.mark.parametrize("kind", [0, POSITION, ATTITUDE], ids=["pose", "position", "attitude"])
def test_error_interface_matches_finite_differences(kind):
    centre = {0: _reference(), POSITION: REGIONS[0].centre, ATTITUDE: REGIONS[2].centre}[kind]
    rng = np.random.default_rng(kind)
    for q, v, u, t in _trajectory_points(rng):
        kin = SYSTEM.error_kinematics(q, v, centre.sample(t), kind)

        def errors(dt, q=q, v=v, u=u, t=t):
            q1, v1 = SYSTEM.step(q, v, u, dt)
            later = SYSTEM.error_kinematics(q1, v1, centre.sample(t + dt), kind)
            return later.psi, later.e_q, later.e_v

        psi_dot, e_q_dot, e_v_dot = derivatives(errors)
        assert rel_err(psi_dot, kin.psi_dot) < 1e-6  # Ψ̇ = ⟨d₁Ψ, e_v⟩
        assert rel_err(e_q_dot, kin.e_q_dot) < 1e-6
        # ė_v = B u + drift where e_q is non-zero (a position region leaves the attitude free).
        live = np.abs(kin.e_q) > 0 if kind else np.ones(6, dtype=bool)
        assert rel_err(e_v_dot[live], (kin.input_matrix @ u + kin.drift)[live]) < 1e-6
        # u_ff makes the centre an exact trajectory of the live coordinates: B u_ff + drift = 0.
        assert np.max(np.abs((kin.input_matrix @ kin.feedforward + kin.drift)[live])) < 1e-12


def test_barrier_rows_match_the_closed_forms_and_finite_differences():
    rng = np.random.default_rng(3)
    gamma = 2.0
    for q, v, u, t in _trajectory_points(rng):
        rows = barrier_rows(SYSTEM, q, v, t, REGIONS[::2], gamma)
        for i, region in enumerate(REGIONS[::2]):
            g, g_dot, phi0, phi1 = oracle_barrier(q, v, region, t, gamma)
            assert rel_err(rows.g[i], g) < 1e-12 and rel_err(rows.g_dot[i], g_dot) < 1e-12
            assert rel_err(rows.phi0[i], phi0) < 1e-12 and rel_err(rows.phi1[i], phi1) < 1e-12

        def h_and_g(dt, q=q, v=v, u=u, t=t):
            q1, v1 = SYSTEM.step(q, v, u, dt)
            later = barrier_rows(SYSTEM, q1, v1, t + dt, REGIONS[::2], gamma)
            return later.g, later.h

        g_rate, h_rate = derivatives(h_and_g)
        assert rel_err(g_rate, rows.g_dot) < 1e-6
        assert rel_err(h_rate, rows.phi0 @ u + rows.phi1) < 1e-6  # ḣ = φ0·u + φ1


def test_lyapunov_row_is_the_sum_of_the_position_and_attitude_clfs():
    # One CLF on the pose error with weights (½α, ½ε) and κ = 0.4 is V_p(α, ε) + V_R(½κα, ½κε):
    # the inspection's α_p = 10, ε_p = 1, α_R = 2, ε_R = 0.2.
    reference = _reference()
    rng = np.random.default_rng(4)
    for q, v, u, t in _trajectory_points(rng):
        row = lyapunov_rows(SYSTEM, q, v, t, reference, 10.0, 1.0)
        V, psi0, psi1, u_ff = oracle_lyapunov(q, v, reference, t, 10.0, 1.0, 2.0, 0.2)
        assert rel_err(row.V, V) < 1e-12 and rel_err(row.psi0, psi0) < 1e-12
        assert rel_err(row.psi1, psi1) < 1e-12 and rel_err(row.feedforward, u_ff) < 1e-12

        def lyapunov(dt, q=q, v=v, u=u, t=t):
            q1, v1 = SYSTEM.step(q, v, u, dt)
            return (lyapunov_rows(SYSTEM, q1, v1, t + dt, reference, 10.0, 1.0).V,)

        (V_rate,) = derivatives(lyapunov)
        assert rel_err(V_rate, row.psi0 @ u + row.psi1) < 1e-6  # V̇ = ψ0·u + ψ1


def test_the_position_rows_depend_on_the_attitude():
    # Thrust is in the body frame: turning the body turns φ0's force part, and only that.
    q = FreeFlyer.pose(np.eye(3), [1.0, 0.5, 0.0])
    turned = FreeFlyer.pose(so3.exp([0, 0, 0.7]), [1.0, 0.5, 0.0])
    rows, rows_turned = (barrier_rows(SYSTEM, x, np.zeros(6), 0.0, REGIONS[:1], 2.0) for x in (q, turned))
    np.testing.assert_allclose(rows_turned.phi0[0, :3], so3.exp([0, 0, 0.7]).T @ rows.phi0[0, :3], atol=1e-14)
    assert np.linalg.norm(rows_turned.phi0[0, :3] - rows.phi0[0, :3]) > 0.1
    assert rows.g[0] == rows_turned.g[0]


@pytest.mark.slow
def test_drift_stays_at_rounding_level_over_a_million_steps():
    # 10⁶ RK4 steps of 1 ms of a tumbling body (the env's compiled integrator: 1000 periods of
    # 1 s, each of 1000 substeps), the torque flipping sign every period so the spin stays bounded.
    core = EnvKernels(SYSTEM, 1, 4, 166)
    q = FreeFlyer.pose(so3.exp([0.3, 2.0, -1.0]), [0.0, 0.0, 0.0])
    core.X[0] = SYSTEM.flatten_state(q, np.array([0.1, 0.0, 0.0, 3.0, -2.0, 1.0]))
    worst = 0.0
    for period in range(1000):
        core.U[0] = np.array([1.0, -2.0, 0.5, 0.5, -0.3, 0.2]) * (1.0 if period % 2 == 0 else -1.0)
        core.advance(1.0, 1000)
        assert core.status[0] == kernels.STEP_OK
        worst = max(worst, float(SYSTEM.manifold_drift(*SYSTEM.unflatten_state(core.X[0]))))
    q, v = SYSTEM.unflatten_state(core.X[0])
    assert worst <= 1e-12
    np.testing.assert_array_equal(q[3], [0.0, 0.0, 0.0, 1.0])
    assert np.linalg.norm(v[3:]) > 1.0  # it did tumble


# ----------------------------------------------------------------------------- the env
def make(scenario="inspection", **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # no render_mode given
        return gym.make(ENV_ID, scenario=scenario, **kwargs)


def test_spaces_info_and_scenario_names():
    assert geocbf_gym.scenario_names(ENV_ID) == ("inspection", "random")
    env = make()
    assert env.action_space == gym.spaces.Box(-1, 1, (6,), np.float32)
    assert env.observation_space.shape == (166,)
    np.testing.assert_array_equal(env.unwrapped.action_limit, [30, 30, 30, 4, 4, 4])
    obs, info = env.reset(seed=0)
    assert info["g"].shape == (4,) and np.all(np.isfinite(info["g"]))
    obs, _reward, _, _, info = env.step(np.array([1, -1, 0.5, 1, -0.5, 0.25]))
    np.testing.assert_allclose(info["u"], [30, -30, 15, 4, -2, 1])  # body-frame force, torque
    assert set(info) >= {"g", "g_min", "violation", "cost", "u", "t"} and info["g_min"].shape == (4,)
    # The observation: the pose, (v, Ω), the reference pose and rate, Ψ, e_q, e_v, 4 region slots.
    q, _v = env.unwrapped.state
    np.testing.assert_allclose(obs[:16], q.ravel(), rtol=1e-6, atol=1e-6)
    region_at = 22 + 22 + 13
    # The target: a position centre (3 entries, padded to 16), then its rate (3, padded to 6).
    np.testing.assert_array_equal(obs[region_at : region_at + 22], 0.0)
    np.testing.assert_array_equal(obs[region_at + 22 : region_at + 27], np.float32([1.0, 0.0, -1.0, 1.0, info["g"][0]]))


def test_the_inspection_scenario_reproduces_the_expected_outcome():
    # docs/theory/systems.md, the free flyer.  Both baselines violate the target, debris and sun regions (min g
    # about −0.38 / −0.07 / −0.05); the CBF-CLF-QP never does and never has an infeasible QP.
    outcome = {}
    for name, policy in (("min-norm", CLFMinNorm()), ("PD", GeometricPD()), ("QP", CBFCLFQP())):
        env = make()
        env.reset(seed=0)
        g_min, infeasible, truncated = np.full(4, np.inf), 0, False
        while not truncated:
            *_, truncated, info = env.step(policy(env))
            g_min = np.minimum(g_min, info["g_min"])
            result = getattr(policy, "last_result", None)
            infeasible += result is not None and not result.qp.feasible
        outcome[name] = (g_min, infeasible)
    for name in ("min-norm", "PD"):
        g_min, _ = outcome[name]
        assert g_min[0] < -0.3 and g_min[2] < -0.05 and g_min[3] < -0.04, (name, g_min)
    g_min, infeasible = outcome["QP"]
    assert np.all(g_min > 0.05) and g_min[1] > 10.0 and infeasible == 0, g_min


def test_the_capped_clf_row_does_not_chatter_and_its_outcome_does_not_depend_on_rounding():
    # The paper's uncapped CLF row at 20 ms: its multiplier outgrows what one held period can
    # follow, the attitude torque flips between its bounds, and a 1e-12 rad turn of the start
    # moves min g by more than 1e-4.  Capped for the held input (the default), no flips, and
    # the same min g to 1e-9; still safe, never infeasible.
    turns = [None, np.array([1e-12, 0, 0]), np.array([0, -1e-12, 0]), np.array([0, 0, 1e-12])]
    runs = {cap: [inspection_run(0.02, cap, turn) for turn in turns] for cap in (None, "held-input")}
    uncapped, capped = runs[None], runs["held-input"]
    assert min(run.flips for run in uncapped) > 50
    assert np.ptp([run.g_min for run in uncapped], axis=0).max() > 1e-4
    assert all(run.flips == 0 and run.infeasible == 0 for run in capped)
    assert np.ptp([run.g_min for run in capped], axis=0).max() < 1e-9
    assert np.all(capped[0].g_min > 0.05)
    # With the scenario's H = I the cap follows the smallest moment and the other axes lag: the
    # return is more than 2 worse.  With H = M⁻¹ every axis has one time constant: no flips, and
    # it tracks as the uncapped row does.
    isotropic = inspection_run(0.02, "held-input", H=np.diag(1.0 / make().unwrapped.system.metric_diagonal))
    assert capped[0].episode_return < uncapped[0].episode_return - 2.0
    assert isotropic.flips == 0 and isotropic.infeasible == 0 and np.all(isotropic.g_min > 0.05)
    assert isotropic.episode_return > uncapped[0].episode_return - 0.2


def test_random_scenarios_are_strictly_safe_and_mix_region_kinds():
    kinds = set()
    env = make("random")
    for seed in range(500):  # every draw succeeds (the orbit may start outside the keep-in ball)
        _, info = env.reset(seed=seed)
        scenario = env.unwrapped.scenario
        kinds |= {(region.error, region.keep_out) for region in scenario.regions}
        assert 1 <= len(scenario.regions) <= 4 and np.all(info["g"][: len(scenario.regions)] > 0)
    assert kinds == {(POSITION, False), (POSITION, True), (ATTITUDE, True)}


def test_rgb_array_frames():
    env = make(render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(20):
        env.step(env.action_space.sample())
    frame = env.render()
    assert frame.shape == (*FRAME_SIZE, 3) and frame.dtype == np.uint8 and frame.std() > 5
    env.close()


def test_bad_poses_and_scenarios_are_refused_by_name_and_change_nothing():
    # (Bad actions and steps before reset: tests/test_envs.py, for every env.)
    env = make()
    env.reset(seed=0)
    before = env.unwrapped.state_flat
    with pytest.raises(ValueError, match="unknown scenario 'paper-static'"):
        make("paper-static")
    off = np.eye(4)
    off[3, 0] = 0.1  # not a pose: the bottom row must be [0, 0, 0, 1]
    with pytest.raises(ValueError, match="off the manifold"):
        env.reset(options={"state": (off, np.zeros(6))})
    np.testing.assert_array_equal(env.unwrapped.state_flat, before)
    scenario = env.unwrapped.scenario
    bad_kind = SafetyRegion(HarmonicPoint.constant([0, 0, 0]), ScalarCurve.constant(1.0), error=3)
    with pytest.raises(ValueError, match=r"error kinds 0 \(SE3\), 1 \(position\), 2 \(attitude\), got 3"):
        gym.make(ENV_ID, scenario=_replace(scenario, regions=(bad_kind,)))
    with pytest.raises(ValueError, match=r"one per input \(6,\)"):
        gym.make(ENV_ID, scenario=_replace(scenario, action_limit=(30.0, 4.0)))
    with pytest.raises(ValueError, match="4 region slots; the scenario has 5"):
        gym.make(ENV_ID, scenario=_replace(scenario, regions=scenario.regions + scenario.regions[:1]))
    with pytest.raises(ValueError, match="action_limit must be positive"):
        _replace(scenario, action_limit=(30, 30, 30, 4, 4, 0))


def _replace(scenario: Scenario, **changes) -> Scenario:
    import dataclasses

    return dataclasses.replace(scenario, **changes)
