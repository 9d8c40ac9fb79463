"""Native vector envs: N sub-envs of one system stepped together on a batch axis.

``gym.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point")`` builds a
:class:`ManifoldSafetyVectorEnv`.  Sub-env i is the single env of ``envs/base.py`` in every
respect (spaces, scenario draws, substeps, observation, reward, ``info`` keys): both hold their
envs in an :class:`~geocbf_gym.envs.base.EnvKernels` (the single env one of size 1) and step
them with the same compiled kernels (``systems/kernels.py``), so sub-env i follows the single
env's trajectory bit for bit by construction.  Each sub-env takes its own adaptive substeps, as
the single env does.  A sub-env that cannot be integrated (too fast, or non-finite) raises
:class:`~geocbf_gym.systems.IntegrationError` naming it, and no sub-env changes.

**Seeds.**  ``reset(seed=s)`` seeds sub-env i with ``s + i`` (a list gives one seed each), like
:class:`gymnasium.vector.SyncVectorEnv`; each sub-env draws its random scenarios from its own
generator, so the vector env reproduces N single envs with those seeds exactly: states,
observations, rewards and infos (``tests/test_vector_env.py``).

**Autoreset** follows Gymnasium 1.x (``autoreset_mode``, default ``AutoresetMode.NEXT_STEP``):
with NEXT_STEP, the step after a sub-env's episode ended resets it (its action is ignored, its
reward is 0); with SAME_STEP the ended sub-env is reset in the same step and its last
observation and info are in ``info["final_obs"]`` and ``info["final_info"]``; with DISABLED the
caller resets ended sub-envs with ``reset(options={"reset_mask": mask})``.

**info** has the single env's keys, batched, each with Gymnasium's ``_key`` mask of the sub-envs
that report it (a sub-env that was reset in this step reports only ``g`` and ``t``):
``g`` (N, K), ``g_min`` (N, K), ``violation`` (N,), ``cost`` (N,), ``u`` (N, m), ``t`` (N,).
K = ``max_regions`` (3; 4 for the free flyer) in every scenario; the slots a sub-env does not
use hold +inf, as in the single env.  Every rejected call (bad actions, seeds, reset options) leaves every sub-env, its
time and its RNG as they were.

The model a batched shield needs is public: :attr:`system`, :attr:`scenarios`, :attr:`time`
(N,), :attr:`state` (and :attr:`state_flat`), :attr:`action_limit` (N,) or (N, m),
:attr:`tracking_error` (N,), :attr:`autoreset_pending`, and the env's compiled step
:attr:`kernels` (``envs/base.py``'s ``EnvKernels``: the arrays ``VectorCBFShield`` solves on and
steps through, and the QP controllers of ``control/policies.py`` solve on).  The kernels' rows
of the regions and references are also readable as :attr:`region_rows` and
:attr:`reference_rows`.
Vector envs do not render; render a single env (``gym.make(id, render_mode=...)``).
"""

from __future__ import annotations

import copy
from typing import Any, ClassVar

import numpy as np
from gymnasium.error import ResetNeeded
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from geocbf_gym.envs.base import (
    TRACKING_WEIGHTS,
    EnvKernels,
    ManifoldSafetyEnv,
    validated_action_array,
    validated_flag,
)
from geocbf_gym.envs.disturbances import DISTURBANCE_STREAM, Disturbance
from geocbf_gym.envs.scenarios import Scenario
from geocbf_gym.systems import IntegrationError, kernels

__all__ = ["ManifoldSafetyVectorEnv"]


class ManifoldSafetyVectorEnv(VectorEnv):
    """N sub-envs of one geocbf env, stepped together (see the module docstring).

    Args:
        num_envs: N ≥ 1.
        scenario, control_period, substeps, terminate_on_violation: as for the single env
            (one value for all sub-envs).
        autoreset_mode: a :class:`gymnasium.vector.AutoresetMode` or its value.
        render_mode: must be None (vector envs do not render).
    """

    #: The single env this vector env batches (set by each env file).
    single_env_class: ClassVar[type[ManifoldSafetyEnv]]
    metadata: ClassVar[dict[str, Any]] = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int,
        scenario: str | Scenario | None = None,
        *,
        control_period: float = 0.02,
        substeps: int | None = None,
        terminate_on_violation: bool = False,
        autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        disturbance: Disturbance | None = None,
        model_scale: float = 1.0,
    ) -> None:
        if not (isinstance(num_envs, (int, np.integer)) and not isinstance(num_envs, bool) and num_envs >= 1):
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if render_mode is not None:
            raise ValueError(
                f"vector envs do not render (got render_mode={render_mode!r}); render a single env made with gym.make"
            )
        try:
            autoreset_mode = AutoresetMode(autoreset_mode)
        except ValueError:
            modes = [mode.value for mode in AutoresetMode]
            raise ValueError(f"autoreset_mode must be one of {modes}, got {autoreset_mode!r}") from None
        # One single env validates the arguments and defines the spaces, the system and the
        # fixed scenario: the sub-envs are that env, so the contract cannot drift apart.
        self._template = template = self.single_env_class(
            scenario,
            control_period=control_period,
            substeps=substeps,
            terminate_on_violation=terminate_on_violation,
            disturbance=disturbance,
            model_scale=model_scale,
        )
        if disturbance is not None and callable(disturbance.mode):
            raise ValueError(
                "the vector env takes 'constant' and 'random' disturbances; a callable one reads a single env's "
                "model at every sample (gym.make, or SyncVectorEnv over single envs)"
            )
        self.num_envs = n = int(num_envs)
        self.system = template.system
        self.control_period = template.control_period
        self.substeps = template.substeps
        self.terminate_on_violation = template.terminate_on_violation
        self.render_mode = None
        self.autoreset_mode = autoreset_mode
        self.metadata = {**self.metadata, "autoreset_mode": autoreset_mode}
        self.single_observation_space = template.observation_space
        self.single_action_space = template.action_space
        self.observation_space = batch_space(self.single_observation_space, n)
        self.action_space = batch_space(self.single_action_space, n)

        self.max_regions = template.max_regions
        self._slots = self.max_regions  # every scenario reports max_regions slots (envs/base.py)
        self._core = EnvKernels(self.system, n, self._slots, self.single_observation_space.shape[0])
        self.model_scale = template.model_scale
        self._core.gain[:] = 1.0 / self.model_scale  # the plant's mass scale (envs/disturbances.py)
        # Each sub-env's disturbance draws from its own generator, as a single env's does.
        self.disturbance = disturbance
        self._disturbance_bound = template.disturbance_bound
        self._disturbance_rngs = [np.random.default_rng() for _ in range(n)]
        self._episode_steps = np.ones(n, dtype=np.int64)
        # The family bounds every input alike (one number) or each input (the free flyer).
        self._limit_per_input = np.ndim(template.scenario_action_limit) > 0
        self._scenarios: list[Scenario | None] = [None] * n
        self._rngs: list[np.random.Generator | None] = [None] * n
        self._ended = np.zeros(n, dtype=bool)  # episode ended at the last step (autoreset pending)
        self._was_reset = False

    # ------------------------------------------------------------------ public model
    @property
    def scenarios(self) -> tuple[Scenario, ...]:
        """The current scenario of every sub-env."""
        self._require_reset()
        return tuple(self._scenarios)

    @property
    def time(self) -> np.ndarray:
        """Current time of every sub-env (N,), in seconds."""
        return self._core.steps * self.control_period

    @property
    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """The configurations (N, ...) and velocities (N, nv), as new arrays."""
        self._require_reset()
        return self.system.unflatten_state(self._core.X)

    @property
    def state_flat(self) -> np.ndarray:
        """The flat states (N, state_size) (``systems/base.py``), a copy."""
        self._require_reset()
        return self._core.X.copy()

    @property
    def tracking_error(self) -> np.ndarray:
        """Ψ(q, q_d(t)) of every sub-env (N,) at its current state (the single env's ``tracking_error``)."""
        self._require_reset()
        return self._core.tracking[:, 0].copy()

    @property
    def region_rows(self) -> np.ndarray:
        """Every sub-env's region slots as kernel rows (N, K, REGION_ROW) (``systems/kernels.py``;
        unused slots have active flag 0), a read-only view."""
        self._require_reset()
        return kernels.read_only(self._core.regions)

    @property
    def reference_rows(self) -> np.ndarray:
        """Every sub-env's reference as a curve row (N, CURVE_ROW), a read-only view."""
        self._require_reset()
        return kernels.read_only(self._core.references)

    @property
    def kernels(self) -> EnvKernels:
        """The sub-envs' compiled step and its arrays, which a shield drives (``shields/core.py``)."""
        return self._core

    @property
    def autoreset_pending(self) -> np.ndarray:
        """Sub-envs (N,) whose episode ended at the last step; with NEXT_STEP the next step()
        resets them and ignores their actions."""
        return self._ended.copy()

    @property
    def scenario_gains(self):
        """The controller gains of every sub-env's scenarios, known before any reset (envs/base.py)."""
        return self._template.scenario_gains

    @property
    def action_limit(self) -> np.ndarray:
        """Physical input per unit action of every sub-env: (N,), or (N, m) for a family with one
        bound per input (the free-flyer's force and torque)."""
        limit = self._core.limit
        return limit.copy() if self._limit_per_input else limit[:, 0].copy()

    # ------------------------------------------------------------------ Gymnasium API
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        """Reset every sub-env, or those in ``options["reset_mask"]`` (a bool array (N,)).

        ``seed``: None, an int s (sub-env i gets s + i) or a list of N seeds.
        ``options["state"] = (q, v)`` with leading axis N starts the reset sub-envs there; a
        state on the unsafe side of a region of its sub-env's scenario is refused unless
        ``options["allow_unsafe"]`` is True (the single env's rule).
        """
        # Everything is validated before any sub-env changes (a rejected call changes nothing).
        if options is not None and not isinstance(options, dict):
            raise TypeError(f"reset options must be a dict or None, got {type(options).__name__}")
        options = dict(options or {})
        unknown = set(options) - {"reset_mask", "state", "allow_unsafe"}
        if unknown:
            raise ValueError(
                f"unknown reset options {sorted(unknown)}, expected 'reset_mask', 'state' and/or 'allow_unsafe'"
            )
        allow_unsafe = validated_flag("options['allow_unsafe']", options.get("allow_unsafe", False))
        n = self.num_envs
        if seed is None:
            seeds = [None] * n
        elif _is_seed(seed):
            seeds = [int(seed) + i for i in range(n)]
        else:
            try:
                seeds = list(seed)
            except TypeError:
                msg = f"seed must be None, a non-negative int or a list of num_envs={n} seeds, got {seed!r}"
                raise ValueError(msg) from None
            if len(seeds) != n:
                raise ValueError(f"seed must be None, an int or a list of num_envs={n} seeds, got {len(seeds)}")
        bad = [i for i, s in enumerate(seeds) if not (s is None or _is_seed(s))]
        if bad:
            raise ValueError(f"seeds must be None or non-negative ints; sub-envs {bad} got {[seeds[i] for i in bad]}")
        mask = options.get("reset_mask")
        if mask is None:
            mask = np.ones(n, dtype=bool)
        elif not (isinstance(mask, np.ndarray) and mask.dtype == np.bool_ and mask.shape == (n,) and mask.any()):
            raise ValueError(f"options['reset_mask'] must be a bool array of shape ({n},) with a True entry")
        elif not self._was_reset and not mask.all():
            raise ResetNeeded("the first reset() must reset every sub-env (no reset_mask)")
        states = self._validated_states(options.get("state"), mask)
        # Every reset sub-env's scenario is drawn (on its generator's copy) and its start checked
        # before any sub-env changes.
        starts = {int(i): self._draw(int(i), seeds[i]) for i in np.flatnonzero(mask)}
        if states is not None and not allow_unsafe:
            for i, (_, scenario) in starts.items():
                try:
                    self._template.require_safe_start(scenario, states[i][0])
                except ValueError as exc:
                    raise ValueError(f"sub-env {i}: {exc}") from None
        for i, (rng, scenario) in starts.items():
            if seeds[i] is not None:
                self._disturbance_rngs[i] = np.random.default_rng((seeds[i], DISTURBANCE_STREAM))
            self._start(i, rng, scenario, None if states is None else states[i])
        self._was_reset = True
        self._ended[mask] = False
        obs, g = self._observe()
        return obs, self._reset_info(g, mask)

    def step(self, actions):
        """Step every sub-env with its row of ``actions`` (N, m) (module docstring: autoreset, info)."""
        self._require_reset()
        a = self._validated_actions(actions)
        resetting = self._ended.copy() if self.autoreset_mode == AutoresetMode.NEXT_STEP else np.zeros_like(self._ended)
        if self.autoreset_mode == AutoresetMode.DISABLED and self._ended.any():
            ended = np.flatnonzero(self._ended).tolist()
            raise ResetNeeded(
                f"sub-envs {ended} ended; with autoreset_mode=DISABLED reset them with options={{'reset_mask': mask}}"
            )
        stepping = ~resetting
        all_stepping = not resetting.any()
        g_min = self._integrate(actions, a, stepping)
        core = self._core
        u = core.U.copy()  # the inputs applied (a shield's answers under its step)
        violation = _least_per_row(g_min) < 0.0
        if not all_stepping:
            for i in np.flatnonzero(resetting):
                self._reset_one(int(i), None, None)
        obs, g = self._observe()
        kernels.rewards(core.tracking, core.A, TRACKING_WEIGHTS, self.control_period, core.reward)
        reward = core.reward.copy() if all_stepping else np.where(stepping, core.reward, 0.0)
        terminated = stepping & violation & self.terminate_on_violation
        truncated = stepping & (self._core.steps >= self._episode_steps)
        ended = terminated | truncated

        # g is a new array with +inf in the unused slots already (kernels.observe): every sub-env reports it.
        info = {
            "g": g,
            "t": self.time,
            "_g": np.ones(self.num_envs, dtype=bool),
            "_t": np.ones(self.num_envs, dtype=bool),
        }
        if all_stepping or stepping.any():
            step_info = {
                "g_min": g_min,
                "violation": violation,
                "cost": violation.astype(float),
                "u": u,
            }
            if self.disturbance is not None:
                step_info["disturbance"] = core.D.copy()
            for key, value in step_info.items():
                info[key] = value if all_stepping else np.where(_column(stepping, value), value, np.zeros_like(value))
                info[f"_{key}"] = stepping.copy()
        if self.autoreset_mode == AutoresetMode.SAME_STEP and ended.any():
            info["final_obs"] = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(ended):
                info["final_obs"][i] = obs[i].copy()
            info["_final_obs"] = ended.copy()
            info["final_info"] = {}
            for key in ("g", "g_min", "violation", "cost", "u", "t", "disturbance"):
                if key not in info:
                    continue
                value = info[key]
                info["final_info"][key] = np.where(_column(ended, value), value, np.zeros_like(value))
                info["final_info"][f"_{key}"] = ended.copy()
            info["_final_info"] = ended.copy()
            for i in np.flatnonzero(ended):
                self._reset_one(int(i), None, None)
            obs, g = self._observe()
            reset_info = self._reset_info(g, np.ones(self.num_envs, dtype=bool))
            info["g"], info["t"] = reset_info["g"], reset_info["t"]
            for key in ("g_min", "violation", "cost", "u", "disturbance"):
                if key not in info:
                    continue
                reporting = info[f"_{key}"] & ~ended
                if reporting.any():
                    info[key] = np.where(_column(ended, info[key]), np.zeros_like(info[key]), info[key])
                    info[f"_{key}"] = reporting
                else:  # every sub-env that stepped was reset: as in SyncVectorEnv, no sub-env reports the key
                    del info[key], info[f"_{key}"]
            ended = np.zeros_like(ended)
        self._ended = ended
        return obs, reward, terminated, truncated, info

    def close_extras(self, **kwargs: Any) -> None:
        """Close the template env the sub-envs share."""
        template = getattr(self, "_template", None)  # absent if the constructor raised
        if template is not None:
            template.close()

    # ------------------------------------------------------------------ internals
    def _require_reset(self) -> None:
        if not self._was_reset:
            raise ResetNeeded("call reset() before step() or reading the model")

    def _validated_actions(self, actions) -> np.ndarray:
        a = validated_action_array(actions, self.action_space.shape, "actions")  # a new array: clipped in place
        return np.minimum(
            np.maximum(a, -1.0, out=a), 1.0, out=a
        )  # as the single env: finite actions outside [-1, 1] are clipped

    def _validated_states(self, state, mask):
        if state is None:
            return None
        try:
            q, v = state
        except (TypeError, ValueError):
            raise ValueError("options['state'] must be a pair (q, v) of arrays with leading axis num_envs") from None
        q, v = np.asarray(q, dtype=float), np.asarray(v, dtype=float)
        if len(q) != self.num_envs or len(v) != self.num_envs:
            raise ValueError(f"options['state'] arrays need a leading axis of num_envs={self.num_envs}")
        states = {}
        for i in np.flatnonzero(mask):
            try:
                states[int(i)] = self._template.validated_start_state(q[i], v[i])
            except ValueError as exc:
                raise ValueError(f"sub-env {int(i)}: {exc}") from None
        return states

    def _reset_one(self, i: int, seed: int | None, state) -> None:
        """Sub-env i starts an episode: the single env's reset, on row i of the batch."""
        self._start(i, *self._draw(i, seed), state)

    def _draw(self, i: int, seed: int | None) -> tuple[np.random.Generator, Scenario]:
        """Sub-env i's generator for its next episode (a new one if seeded, else a copy of its
        own, so that nothing changes until :meth:`_start`) and the scenario drawn from it."""
        if seed is not None or self._rngs[i] is None:
            rng, _ = seeding.np_random(seed)
        else:
            rng = copy.deepcopy(self._rngs[i])
        return rng, self._template.episode_scenario(rng)

    def _start(self, i: int, rng: np.random.Generator, scenario: Scenario, state) -> None:
        """Sub-env i starts an episode of ``scenario`` (drawn from ``rng``, now its generator)."""
        self._rngs[i] = rng
        q, v = (scenario.initial_configuration, scenario.initial_velocity) if state is None else state
        self._core.load(i, scenario, q, v)
        self._episode_steps[i] = max(1, round(scenario.horizon / self.control_period))
        self._scenarios[i] = scenario
        if self.disturbance is not None:
            self._core.D[i] = self.disturbance.at_reset(self._disturbance_bound, self._disturbance_rngs[i])

    def _integrate(self, actions, a: np.ndarray, stepping: np.ndarray) -> np.ndarray:
        """One control period for every stepping sub-env (the single env's kernel) under its
        action a[i] (``actions`` as the caller gave them, validated and clipped); returns g_min
        (N, K) over its substeps.  Under a shield's step the shield's kernel holds the QP's
        answers instead (``envs/base.py``'s ``EnvKernels``).

        Raises :class:`IntegrationError` naming the stepping sub-envs that cannot be integrated;
        then no sub-env changes (the rows of sub-envs about to be reset are not stepped)."""
        core = self._core
        before = core.X.copy()
        held, generators = self._draw_disturbances(stepping)
        core.A[:] = a
        core.stepping[:] = stepping
        if core.driver is None:
            np.multiply(core.limit, a, out=core.U)
            core.advance(self.control_period, self.substeps)
        else:
            core.driver.step_envs(core, actions, self.control_period, self.substeps, False)
        # The kernel sets every status, STEP_OK (0) for the sub-envs it did not step.
        failed = np.flatnonzero(core.status) if core.status.any() else ()
        if len(failed):
            core.X[:] = before
            if held is not None:  # the disturbances and their generators as they were
                core.D[:] = held
                for rng, state in zip(self._disturbance_rngs, generators):
                    rng.bit_generator.state = state
            bad = failed.tolist()
            if np.any(core.status[failed] == kernels.STEP_TOO_FAST):
                fast = failed[core.status[failed] == kernels.STEP_TOO_FAST]
                try:
                    self.system.substeps_for(core.X[fast], core.U[fast], self.control_period, self.substeps)
                except IntegrationError as exc:
                    raise IntegrationError(f"sub-envs {bad}: {exc}", bad) from None
            if np.all(core.status[failed] == kernels.STEP_OUT_OF_RANGE):
                raise IntegrationError(
                    f"sub-envs {bad}: one control period leaves STATE_BOUND = {kernels.STATE_BOUND:g}, beyond which "
                    "the float32 observation overflows; no sub-env changed",
                    bad,
                )
            raise IntegrationError(
                f"sub-envs {bad}: the state became non-finite (or left STATE_BOUND) in one control period; "
                "no sub-env changed",
                bad,
            )
        core.steps += stepping
        return core.g_min.copy()

    def _draw_disturbances(self, stepping: np.ndarray) -> tuple[np.ndarray | None, list | None]:
        """Each stepping sub-env's disturbance for the coming period, from its own generator (the
        single env's draw); returns what a failed step puts back (None without a disturbance)."""
        if self.disturbance is None:
            return None, None
        core, bound = self._core, self._disturbance_bound
        held = core.D.copy()
        generators = [rng.bit_generator.state for rng in self._disturbance_rngs]
        for i in np.flatnonzero(stepping):
            core.D[i] = self.disturbance.at_step(None, bound, self._disturbance_rngs[i], core.D[i])
        return held, generators

    def _observe(self):
        """The observation (a new array) and g (N, K) of every sub-env (the single env's kernel)."""
        core = self._core
        core.observe(self.control_period)
        return core.obs.copy(), core.g.copy()

    def _reset_info(self, g: np.ndarray, mask: np.ndarray) -> dict[str, np.ndarray]:
        """``g`` and ``t`` for the sub-envs in ``mask``, with their masks (g holds +inf in the
        unused slots, as the single env's: ``kernels.observe`` writes it there)."""
        info = {"g": np.where(mask[:, None], g, 0.0), "t": np.where(mask, self.time, 0.0)}
        return {**info, "_g": mask.copy(), "_t": mask.copy()}


def _is_seed(seed) -> bool:
    """A seed gymnasium accepts: a non-negative int (numpy ints too, not bools)."""
    return isinstance(seed, (int, np.integer)) and not isinstance(seed, (bool, np.bool_)) and seed >= 0


def _least_per_row(values: np.ndarray) -> np.ndarray:
    """The least entry of each row of ``values`` (N, K), column by column: numpy's own
    ``min(axis=1)`` over K = 3 or 4 columns took 40 µs at N = 1024, this 3.5 µs."""
    least = values[:, 0].copy()
    for k in range(1, values.shape[1]):
        np.minimum(least, values[:, k], out=least)
    return least


def _column(mask: np.ndarray, value: np.ndarray) -> np.ndarray:
    """``mask`` (N,) shaped to broadcast against ``value`` (N, ...)."""
    return mask.reshape(mask.shape + (1,) * (np.ndim(value) - 1))
