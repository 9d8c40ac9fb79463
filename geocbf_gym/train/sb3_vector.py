"""Training stable-baselines3 through the native vector envs.

SB3 has its own vector-env API (``VecEnv``: ``step_async``/``step_wait``, a list of per-env info
dicts, the terminal observation in ``info["terminal_observation"]``), older than Gymnasium 1.x's
``VectorEnv``.  :class:`GymnasiumVecEnv` adapts one to the other: it takes a Gymnasium vector env
in ``AutoresetMode.SAME_STEP`` (SB3 resets an ended env within the same step, so the two
semantics then agree exactly) and presents it as an SB3 ``VecEnv``, splitting the batched infos
(``_key`` masks respected) into one dict per sub-env, shaped like the single env's info, with
the shield's report as :class:`~geocbf_gym.shields.CBFShield` gives it.

:class:`VecSafetyStatistics` adds the per-episode safety columns for ``VecMonitor`` and the
optional intervention penalty, over any SB3 ``VecEnv`` of geocbf envs: this adapter or SB3's
``DummyVecEnv`` of single envs (``train/rl.py::make_vec_env`` builds both)::

    envs = gym.make_vec(env_id, num_envs=8, vectorization_mode="vector_entry_point",
                        autoreset_mode=AutoresetMode.SAME_STEP)
    venv = VecMonitor(VecSafetyStatistics(GymnasiumVecEnv(VectorCBFShield(envs))), info_keywords=EPISODE_KEYS)
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from typing_extensions import override

from geocbf_gym.shields.core import report_rows

#: The info key of the shield's correction in action units, (u_safe − u_proposed)/ū
#: (:class:`VecSafetyStatistics` with ``record_corrections``).
CORRECTION_KEY = "action_correction"

__all__ = ["CORRECTION_KEY", "GymnasiumVecEnv", "VecSafetyStatistics"]

_PER_ENV_SKIP = ("final_obs", "final_info")


def _split_info(info: dict[str, Any], n: int) -> list[dict[str, Any]]:
    """A batched Gymnasium info dict as one dict per sub-env (each with the entries its ``_key``
    masks allow).

    Arrays with a leading axis of length n give their rows (Python's numbers for one number per
    sub-env); a nested dict is split the same way, except the shield's report, which becomes the
    single shield's report of each sub-env (``shields/core.py::report_rows``).  It works entry by
    entry for all the sub-envs at once (one ``tolist`` per entry, not one look-up per sub-env and
    entry): at N = 64 the split was most of an SB3 step's cost outside the policy."""
    infos: list[dict[str, Any]] = [{} for _ in range(n)]
    for key, value in info.items():
        if key.startswith("_") or key in _PER_ENV_SKIP:
            continue
        if key == "shield":
            rows = report_rows(value)
        elif isinstance(value, dict):
            rows = _split_info(value, n)
        elif isinstance(value, np.ndarray) and value.ndim >= 1 and len(value) == n:
            rows = value.tolist() if value.ndim == 1 else list(value)  # numbers, or row views
        else:
            rows = [value] * n
        mask = info.get(f"_{key}")
        if mask is None:
            for out, row in zip(infos, rows):
                out[key] = row
        else:
            for out, row, reported in zip(infos, rows, mask.tolist()):
                if reported:
                    out[key] = row
    return infos


class GymnasiumVecEnv(VecEnv):
    """An SB3 ``VecEnv`` over a Gymnasium 1.x vector env in SAME_STEP autoreset mode.

    Seeding follows SB3: ``seed(s)`` makes the next ``reset()`` seed sub-env i with s + i (the
    vector env's own convention for ``reset(seed=s)`` too)."""

    def __init__(self, envs: gym.vector.VectorEnv) -> None:
        mode = envs.metadata.get("autoreset_mode")
        if mode != AutoresetMode.SAME_STEP:
            raise ValueError(
                "GymnasiumVecEnv needs a vector env with autoreset_mode=AutoresetMode.SAME_STEP "
                f"(SB3's semantics: an ended env is reset in the same step), got {mode!r}"
            )
        self.envs = envs
        super().__init__(envs.num_envs, envs.single_observation_space, envs.single_action_space)
        self._actions: np.ndarray | None = None

    @override
    def reset(self):
        seeds = self._seeds if any(seed is not None for seed in self._seeds) else None
        obs, info = self.envs.reset(seed=seeds)
        self._reset_seeds()
        self.reset_infos = _split_info(info, self.num_envs)
        return obs

    @override
    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    @override
    def step_wait(self):
        obs, reward, terminated, truncated, info = self.envs.step(self._actions)
        n = self.num_envs
        infos = _split_info(info, n)
        # As SB3's DummyVecEnv: every info says whether its episode was cut off by the time limit.
        for out, cut in zip(infos, (truncated & ~terminated).tolist()):
            out["TimeLimit.truncated"] = cut
        ended = np.flatnonzero(terminated | truncated)
        finals = _split_info(info["final_info"], n) if len(ended) else ()
        for i in ended:
            # The ended episode's last step: its info (the top level holds the reset's g and t).
            infos[i].update(finals[i])
            infos[i]["terminal_observation"] = info["final_obs"][i]
        return obs, reward.astype(np.float32), terminated | truncated, infos

    @override
    def close(self) -> None:
        self.envs.close()

    def _per_env(self, value, indices):
        if isinstance(value, np.ndarray) and value.ndim >= 1 and len(value) == self.num_envs:
            return [value[i] for i in indices]
        return [value for _ in indices]

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        """The attribute of the vector env (``envs.unwrapped``), split per sub-env when it is an
        array with one entry per sub-env (e.g. ``action_limit``)."""
        return self._per_env(getattr(self.envs.unwrapped, attr_name), list(self._get_indices(indices)))

    @override
    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        raise AttributeError("the sub-envs of a native vector env share their attributes; set them on envs.unwrapped")

    @override
    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        result = getattr(self.envs.unwrapped, method_name)(*method_args, **method_kwargs)
        return self._per_env(result, list(self._get_indices(indices)))

    @override
    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]  # sub-envs are rows, not wrapped envs

    @override
    def get_images(self):
        raise NotImplementedError("native vector envs do not render")


class VecSafetyStatistics(VecEnvWrapper):
    """Per-episode safety columns (``EPISODE_KEYS`` of ``train/rl.py``: violating steps,
    interventions, infeasible QPs, min g) in the info of each episode's last step, for
    ``VecMonitor``; the optional intervention penalty
    −c·(|u_safe − u_proposed| / ū)² on the reward (module docstring of ``train/rl.py``); and,
    with ``record_corrections``, the shield's correction (u_safe − u_proposed)/ū in each step's
    info (``CORRECTION_KEY``, for ``train/safe_action.py``), with the bound of the episode that took
    the step."""

    def __init__(self, venv: VecEnv, intervention_penalty: float = 0.0, record_corrections: bool = False) -> None:
        super().__init__(venv)
        self.intervention_penalty = float(intervention_penalty)
        self.record_corrections = bool(record_corrections)
        n = self.num_envs
        self._limits = np.full(n, np.nan)  # read at reset: a random scenario's limit exists only then
        # The episodes' running counts as Python lists: they change by one env's number at a
        # time, which costs a list a few nanoseconds and a numpy array a scalar conversion.
        self._cost, self._interventions, self._infeasible = [0] * n, [0] * n, [0] * n
        self._g_min = [math.inf] * n

    @property
    def spec(self):
        """The Gymnasium spec of the envs underneath (``VecMonitor`` names its id in the
        monitor file's header)."""
        return self.venv.get_attr("spec", [0])[0]

    def _clear(self, envs) -> None:
        for i in envs:
            self._cost[i] = self._interventions[i] = self._infeasible[i] = 0
            self._g_min[i] = math.inf

    def _read_limits(self) -> None:
        self._limits = np.array(self.venv.get_attr("action_limit"), dtype=float)

    @override
    def reset(self):
        obs = self.venv.reset()
        self._clear(range(self.num_envs))
        self._read_limits()
        return obs

    @override
    def step_wait(self):
        obs, reward, dones, infos = self.venv.step_wait()
        reward = reward.copy()
        cost, g_min = self._cost, self._g_min
        for i, info in enumerate(infos):
            cost[i] += info["violation"]
            g_min[i] = min(g_min[i], *info["g_min"].tolist())
            shield = info.get("shield")
            if shield is not None:
                self._interventions[i] += shield["intervened"]
                self._infeasible[i] += not shield["feasible"]
                if self.intervention_penalty or self.record_corrections:
                    # (u_safe − u_proposed)/ū, input by input (ū one number, or one per input).
                    relative = (shield["u_safe"] - shield["u_proposed"]) / self._limits[i]
                    reward[i] -= self.intervention_penalty * float(np.dot(relative, relative))
                    if self.record_corrections:
                        info[CORRECTION_KEY] = relative
        ended = np.flatnonzero(dones).tolist()
        for i in ended:
            infos[i].update(
                episode_cost=int(cost[i]),
                episode_interventions=int(self._interventions[i]),
                episode_infeasible=int(self._infeasible[i]),
                episode_g_min=float(g_min[i]),
            )
        if ended:
            self._clear(ended)
            self._read_limits()  # the new episodes' (a random scenario's limit may differ)
        return obs, reward, dones, infos
