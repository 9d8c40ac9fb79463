"""Shared fixtures: the three systems, and a moving point of each kind for each manifold."""

import os

import pytest
from hypothesis import settings

from .helpers import SYSTEMS

# Tests draw off-screen, including render_mode="human".
os.environ.setdefault("MPLBACKEND", "Agg")

# In CI the property tests replay the same examples every run (no flaky discoveries on main);
# locally they explore new ones.
settings.register_profile("ci", derandomize=True, deadline=None)
if os.environ.get("CI"):
    settings.load_profile("ci")


@pytest.fixture(params=list(SYSTEMS), ids=list(SYSTEMS))
def system(request):
    return SYSTEMS[request.param]
