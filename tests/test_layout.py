"""Dependency direction of the layers (docs/api.md), read from the import statements of every module."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "geocbf_gym"

# What each layer may import from the project, and which third-party packages are off limits.
ALLOWED = {
    "geometry": {"geometry"},
    "systems": {"geometry", "systems"},
    "control": {"geometry", "systems", "control"},
    "shields": {"geometry", "systems", "control", "shields", "envs"},
    "envs": {"geometry", "systems", "envs"},
}
FORBIDDEN_THIRD_PARTY = {
    "geometry": {"gymnasium", "stable_baselines3", "torch"},
    "systems": {"gymnasium", "stable_baselines3", "torch"},
    "control": {"gymnasium", "stable_baselines3", "torch"},
    "shields": {"stable_baselines3", "torch"},
    "envs": {"stable_baselines3", "torch"},
}


def _imports(path: Path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module


MODULES = sorted(p for p in PACKAGE.rglob("*.py") if p.parent != PACKAGE)


@pytest.mark.parametrize("path", MODULES, ids=[str(p.relative_to(PACKAGE)) for p in MODULES])
def test_imports_follow_the_dependency_direction(path):
    layer = path.relative_to(PACKAGE).parts[0]
    if layer not in ALLOWED:
        return  # train/ sits on top and may import anything
    for name in _imports(path):
        parts = name.split(".")
        if parts[0] == "geocbf_gym" and len(parts) > 1:
            assert parts[1] in ALLOWED[layer], f"{path.name}: {layer} must not import {name}"
        assert parts[0] not in FORBIDDEN_THIRD_PARTY[layer], f"{path.name}: {layer} must not import {name}"


def test_every_layer_is_checked():
    layers = {p.relative_to(PACKAGE).parts[0] for p in MODULES}
    assert layers <= set(ALLOWED) | {"train"}
    assert {"geometry", "systems", "envs"} <= layers


# One place per system: a system's manifold name is written in its systems file and its
# scenario file only, and no module branches on a system's name (issue: one compiled core).
MANIFOLD_NAMES = {"R3", "S2", "SO3", "SE3"}
SYSTEM_FILES = {
    "systems/point_mass.py",
    "systems/spherical_pendulum.py",
    "systems/pendulum3d.py",
    "systems/free_flyer.py",
    "envs/scenarios/point_mass_3d.py",
    "envs/scenarios/spherical_pendulum.py",
    "envs/scenarios/pendulum_3d.py",
    "envs/scenarios/free_flyer.py",
}


def _names_and_branches(source: str):
    """Lines of a module's string constants naming a manifold, and of its comparisons of a
    ``.manifold`` attribute with a constant."""
    names, branches = [], []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Constant) and node.value in MANIFOLD_NAMES:
            names.append(node.lineno)
        if isinstance(node, ast.Compare):
            sides = [node.left, *node.comparators]
            named = any(isinstance(side, ast.Attribute) and side.attr == "manifold" for side in sides)
            if named and any(isinstance(side, ast.Constant) for side in sides):
                branches.append(node.lineno)
    return names, branches


@pytest.mark.parametrize("path", MODULES, ids=[str(p.relative_to(PACKAGE)) for p in MODULES])
def test_no_module_outside_a_system_names_or_branches_on_one(path):
    relative = str(path.relative_to(PACKAGE))
    names, branches = _names_and_branches(path.read_text())
    assert not branches, f"{relative} branches on a manifold name at lines {branches}"
    if relative not in SYSTEM_FILES:
        assert not names, f"{relative} names a manifold (a dict or branch per system) at lines {names}"


def test_the_layout_check_sees_a_branch():
    # The check itself: the code this issue removed (a dict per manifold, a branch on one) fails it.
    names, branches = _names_and_branches('LIMITS = {"R3": 30.0}\nif system.manifold == "S2":\n    pass\n')
    assert names == [1, 2] and branches == [2]
