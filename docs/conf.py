"""Sphinx configuration of the kprlang documentation (MyST Markdown pages, API pages from docstrings).

Build: ``python -m sphinx -W -b html docs docs/_build/html`` (tests/test_docs.py builds it so). The
diagnostics reference and the environment vocabularies are generated at build time by ``_ext/kprdocs.py``
from `kprlang.explanations` and `kprlang.vocab`: they are never edited by hand.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent / "_ext"))

project = "kprlang"
author = "the kprlang maintainers"
extensions = ["myst_parser", "sphinx.ext.autodoc", "sphinx.ext.napoleon", "sphinx.ext.mathjax", "kprdocs"]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
exclude_patterns = ["_build", "README.md"]
myst_enable_extensions = ["colon_fence", "dollarmath"]
myst_heading_anchors = 3
default_role = "code"
"""Single backticks in docstrings (`name`) render as code: the docstrings use them for names."""
autodoc_member_order = "bysource"
autodoc_typehints = "description"
napoleon_google_docstring = True
napoleon_numpy_docstring = False
html_theme = "alabaster"
html_static_path: list[str] = []
suppress_warnings = ["myst.header"]
