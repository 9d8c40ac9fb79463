"""The scenarios of ``geocbf/SphericalPendulum-v0``: a spherical pendulum on S² among caps.

Regions are caps g = s (b − 1 + q·c) ≥ 0, i.e. the points within angle arccos(1 − b) of the
centre c.  The paper's two scenarios are those of docs/theory/scenarios.md (the safe set is the band between
two cones about c); a random one (``scenarios/__init__.py``) has a keep-in cap of angular radius
45°–90° in a random frame, breathing slightly, up to two obstacles of radius 5°–15° circling at
up to 0.3 rad/s (the unit input limit is 20 rad/s²), 0.15 rad of clearance, and a reference
swinging through the cap.
"""

from __future__ import annotations

import numpy as np

from geocbf_gym.envs.scenarios import Gains, RandomParts, Scenario, ScenarioFamily, random_rotation
from geocbf_gym.systems import MovingPoint, SafetyRegion, ScalarCurve, SphericalCurve

__all__ = ["SCENARIOS"]

GAINS = Gains(alpha=16.0, epsilon=1.0, gamma=3.0, mu=100.0, kp=8.0, kd=4.0)
# About twice the largest input the paper's CBF-CLF-QP and PD baselines ask for in the paper
# scenarios, so the limit shapes rather than dominates the behaviour.
ACTION_LIMIT = 20.0


def _paper_reference() -> SphericalCurve:
    # Polar angle from +z θ = 0.52 + 0.34 sin 0.6t, azimuth 0.8t (docs/theory/scenarios.md).
    return SphericalCurve(polar=ScalarCurve(offset=0.52, amplitude=0.34, frequency=0.6), azimuth=ScalarCurve(slope=0.8))


def _cones(centre: MovingPoint) -> tuple[SafetyRegion, ...]:
    # Read literally (docs/theory/paper.md, item 4): safe band 15°–45° from +z, i.e. 135°–165° from c = −z.
    return (
        SafetyRegion(centre, ScalarCurve.constant(np.cos(np.pi / 12) + 1.0)),
        SafetyRegion(centre, ScalarCurve.constant(np.cos(np.pi / 4) + 1.0), keep_out=True),
    )


def _paper_static() -> Scenario:
    q0 = SphericalCurve(polar=ScalarCurve.constant(0.45), azimuth=ScalarCurve.constant(-0.3)).sample(0.0).value
    regions = _cones(SphericalCurve.constant([0.0, 0.0, -1.0]))
    return Scenario("paper-static", "S2", regions, _paper_reference(), q0, np.zeros(3), 20.0, ACTION_LIMIT, GAINS)


def _paper_moving() -> Scenario:
    # c(t) = [sin(π/5) cos 0.25t, sin(π/5) sin 0.25t, −cos(π/5)]: polar π − π/5, azimuth 0.25t.
    centre = SphericalCurve(polar=ScalarCurve.constant(np.pi - np.pi / 5), azimuth=ScalarCurve(slope=0.25))
    angle = np.pi / 5 - np.pi / 6
    q0 = np.array([-np.sin(angle), 0.0, np.cos(angle)])
    return Scenario(
        "paper-moving", "S2", _cones(centre), _paper_reference(), q0, np.zeros(3), 48.0, ACTION_LIMIT, GAINS
    )


def _random_parts(rng: np.random.Generator) -> RandomParts:
    frame = random_rotation(rng)
    cap = rng.uniform(np.pi / 4, np.pi / 2)  # angular radius of the keep-in cap
    keep_in = SafetyRegion(
        SphericalCurve(polar=ScalarCurve(), frame=frame),
        ScalarCurve(offset=1.0 - np.cos(cap), amplitude=rng.uniform(0, 0.05), frequency=rng.uniform(0.1, 0.5)),
    )

    def obstacle() -> SafetyRegion:
        radius = rng.uniform(np.pi / 36, np.pi / 12)  # 5° to 15°
        centre = SphericalCurve(
            polar=ScalarCurve.constant(rng.uniform(0.3, cap)),
            azimuth=ScalarCurve(offset=rng.uniform(0, 2 * np.pi), slope=rng.uniform(-0.3, 0.3)),
            frame=frame,
        )
        return SafetyRegion(centre, ScalarCurve.constant(1.0 - np.cos(radius)), keep_out=True)

    reference = SphericalCurve(
        polar=ScalarCurve(
            offset=rng.uniform(0.3, 0.9) * cap, amplitude=rng.uniform(0.2, 0.5) * cap, frequency=rng.uniform(0.3, 0.8)
        ),
        azimuth=ScalarCurve(offset=rng.uniform(0, 2 * np.pi), slope=rng.choice([-1, 1]) * rng.uniform(0.3, 0.8)),
        frame=frame,
    )

    def initial() -> np.ndarray:
        polar = ScalarCurve.constant(rng.uniform(0, cap))
        azimuth = ScalarCurve.constant(rng.uniform(0, 2 * np.pi))
        return SphericalCurve(polar=polar, azimuth=azimuth, frame=frame).sample(0.0).value

    return RandomParts(keep_in, obstacle, reference, initial)


SCENARIOS = ScenarioFamily(
    manifold="S2",
    gains=GAINS,
    action_limit=ACTION_LIMIT,
    paper={"paper-static": _paper_static, "paper-moving": _paper_moving},
    random_parts=_random_parts,
    clearance=0.15,
    baseline_min_g={"paper-static": "−0.05", "paper-moving": "−0.63"},
)
