"""The scenarios of ``geocbf/FreeFlyer-v0``: a free-flying rigid body among position and attitude balls.

Position regions are balls g = s (b − |p − c|²) ≥ 0 (error kind ``POSITION``, b the squared
radius); attitude regions are balls g = s (b − ½ tr(I − R_cᵀR)) ≥ 0 (kind ``ATTITUDE``; b = 1 −
cos of the angle: a keep-out ball about R_c keeps the body from pointing a sensor within that
angle of a direction).  Two scenarios (docs/theory/scenarios.md):

* ``"inspection"`` (20 s): a body orbits a target at the origin on a breathing, tilted orbit
  with its x axis toward the target; it must stay 1 m clear of the target, inside 4 m, 0.4 m
  clear of passing debris, and keep its attitude 18° away from an attitude whose sensor would
  face the sun.  The reference itself breaks the target, debris and sun constraints for part
  of the time (21%, 3% and 12%), so a tracking controller without a safety filter violates;
* ``"random"`` (``scenarios/__init__.py``): a keep-in ball of radius 3–4 m about the origin,
  up to three obstacles, each a position ball of radius 0.3–0.6 m (static, or moving at up to
  0.35 m/s) or an attitude keep-out ball of 14°–26° (static, or turning at up to 0.3 rad/s);
  0.2 of clearance (m between position balls, rad between attitude balls); a reference orbit
  of radius 1.5–2.5 m breathing by up to 1.5 m (so it leaves the keep-in ball at times) with
  an attitude turning about a random axis; the start is at rest near the orbit's first point,
  pulled inside the keep-in ball.  The 30 N limit accelerates the 2.5 kg body at
  12 m/s² per axis and the 4 N·m limit turns it at 8 rad/s² or more, far above what the
  obstacles' motion asks.

The gains are the R³ point mass's for the position and (via the pose error's attitude weight
κ = 0.4, ``systems/free_flyer.py``) α_R = 2, ε_R = 0.2 for the attitude.  The PD gains are
k_p = 10, k_d = 8 for the position and k_R = 2, k_Ω = 1 for the attitude; ``Gains.kp`` holds
2/κ = 5 in its attitude entries because it multiplies the pose error's attitude part κ e_R
(5 · κ e_R = 2 e_R), and ``Gains.kd`` holds k_Ω = 1.
"""

from __future__ import annotations

import numpy as np

from geocbf_gym.envs.scenarios import Gains, RandomParts, Scenario, ScenarioFamily, random_direction, random_rotation
from geocbf_gym.geometry import so3
from geocbf_gym.systems import (
    HarmonicPoint,
    ModulatedPoint,
    PoseCurve,
    RotationCurve,
    SafetyRegion,
    ScalarCurve,
)
from geocbf_gym.systems.free_flyer import ATTITUDE, POSITION, FreeFlyer

__all__ = ["SCENARIOS"]

_KAPPA = 0.4  # FreeFlyer's default attitude weight: kp = 2/κ on κ e_R is the attitude gain k_R = 2
GAINS = Gains(
    alpha=10.0,
    epsilon=1.0,
    gamma=2.0,
    mu=10.0,
    kp=(10.0, 10.0, 10.0, 2.0 / _KAPPA, 2.0 / _KAPPA, 2.0 / _KAPPA),
    kd=(8.0, 8.0, 8.0, 1.0, 1.0, 1.0),
)
#: 30 N per body-frame force axis, 4 N·m per torque axis.
ACTION_LIMIT = (30.0, 30.0, 30.0, 4.0, 4.0, 4.0)
_HALF_PI = 0.5 * np.pi


def _rz(angle: float) -> np.ndarray:
    return so3.exp(np.array([0.0, 0.0, angle]))


def _orbit(radius: float, breathing: float, breathing_rate: float, rate: float, height: float, phase: float = 0.0):
    """p(t) = [ρ cos(ωt + φ), ρ sin(ωt + φ), h sin(ωt + φ)] with ρ = radius + breathing·cos(breathing_rate·t)."""
    rho = ScalarCurve(offset=radius, amplitude=breathing, frequency=breathing_rate, phase=_HALF_PI)
    return ModulatedPoint(
        envelope=(rho, rho, ScalarCurve.constant(1.0)),
        carrier=(
            ScalarCurve(amplitude=1.0, frequency=rate, phase=phase + _HALF_PI),
            ScalarCurve(amplitude=1.0, frequency=rate, phase=phase),
            ScalarCurve(amplitude=height, frequency=rate, phase=phase),
        ),
    )


def _inspection() -> Scenario:
    # ρ = 1.5 + 0.7 cos 0.7t, p_d = [ρ cos 0.5t, ρ sin 0.5t, 0.3 sin 0.5t]; R_d = Rz(π) exp(t hat([0, 0, 0.5])).
    reference = PoseCurve(
        _orbit(1.5, 0.7, 0.7, 0.5, 0.3),
        RotationCurve(angle=ScalarCurve(slope=0.5), axis=[0.0, 0.0, 1.0], initial=_rz(np.pi)),
    )
    # Debris c(t) = 1.5 [cos θ, sin θ, 0], θ = 2 − 0.4t.
    debris = HarmonicPoint(amplitude=[1.5, 1.5, 0.0], frequency=[-0.4, -0.4, 0.0], phase=[2.0 + _HALF_PI, 2.0, 0.0])
    sun = _rz(np.pi + 3.0) @ so3.exp(np.array([0.1, 0.0, 0.0]))
    origin = HarmonicPoint.constant([0.0, 0.0, 0.0])
    regions = (
        SafetyRegion(origin, ScalarCurve.constant(1.0), keep_out=True, error=POSITION),  # the target
        SafetyRegion(origin, ScalarCurve.constant(16.0), error=POSITION),  # keep in 4 m
        SafetyRegion(debris, ScalarCurve.constant(0.16), keep_out=True, error=POSITION),
        SafetyRegion(RotationCurve.constant(sun), ScalarCurve.constant(0.05), keep_out=True, error=ATTITUDE),
    )
    start = reference.sample(0.0).value
    q0 = FreeFlyer.pose(start[:3, :3], start[:3, 3] + np.array([0.0, 0.2, 0.0]))
    return Scenario("inspection", "SE3", regions, reference, q0, np.zeros(6), 20.0, ACTION_LIMIT, GAINS)


def _random_parts(rng: np.random.Generator) -> RandomParts:
    keep_in_radius = rng.uniform(3.0, 4.0)
    breathing = rng.uniform(0, 0.5)
    keep_in = SafetyRegion(
        HarmonicPoint.constant([0.0, 0.0, 0.0]),
        ScalarCurve(offset=keep_in_radius**2, amplitude=breathing, frequency=rng.uniform(0.1, 0.5)),
        error=POSITION,
    )
    # The orbit may start outside the keep-in ball (at ρ(0) up to 4 m): the start is drawn near
    # its first point pulled in to 0.8 of the ball's smallest radius.
    start_radius = 0.8 * np.sqrt(keep_in_radius**2 - breathing)
    position = _orbit(
        rng.uniform(1.5, 2.5),
        rng.uniform(0.5, 1.5),
        rng.uniform(0.3, 0.8),
        rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 0.6),
        rng.uniform(0.0, 0.8),
        rng.uniform(0, 2 * np.pi),
    )
    attitude = RotationCurve(
        angle=ScalarCurve(slope=rng.uniform(-0.5, 0.5), amplitude=rng.uniform(0, 1.0), frequency=rng.uniform(0.2, 0.8)),
        axis=random_direction(rng),
        initial=random_rotation(rng),
    )
    reference = PoseCurve(position, attitude)

    def obstacle() -> SafetyRegion:
        if rng.random() < 0.6:  # a position ball near the orbit, static or moving
            centre = random_direction(rng) * rng.uniform(1.2, 2.5)
            moving = rng.random() < 0.5
            amplitude = random_direction(rng) * rng.uniform(0.2, 0.6) if moving else np.zeros(3)
            frequency = np.full(3, rng.uniform(0.2, 0.6))  # speed ≤ 0.6 · 0.6 = 0.36 m/s
            return SafetyRegion(
                HarmonicPoint(
                    offset=centre, amplitude=amplitude, frequency=frequency, phase=rng.uniform(0, 2 * np.pi, 3)
                ),
                ScalarCurve.constant(rng.uniform(0.3, 0.6) ** 2),
                keep_out=True,
                error=POSITION,
            )
        # An attitude ball near the reference's attitudes, static or turning.
        near = attitude.sample(rng.uniform(0, 20.0)).value @ so3.exp(random_direction(rng) * rng.uniform(0.3, 1.0))
        return SafetyRegion(
            RotationCurve(angle=ScalarCurve(slope=rng.uniform(-0.3, 0.3)), axis=random_direction(rng), initial=near),
            ScalarCurve.constant(1.0 - np.cos(np.radians(rng.uniform(14.0, 26.0)))),
            keep_out=True,
            error=ATTITUDE,
        )

    def initial() -> np.ndarray:
        start = reference.sample(0.0).value
        # Near the reference's start (pulled inside the keep-in ball), widely enough that an
        # obstacle there leaves room.
        R0 = start[:3, :3] @ so3.exp(random_direction(rng) * rng.uniform(0, 1.0))
        p = start[:3, 3] * min(1.0, start_radius / np.linalg.norm(start[:3, 3]))
        return FreeFlyer.pose(R0, p + random_direction(rng) * rng.uniform(0, 1.0))

    return RandomParts(keep_in, obstacle, reference, initial)


SCENARIOS = ScenarioFamily(
    manifold="SE3",
    gains=GAINS,
    action_limit=ACTION_LIMIT,
    paper={"inspection": _inspection},
    random_parts=_random_parts,
    clearance=0.2,
    baseline_min_g={"inspection": "−0.380 / −0.069 / −0.045 (min-norm), −0.345 / −0.087 / −0.045 (PD)"},
    max_obstacles=3,
)
