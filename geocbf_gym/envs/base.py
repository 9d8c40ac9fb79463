"""The environment construction shared by the three systems.

:class:`ManifoldSafetyEnv` is a thin Gymnasium adapter around a
:class:`~geocbf_gym.systems.ManifoldSystem` and a :class:`~geocbf_gym.envs.scenarios.Scenario`;
each env file only chooses the system, its scenario family (``envs/scenarios/<env>.py``) and
how its scene is drawn (``view``), and documents the env.

One control period Δ (``control_period``, default 0.02 s) holds the action fixed (zero-order
hold) and integrates ``substeps`` RK4 steps of Δ/substeps, more when the body turns
fast: the count comes from a bound on the angular speed the held input can reach *within* the
period (``ManifoldSystem.substeps_for``), so no substep turns the body by more than
``MAX_TURN_PER_SUBSTEP`` = 0.1 rad.  The constraints are checked after every substep, which is
the resolution at which violations are counted.

**Never wrong silently.**  A period that would need more than ``MAX_SUBSTEPS`` = 1000 substeps
raises :class:`~geocbf_gym.systems.IntegrationError` before integrating (within microseconds),
and so does a step whose state or constraint values come out non-finite, or whose state leaves
``STATE_BOUND`` = 1e18 (``systems/kernels.py``: below it every entry of the float32 observation
is finite); the state, time and RNG are then those before the call.
``reset(options={"state": ...})`` rejects a state beyond that bound and one that a period under
the largest input could not integrate (on SO(3) |Ω| must stay below about 5000 rad/s at
Δ = 20 ms; R³ steps exactly at any speed), and a state on the unsafe side of a region of the
episode's scenario (some g_i < 0 at t = 0) unless ``options["allow_unsafe"]`` is True (the
reset's ``info["g"]`` then shows the negative values).  Every rejected call (bad action,
seed, option or state) leaves the env exactly as it was.  Stepping after the episode ended
(``terminated`` or ``truncated``) raises :class:`gymnasium.error.ResetNeeded`.

Observation (float32, the same layout for every scenario of an env, so an agent trained on
random scenarios can be evaluated on the paper's):

================================  ===============================================================
slice                             content
================================  ===============================================================
state                             q (R³, S²: 3; SO(3): R row-major, 9; SE(3): the 4×4 pose, 16)
                                  and v (q̇ or Ω, 3; (v, Ω), 6)
reference                         q_d(t) and its rate (q̇_d, or Ω_d for SO(3))
tracking errors                   Ψ(q, q_d), e_q = d₁Ψ, e_v (nv each): the geometric errors the
                                  CLF is built from, so a learner need not derive them
per region slot (``max_regions``  centre c_i(t) and its rate (zero-padded to the sizes of q and
slots: 3, 4 for the free flyer)   v: a free flyer's position centre has 3 and 3), b_i, ḃ_i, s_i,
                                  active flag (1/0), g_i
time                              t / horizon
================================  ===============================================================

Unused region slots are zero in the observation (active flag 0, g shown as 0 so that every entry
is finite for a learner).  Reward per step:
``−(Ψ(q, q_d) + 0.1 |e_v|² + 0.01 |a|²) · Δ`` at the end of the step, with a the action in
[−1, 1]ᵐ: a tracking cost integrated over time, so episode returns are comparable across
control periods.  Safety is not in the reward; it is reported in ``info`` (safe-RL convention:
``info["cost"]``) and enforced by the shield.

``info["g"]`` and ``info["g_min"]`` hold one value per region slot: always ``max_regions``
entries in every scenario (3; 4 for the free flyer), region i in slot i and +inf in the slots the scenario does not use
(a region that is not there cannot be violated; the observation's active flags say which), so
that the infos of any scenarios batch into one array (gymnasium's SyncVectorEnv, the native
vector envs) and their minimum is still the binding constraint.

**A plant that differs from the model** (``envs/disturbances.py``): ``disturbance`` adds a
bounded input disturbance, reported in ``info["disturbance"]``, and ``model_scale`` makes the
plant's mass and inertia s times the model's; the kernels integrate the model under
(u + d)/s (``kernels.advance``).  Both leave the env bit for bit as it was when nominal.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded

from geocbf_gym.envs import rendering  # matplotlib itself is imported only when drawing
from geocbf_gym.envs.disturbances import DISTURBANCE_STREAM, Disturbance
from geocbf_gym.envs.scenarios import SCENARIO_NAMES, Gains, Scenario, ScenarioFamily, check_scenario
from geocbf_gym.systems import MAX_SUBSTEPS, IntegrationError, ManifoldSystem, kernels
from geocbf_gym.systems.regions import region_rows

__all__ = [
    "TRACKING_WEIGHTS",
    "EnvKernels",
    "ManifoldSafetyEnv",
    "validated_action_array",
    "validated_flag",
    "validated_period",
    "validated_scale",
]

#: Weights of Ψ, |e_v|² and |a|² in the reward (module docstring).
TRACKING_WEIGHTS = np.array([1.0, 0.1, 0.01])


def validated_period(name: str, value) -> float:
    """A positive finite number of seconds as a float; numpy scalars are numbers, bools are not."""
    number = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
    if not (number and np.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number of seconds, got {value!r}")
    return float(value)


def validated_scale(value) -> float:
    """``model_scale`` as a positive finite float, or a ValueError (``envs/disturbances.py``)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise ValueError(f"model_scale must be a positive finite number, got {value!r}")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"model_scale must be a positive finite number, got {value!r}")
    return float(value)


def validated_flag(name: str, value) -> bool:
    """A bool (Python or numpy); anything else (a string such as "no", a number) is a mistake."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be a bool, got {value!r} of type {type(value).__name__}")
    return bool(value)


def validated_action_array(action, shape: tuple[int, ...], what: str = "action") -> np.ndarray:
    """``action`` as a float array of ``shape``, finite, from a real numeric (integer or float) input.

    Complex (the imaginary part would be dropped), boolean, string and object inputs are rejected."""
    if isinstance(action, np.ndarray) and action.dtype.kind == "f" and action.shape == shape:
        # The common case (a policy's float actions), checked in one sum (Python's for a vector,
        # numpy's for a batch): a NaN or inf makes it non-finite, and so may an overflow of large
        # finite entries, which the full check below then accepts.
        a = action.astype(float)
        if math.isfinite(sum(a.tolist()) if a.ndim == 1 else a.sum()):
            return a
    try:
        if action is None:  # np.asarray would make an object array
            raise TypeError
        raw = np.asarray(action)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be a real numeric array of shape {shape}, got {action!r}") from exc
    if raw.dtype.kind not in "iuf":
        raise ValueError(f"{what} must be a real numeric array of shape {shape}, got dtype {raw.dtype} ({action!r})")
    if raw.shape != shape:
        raise ValueError(f"{what} must have shape {shape}, got {raw.shape}")
    a = raw.astype(float)
    if not np.all(np.isfinite(a)):
        if a.ndim == 2:  # a batch (vector env): name the sub-envs
            bad = ~np.all(np.isfinite(a), axis=1)
            raise ValueError(f"{what} must be finite; sub-envs {np.flatnonzero(bad).tolist()} got {a[bad].tolist()}")
        raise ValueError(f"{what} must be finite, got {a}")
    return a


# gymnasium.Env's generator and its seed (instance attributes once set): what a refused reset puts back.
_GENERATOR_ATTRIBUTES = ("_np_random", "_np_random_seed")


class EnvKernels:
    """The compiled step of N envs of one system (``systems/kernels.py``), with the arrays the
    kernels read and write: the single env holds one of N = 1, the vector env one of N.

    Row i of every array is env i: ``X`` (N, state_size) the flat states, ``regions``
    (N, K, REGION_ROW), ``references`` (N, CURVE_ROW), ``limit`` (N, m) the input bounds,
    ``steps`` (N,) the control periods taken, ``horizon`` (N,), ``times`` (N,) the times last
    observed (the current ones between steps), and the outputs of the last call.

    ``driver`` is None, or, for the duration of a shield's step, the shield's core
    (``shields/core.py``): the env's step then hands its actions to ``driver.step_envs``, which
    solves the QPs and advances the envs with their answers in one compiled call."""

    def __init__(self, system: ManifoldSystem, n: int, slots: int, observation_size: int) -> None:
        self.system = system
        nx, m = system.state_size, system.input_dim
        self.X = np.zeros((n, nx))
        self.U = np.zeros((n, m))
        self.D = np.zeros((n, m))
        self.gain = np.ones(n)
        self.A = np.zeros((n, m))
        self.regions = np.zeros((n, slots, kernels.REGION_ROW))
        self.references = np.zeros((n, kernels.CURVE_ROW))
        self.limit = np.ones((n, m))
        self.steps = np.zeros(n, dtype=np.int64)
        self.horizon = np.ones(n)
        self.stepping = np.ones(n, dtype=np.bool_)
        self.g_min = np.zeros((n, slots))
        self.status = np.zeros(n, dtype=np.int64)
        self.obs = np.zeros((n, observation_size), dtype=np.float32)
        self.g = np.zeros((n, slots))
        self.tracking = np.zeros((n, 2))
        self.reward = np.zeros(n)
        self.times = np.zeros(n)
        self.scratch = kernels.scratch(nx, system.velocity_dim, m)
        self.driver = None
        self._bundle()

    def _bundle(self) -> None:
        """The kernels' view of the arrays: ``arrays`` (``kernels.EnvArrays``, packed into one
        reference by ``kernels.pack``; the rows the kernels only read as read-only views, as
        the shield's are) and the kernels bound to this system, each at its first use (a kernel
        an env never runs is never compiled)."""
        self.arrays = kernels.pack(kernels.EnvArrays(
            self.X, self.U, self.D, self.gain, self.A, self.system.parameters, self.system.velocity_dim,
            kernels.read_only(self.regions),
            kernels.read_only(self.references), self.steps, self.horizon, TRACKING_WEIGHTS, self.stepping,
            self.g_min, self.status, self.times, self.obs, self.g, self.tracking, self.reward, self.scratch,
        ))  # fmt: skip
        self._calls: dict = {}

    def __getstate__(self) -> dict:
        # Native entry points do not pickle, and views would come back as copies: both are made again.
        # A driver is set only during a shield's step.
        return {k: v for k, v in self.__dict__.items() if k not in ("arrays", "_calls", "driver")} | {"driver": None}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bundle()

    def _run(self, kernel, arguments: tuple) -> None:
        call = self._calls.get(kernel)
        if call is None:
            call = self._calls[kernel] = self.system.bound(kernel, *arguments)
        call(*arguments)

    def step(self, period: float, minimum: int) -> None:
        """``kernels.step`` on the arrays: advance the stepping envs in place (only those whose
        ``status`` is ``STEP_OK``), observe every env and compute the rewards."""
        self._run(kernels.step, (self.arrays, float(period), int(minimum)))

    def advance(self, period: float, minimum: int) -> None:
        """``kernels.advance`` on the arrays (no observation)."""
        self._run(kernels.advance, (self.arrays, float(period), int(minimum)))

    def observe(self, period: float) -> None:
        """``kernels.observe`` of every env at its time ``steps · period``."""
        np.multiply(self.steps, period, out=self.times)
        self._run(kernels.observe, (self.arrays,))

    def load(self, i: int, scenario: Scenario, q: np.ndarray, v: np.ndarray) -> None:
        """Env i starts an episode of ``scenario`` at (q, v)."""
        self.X[i] = self.system.flatten_state(q, v)
        self.steps[i] = 0
        self.horizon[i] = scenario.horizon
        self.limit[i] = scenario.action_limit
        self.regions[i] = region_rows(scenario.regions, self.regions.shape[1])
        self.references[i] = scenario.reference.row


class ManifoldSafetyEnv(gym.Env[np.ndarray, np.ndarray]):
    """Gymnasium env for one manifold system under 1–3 (moving) safety regions.

    Subclasses set ``system`` construction (:meth:`_make_system`) and ``default_substeps``.
    ``env.unwrapped`` exposes the model that a shield needs: :attr:`system`, :attr:`scenario`
    (regions with exact time derivatives, reference, gains, action limit), :attr:`time`,
    :attr:`state` (and :attr:`state_flat`), :attr:`control_period`, :attr:`substeps`.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["human", "rgb_array"], "render_fps": 50}
    max_regions: ClassVar[int] = 3
    default_substeps: ClassVar[int] = 2
    #: The env's named scenarios (``envs/scenarios/``); None for an env that only takes a
    #: :class:`Scenario` (as a system defined outside the library may).
    scenario_family: ClassVar[ScenarioFamily | None] = None
    #: How the env's scene is drawn (``envs/rendering.py``); None for an env that does not render.
    view: ClassVar[Any] = None

    def __init__(
        self,
        scenario: str | Scenario | None = None,
        *,
        control_period: float = 0.02,
        substeps: int | None = None,
        terminate_on_violation: bool = False,
        render_mode: str | None = None,
        disturbance: Disturbance | None = None,
        model_scale: float = 1.0,
    ) -> None:
        self.system: ManifoldSystem = self._make_system()
        names = SCENARIO_NAMES if self.scenario_family is None else self.scenario_family.names
        if scenario is None and self.scenario_family is not None:
            scenario = names[0]  # the family's first named scenario: "paper-static", "inspection"
        if isinstance(scenario, Scenario):
            self.validate_scenario(scenario)
            self._scenario_name = "custom"
            self._fixed_scenario: Scenario | None = scenario
        elif isinstance(scenario, str) and scenario in names:
            if self.scenario_family is None:
                raise ValueError(f"{type(self).__name__} has no named scenarios; pass a Scenario")
            self._scenario_name = scenario
            # Named scenarios are fixed: build them once. Random ones are drawn at every reset.
            self._fixed_scenario = (
                None if scenario == "random" else self.scenario_family.make(self.system, scenario, None)
            )
        else:
            raise ValueError(f"unknown scenario {scenario!r}, expected one of {names} or a Scenario")
        control_period = validated_period("control_period", control_period)
        substeps = self.default_substeps if substeps is None else substeps
        integer = isinstance(substeps, (int, np.integer)) and not isinstance(substeps, (bool, np.bool_))
        if not (integer and 1 <= substeps <= MAX_SUBSTEPS):
            raise ValueError(f"substeps must be an integer in [1, MAX_SUBSTEPS={MAX_SUBSTEPS}], got {substeps!r}")
        terminate_on_violation = validated_flag("terminate_on_violation", terminate_on_violation)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        if render_mode is not None and self.view is None:
            raise ValueError(f"{type(self).__name__} has no view to draw with; render_mode must be None")
        if render_mode == "human":
            rendering.require_interactive_backend()
        if "human" in self.metadata["render_modes"] and not rendering.human_mode_available():
            # This machine cannot show a window: the env offers the modes it can draw in.
            drawable = [mode for mode in self.metadata["render_modes"] if mode != "human"]
            self.metadata = {**self.metadata, "render_modes": drawable}
        if disturbance is not None and not isinstance(disturbance, Disturbance):
            raise ValueError(f"disturbance must be None or a Disturbance, got {disturbance!r}")
        self.disturbance = disturbance
        self._disturbance_bound = None if disturbance is None else disturbance.bounds(self.system.input_dim)
        self._disturbance_rng = np.random.default_rng()  # reseeded from a reset's seed (envs/disturbances.py)
        self.model_scale = validated_scale(model_scale)
        self.control_period = control_period
        self.substeps = int(substeps)
        self.dt = self.control_period / self.substeps
        self.terminate_on_violation = terminate_on_violation
        self.render_mode = render_mode

        self.action_space = spaces.Box(-1.0, 1.0, (self.system.input_dim,), np.float32)
        q_size = math.prod(self.system.configuration_shape)
        self.observation_space = self._observation_space(q_size)

        self.scenario: Scenario = self._fixed_scenario  # type: ignore[assignment]  # set at reset for random
        # The compiled step of a batch of one (systems/kernels.py): the vector env runs the same.
        self._core = EnvKernels(self.system, 1, self.max_regions, self.observation_space.shape[0])
        self._core.gain[:] = 1.0 / self.model_scale
        self._was_reset = False
        self._episode_over = False  # terminated or truncated at the last step: only reset() may follow
        self._renderer = None
        self._trace = rendering.Trace()  # what the frames show of the episode (render modes only)

    def validate_scenario(self, scenario: Scenario) -> None:
        """ValueError unless this env can run ``scenario``: its system, at most ``max_regions``
        regions, error kinds the system offers, a start on the manifold, one action bound per
        input if it gives several, and what ``scenarios.check_scenario`` asks (curves of the
        kinds the regions measure, a start strictly inside the safe set, no keep-in region
        swallowed by a keep-out one)."""
        if scenario.manifold != self.system.manifold:
            raise ValueError(f"scenario is for {scenario.manifold}, this env is {self.system.manifold}")
        if len(scenario.regions) > self.max_regions:
            raise ValueError(
                f"{type(self).__name__} has {self.max_regions} region slots; the scenario has {len(scenario.regions)}"
            )
        for region in scenario.regions:
            self.system.error_kind(region.error)
        limit_shape = np.shape(scenario.action_limit)
        if limit_shape not in ((), (self.system.input_dim,)):
            raise ValueError(
                f"action_limit must be one number or one per input ({self.system.input_dim},), got shape {limit_shape}"
            )
        self.system.validate_state(scenario.initial_configuration, scenario.initial_velocity)
        check_scenario(self.system, scenario)

    def _observation_space(self, q_size: int) -> spaces.Box:
        """Bounds per component: ±1 for points of S² and entries of rotations, [0, 1] for the
        active flags, ±1 for s, t/T ≥ 0; the rest is unbounded, written as float32's largest
        value (gymnasium warns on infinite bounds)."""
        big = float(np.finfo(np.float32).max)
        bound = self.system.configuration_bound
        q_bound = big if bound is None else bound
        v = self.system.velocity_dim
        point_low, point_high = [-q_bound] * q_size + [-big] * v, [q_bound] * q_size + [big] * v
        region_low = [*point_low, -big, -big, -1.0, 0.0, -big]  # c, ċ, b, ḃ, s, active, g
        region_high = [*point_high, big, big, 1.0, 1.0, big]
        tracking_low, tracking_high = [0.0] + [-big] * (2 * v), [big] * (1 + 2 * v)  # Ψ ≥ 0, e_q, e_v
        low = point_low * 2 + tracking_low + region_low * self.max_regions + [0.0]
        high = point_high * 2 + tracking_high + region_high * self.max_regions + [big]
        return spaces.Box(np.array(low, np.float32), np.array(high, np.float32), dtype=np.float32)

    # ------------------------------------------------------------------ subclass hooks
    def _make_system(self) -> ManifoldSystem:
        raise NotImplementedError

    # ------------------------------------------------------------------ public model
    @property
    def time(self) -> float:
        """Current time t in seconds."""
        return int(self._core.steps[0]) * self.control_period

    @property
    def disturbance_bound(self) -> np.ndarray | None:
        """The disturbance bound d̄ (m,) of the env's ``disturbance`` (None without one)."""
        return None if self._disturbance_bound is None else self._disturbance_bound.copy()

    @property
    def kernels(self) -> EnvKernels:
        """The env's compiled step and its arrays (a batch of one), which a shield drives
        (``shields/core.py``)."""
        return self._core

    @property
    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the current configuration and velocity ``(q, v)``."""
        self._require_reset()
        return self.system.unflatten_state(self._core.X[0])

    @property
    def state_flat(self) -> np.ndarray:
        """The state as the flat array ``[q (row-major), v]`` (``systems/base.py``), a copy."""
        self._require_reset()
        return self._core.X[0].copy()

    @property
    def tracking_error(self) -> float:
        """Ψ(q, q_d(t)) at the current state: the reward's tracking term (module docstring)."""
        self._require_reset()
        return float(self._core.tracking[0, 0])

    @property
    def action_limit(self) -> float | np.ndarray:
        """Physical input per unit action (N, normalised input or N·m): one number, or one per
        input (the free flyer's force and torque bounds)."""
        return self.scenario.action_limit

    @property
    def scenario_gains(self) -> Gains:
        """The controller gains of this env's scenarios, known before any reset (a shield
        validates its own against them): the fixed scenario's, or those every random scenario of
        the family shares."""
        return (self._fixed_scenario or self.scenario_family).gains

    @property
    def scenario_action_limit(self) -> float | np.ndarray:
        """The action limit of this env's scenarios, known before any reset (as ``scenario_gains``)."""
        return (self._fixed_scenario or self.scenario_family).action_limit

    def episode_scenario(self, rng: np.random.Generator) -> Scenario:
        """The scenario of a new episode: the fixed one, or a random one drawn from ``rng``."""
        return self._fixed_scenario or self.scenario_family.make(self.system, "random", rng)

    def per_region(self, values) -> np.ndarray:
        """Per-region values (g, g_min, a shield's h) as ``info`` reports them: an array of
        ``max_regions`` slots, +inf in the slots the scenario does not use (module docstring)."""
        values = list(values)
        return np.array(values + [np.inf] * (self.max_regions - len(values)), dtype=float)

    def constraint_values(self, q: np.ndarray, t: float) -> np.ndarray:
        """g_i(t, q) for every region of the current scenario, shape (k,)."""
        return np.array([region.g(self.system, q, t) for region in self.scenario.regions])

    # ------------------------------------------------------------------ Gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode.

        ``options={"state": (q, v)}`` starts from a given state (validated: on the manifold, slow
        enough to integrate, module docstring, and on the safe side of every region unless
        ``options["allow_unsafe"]`` is True).  Everything is validated before anything changes: a
        rejected call leaves the state, the scenario and the RNG as they were.
        """
        state, allow_unsafe = self._validated_reset_options(options)
        if isinstance(seed, (bool, np.bool_)):  # an int to Python, never a seed (the vector env agrees)
            raise ValueError(f"seed must be None or a non-negative int, got {seed!r}")
        if isinstance(seed, np.integer):
            seed = int(seed)  # numpy's ints, as the vector env takes them (gymnasium takes Python's only)
        # The scenario is drawn before the start is checked against it: a refused start puts back
        # the generator as it was (a new one if seeded, the same one advanced by the draw otherwise).
        saved = {name: self.__dict__[name] for name in _GENERATOR_ATTRIBUTES if name in self.__dict__}
        generator = saved.get("_np_random")
        generator_state = None if generator is None else generator.bit_generator.state
        super().reset(seed=seed)  # gymnasium validates the seed before replacing the generator
        scenario = self.episode_scenario(self.np_random)
        if state is not None and not allow_unsafe:
            try:
                self.require_safe_start(scenario, state[0])
            except ValueError:
                for name in _GENERATOR_ATTRIBUTES:
                    self.__dict__.pop(name, None)
                self.__dict__.update(saved)
                if generator is not None:
                    generator.bit_generator.state = generator_state
                raise
        q, v = state if state is not None else (scenario.initial_configuration.copy(), scenario.initial_velocity.copy())
        self.scenario = scenario
        core = self._core
        core.load(0, scenario, q, v)
        if seed is not None:
            self._disturbance_rng = np.random.default_rng((seed, DISTURBANCE_STREAM))
        if self.disturbance is not None:
            core.D[0] = self.disturbance.at_reset(self._disturbance_bound, self._disturbance_rng)
        self._was_reset = True
        self._episode_over = False
        self._steps_per_episode = max(1, round(scenario.horizon / self.control_period))
        core.observe(self.control_period)
        if self.render_mode is not None:
            self._trace.start(0.0, q, core.g[0].copy())
        if self.render_mode == "human":
            self.render()
        return core.obs[0].copy(), {"g": core.g[0].copy(), "t": 0.0}

    def _validated_reset_options(self, options) -> tuple[tuple[np.ndarray, np.ndarray] | None, bool]:
        """The start state of ``options`` (None without one) and its ``allow_unsafe`` flag, or a
        ValueError naming the problem."""
        if options is None:
            return None, False
        if not isinstance(options, dict):
            raise TypeError(f"reset options must be a dict or None, got {type(options).__name__}")
        unknown = set(options) - {"state", "allow_unsafe"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}, expected 'state' and 'allow_unsafe'")
        allow_unsafe = validated_flag("options['allow_unsafe']", options.get("allow_unsafe", False))
        if "state" not in options:
            return None, allow_unsafe
        try:
            q, v = options["state"]
        except (TypeError, ValueError):
            raise ValueError("options['state'] must be a pair (q, v) of arrays") from None
        return self.validated_start_state(q, v), allow_unsafe

    def require_safe_start(self, scenario: Scenario, q: np.ndarray) -> None:
        """ValueError, naming the regions, if the configuration ``q`` is on the unsafe side of a
        region of ``scenario`` at t = 0 (some g_i < 0): a start the shield cannot vouch for."""
        unsafe = [(i, float(region.g(self.system, q, 0.0))) for i, region in enumerate(scenario.regions)]
        unsafe = [(i, g) for i, g in unsafe if not g >= 0.0]
        if unsafe:
            where = ", ".join(
                f"region {i} ({'keep-out' if scenario.regions[i].keep_out else 'keep-in'}, g = {g:.3g})"
                for i, g in unsafe
            )
            raise ValueError(
                f"options['state'] is on the unsafe side of {where} at t = 0; pass options['allow_unsafe']=True "
                "to start there anyway (the reset's info['g'] then shows it)"
            )

    def validated_start_state(self, q, v) -> tuple[np.ndarray, np.ndarray]:
        """``(q, v)`` as float copies if an episode may start there: on the manifold, within
        ``STATE_BOUND`` (module docstring), and slow enough that one control period under the
        largest input of the box needs at most ``MAX_SUBSTEPS`` substeps; a ValueError otherwise."""
        q, v = self.system.validate_state(q, v)
        largest = float(max(np.max(np.abs(q)), np.max(np.abs(v))))
        if largest > kernels.STATE_BOUND:
            raise ValueError(
                f"options['state'] has entries up to {largest:.3g}, beyond STATE_BOUND = {kernels.STATE_BOUND:g}, "
                "the range in which every entry of the float32 observation is finite"
            )
        largest_input = np.full(self.system.input_dim, 1.0) * self.scenario_action_limit
        try:
            self.system.substeps_for(self.system.flatten_state(q, v), largest_input, self.control_period, 1)
        except IntegrationError as exc:
            raise ValueError(f"options['state'] moves too fast to integrate: {exc}") from None
        return q, v

    def step(self, action):
        """Hold ``action`` for one control period (module docstring).

        Returns ``(obs, reward, terminated, truncated, info)`` with the ``info`` keys of the
        module docstring.  Raises ValueError for a bad action, ``ResetNeeded`` before a reset or
        after the episode ended, and ``IntegrationError`` for a period that cannot be integrated;
        the env is then unchanged."""
        self._require_reset()
        if self._episode_over:
            raise ResetNeeded(f"the episode ended (terminated or truncated) at t = {self.time:g} s; call reset()")
        a = self._validated_action(action)
        core = self._core
        held = self._draw_disturbance()
        core.A[0] = a
        # One kernel integrates the period (enough RK4 substeps that none turns the body by more
        # than MAX_TURN_PER_SUBSTEP, the constraints checked after each), observes and rewards.
        # It writes the state only if the whole period succeeded.  Under a shield's step, the
        # shield's kernel first replaces the action by the QP's answer (class EnvKernels).
        try:
            if core.driver is None:
                core.U[0] = self.scenario.action_limit * a
                core.step(self.control_period, self.substeps)
            else:
                core.driver.step_envs(core, action, self.control_period, self.substeps, True)
        except Exception:  # the shield refused (data with no answer), or a wrapper's check: nothing moved
            self._put_back_disturbance(held)
            raise
        status = int(core.status[0])
        u = core.U[0].copy()
        if status != kernels.STEP_OK:
            applied = (u + core.D[0]) * core.gain[0]  # what the plant received (kernels.advance)
            self._put_back_disturbance(held)
            if status == kernels.STEP_TOO_FAST:  # the same rule in Python raises, naming the speed
                self.system.substeps_for(core.X[0], applied, self.control_period, self.substeps)
            q, v = self.state
            if status == kernels.STEP_OUT_OF_RANGE:
                raise IntegrationError(
                    f"one control period from q={q}, v={v} under u = {u} leaves STATE_BOUND = {kernels.STATE_BOUND:g}, "
                    "beyond which the float32 observation overflows; the state is left unchanged"
                )
            raise IntegrationError(
                f"the state became non-finite in one control period from q={q}, v={v} under u = {u}; "
                "the state is left unchanged"
            )
        core.steps[0] += 1
        t = self.time
        g_min = core.g_min[0].copy()
        violation = bool(g_min.min() < 0.0)
        terminated = self.terminate_on_violation and violation
        # The episode length depends on the scenario (10, 20 or 48 s), so the env truncates
        # itself at the scenario horizon rather than relying on a registered TimeLimit.
        truncated = int(core.steps[0]) >= self._steps_per_episode
        self._episode_over = terminated or truncated
        info = {
            "g": core.g[0].copy(),
            "g_min": g_min,
            "violation": violation,
            "cost": 1.0 if violation else 0.0,
            "u": u,
            "t": t,
        }
        if self.disturbance is not None:
            info["disturbance"] = core.D[0].copy()
        if self.render_mode is not None:
            self._trace.append(t, self.state[0], info["g"].copy())
            if self.render_mode == "human":
                self.render()
        return core.obs[0].copy(), float(core.reward[0]), terminated, truncated, info

    def render(self):
        """The current picture: a ``(height, width, 3)`` uint8 frame with ``render_mode="rgb_array"``,
        a window update with ``"human"``."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' to gym.make")
            return None
        self._require_reset()
        if self._renderer is None:
            self._renderer = rendering.Renderer(self.view, human=self.render_mode == "human")
        frame = self._renderer.draw(self, self._trace)
        return frame if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        """Close the rendering window, if one is open."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------ internals

    def _require_reset(self) -> None:
        if not self._was_reset:
            raise ResetNeeded("call reset() before step() or render()")

    def _draw_disturbance(self):
        """Set the coming period's disturbance (``envs/disturbances.py``); returns what
        :meth:`_put_back_disturbance` needs if the step fails (None without a disturbance)."""
        if self.disturbance is None:
            return None
        held, generator = self._core.D[0].copy(), self._disturbance_rng.bit_generator.state
        self._core.D[0] = self.disturbance.at_step(self, self._disturbance_bound, self._disturbance_rng, held)
        return held, generator

    def _put_back_disturbance(self, held) -> None:
        """The disturbance and its generator as before :meth:`_draw_disturbance` (a failed step
        changes nothing)."""
        if held is not None:
            self._core.D[0], self._disturbance_rng.bit_generator.state = held

    def _validated_action(self, action) -> np.ndarray:
        a = validated_action_array(action, self.action_space.shape)
        # Finite actions outside [-1, 1] are clipped, as Box-action envs conventionally do.
        return np.minimum(np.maximum(a, -1.0), 1.0)  # np.clip's Python wrapper costs more than the work
