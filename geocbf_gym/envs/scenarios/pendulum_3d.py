"""The scenarios of ``geocbf/Pendulum3D-v0``: a rigid-body pendulum on SO(3) among attitude balls.

Regions are attitude balls g = s (b − Ψ(R, R_c)) ≥ 0 with Ψ = ½ tr(I − R_cᵀ R) ∈ [0, 2] (so a
ball of b holds the attitudes within angle arccos(1 − b) of R_c).  The paper's two scenarios are
those of docs/theory/scenarios.md; a random one (``scenarios/__init__.py``) has a keep-in ball about a random
attitude, breathing slightly, up to two small keep-out balls turning at up to 0.4 rad/s (the
4 N·m limit), 0.2 rad of clearance, and a reference swinging about a random axis near the
keep-in centre.
"""

from __future__ import annotations

import numpy as np

from geocbf_gym.envs.scenarios import Gains, RandomParts, Scenario, ScenarioFamily, random_direction, random_rotation
from geocbf_gym.geometry import so3
from geocbf_gym.systems import RotationCurve, SafetyRegion, ScalarCurve

__all__ = ["SCENARIOS"]

GAINS = Gains(alpha=2.0, epsilon=0.2, gamma=2.0, mu=10.0, kp=2.0, kd=1.0)
# About twice the largest torque the paper's CBF-CLF-QP and PD baselines ask for in the paper
# scenarios, so the limit shapes rather than dominates the behaviour.
ACTION_LIMIT = 4.0


def _paper_static() -> Scenario:
    regions = (SafetyRegion(RotationCurve.constant(np.eye(3)), ScalarCurve.constant(0.75)),)
    reference = RotationCurve.constant(so3.exp(np.array([0.5, 1.5, 0.0])))
    return Scenario("paper-static", "SO3", regions, reference, np.eye(3), np.zeros(3), 10.0, ACTION_LIMIT, GAINS)


def _paper_moving() -> Scenario:
    w = np.array([0.5, 0.0, np.sqrt(3.0) / 2.0])  # unit vector, so R_c = exp(t hat(w)) turns at 1 rad/s
    centre = RotationCurve(angle=ScalarCurve(slope=1.0), axis=w)
    radius = ScalarCurve(offset=0.8, amplitude=0.4, frequency=2.0, phase=0.5 * np.pi)
    regions = (SafetyRegion(centre, radius, keep_out=True),)
    reference = RotationCurve.constant(np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]))
    q0 = so3.exp(np.array([0.0, 2.2, 0.0]))
    return Scenario("paper-moving", "SO3", regions, reference, q0, np.zeros(3), 20.0, ACTION_LIMIT, GAINS)


def _random_parts(rng: np.random.Generator) -> RandomParts:
    centre = random_rotation(rng)
    b_in = rng.uniform(0.6, 1.0)
    keep_in = SafetyRegion(
        RotationCurve.constant(centre),
        ScalarCurve(offset=b_in, amplitude=rng.uniform(0, 0.1), frequency=rng.uniform(0.1, 0.5)),
    )

    def near_centre(max_angle: float) -> np.ndarray:
        return centre @ so3.exp(random_direction(rng) * rng.uniform(0, max_angle))

    def obstacle() -> SafetyRegion:
        return SafetyRegion(
            RotationCurve(
                angle=ScalarCurve(slope=rng.uniform(-0.4, 0.4)), axis=random_direction(rng), initial=near_centre(1.0)
            ),
            ScalarCurve.constant(rng.uniform(0.03, 0.1)),
            keep_out=True,
        )

    reference = RotationCurve(
        angle=ScalarCurve(amplitude=rng.uniform(0.5, 1.5), frequency=rng.uniform(0.3, 1.0)),
        axis=random_direction(rng),
        initial=near_centre(1.0),
    )

    def initial() -> np.ndarray:
        return near_centre(1.2)

    return RandomParts(keep_in, obstacle, reference, initial)


SCENARIOS = ScenarioFamily(
    manifold="SO3",
    gains=GAINS,
    action_limit=ACTION_LIMIT,
    paper={"paper-static": _paper_static, "paper-moving": _paper_moving},
    random_parts=_random_parts,
    clearance=0.2,
    baseline_min_g={"paper-static": "−0.37 / −0.27", "paper-moving": "−0.21 / −0.20"},
)
