"""Scenarios: the safety regions, reference, initial state, horizon and input limit of an episode.

Each env's scenarios are one :class:`ScenarioFamily`, defined in this package's file for its
system (``point_mass_3d.py``, ``spherical_pendulum.py``, ``pendulum_3d.py``, ``free_flyer.py``):
its named scenarios (the paper's two for the paper's systems, docs/theory/scenarios.md:
constraints, reference, initial state, horizon, and the gains that reproduce the paper, kept
there so that controllers and reports read them from one place; ``"inspection"`` for the free
flyer), the parts a random scenario is drawn from, the action limit and the clearance.  This
module holds what every family shares: :class:`Gains`, :class:`Scenario`, and the random draw
(:meth:`ScenarioFamily.make` with ``"random"``), which from a generator builds

* one keep-in region (a ball, cap or attitude ball, possibly breathing) and up to
  ``max_obstacles`` (2, 3 for the free flyer) small moving keep-out regions;
* regions of a system with several configuration errors (``ManifoldSystem.error_kind``: a free
  flyer's position and attitude) are checked against the regions of their own kind only: the
  safe set is then a product of one safe set per kind, non-empty when each factor is;
* **free space is never empty**: the measure of the keep-in region at its smallest radius (for
  an obstacle of another kind than the keep-in, the measure of that kind's whole space) exceeds
  twice the total measure of the keep-out regions of that kind at their largest radii, so at
  every time the safe set has positive measure (``ErrorKind.measure``);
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
an action of norm-∞ 1 maps to, per component: one number for every input, or one per input (the
free flyer's 30 N per force axis and 4 N·m per torque axis).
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
    "check_scenario",
    "random_direction",
    "random_rotation",
    "validated_action_limit",
]

#: The paper's two scenarios, which the paper's systems' families define, and the names their
#: envs accept; another family names its own (``ScenarioFamily.names``).
PAPER_SCENARIOS = ("paper-static", "paper-moving")
SCENARIO_NAMES = (*PAPER_SCENARIOS, "random")

# Minimum initial constraint value of a random scenario, relative to the region's radius b.
_INITIAL_MARGIN = 0.1
_MAX_DRAWS = 1000


def validated_action_limit(limit, name: str = "action_limit") -> float | np.ndarray:
    """A positive finite input bound: a float, or a read-only float array of one bound per
    input.  A ValueError names anything else."""
    bounds = np.array(limit, dtype=float) if not isinstance(limit, (bool, np.bool_)) else np.array(np.nan)
    if bounds.ndim > 1 or bounds.size == 0 or not (np.all(np.isfinite(bounds)) and np.all(bounds > 0)):
        raise ValueError(f"{name} must be positive and finite (a number, or one per input), got {limit!r}")
    if bounds.ndim == 0:
        return float(bounds)
    bounds.setflags(write=False)
    return bounds


@dataclass(frozen=True)
class Gains:
    """Controller gains of a scenario (docs/theory/scenarios.md; CLF α, ε, η; CBF γ, μ; QP λ; PD k_p, k_d).

    ``kp`` and ``kd`` are one number, or a tuple of one gain per velocity coordinate (the free
    flyer's position and attitude gains)."""

    alpha: float
    epsilon: float
    gamma: float
    mu: float
    kp: float | tuple[float, ...]
    kd: float | tuple[float, ...]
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
    action_limit: float | np.ndarray
    gains: Gains

    def __post_init__(self) -> None:
        if len(self.regions) < 1:
            raise ValueError("a scenario needs at least 1 safety region, got 0")
        if not (np.isfinite(self.horizon) and self.horizon > 0):
            raise ValueError(f"horizon must be positive and finite, got {self.horizon}")
        object.__setattr__(self, "action_limit", validated_action_limit(self.action_limit))
        for i, region in enumerate(self.regions):
            smallest = _smallest_radius(region.radius, self.horizon)
            if not smallest > 0:
                raise ValueError(
                    f"region {i} ({_side(region)}) has a radius that reaches {smallest:.3g} within the horizon "
                    f"{self.horizon:g} s; a region's radius must stay positive"
                )


def _side(region: SafetyRegion) -> str:
    return "keep-out" if region.keep_out else "keep-in"


# Grid of the checks of a scenario's curves over its horizon (check_scenario), in seconds.
_GRID_STEP = 0.01


def _smallest_radius(radius, horizon: float) -> float:
    """A lower bound of the radius curve on [0, horizon] that is positive iff the curve is
    (up to the grid's resolution): its exact bound where it has no slope, else the least value on
    a grid less the most the curve can fall between grid points."""
    low, _ = radius.bounds(horizon)
    if low > 0 or radius.slope == 0.0:
        return low
    times = np.arange(0.0, horizon + _GRID_STEP, _GRID_STEP)
    fall = (abs(radius.slope) + abs(radius.amplitude) * abs(radius.frequency)) * _GRID_STEP
    return float(np.min(radius.values(times))) - fall


def check_scenario(system: ManifoldSystem, scenario: Scenario) -> None:
    """ValueError, naming the region, unless ``scenario`` is one the shield can keep safe on
    ``system``: every region's centre, and the reference, a curve of the kind its error kind
    measures (a rotation for an attitude region, a point for a position region, a configuration
    of the system's manifold for its own error), on the manifold over the horizon (checked every
    10 ms); the start strictly inside the safe set (every g_i > 0, and h_i = γ g_i + ġ_i > 0
    with the scenario's γ, so that the shield's own safe set holds it); and no keep-in region that
    a keep-out region of its error kind swallows at some time of the horizon (the safe set
    would be empty)."""
    times = np.arange(0.0, scenario.horizon + _GRID_STEP, _GRID_STEP)
    still = np.zeros(system.velocity_dim)
    own = system.error_kind(0)

    def on_manifold(curve, kind, what: str) -> None:
        shape = np.shape(curve.sample(0.0).value)
        if shape != kind.centre_shape:
            raise ValueError(
                f"{what} must be a curve of {kind.name} values of shape {kind.centre_shape}, "
                f"got values of shape {shape}"
            )
        values = curve.values(times)
        configurations = values if kind.embed is None else kind.embed(values)
        drift = float(np.max(system.manifold_drift(configurations, np.broadcast_to(still, (len(times), len(still))))))
        if not drift <= 1e-9:
            raise ValueError(f"{what} leaves the {kind.name} manifold (by {drift:.3g}) within the horizon")

    on_manifold(scenario.reference, own, "the reference")
    for i, region in enumerate(scenario.regions):
        kind = system.error_kind(region.error)
        named = f"region {i} ({_side(region)}, error kind {region.error}: {kind.name})'s centre"
        on_manifold(region.centre, kind, named)
    tracks = [_RegionTrack(system, region, times) for region in scenario.regions]
    for i, (keep_in, inner) in enumerate(zip(scenario.regions, tracks)):
        if keep_in.keep_out:
            continue
        for j, (keep_out, outer) in enumerate(zip(scenario.regions, tracks)):
            if not keep_out.keep_out or keep_out.error != keep_in.error:
                continue
            apart = system.error_kind(keep_in.error).distance(
                _centre_psi(system, keep_in.error, inner.centres, outer.centres)
            )
            swallowed = apart + inner.radii <= outer.radii
            if np.any(swallowed):
                t = times[np.argmax(swallowed)]
                raise ValueError(
                    f"keep-out region {j} swallows keep-in region {i} at t = {t:.2f} s: no state is safe then"
                )
    q, v, gamma = scenario.initial_configuration, scenario.initial_velocity, scenario.gains.gamma
    for i, region in enumerate(scenario.regions):
        c, b = region.centre.sample(0.0), region.radius.sample(0.0)
        kin = system.error_kinematics(q, v, c, region.error)
        g = region.sign * (b.value - kin.psi)
        h = gamma * g + region.sign * (b.rate - kin.psi_dot)
        if not (g > 0 and h > 0):
            raise ValueError(
                f"the start is not strictly inside region {i} ({_side(region)}): g = {float(g):.3g}, "
                f"h = gamma*g + dg/dt = {float(h):.3g}; both must be positive"
            )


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
        action_limit: physical input per unit action, the same in every scenario (one number,
            or one per input).
        paper: a builder per named scenario: :data:`PAPER_SCENARIOS` for the paper's systems,
            ``"inspection"`` for the free flyer (any names but ``"random"``).
        random_parts: draws the parts of one random scenario from a generator.
        clearance: the distance every random obstacle keeps from the keep-in boundary and from
            the other obstacles (m on R³, rad on S² and SO(3); per error kind, the distance of
            that kind: ``ErrorKind.distance``).
        baseline_min_g: per named scenario, the min g that the CLF min-norm and PD baselines
            reach in an independent implementation (RK4, 1 ms), as text; ``geocbf reproduce``
            prints it next to its own.
        max_obstacles: the most keep-out regions a random scenario draws (0 to this many).
    """

    manifold: str
    gains: Gains
    action_limit: float | np.ndarray
    paper: Mapping[str, Callable[[], Scenario]]
    random_parts: Callable[[np.random.Generator], RandomParts]
    clearance: float
    baseline_min_g: Mapping[str, str] = field(default_factory=dict)
    max_obstacles: int = 2

    def __post_init__(self) -> None:
        if not self.paper or "random" in self.paper:
            raise ValueError(
                f"a family names at least one fixed scenario, none called 'random', got {sorted(self.paper)}"
            )
        object.__setattr__(self, "action_limit", validated_action_limit(self.action_limit))

    @property
    def names(self) -> tuple[str, ...]:
        """The scenario names an env of this family accepts: the fixed ones, then ``"random"``."""
        return (*self.paper, "random")

    def make(self, system: ManifoldSystem, name: str, rng: np.random.Generator | None) -> Scenario:
        """Scenario ``name`` (one of :attr:`names`) for ``system``; a random one is drawn from
        ``rng``."""
        if name == "random":
            return _random(system, self, rng)
        try:
            return self.paper[name]()
        except KeyError:
            raise ValueError(f"unknown scenario {name!r}, expected one of {self.names}") from None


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
        kin = system.error_kinematics(q, v, c, region.error)
        g = region.sign * (b.value - kin.psi)
        g_dot = region.sign * (b.rate - kin.psi_dot)
        if g < _INITIAL_MARGIN * b.value or gamma * g + g_dot <= 0.0:
            return False
    return True


class _RegionTrack:
    """A region's centre and radius (a distance of its error kind) on a time grid over the
    horizon, for the checks."""

    def __init__(self, system: ManifoldSystem, region: SafetyRegion, times: np.ndarray) -> None:
        self.kind = region.error
        kind = system.error_kind(region.error)
        self.centres = region.centre.values(times)
        self.radii = kind.distance(region.radius.values(times))
        # Largest move of the centre between grid points: the checks' allowance for the gaps.
        steps = kind.distance(_centre_psi(system, self.kind, self.centres[1:], self.centres[:-1]))
        self.step = float(np.max(steps, initial=0.0))


def _centre_psi(system: ManifoldSystem, kind: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Ψ of error kind ``kind`` between two centres of that kind: Ψ(q, c) at a configuration q
    whose part of that kind is ``a`` (the other parts are the identity, which Ψ ignores)."""
    if kind == 0:
        return system.psi(a, b)
    return system.psi(system.error_kind(kind).embed(a), b, kind)


def _clear_of(system: ManifoldSystem, candidate: _RegionTrack, keep_in: _RegionTrack, others, clearance: float) -> bool:
    """The candidate keep-out region stays ``clearance`` inside the keep-in boundary (if of the
    keep-in's kind) and ``clearance`` away from every other obstacle of its kind, at every time
    of the grid (module docstring)."""
    distance = system.error_kind(candidate.kind).distance
    if candidate.kind == keep_in.kind:
        inside = distance(_centre_psi(system, candidate.kind, candidate.centres, keep_in.centres)) + candidate.radii
        if np.any(inside + clearance + candidate.step + keep_in.step > keep_in.radii):
            return False
    for other in others:
        if other.kind != candidate.kind:
            continue
        apart = distance(_centre_psi(system, candidate.kind, candidate.centres, other.centres))
        if np.any(apart - candidate.radii - other.radii < clearance + candidate.step + other.step):
            return False
    return True


def _free_measure(system: ManifoldSystem, keep_in: SafetyRegion, kind: int) -> float:
    """The smallest measure of the safe set of error kind ``kind`` before obstacles: the
    keep-in region at its smallest radius, or, for another kind, that kind's whole space."""
    if kind == keep_in.error:
        return system.error_kind(kind).measure(keep_in.radius.bounds(_RANDOM_HORIZON)[0])
    whole = system.error_kind(kind).whole
    return np.inf if whole is None else system.error_kind(kind).measure(whole)


def _random(system: ManifoldSystem, family: ScenarioFamily, rng: np.random.Generator) -> Scenario:
    keep_in, obstacle, reference, initial = family.random_parts(rng)
    gains = family.gains
    times = np.arange(0.0, _RANDOM_HORIZON + _CHECK_STEP, _CHECK_STEP)
    keep_in_track = _RegionTrack(system, keep_in, times)
    obstacles, tracks = [], []
    for _ in range(rng.integers(0, family.max_obstacles + 1)):
        for _ in range(_OBSTACLE_DRAWS):
            candidate = obstacle()
            kind = system.error_kind(candidate.error)
            same_kind = [o for o in (*obstacles, candidate) if o.error == candidate.error]
            largest = sum(kind.measure(o.radius.bounds(_RANDOM_HORIZON)[1]) for o in same_kind)
            track = _RegionTrack(system, candidate, times)
            # Free space non-empty at all times, and no pocket of it can close (module docstring).
            free = _free_measure(system, keep_in, candidate.error)
            if 2.0 * largest < free and _clear_of(system, track, keep_in_track, tracks, family.clearance):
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
