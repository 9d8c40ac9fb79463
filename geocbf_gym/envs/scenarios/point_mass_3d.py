"""The scenarios of ``geocbf/PointMass3D-v0``: a point mass in R³ among spherical regions.

Regions are balls g = s (b − |q − c|²) ≥ 0 with b the squared radius.  The paper's two
scenarios are those of docs/theory/scenarios.md; a random one (``scenarios/__init__.py``) has a keep-in ball
of radius 2.5–3.5 m that breathes slightly, up to two obstacles of radius 0.15–0.5 m moving
harmonically at up to 1.4 m/s (the 30 N limit accelerates the 2.5 kg mass at 12 m/s²), 0.5 m of
clearance, and a harmonic reference reaching up to 0.9 of the keep-in radius on every axis.
"""

from __future__ import annotations

import numpy as np

from geocbf_gym.envs.scenarios import Gains, RandomParts, Scenario, ScenarioFamily
from geocbf_gym.systems import HarmonicPoint, SafetyRegion, ScalarCurve

__all__ = ["SCENARIOS"]

GAINS = Gains(alpha=10.0, epsilon=1.0, gamma=2.0, mu=10.0, kp=10.0, kd=8.0)
# About twice the largest force the paper's CBF-CLF-QP and PD baselines ask for in the paper
# scenarios, so the limit shapes rather than dominates the behaviour.
ACTION_LIMIT = 30.0
_HALF_PI = 0.5 * np.pi


def _paper_reference() -> HarmonicPoint:
    # q_d = [−0.5 sin 1.5t, 1.25 cos(1.25t + π/4), 0.75 cos(0.75t + π/6)], cos x = sin(x + π/2).
    return HarmonicPoint(
        amplitude=[-0.5, 1.25, 0.75],
        frequency=[1.5, 1.25, 0.75],
        phase=[0.0, np.pi / 4 + _HALF_PI, np.pi / 6 + _HALF_PI],
    )


def _paper_static() -> Scenario:
    regions = (
        SafetyRegion(HarmonicPoint.constant([0.0, 0.0, 0.0]), ScalarCurve.constant(2.5**2)),
        SafetyRegion(HarmonicPoint.constant([0.0, 0.0, 0.5]), ScalarCurve.constant(0.85**2), keep_out=True),
    )
    q0 = np.array([1.5, 0.0, 1.6])
    return Scenario("paper-static", "R3", regions, _paper_reference(), q0, np.zeros(3), 20.0, ACTION_LIMIT, GAINS)


def _paper_moving() -> Scenario:
    regions = (
        SafetyRegion(HarmonicPoint.constant([0.0, 0.0, 0.0]), ScalarCurve.constant(3.0**2)),
        # [cos 0.5t, sin 0.5t, 0] and [sin 0.8t, cos 0.8t, 0]
        SafetyRegion(
            HarmonicPoint(amplitude=[1, 1, 0], frequency=[0.5, 0.5, 0], phase=[_HALF_PI, 0, 0]),
            ScalarCurve.constant(0.15**2),
            keep_out=True,
        ),
        SafetyRegion(
            HarmonicPoint(amplitude=[1, 1, 0], frequency=[0.8, 0.8, 0], phase=[0, _HALF_PI, 0]),
            ScalarCurve.constant(0.15**2),
            keep_out=True,
        ),
    )
    # q_d = [−sin 1.25t, cos 1.25t, 0]
    reference = HarmonicPoint(amplitude=[-1, 1, 0], frequency=[1.25, 1.25, 0], phase=[0, _HALF_PI, 0])
    q0 = np.array([0.0, 0.5, 0.3])
    return Scenario("paper-moving", "R3", regions, reference, q0, np.zeros(3), 20.0, ACTION_LIMIT, GAINS)


def _random_parts(rng: np.random.Generator) -> RandomParts:
    r_in = rng.uniform(2.5, 3.5)
    keep_in = SafetyRegion(
        HarmonicPoint.constant(rng.uniform(-0.3, 0.3, 3)),
        ScalarCurve(offset=r_in**2, amplitude=rng.uniform(0, 0.5), frequency=rng.uniform(0.1, 0.5)),
    )

    def obstacle() -> SafetyRegion:
        radius = rng.uniform(0.15, 0.5)
        centre = HarmonicPoint(
            offset=rng.uniform(-1.0, 1.0, 3),
            amplitude=rng.uniform(0, 1.0, 3),
            frequency=rng.uniform(0.1, 0.8, 3),
            phase=rng.uniform(0, 2 * np.pi, 3),
        )
        return SafetyRegion(centre, ScalarCurve.constant(radius**2), keep_out=True)

    # Amplitudes up to 0.9 r_in in every axis: the reference leaves the keep-in ball at times.
    reference = HarmonicPoint(
        amplitude=rng.uniform(0.3, 0.9, 3) * r_in,
        frequency=rng.uniform(0.3, 1.2, 3),
        phase=rng.uniform(0, 2 * np.pi, 3),
    )

    def initial() -> np.ndarray:
        return rng.uniform(-1.0, 1.0, 3) * r_in

    return RandomParts(keep_in, obstacle, reference, initial)


SCENARIOS = ScenarioFamily(
    manifold="R3",
    gains=GAINS,
    action_limit=ACTION_LIMIT,
    paper={"paper-static": _paper_static, "paper-moving": _paper_moving},
    random_parts=_random_parts,
    clearance=0.5,
    baseline_min_g={"paper-static": "−0.69", "paper-moving": "−0.02"},
)
