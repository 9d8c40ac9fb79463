"""The documentation builds with every warning an error, and cites no file outside the repository."""

import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import geocbf_gym

ROOT = Path(__file__).resolve().parents[1]


def test_the_docs_build_with_warnings_as_errors(tmp_path):
    # A broken reference, a bad docstring or a missing page fails the build (-W), and every
    # problem is listed (--keep-going).
    result = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-b", "html", "-q", str(ROOT / "docs"), str(tmp_path)],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr
    pages = {path.relative_to(tmp_path).as_posix() for path in tmp_path.rglob("*.html")}
    for page in ("index.html", "api.html", "theory/qp.html", "theory/sampled-data.html", "theory/paper.html"):
        assert page in pages, page
    assert "CBFShield" in (tmp_path / "api.html").read_text()
    # The pages read offline: MathJax is a file of the build, and no page loads a script from
    # another site (it came from a CDN before).
    theory = (tmp_path / "theory" / "qp.html").read_text()
    script = re.search(r'<script[^>]*src="([^"]*mathjax[^"]*)"', theory, re.IGNORECASE)
    assert script is not None and not script.group(1).startswith(("http:", "https:", "//")), script
    assert (tmp_path / "theory" / script.group(1).split("?")[0]).resolve().is_file()
    for page in tmp_path.rglob("*.html"):
        remote = re.findall(r'<script[^>]*src="((?:https?:)?//[^"]*)"', page.read_text())
        assert not remote, (page.name, remote)


def test_no_file_cites_the_planning_documents():
    # The project stands alone: its docs pages replaced the planning documents it once cited.
    names = ("SPEC" + ".md", "DESIGN" + ".md")
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    citing = [
        path
        for path in tracked
        if path.endswith((".py", ".md", ".toml", ".txt", ".cfg")) and any(n in (ROOT / path).read_text() for n in names)
    ]
    assert citing == []


def test_the_env_pages_are_written_from_the_current_envs():
    # docs/envs/*.md come from the env docstrings, systems and scenario files
    # (docs/_scripts/env_pages.py); a change to any of them must regenerate the pages.
    import importlib.util

    import geocbf_gym

    spec = importlib.util.spec_from_file_location("env_pages", ROOT / "docs" / "_scripts" / "env_pages.py")
    env_pages = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(env_pages)
    for env_id in geocbf_gym.ENV_IDS:
        name = env_id.split("/")[1].removesuffix("-v0")
        committed = (ROOT / "docs" / "envs" / f"{name}.md").read_text()
        assert committed == env_pages.page(env_id), f"docs/envs/{name}.md is stale: run docs/_scripts/env_pages.py"
        assert (ROOT / "docs" / "_static" / "envs" / f"{name}.gif").stat().st_size > 10_000


def test_the_public_docstrings_follow_the_convention():
    # The package's lint configuration (pyproject.toml, [tool.ruff.lint]) includes the docstring
    # rules: Google's convention with the project's two differences, and every public module,
    # class, function and method documented.  (--select on the command line would drop the
    # configured ignores, so the configuration is used as it is.)
    result = subprocess.run(
        [sys.executable, "-m", "ruff", "check", "geocbf_gym"], cwd=ROOT, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stdout + result.stderr


# ----------------------------------------------------------------------------- stated spaces
_BOX = re.compile(r"`Box\((-?inf|-?\d+), (-?inf|-?\d+), \((\d+),\), float32\)`")


def _section(text: str, heading: str) -> str:
    return text.split(f"## {heading}\n", 1)[1].split("\n## ", 1)[0]


def _table_rows(text: str) -> dict[str, list[str]]:
    """The rows of the Markdown tables in ``text`` whose first cell names an env id, by id."""
    rows = {}
    for line in text.splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        found = re.search(r"`(geocbf/[\w-]+)`", cells[0]) if line.lstrip().startswith("|") else None
        if found:
            rows[found.group(1)] = cells[1:]
    return rows


@pytest.mark.parametrize("env_id", geocbf_gym.ENV_IDS)
def test_every_page_states_the_spaces_slots_and_limits_the_env_has(env_id):
    env = gym.make(env_id).unwrapped
    m, size, slots = env.action_space.shape[0], env.observation_space.shape[0], env.max_regions
    page = (ROOT / "docs" / "envs" / f"{env_id.split('/')[1].removesuffix('-v0')}.md").read_text()
    action = _BOX.search(_section(page, "Action Space")).groups()
    observation = _BOX.search(_section(page, "Observation Space")).groups()
    assert action == (str(int(env.action_space.low[0])), str(int(env.action_space.high[0])), str(m))
    assert observation == ("-inf", "inf", str(size))
    assert f"a scenario has 1 to {slots} regions" in page

    index = _table_rows((ROOT / "docs" / "envs" / "index.md").read_text())[env_id]
    assert re.findall(r"\d+", index[1])[-1] == str(m) and index[2] == str(size)

    guide = _table_rows((ROOT / "docs" / "guides" / "using-envs.md").read_text())[env_id]
    stated_limits = {float(x) for x in re.findall(r"(\d+(?:\.\d+)?) (?:N|\(a normalised)", guide[1])}
    assert guide[0] == str(m) and guide[2] == str(slots) and guide[3] == str(size)
    assert stated_limits == {float(x) for x in np.unique(env.action_limit)}
