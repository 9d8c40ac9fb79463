"""Scenarios: the safety regions, reference, initial state, horizon and input limit of an episode.

Each env's scenarios are one :class:`ScenarioFamily`, defined in this package's file for its
system (``point_mass_3d.py``, ``spherical_pendulum.py``, ``pendulum_3d.py``): the paper's two
scenarios (docs/theory/scenarios.md: constraints, reference, initial state, horizon, and the gains
that reproduce the paper, kept there so that controllers and reports read them from one place),
the parts a random scenario is drawn from, the action limit and the clearance.  This module holds
what every family shares: :class:`Gains`, :class:`Scenario`, and the random draw
(:meth:`ScenarioFamily.make` with ``"random"``), which from a generator builds

* one keep-in region (a ball, cap or attitude ball, possibly breathing) and 0–2 small moving
  keep-out regions, so 1–3 regions in all;
* **free space is never empty**: the measure of the keep-in region at its smallest radius
  exceeds twice the total measure of the keep-out regions at their largest radii, so at every
  time the safe set has positive measure (``ManifoldSystem.region_measure``);
* **the initial state is strictly safe**: it is rejection-sampled (at rest) until every
  g_i ≥ ``_INITIAL_MARGIN`` and every h_i = γ g_i + ġ_i > 0 with the scenario's default γ;
* **every random scenario is safely controllable**: each obstacle stays the family's
  ``clearance`` (a distance on the manifold) inside the keep-in boundary and away from every
  other obstacle at all times (checked on a 0.1 s grid, with the centres' largest move between
  grid points added to the clearance).  So no pocket of the safe set ever closes around the
  body: a shielded body squeezed between a moving obstacle and the boundary (seen before this
  rule, with an adversarial policy on S²) cannot happen.  Each family's obstacles also move
  slower than its input limit can accelerate the body away (its file says by how much);
* a reference that wanders in and out of the keep-in region and through obstacles, so that a
  tracking controller without a safety filter does violate.

A family's ``action_limit`` is the physical input (a force, a normalised input, a torque) that
an action of norm-∞ 1 maps to, per component.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from geocbf_gym.geometry import so3
from geocbf_gym.systems import ManifoldSystem, MovingPoint, SafetyRegion

__all__ = [
    "PAPER_SCENARIOS",
    "SCENARIO_NAMES",
    "Gains",
    "RandomParts",
    "Scenario",
    "ScenarioFamily",
    "random_direction",
    "random_rotation",
]

#: The paper's two scenarios, which every family defines, and the names an env accepts.
PAPER_SCENARIOS = ("paper-static", "paper-moving")
SCENARIO_NAMES = (*PAPER_SCENARIOS, "random")

# Minimum initial constraint value of a random scenario, relative to the region's radius b.
_INITIAL_MARGIN = 0.1
_MAX_DRAWS = 1000


@dataclass(frozen=True)
class Gains:
    """Controller gains of a scenario (docs/theory/scenarios.md; CLF α, ε, η; CBF γ, μ; QP λ; PD k_p, k_d)."""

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


class RandomParts(NamedTuple):
    """What one random scenario is drawn from (module docstring): the keep-in region, a
    function drawing a candidate obstacle, the reference, and a function drawing a candidate
    initial configuration (both functions draw from the generator the parts were made with)."""

    keep_in: SafetyRegion
    obstacle: Callable[[], SafetyRegion]
    reference: MovingPoint
    initial: Callable[[], np.ndarray]


@dataclass(frozen=True)
class ScenarioFamily:
    """The scenarios of one system (module docstring).

    Attributes:
        manifold: the system's manifold name (a scenario records it; an env checks it).
        gains: the controller gains of every scenario of the family (known before any draw).
        action_limit: physical input per unit action, the same in every scenario.
        paper: a builder per name of :data:`PAPER_SCENARIOS`.
        random_parts: draws the parts of one random scenario from a generator.
        clearance: the distance every random obstacle keeps from the keep-in boundary and from
            the other obstacles (m on R³, rad on S² and SO(3)).
        baseline_min_g: per paper scenario, the min g that the CLF min-norm and PD baselines
            reach in an independent implementation (RK4, 1 ms), as text; ``geocbf reproduce``
            prints it next to its own.
    """

    manifold: str
    gains: Gains
    action_limit: float
    paper: Mapping[str, Callable[[], Scenario]]
    random_parts: Callable[[np.random.Generator], RandomParts]
    clearance: float
    baseline_min_g: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if set(self.paper) != set(PAPER_SCENARIOS):
            raise ValueError(f"a family defines the scenarios {PAPER_SCENARIOS}, got {sorted(self.paper)}")

    def make(self, system: ManifoldSystem, name: str, rng: np.random.Generator | None) -> Scenario:
        """Scenario ``name`` (one of :data:`SCENARIO_NAMES`) for ``system``; a random one is
        drawn from ``rng``."""
        if name == "random":
            return _random(system, self, rng)
        try:
            return self.paper[name]()
        except KeyError:
            raise ValueError(f"unknown scenario {name!r}, expected one of {SCENARIO_NAMES}") from None


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A random rotation exp(w), w a normal vector scaled to an angle drawn from [0, π) (spread
    over all attitudes, denser near the identity): the frames of random scenarios."""
    return so3.exp(rng.normal(size=3) * rng.uniform(0, np.pi) / np.sqrt(3))


def random_direction(rng: np.random.Generator) -> np.ndarray:
    """A uniformly distributed unit vector."""
    x = rng.normal(size=3)
    return x / np.linalg.norm(x)


_RANDOM_HORIZON = 20.0
# The obstacles' clearance is checked every _CHECK_STEP seconds.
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
        self.centres = region.centre.values(times)
        self.radii = system.psi_to_distance(region.radius.values(times))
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


def _random(system: ManifoldSystem, family: ScenarioFamily, rng: np.random.Generator) -> Scenario:
    keep_in, obstacle, reference, initial = family.random_parts(rng)
    gains = family.gains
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
            if 2.0 * largest < smallest_free and _clear_of(system, track, keep_in_track, tracks, family.clearance):
                obstacles.append(candidate)
                tracks.append(track)
                break
    regions = (keep_in, *obstacles)
    v0 = np.zeros(system.velocity_dim)
    for _ in range(_MAX_DRAWS):
        q0 = initial()
        if _strictly_safe(system, regions, q0, v0, gains.gamma):
            return Scenario(
                "random", family.manifold, regions, reference, q0, v0, _RANDOM_HORIZON, family.action_limit, gains
            )
    # The keep-in region holds over half of the initial-state box and obstacles are small, so
    # this is not reached in practice; if it is, the generator's ranges are wrong.
    raise RuntimeError(f"no strictly safe initial state found in {_MAX_DRAWS} draws")
