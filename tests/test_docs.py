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
