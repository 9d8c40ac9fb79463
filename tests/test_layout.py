"""Dependency direction of DESIGN.md, read from the import statements of every module."""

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
