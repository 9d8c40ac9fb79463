"""The geocbf envs in RLlib: one picklable env creator and a callback that counts violations.

RLlib builds its environments on every worker from a registered *creator* and a plain dict, the
``env_config``.  :func:`make_env` is that creator for all geocbf envs; ``env_config`` holds

* ``env_id`` — one of ``geocbf_gym.ENV_IDS`` (required);
* ``shielded`` — wrap the env in the CBF shield (default True);
* ``shield`` — keyword arguments of :class:`~geocbf_gym.shields.CBFShield` (e.g. ``use_clf``,
  ``margin``), default none;
* any other key — keyword arguments of the env (``scenario``, ``control_period``, …);
* ``num_envs`` — set by RLlib itself under ``gym_env_vectorize_mode="vector_entry_point"``:
  the creator then returns the native vector env under
  :class:`~geocbf_gym.shields.VectorCBFShield` (all QPs of the runner in one batch).

RLlib passes an ``EnvContext`` (a dict with the worker's index); only its items are read, so the
creator and its config pickle to remote workers.  :func:`register` registers the creator with
Ray Tune's registry under a name (``RLLIB_ENV`` by default) to pass as ``config.environment(env=...)``.

:class:`ViolationCallback` logs, per env runner, the lifetime sums ``geocbf/steps``,
``geocbf/violations`` (``info["violation"]``: some g_i < 0 during the step) and
``geocbf/interventions`` (steps the shield changed), which appear in every training result under
``result["env_runners"]``.  Requires ``ray[rllib]`` (the ``rllib`` extra; ray 2.60 pins
gymnasium 1.2.2); docs/guides/training.md shows a full run.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any

import gymnasium as gym

import geocbf_gym
from geocbf_gym.shields import CBFShield, VectorCBFShield

__all__ = ["RLLIB_ENV", "ViolationCallback", "make_env", "register"]

#: The name :func:`register` registers the creator under by default.
RLLIB_ENV = "geocbf"
_OWN_KEYS = ("env_id", "shielded", "shield", "num_envs")
ViolationCallback: type  # defined on first access (``__getattr__`` below)


def make_env(env_config: Mapping[str, Any]) -> gym.Env | gym.vector.VectorEnv:
    """The env of ``env_config`` (module docstring): a single env, or a native vector env when
    ``num_envs`` is given; under the shield unless ``shielded`` is False.  Every bad entry is a
    ValueError naming it: a missing or unknown ``env_id``, a ``shielded`` that is not a bool, a
    ``shield`` that is not a dict of the shield's arguments (or is given with ``shielded``
    False, where it would be ignored), or an env keyword or value the env refuses."""
    if not isinstance(env_config, Mapping):
        raise ValueError(f"env_config must be a dict with at least 'env_id', got {env_config!r}")
    config = dict(env_config.items())
    env_id = config.get("env_id")
    if env_id not in geocbf_gym.ENV_IDS:
        raise ValueError(f"env_config['env_id'] must be one of {geocbf_gym.ENV_IDS}, got {env_id!r}")
    shielded = config.get("shielded", True)
    if not isinstance(shielded, bool):
        raise ValueError(f"env_config['shielded'] must be a bool, got {shielded!r}")
    vector = "num_envs" in config
    shield_class = VectorCBFShield if vector else CBFShield
    shield_options = config.get("shield", {})
    if shield_options is None:
        shield_options = {}
    if not isinstance(shield_options, Mapping):
        raise ValueError(
            f"env_config['shield'] must be a dict of {shield_class.__name__} arguments, got {shield_options!r}"
        )
    if shield_options and not shielded:
        raise ValueError(
            f"env_config['shield'] = {dict(shield_options)!r} is given with shielded=False: it would be ignored"
        )
    accepted = [name for name in inspect.signature(shield_class.__init__).parameters if name not in ("self", "env")]
    unknown = sorted(set(shield_options) - set(accepted))
    if unknown:
        raise ValueError(
            f"env_config['shield'] has {unknown}, which {shield_class.__name__} does not take (it takes {accepted})"
        )
    env_kwargs = {key: value for key, value in config.items() if key not in _OWN_KEYS}
    where = "env_config (the env's keywords)"
    try:
        if vector:
            env = gym.make_vec(
                env_id, num_envs=config["num_envs"], vectorization_mode="vector_entry_point", **env_kwargs
            )
        else:
            env = gym.make(env_id, **env_kwargs)
        if not shielded:
            return env
        where = "env_config['shield']"
        return shield_class(env, **shield_options)
    except TypeError as exc:  # an unknown keyword, or a value of the wrong kind
        raise ValueError(f"{where}: {exc}") from None


def register(name: str = RLLIB_ENV) -> str:
    """Register :func:`make_env` with Ray Tune's registry (which RLlib reads) as ``name``; returns it."""
    from ray.tune.registry import register_env

    register_env(name, make_env)
    return name


def _violation_callback_class():
    from ray.rllib.callbacks.callbacks import RLlibCallback

    class ViolationCallback(RLlibCallback):
        """Counts violating, shield-changed and all env steps on every env runner (module docstring)."""

        def on_episode_step(self, *, episode, metrics_logger=None, **kwargs) -> None:
            """Add the latest step's ``info["violation"]`` and the shield's ``intervened`` to the sums."""
            info = episode.get_infos(-1)
            if "violation" not in info:  # the episode's reset: no step taken yet
                return
            shield = info.get("shield")
            metrics_logger.log_value("geocbf/steps", 1, reduce="lifetime_sum")
            metrics_logger.log_value("geocbf/violations", int(info["violation"]), reduce="lifetime_sum")
            metrics_logger.log_value(
                "geocbf/interventions", int(bool(shield and shield["intervened"])), reduce="lifetime_sum"
            )

    ViolationCallback.__module__, ViolationCallback.__qualname__ = __name__, "ViolationCallback"
    return ViolationCallback


def __getattr__(name: str):
    # ViolationCallback subclasses RLlib's callback class, so it is defined on first access and
    # the module imports without ray; its module and name make it picklable by reference.
    if name == "ViolationCallback":
        try:
            cls = _violation_callback_class()
        except ImportError as exc:
            raise ImportError(f"ViolationCallback needs RLlib: pip install -e '.[rllib]' ({exc})") from None
        globals()[name] = cls
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
