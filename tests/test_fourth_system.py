"""A fourth system defined entirely in this file — a point mass in R³ with a different mass per
axis — run through the library's env, shield and vector shield without touching a library file.

The system is its six kernels (docs: adding a system) and a :class:`ManifoldSystem` subclass;
the env is a :class:`ManifoldSafetyEnv` subclass given a :class:`Scenario`.  The generic kernels
(integrator, observation, CBF/CLF/energy rows, QP) are the library's, compiled for these
functions.  The properties checked are the ones the three systems have: the error interface
against finite differences (through the library's ``check_system``, which also finds the
planted errors below), zero violations under an adversarial policy shielded (and many
without the shield), and a vector env that is N single envs bit for bit.
"""

import warnings

import gymnasium as gym
import numba
import numpy as np
import pytest

from geocbf_gym.control import Adversarial, SystemCheckError, check_system
from geocbf_gym.envs import ManifoldSafetyEnv, ManifoldSafetyVectorEnv
from geocbf_gym.envs.scenarios import Gains, Scenario
from geocbf_gym.shields import CBFShield, VectorCBFShield
from geocbf_gym.systems import HarmonicPoint, ManifoldSystem, SafetyRegion, ScalarCurve, SystemKernels


# Kinetic energy ½ vᵀ diag(p) v, q̈ = u / p: Ψ = |q − c|², e_q = 2(q − c), e_v = q̇ − ċ,
# ė_v = diag(p)⁻¹ u − c̈, u_ff = diag(p) c̈.
@numba.njit
def derivative(x, u, p, out):
    for k in range(3):
        out[k] = x[3 + k]
        out[3 + k] = u[k] / p[k]


@numba.njit
def project(x, p):
    pass


@numba.njit
def rate_bound(x, u, duration, p):
    return 0.0


@numba.njit
def psi(x, c, p):
    return (x[0] - c[0]) ** 2 + (x[1] - c[1]) ** 2 + (x[2] - c[2]) ** 2


@numba.njit
def errors(x, c, c_rate, c_accel, p, out):
    out[0] = psi(x, c, p)
    for k in range(3):
        out[1 + k] = 2.0 * (x[k] - c[k])
        out[4 + k] = x[3 + k] - c_rate[k]
        out[7 + k] = 2.0 * (x[3 + k] - c_rate[k])
        out[10 + k] = -c_accel[k]
        out[13 + k] = p[k] * c_accel[k]


@numba.njit
def input_transpose(x, w, p, out):
    for k in range(3):
        out[k] = w[k] / p[k]


class AnisotropicMass(ManifoldSystem):
    manifold = "R3-anisotropic"
    configuration_shape = (3,)
    kernels = SystemKernels(derivative, project, rate_bound, psi, errors, input_transpose)
    shield_margin = 0.02
    # Measured with geocbf safety --env (docs: adding a system): 20 J let the shielded random policy violate.
    shield_energy_limit = 5.0

    def __init__(self, masses=(1.0, 2.5, 6.0)) -> None:
        self.parameters = np.array(masses, dtype=float)

    @property
    def metric(self):
        return np.diag(self.parameters)

    def manifold_drift(self, q, v):
        return np.zeros(np.shape(q)[:-1])

    def clf_weights(self, alpha, epsilon):
        return (0.5 * alpha, 0.5 * epsilon)

    def psi_to_distance(self, psi):
        return np.sqrt(np.maximum(psi, 0.0))

    def region_measure(self, b):
        return 4.0 / 3.0 * np.pi * b**1.5

    def random_configuration(self, rng, scale=1.0):
        return scale * rng.uniform(-1, 1, 3)


def scenario() -> Scenario:
    return Scenario(
        name="custom",
        manifold=AnisotropicMass.manifold,
        regions=(
            SafetyRegion(HarmonicPoint.constant([0.0, 0.0, 0.0]), ScalarCurve(offset=2.5**2)),
            SafetyRegion(
                HarmonicPoint(
                    offset=[0.0, 0.0, 0.5], amplitude=[0.6, 0.6, 0], frequency=[0.4, 0.4, 0], phase=[1.57, 0, 0]
                ),
                ScalarCurve.constant(0.5**2),
                keep_out=True,
            ),
        ),
        reference=HarmonicPoint(amplitude=[-1.5, 1.5, 0.5], frequency=[1.0, 1.0, 0.5], phase=[0, 1.57, 0]),
        initial_configuration=np.array([1.5, 0.0, 0.0]),
        initial_velocity=np.zeros(3),
        horizon=10.0,
        action_limit=30.0,
        gains=Gains(alpha=10.0, epsilon=1.0, gamma=2.0, mu=10.0, kp=10.0, kd=8.0),
    )


class AnisotropicEnv(ManifoldSafetyEnv):
    def _make_system(self):
        return AnisotropicMass()


class AnisotropicVectorEnv(ManifoldSafetyVectorEnv):
    single_env_class = AnisotropicEnv


def test_the_system_passes_check_system():
    # The library's probe of a new system (control/checks.py): its kernels' memory, and the interface identities by
    # finite differences (Ψ̇, ė_q, ė_v = B u + drift, B u_ff + drift = 0, the CLF, energy and barrier rows).
    worst = check_system(AnisotropicMass(), scenario().reference, scenario().regions)
    assert len(worst) == 8 and max(worst.values()) < 1e-8, worst


# Planted errors, each a kernel of the system above with one mistake.
@numba.njit
def derivative_writing_past_out(x, u, p, out):
    derivative(x, u, p, out)
    out[6] = 0.0  # out has 6 entries


@numba.njit
def psi_reading_past_c(x, c, p):
    return psi(x, c, p) + 0.0 * c[3]  # c has 3 entries


@numba.njit
def errors_with_the_drift_sign_flipped(x, c, c_rate, c_accel, p, out):
    errors(x, c, c_rate, c_accel, p, out)
    for k in range(3):
        out[10 + k] = c_accel[k]


@numba.njit
def errors_writing_into_its_state(x, c, c_rate, c_accel, p, out):
    errors(x, c, c_rate, c_accel, p, out)
    x[0] = x[0]  # unchanged, but a write into an input all the same


def _with(name, **kernels):
    planted = AnisotropicMass.kernels._replace(**kernels)
    return type(name, (AnisotropicMass,), {"kernels": planted})()


def test_check_system_finds_a_kernel_writing_or_reading_past_its_arrays():
    broken = _with("Overrunning", derivative=derivative_writing_past_out, psi=psi_reading_past_c)
    with pytest.raises(SystemCheckError) as caught:
        check_system(broken, scenario().reference, scenario().regions)
    failures = caught.value.failures
    assert "derivative writes past the end of an argument of 6 entries (out)" in failures, failures
    assert any(f.startswith("psi reads past the end of an input") for f in failures), failures
    assert not any(f.startswith(("errors", "project", "input_transpose")) for f in failures), failures


def test_check_system_finds_a_kernel_writing_into_an_input():
    # The library passes a system kernel's inputs read-only (kernels.READ_ARGUMENTS), so such a
    # kernel would not compile inside the env's kernels; check_system says which one it is.
    broken = _with("StateWriting", errors=errors_writing_into_its_state)
    with pytest.raises(SystemCheckError) as caught:
        check_system(broken, scenario().reference, scenario().regions)
    assert caught.value.failures[0].startswith("errors writes into an input"), caught.value.failures
    assert len(caught.value.failures) == 2  # and the note that the identities wait for the memory checks


def test_check_system_finds_a_wrong_sign_in_the_error_interface():
    broken = _with("FlippedDrift", errors=errors_with_the_drift_sign_flipped)
    with pytest.raises(SystemCheckError, match=r"ė_v = B u \+ drift: relative error") as caught:
        check_system(broken, scenario().reference, scenario().regions)
    failed = {failure.split(":")[0] for failure in caught.value.failures}
    # Ψ̇ and ė_q do not read the drift; the acceleration-level identities do.
    assert "Ψ̇ = e_q·e_v" not in failed and "ė_q" not in failed, failed
    assert {"ė_v = B u + drift", "V̇ = ψ0·u + ψ1 (CLF)", "ḣ = φ0·u + φ1 of the regions"} <= failed, failed


def _violations(env, steps=1000):
    env.reset(seed=0)
    policy = Adversarial(0)
    violations = infeasible = 0
    for _ in range(steps):
        *_, terminated, truncated, info = env.step(policy(env.unwrapped))
        violations += info["violation"]
        infeasible += not info.get("shield", {"feasible": True})["feasible"]
        if terminated or truncated:
            env.reset()
    return violations, infeasible


# The env-level checks compile every generic kernel for this new system (about a minute on a
# cold cache, on top of the four shipped systems): they run in the slow checks.
@pytest.mark.slow
def test_the_shield_keeps_the_new_system_safe_and_the_raw_env_is_not():
    shielded = CBFShield(gym.wrappers.PassiveEnvChecker(AnisotropicEnv(scenario())))
    assert _violations(shielded) == (0, 0)
    violations, _ = _violations(AnisotropicEnv(scenario()))
    assert violations > 100


@pytest.mark.slow
def test_the_vector_env_and_shield_are_single_envs_bit_for_bit():
    n, steps = 4, 120
    envs = VectorCBFShield(AnisotropicVectorEnv(n, scenario()))
    singles = [CBFShield(AnisotropicEnv(scenario())) for _ in range(n)]
    obs, _ = envs.reset(seed=0)
    for i, single in enumerate(singles):
        np.testing.assert_array_equal(single.reset(seed=i)[0], obs[i])
    rng = np.random.default_rng(1)
    violations = 0
    for _ in range(steps):
        actions = rng.uniform(-1, 1, (n, 3))
        obs, reward, _, _, info = envs.step(actions)
        violations += int(info["violation"].sum())
        for i, single in enumerate(singles):
            single_obs, single_reward, _, _, single_info = single.step(actions[i])
            np.testing.assert_array_equal(single_obs, obs[i])
            assert single_reward == reward[i]
            np.testing.assert_array_equal(single_info["shield"]["u_safe"], info["shield"]["u_safe"][i])
    assert violations == 0


@pytest.mark.slow
@pytest.mark.parametrize("checker", ["gymnasium", "sb3"])
def test_check_env_passes(checker):
    if checker == "gymnasium":  # the raw env, as gymnasium asks; SB3's checker takes the shielded one
        from gymnasium.utils.env_checker import check_env

        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(AnisotropicEnv(scenario()), skip_render_check=True)
    else:
        from stable_baselines3.common.env_checker import check_env

        check_env(CBFShield(AnisotropicEnv(scenario())), warn=True)


def test_a_system_without_shield_defaults_must_be_given_them():
    bare = type("Bare", (AnisotropicMass,), {"shield_margin": None})
    env_class = type("BareEnv", (AnisotropicEnv,), {"_make_system": lambda self: bare()})
    with pytest.raises(ValueError, match="declares no shield_margin; give the shield margin="):
        CBFShield(env_class(scenario()))
    CBFShield(env_class(scenario()), margin=0.02)  # given explicitly, it is accepted


def make_env():
    """The env of this file with its scenario: what ``geocbf safety --env`` takes."""
    return AnisotropicEnv(scenario())


@pytest.mark.slow
def test_geocbf_safety_evaluates_an_env_of_ones_own(tmp_path, capsys):
    from geocbf_gym.train import cli

    # Seeds 0-9 hold the episodes (4 and 9) in which the shielded random policy violated with the 20 J energy cap
    # the guide had before it was measured with this command.
    assert cli.main(["safety", "--env", "tests.test_fourth_system:make_env", "--random-seeds", "10", "--output",
                     str(tmp_path)]) == 0  # fmt: skip
    rows = [line for line in (tmp_path / "README.md").read_text().splitlines() if line.startswith("| `tests.")]
    assert [row.split("|")[2].strip() for row in rows] == ["random", "adversarial", "greedy"], rows
    for row in rows:  # env | policy | episodes | shielded: violating steps | min g | interventions | infeasible | raw
        cells = [cell.strip() for cell in row.strip("|").split("|")]
        assert cells[2:4] == ["10", "0"] and cells[6] == "0" and cells[7] == "10 / 10", row  # the raw env violates


def test_geocbf_safety_names_a_bad_env_spec(capsys):
    from geocbf_gym.train import cli

    for spec, message in [
        ("no_colon", "must be 'module:attribute'"),
        ("tests.no_such_module:make", "cannot import 'tests.no_such_module'"),
        ("tests.test_fourth_system:nothing", "has no callable 'nothing'"),
        ("tests.test_fourth_system:AnisotropicMass", "not a geocbf env"),
    ]:
        assert cli.main(["safety", "--env", spec]) == 2
        assert message in capsys.readouterr().err, spec
