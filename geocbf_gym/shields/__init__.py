"""Safety shields: :class:`CBFShield` wraps a geocbf env and projects every action through the
geometric CBF(-CLF)-QP (``geocbf_gym.control``)."""

from geocbf_gym.shields.cbf_shield import DEFAULT_ENERGY_LIMIT, DEFAULT_LINEAR_RATE, DEFAULT_MARGIN, CBFShield

__all__ = ["DEFAULT_ENERGY_LIMIT", "DEFAULT_LINEAR_RATE", "DEFAULT_MARGIN", "CBFShield"]
