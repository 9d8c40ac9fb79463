"""The documentation builds with every warning an error, and cites no file outside the repository."""

import subprocess
import sys
from pathlib import Path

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
