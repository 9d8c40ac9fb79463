"""What several test files share: the systems and moving points, finite differences, QP
instance families and the env cases (every registered id with its named scenarios).  Test
files import from here, never from one another."""

import numpy as np

import geocbf_gym
from geocbf_gym.control.qp import QPProblem
from geocbf_gym.geometry import so3
from geocbf_gym.systems import (
    HarmonicPoint,
    PointMass,
    RigidBodyPendulum,
    RotationCurve,
    ScalarCurve,
    SphericalCurve,
    SphericalPendulum,
)

# ----------------------------------------------------------------------------- env cases
#: (env id, scenario) for every registered env and each of its scenarios.
ENV_CASES = [(env_id, scenario) for env_id in geocbf_gym.ENV_IDS for scenario in geocbf_gym.scenario_names(env_id)]
ENV_CASE_IDS = [f"{env_id.split('/')[1]}-{scenario}" for env_id, scenario in ENV_CASES]


def moving_scenario(env_id: str) -> str:
    """A named scenario of ``env_id`` with moving regions ("paper-moving"; the free flyer's inspection)."""
    names = geocbf_gym.scenario_names(env_id)
    return "paper-moving" if "paper-moving" in names else names[0]


#: What every shield report carries (single and vector).
SHIELD_KEYS = {"u_proposed", "u_safe", "intervened", "correction", "slack", "feasible", "active", "h", "guaranteed"}


def static_scenario(env_id: str) -> str:
    """The env's first named scenario ("paper-static"; the free flyer's inspection)."""
    return geocbf_gym.scenario_names(env_id)[0]


# ----------------------------------------------------------------------------- systems
SYSTEMS = {"R3": PointMass(), "S2": SphericalPendulum(), "SO3": RigidBodyPendulum()}


def moving_points(manifold: str):
    """A static and two moving points on ``manifold``, as in the scenarios and beyond."""
    if manifold == "R3":
        return [
            HarmonicPoint.constant([0.2, -0.4, 0.5]),
            HarmonicPoint(offset=[0.1, 0, 0], amplitude=[1.0, 0.5, 0.3], frequency=[0.5, 1.3, 0.8], phase=[0, 1, 2]),
            HarmonicPoint(amplitude=[-1, 1, 0], frequency=[1.25, 1.25, 0], phase=[0, np.pi / 2, 0]),
        ]
    if manifold == "S2":
        frame = so3.exp(np.array([0.3, -0.5, 0.8]))
        return [
            SphericalCurve.constant([0.0, 0.0, -1.0]),
            SphericalCurve(
                polar=ScalarCurve(offset=0.52, amplitude=0.34, frequency=0.6), azimuth=ScalarCurve(slope=0.8)
            ),
            SphericalCurve(
                polar=ScalarCurve(offset=1.1, amplitude=0.2, frequency=1.7),
                azimuth=ScalarCurve(slope=-0.4, amplitude=0.3, frequency=0.9),
                frame=frame,
            ),
        ]
    w = np.array([0.5, 0.0, np.sqrt(3) / 2])
    return [
        RotationCurve.constant(so3.exp(np.array([0.5, 1.5, 0.0]))),
        RotationCurve(angle=ScalarCurve(slope=1.0), axis=w),
        RotationCurve(
            angle=ScalarCurve(amplitude=1.2, frequency=0.7, slope=0.3),
            axis=w[[2, 0, 1]],
            initial=so3.exp(np.array([-0.4, 0.2, 1.0])),
        ),
    ]


def random_state(system, rng, speed: float = 1.0):
    """A random configuration and a random (tangent) velocity."""
    q = system.random_configuration(rng, scale=2.0)
    v = speed * rng.normal(size=3)
    if system.manifold == "S2":
        v = v - (v @ q) * q
    return q, v


# ----------------------------------------------------------------------------- finite differences
H = 1e-3  # Richardson-extrapolated central differences: truncation ~H⁴ ≈ 1e-12, rounding ~1e-13


def rel_err(approx, exact):
    approx, exact = np.ravel(approx), np.ravel(exact)
    return np.linalg.norm(approx - exact) / max(np.linalg.norm(exact), 1e-3)


def derivatives(f, h=H):
    """Time derivatives at 0 of each output of f(dt), by Richardson-extrapolated central differences."""

    def central(step):
        plus, minus = f(step), f(-step)
        return [(np.asarray(a) - np.asarray(b)) / (2 * step) for a, b in zip(plus, minus)]

    coarse, fine = central(h), central(h / 2)
    return [(4 * b - a) / 3 for a, b in zip(coarse, fine)]


# ----------------------------------------------------------------------------- QP instances
FAMILIES = ("random", "several-active", "zero-row", "duplicate-rows", "infeasible", "at-bounds")


def make_instance(seed: int, family: str) -> QPProblem:
    """A random instance of one family; the degenerate families are built to be degenerate."""
    rng = np.random.default_rng(seed)
    k = int(rng.integers(1, 4))
    limit = float(rng.uniform(0.5, 20))
    u_p = rng.normal(size=3) * limit * rng.uniform(0.2, 1.5)
    a = rng.normal(size=(k, 3)) * rng.uniform(0.01, 10, size=(k, 1))
    b = rng.normal(size=k) * limit
    use_clf = bool(rng.integers(0, 2))
    clf_a = rng.normal(size=3) if use_clf else None
    clf_b = float(rng.normal() * 10)
    H = None
    if rng.random() < 0.3:
        M = rng.normal(size=(3, 3))
        H = M @ M.T + 0.1 * np.eye(3)
    if family == "several-active":
        # Every row passes through one point inside the box, and u_p lies beyond all of them.
        point = rng.uniform(-0.5, 0.5, 3) * limit
        b = -a @ point
        u_p = point - 5 * limit * a.sum(axis=0) / np.linalg.norm(a.sum(axis=0))
    elif family == "zero-row":
        a[0] = 0.0  # φ0 = 0 at a region's centre
        b[0] = abs(b[0]) if rng.random() < 0.7 else -abs(b[0]) - 0.1
    elif family == "duplicate-rows":
        a[-1] = a[0] * rng.uniform(0.5, 2)
        b[-1] = b[0] * (a[-1] @ a[-1]) ** 0.5 / (a[0] @ a[0]) ** 0.5
    elif family == "infeasible":
        a = np.vstack([a[0], -a[0]])
        b = np.array([-1.0, -1.0]) * np.linalg.norm(a[0])  # a·u ≥ 1 and −a·u ≥ 1
    elif family == "at-bounds":
        u_p = np.sign(rng.normal(size=3)) * limit * 3  # far outside the box
    return QPProblem(u_p, a, b, limit, clf_a, clf_b, H, slack_weight=float(rng.choice([1.0, 100.0, 1e4])))
