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

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from typing_extensions import override

from geocbf_gym.shields.core import report_row

__all__ = ["GymnasiumVecEnv", "VecSafetyStatistics"]

_PER_ENV_SKIP = ("final_obs", "final_info")


def _split_info(info: dict[str, Any], i: int, n: int) -> dict[str, Any]:
    """Sub-env i's entries of a batched Gymnasium info dict (those its ``_key`` mask allows).

    Arrays with a leading axis of length n give their row i; a nested dict is split the same
    way, except the shield's report, which becomes the single shield's report of sub-env i
    (``shields/core.py::report_row``)."""
    out: dict[str, Any] = {}
    for key, value in info.items():
        if key.startswith("_") or key in _PER_ENV_SKIP:
            continue
        mask = info.get(f"_{key}")
        if mask is not None and not mask[i]:
            continue
        if key == "shield":
            out[key] = report_row(value, i)
        elif isinstance(value, dict):
            out[key] = _split_info(value, i, n)
        elif isinstance(value, np.ndarray) and value.ndim >= 1 and len(value) == n:
            row = value[i]
            out[key] = row.item() if np.ndim(row) == 0 else row
        else:
            out[key] = value
    return out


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
        self.reset_infos = [_split_info(info, i, self.num_envs) for i in range(self.num_envs)]
        return obs

    @override
    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    @override
    def step_wait(self):
        obs, reward, terminated, truncated, info = self.envs.step(self._actions)
        n = self.num_envs
        infos = [_split_info(info, i, n) for i in range(n)]
        for i in np.flatnonzero(terminated | truncated):
            # The ended episode's last step: its info (the top level holds the reset's g and t).
            infos[i].update(_split_info(info["final_info"], i, n))
            infos[i]["terminal_observation"] = info["final_obs"][i]
            infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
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
    ``VecMonitor``; and the optional intervention penalty
    −c·(|u_safe − u_proposed| / ū)² on the reward (module docstring of ``train/rl.py``)."""

    def __init__(self, venv: VecEnv, intervention_penalty: float = 0.0) -> None:
        super().__init__(venv)
        self.intervention_penalty = float(intervention_penalty)
        n = self.num_envs
        self._limits = np.full(n, np.nan)  # read at reset: a random scenario's limit exists only then
        self._cost, self._interventions, self._infeasible = (np.zeros(n, dtype=np.int64) for _ in range(3))
        self._g_min = np.full(n, np.inf)

    @property
    def spec(self):
        """The Gymnasium spec of the envs underneath (``VecMonitor`` names its id in the
        monitor file's header)."""
        return self.venv.get_attr("spec", [0])[0]

    def _clear(self, mask: np.ndarray) -> None:
        for counts in (self._cost, self._interventions, self._infeasible):
            counts[mask] = 0
        self._g_min[mask] = np.inf

    @override
    def reset(self):
        obs = self.venv.reset()
        self._clear(np.ones(self.num_envs, dtype=bool))
        self._limits = np.array(self.venv.get_attr("action_limit"), dtype=float)
        return obs

    @override
    def step_wait(self):
        obs, reward, dones, infos = self.venv.step_wait()
        reward = reward.copy()
        for i, info in enumerate(infos):
            self._cost[i] += info["violation"]
            self._g_min[i] = min(self._g_min[i], float(np.min(info["g_min"])))
            shield = info.get("shield")
            if shield is not None:
                self._interventions[i] += shield["intervened"]
                self._infeasible[i] += not shield["feasible"]
                if self.intervention_penalty:
                    # |(u_safe − u_proposed)/ū|², input by input (ū one number, or one per input).
                    relative = (shield["u_safe"] - shield["u_proposed"]) / self._limits[i]
                    reward[i] -= self.intervention_penalty * float(np.dot(relative, relative))
            if dones[i]:
                info.update(
                    episode_cost=int(self._cost[i]),
                    episode_interventions=int(self._interventions[i]),
                    episode_infeasible=int(self._infeasible[i]),
                    episode_g_min=float(self._g_min[i]),
                )
        self._clear(np.asarray(dones, dtype=bool))
        self._limits = np.array(self.venv.get_attr("action_limit"), dtype=float)  # new episodes may differ
        return obs, reward, dones, infos
