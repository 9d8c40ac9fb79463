"""Scenarios: the safety regions, reference, initial state, horizon and input limit of an episode.

The paper's six scenarios are SPEC.md §6 verbatim (constraints, reference, initial state,
horizon, and the gains that reproduce the paper, kept here so that controllers and reports
read them from one place).  ``random_scenario`` draws a fresh scenario from a generator:

* one keep-in region (a ball, cap or attitude ball, possibly breathing) and 0–2 small moving
  keep-out regions, so 1–3 regions in all;
* **free space is never empty**: the measure of the keep-in region at its smallest radius
  exceeds twice the total measure of the keep-out regions at their largest radii, so at every
  time the safe set has positive measure (``ManifoldSystem.region_measure``);
* **the initial state is strictly safe**: it is rejection-sampled (at rest) until every
  g_i ≥ ``_INITIAL_MARGIN`` and every h_i = γ g_i + ġ_i > 0 with the scenario's default γ;
* **every random scenario is safely controllable**: each obstacle stays a clearance (0.5 m on
  R³, 0.15 rad on S², 0.2 rad on SO(3)) inside the keep-in boundary and away from every other
  obstacle at all times (checked on a 0.1 s grid, with the centres' largest move between grid
  points added to the clearance).  So no pocket of the safe set ever closes around the body: a
  shielded body squeezed between a moving obstacle and the boundary (seen before this rule,
  with an adversarial policy on S²) cannot happen.  Obstacles also move slower than the input
  limits can accelerate the body away (≤ 1.4 m/s against 12 m/s², ≤ 0.3 rad/s on S², ≤ 0.4 rad/s
  on SO(3));
* a reference that wanders in and out of the keep-in region and through obstacles, so that a
  tracking controller without a safety filter does violate.

Action limits (``action_limit``) are the physical force (R³, N), normalised input (S²) or torque
(SO(3), N·m) that an action of norm-∞ 1 maps to, per component.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from geocbf_gym.geometry import so3
from geocbf_gym.systems import (
    HarmonicPoint,
    ManifoldSystem,
    MovingPoint,
    RotationCurve,
    SafetyRegion,
    ScalarCurve,
    SphericalCurve,
)

__all__ = ["ACTION_LIMITS", "GAINS", "SCENARIO_NAMES", "Gains", "Scenario", "make_scenario"]

SCENARIO_NAMES = ("paper-static", "paper-moving", "random")

# Minimum initial constraint value of a random scenario, relative to the region's radius b.
_INITIAL_MARGIN = 0.1
_MAX_DRAWS = 1000


@dataclass(frozen=True)
class Gains:
    """Controller gains of SPEC.md §6 (CLF α, ε, η; CBF γ, μ; QP λ; PD k_p, k_d)."""

    alpha: float
    epsilon: float
    gamma: float
    mu: float
    kp: float
    kd: float
    eta: float = 1.0
    slack_weight: float = 100.0


@dataclass(frozen=True)
class Scenario:
    """Everything an episode needs besides the system (see module docstring)."""

    name: str
    manifold: str
    regions: tuple[SafetyRegion, ...]
    reference: MovingPoint
    initial_configuration: np.ndarray
    initial_velocity: np.ndarray
    horizon: float
    action_limit: float
    gains: Gains

    def __post_init__(self) -> None:
        if not 1 <= len(self.regions) <= 3:
            raise ValueError(f"a scenario needs 1 to 3 safety regions, got {len(self.regions)}")
        if not (np.isfinite(self.horizon) and self.horizon > 0):
            raise ValueError(f"horizon must be positive and finite, got {self.horizon}")
        if not (np.isfinite(self.action_limit) and self.action_limit > 0):
            raise ValueError(f"action_limit must be positive and finite, got {self.action_limit}")


# ----------------------------------------------------------------------------- paper (SPEC §6)
_R3_GAINS = Gains(alpha=10.0, epsilon=1.0, gamma=2.0, mu=10.0, kp=10.0, kd=8.0)
_S2_GAINS = Gains(alpha=16.0, epsilon=1.0, gamma=3.0, mu=100.0, kp=8.0, kd=4.0)
_SO3_GAINS = Gains(alpha=2.0, epsilon=0.2, gamma=2.0, mu=10.0, kp=2.0, kd=1.0)
#: The gains of every paper and random scenario of a manifold (known before any draw).
GAINS = {"R3": _R3_GAINS, "S2": _S2_GAINS, "SO3": _SO3_GAINS}

# Input limits: about twice the largest input the paper's CBF-CLF-QP and PD baselines ask for
# in the paper scenarios, so the limits shape rather than dominate the behaviour.
#: Physical input per unit action of the paper and random scenarios, per manifold.
ACTION_LIMITS = {"R3": 30.0, "S2": 20.0, "SO3": 4.0}

_HALF_PI = 0.5 * np.pi


def _sin(amplitude: float, frequency: float, phase: float = 0.0) -> ScalarCurve:
    return ScalarCurve(amplitude=amplitude, frequency=frequency, phase=phase)


def _r3_paper_reference() -> HarmonicPoint:
    # q_d = [−0.5 sin 1.5t, 1.25 cos(1.25t + π/4), 0.75 cos(0.75t + π/6)], cos x = sin(x + π/2).
    return HarmonicPoint(
        amplitude=[-0.5, 1.25, 0.75],
        frequency=[1.5, 1.25, 0.75],
        phase=[0.0, np.pi / 4 + _HALF_PI, np.pi / 6 + _HALF_PI],
    )


def _r3_static(rng) -> Scenario:
    regions = (
        SafetyRegion(HarmonicPoint.constant([0.0, 0.0, 0.0]), ScalarCurve.constant(2.5**2)),
        SafetyRegion(HarmonicPoint.constant([0.0, 0.0, 0.5]), ScalarCurve.constant(0.85**2), keep_out=True),
    )
    return Scenario(
        "paper-static",
        "R3",
        regions,
        _r3_paper_reference(),
        np.array([1.5, 0.0, 1.6]),
        np.zeros(3),
        20.0,
        ACTION_LIMITS["R3"],
        _R3_GAINS,
    )


def _r3_moving(rng) -> Scenario:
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
    return Scenario(
        "paper-moving",
        "R3",
        regions,
        reference,
        np.array([0.0, 0.5, 0.3]),
        np.zeros(3),
        20.0,
        ACTION_LIMITS["R3"],
        _R3_GAINS,
    )


def _s2_reference() -> SphericalCurve:
    # Polar angle from +z θ = 0.52 + 0.34 sin 0.6t, azimuth 0.8t (SPEC.md §6).
    return SphericalCurve(polar=ScalarCurve(offset=0.52, amplitude=0.34, frequency=0.6), azimuth=ScalarCurve(slope=0.8))


def _s2_cones(centre: MovingPoint) -> tuple[SafetyRegion, ...]:
    # Read literally (SPEC.md §7.4): safe band 15°–45° from +z, i.e. 135°–165° from c = −z.
    return (
        SafetyRegion(centre, ScalarCurve.constant(np.cos(np.pi / 12) + 1.0)),
        SafetyRegion(centre, ScalarCurve.constant(np.cos(np.pi / 4) + 1.0), keep_out=True),
    )


def _s2_static(rng) -> Scenario:
    q0 = SphericalCurve(polar=ScalarCurve.constant(0.45), azimuth=ScalarCurve.constant(-0.3)).sample(0.0).value
    return Scenario(
        "paper-static",
        "S2",
        _s2_cones(SphericalCurve.constant([0.0, 0.0, -1.0])),
        _s2_reference(),
        q0,
        np.zeros(3),
        20.0,
        ACTION_LIMITS["S2"],
        _S2_GAINS,
    )


def _s2_moving(rng) -> Scenario:
    # c(t) = [sin(π/5) cos 0.25t, sin(π/5) sin 0.25t, −cos(π/5)]: polar π − π/5, azimuth 0.25t.
    centre = SphericalCurve(polar=ScalarCurve.constant(np.pi - np.pi / 5), azimuth=ScalarCurve(slope=0.25))
    angle = np.pi / 5 - np.pi / 6
    q0 = np.array([-np.sin(angle), 0.0, np.cos(angle)])
    return Scenario(
        "paper-moving", "S2", _s2_cones(centre), _s2_reference(), q0, np.zeros(3), 48.0, ACTION_LIMITS["S2"], _S2_GAINS
    )


def _so3_static(rng) -> Scenario:
    regions = (SafetyRegion(RotationCurve.constant(np.eye(3)), ScalarCurve.constant(0.75)),)
    reference = RotationCurve.constant(so3.exp(np.array([0.5, 1.5, 0.0])))
    return Scenario(
        "paper-static", "SO3", regions, reference, np.eye(3), np.zeros(3), 10.0, ACTION_LIMITS["SO3"], _SO3_GAINS
    )


def _so3_moving(rng) -> Scenario:
    w = np.array([0.5, 0.0, np.sqrt(3.0) / 2.0])  # unit vector, so R_c = exp(t hat(w)) turns at 1 rad/s
    centre = RotationCurve(angle=ScalarCurve(slope=1.0), axis=w)
    regions = (
        SafetyRegion(centre, ScalarCurve(offset=0.8, amplitude=0.4, frequency=2.0, phase=_HALF_PI), keep_out=True),
    )
    reference = RotationCurve.constant(np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]))
    return Scenario(
        "paper-moving",
        "SO3",
        regions,
        reference,
        so3.exp(np.array([0.0, 2.2, 0.0])),
        np.zeros(3),
        20.0,
        ACTION_LIMITS["SO3"],
        _SO3_GAINS,
    )


# ----------------------------------------------------------------------------- random scenarios
def _random_rotation(rng) -> np.ndarray:
    return so3.exp(rng.normal(size=3) * rng.uniform(0, np.pi) / np.sqrt(3))


def _unit(rng) -> np.ndarray:
    x = rng.normal(size=3)
    return x / np.linalg.norm(x)


def _r3_random_parts(rng):
    r_in = rng.uniform(2.5, 3.5)
    keep_in = SafetyRegion(
        HarmonicPoint.constant(rng.uniform(-0.3, 0.3, 3)),
        ScalarCurve(offset=r_in**2, amplitude=rng.uniform(0, 0.5), frequency=rng.uniform(0.1, 0.5)),
    )

    def obstacle():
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

    def initial():
        return rng.uniform(-1.0, 1.0, 3) * r_in

    return keep_in, obstacle, reference, initial, _R3_GAINS


def _s2_random_parts(rng):
    frame = _random_rotation(rng)
    cap = rng.uniform(np.pi / 4, np.pi / 2)  # angular radius of the keep-in cap
    keep_in = SafetyRegion(
        SphericalCurve(polar=ScalarCurve(), frame=frame),
        ScalarCurve(offset=1.0 - np.cos(cap), amplitude=rng.uniform(0, 0.05), frequency=rng.uniform(0.1, 0.5)),
    )

    def obstacle():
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

    def initial():
        return (
            SphericalCurve(
                polar=ScalarCurve.constant(rng.uniform(0, cap)),
                azimuth=ScalarCurve.constant(rng.uniform(0, 2 * np.pi)),
                frame=frame,
            )
            .sample(0.0)
            .value
        )

    return keep_in, obstacle, reference, initial, _S2_GAINS


def _so3_random_parts(rng):
    centre = _random_rotation(rng)
    b_in = rng.uniform(0.6, 1.0)
    keep_in = SafetyRegion(
        RotationCurve.constant(centre),
        ScalarCurve(offset=b_in, amplitude=rng.uniform(0, 0.1), frequency=rng.uniform(0.1, 0.5)),
    )

    def near_centre(max_angle):
        return centre @ so3.exp(_unit(rng) * rng.uniform(0, max_angle))

    def obstacle():
        return SafetyRegion(
            RotationCurve(angle=ScalarCurve(slope=rng.uniform(-0.4, 0.4)), axis=_unit(rng), initial=near_centre(1.0)),
            ScalarCurve.constant(rng.uniform(0.03, 0.1)),
            keep_out=True,
        )

    reference = RotationCurve(
        angle=ScalarCurve(amplitude=rng.uniform(0.5, 1.5), frequency=rng.uniform(0.3, 1.0)),
        axis=_unit(rng),
        initial=near_centre(1.0),
    )

    def initial():
        return near_centre(1.2)

    return keep_in, obstacle, reference, initial, _SO3_GAINS


_RANDOM_PARTS = {"R3": _r3_random_parts, "S2": _s2_random_parts, "SO3": _so3_random_parts}
_RANDOM_HORIZON = 20.0
# Clearance (a distance: m on R³, rad on S² and SO(3)) every obstacle keeps from the keep-in
# boundary and from the other obstacles, checked every _CHECK_STEP seconds.
_CLEARANCE = {"R3": 0.5, "S2": 0.15, "SO3": 0.2}
_CHECK_STEP = 0.1
_OBSTACLE_DRAWS = 20


def _strictly_safe(system: ManifoldSystem, regions, q, v, gamma: float) -> bool:
    for region in regions:
        c = region.centre.sample(0.0)
        b = region.radius.sample(0.0)
        kin = system.error_kinematics(q, v, c)
        g = region.sign * (b.value - kin.psi)
        g_dot = region.sign * (b.rate - kin.psi_dot)
        if g < _INITIAL_MARGIN * b.value or gamma * g + g_dot <= 0.0:
            return False
    return True


class _RegionTrack:
    """A region's centre and radius (a distance) on a time grid over the horizon, for the checks."""

    def __init__(self, system: ManifoldSystem, region: SafetyRegion, times: np.ndarray) -> None:
        self.centres = np.array([region.centre.sample(t).value for t in times])
        self.radii = system.psi_to_distance(np.array([region.radius.sample(t).value for t in times]))
        # Largest move of the centre between grid points: the checks' allowance for the gaps.
        steps = system.psi_to_distance(system.psi(self.centres[1:], self.centres[:-1]))
        self.step = float(np.max(steps, initial=0.0))


def _clear_of(system: ManifoldSystem, candidate: _RegionTrack, keep_in: _RegionTrack, others, clearance: float) -> bool:
    """The candidate keep-out region stays ``clearance`` inside the keep-in boundary and
    ``clearance`` away from every other obstacle, at every time of the grid (module docstring)."""
    inside = system.psi_to_distance(system.psi(candidate.centres, keep_in.centres)) + candidate.radii
    if np.any(inside + clearance + candidate.step + keep_in.step > keep_in.radii):
        return False
    for other in others:
        apart = system.psi_to_distance(system.psi(candidate.centres, other.centres))
        if np.any(apart - candidate.radii - other.radii < clearance + candidate.step + other.step):
            return False
    return True


def _random(system: ManifoldSystem, rng: np.random.Generator) -> Scenario:
    keep_in, obstacle, reference, initial, gains = _RANDOM_PARTS[system.manifold](rng)
    smallest_free = system.region_measure(keep_in.radius.bounds(_RANDOM_HORIZON)[0])
    times = np.arange(0.0, _RANDOM_HORIZON + _CHECK_STEP, _CHECK_STEP)
    keep_in_track = _RegionTrack(system, keep_in, times)
    obstacles, tracks = [], []
    for _ in range(rng.integers(0, 3)):
        for _ in range(_OBSTACLE_DRAWS):
            candidate = obstacle()
            largest = sum(system.region_measure(o.radius.bounds(_RANDOM_HORIZON)[1]) for o in (*obstacles, candidate))
            track = _RegionTrack(system, candidate, times)
            # Free space non-empty at all times, and no pocket of it can close (module docstring).
            if 2.0 * largest < smallest_free and _clear_of(
                system, track, keep_in_track, tracks, _CLEARANCE[system.manifold]
            ):
                obstacles.append(candidate)
                tracks.append(track)
                break
    regions = (keep_in, *obstacles)
    v0 = np.zeros(3)
    for _ in range(_MAX_DRAWS):
        q0 = initial()
        if _strictly_safe(system, regions, q0, v0, gains.gamma):
            return Scenario(
                "random",
                system.manifold,
                regions,
                reference,
                q0,
                v0,
                _RANDOM_HORIZON,
                ACTION_LIMITS[system.manifold],
                gains,
            )
    # The keep-in region holds over half of the initial-state box and obstacles are small, so
    # this is not reached in practice; if it is, the generator's ranges are wrong.
    raise RuntimeError(f"no strictly safe initial state found in {_MAX_DRAWS} draws")


_PAPER: dict[tuple[str, str], Callable] = {
    ("R3", "paper-static"): _r3_static,
    ("R3", "paper-moving"): _r3_moving,
    ("S2", "paper-static"): _s2_static,
    ("S2", "paper-moving"): _s2_moving,
    ("SO3", "paper-static"): _so3_static,
    ("SO3", "paper-moving"): _so3_moving,
}


def make_scenario(system: ManifoldSystem, name: str, rng: np.random.Generator) -> Scenario:
    """Build scenario ``name`` (one of :data:`SCENARIO_NAMES`) for ``system``; random ones use ``rng``."""
    if name == "random":
        return _random(system, rng)
    try:
        return _PAPER[(system.manifold, name)](rng)
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}, expected one of {SCENARIO_NAMES}") from None
