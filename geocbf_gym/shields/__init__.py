"""Safety shields: :class:`CBFShield` wraps a geocbf env and projects every action through the
geometric CBF(-CLF)-QP (``geocbf_gym.control``); :class:`VectorCBFShield` does the same for a
native vector env, all N QPs at once; both are built on ``core.py`` (filter, report, counters)."""

from geocbf_gym.shields.cbf_shield import CBFShield
from geocbf_gym.shields.core import (
    DEFAULT_LINEAR_RATE,
    MAX_CONTROL_PERIOD,
    MAX_ROBUST_CONTROL_PERIOD,
    ShieldBypassError,
)
from geocbf_gym.shields.vector_shield import VectorCBFShield

__all__ = [
    "DEFAULT_LINEAR_RATE",
    "MAX_CONTROL_PERIOD",
    "MAX_ROBUST_CONTROL_PERIOD",
    "CBFShield",
    "ShieldBypassError",
    "VectorCBFShield",
]
