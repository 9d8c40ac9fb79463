"""The scripts in examples/ run at a tiny size, through the public API only, with zero
violations (each exits with status 1 on a violation under the shield)."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
TINY = {
    "sb3_ppo_shielded.py": ["--timesteps", "2048", "--eval-episodes", "1", "--env", "geocbf/PointMass3D-v0"],
    "sb3_sac_shielded.py": ["--timesteps", "300", "--eval-episodes", "1"],
    "cleanrl_ppo_vector.py": ["--num-envs", "8", "--num-steps", "32", "--timesteps", "512"],
}
# What the examples may import from the package: what a user of the library imports.
PUBLIC = {"geocbf_gym", "geocbf_gym.shields", "geocbf_gym.train.rollout"}


def test_every_example_is_run_here():
    assert sorted(TINY) == sorted(path.name for path in EXAMPLES.glob("*.py"))


@pytest.mark.slow  # three trainings, each in a fresh process
@pytest.mark.parametrize("script", sorted(TINY))
def test_example_runs_with_zero_violations(script):
    run = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *TINY[script]], capture_output=True, text=True, timeout=600
    )
    assert run.returncode == 0, run.stdout + run.stderr
    training = [line for line in run.stdout.splitlines() if line.startswith("training:")]
    assert len(training) == 1 and training[0].startswith("training: 0 violating steps in "), run.stdout
    steps = int(training[0].split(" in ")[1].split()[0])
    assert steps >= int(TINY[script][TINY[script].index("--timesteps") + 1])


@pytest.mark.parametrize("script", sorted(TINY))
def test_examples_use_only_the_public_api(script):
    tree = ast.parse((EXAMPLES / script).read_text())
    modules = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    modules |= {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    ours = {module for module in modules if module.split(".")[0] == "geocbf_gym"}
    assert ours <= PUBLIC, ours - PUBLIC
