"""Sphinx configuration of the geocbf_gym documentation (build: see the README)."""

from __future__ import annotations

import geocbf_gym

project = "geocbf_gym"
author = "geocbf_gym developers"
release = version = geocbf_gym.__version__
copyright = "2026, geocbf_gym developers"

# MathJax comes with the build (sphinx-mathjax-offline copies it into _static and points
# mathjax_path at it), so the pages read without a network.
extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx-mathjax-offline",
]
source_suffix = {".md": "markdown"}
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 3
exclude_patterns = ["_build"]

html_theme = "furo"
html_title = f"geocbf_gym {release}"
html_static_path = ["_static"]

autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "show-inheritance": True}
napoleon_google_docstring = True
napoleon_numpy_docstring = False
# The docstrings write symbols in double backticks and formulas in plain Unicode.
default_role = "code"
nitpicky = False
autodoc_inherit_docstrings = False  # gymnasium's own docstrings are not written for this build


def _escape_bars(app, what, name, obj, options, lines) -> None:
    """The docstrings write norms as |x|, which reStructuredText would read as substitutions:
    escape every bar outside ``literal`` text."""
    for index, line in enumerate(lines):
        parts = line.split("``")
        lines[index] = "``".join(part if k % 2 else part.replace("|", "\\|") for k, part in enumerate(parts))


def setup(app) -> None:
    app.connect("autodoc-process-docstring", _escape_bars)
