"""Sphinx configuration of ofdr's documentation (``sphinx-build -W -b html docs docs/_build/html``)."""

from __future__ import annotations

import ofdr

project = "ofdr"
author = "the ofdr developers"
release = version = ofdr.__version__
copyright = "2026, the ofdr developers"

extensions = [
    "myst_parser",  # the pages are Markdown, so they also read well on GitHub
    "sphinx.ext.autodoc",
    "numpydoc",  # the docstrings are numpydoc
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "sphinxarg.ext",  # the CLI reference, generated from ofdr.cli.build_parser
]

source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
exclude_patterns = ["_build"]
myst_heading_anchors = 3  # GitHub-style anchors, so links between pages work on GitHub and here
myst_enable_extensions = ["dollarmath"]
# The scenario-file examples hold `[[...]]` placeholders, which the TOML lexer cannot read.
suppress_warnings = ["misc.highlighting_failure"]

autodoc_member_order = "bysource"
autodoc_typehints = "none"  # numpydoc's Parameters sections carry the types and shapes
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_validation_checks: set[str] = set()

html_theme = "alabaster"
html_title = f"ofdr {release}"
html_static_path: list[str] = []
