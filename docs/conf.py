"""Sphinx configuration of the ngorgano documentation.

Build offline, warnings as errors (what CI runs)::

    pip install ".[docs]"
    sphinx-build -W --keep-going -b html docs docs/_build/html

Nothing is downloaded at build time and no example is run: the gallery shows the picture
each example writes into ``docs/_static/examples/`` when it is run by hand.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE / "_ext"))
os.environ.setdefault("PYVISTA_OFF_SCREEN", "true")

import ngorgano  # noqa: E402

project = "ngorgano"
author = "the ngorgano developers"
copyright = "the ngorgano developers"  # noqa: A001 - Sphinx's name
release = ngorgano.__version__
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "ngorgano_reference",  # docs/_ext: the generated reference pages and the docstring check
]

# the gallery needs examples/ with its README; without it the page says where examples go
EXAMPLES = ROOT / "examples"
if any((EXAMPLES / f"README.{ext}").is_file() for ext in ("rst", "txt")):
    extensions.append("sphinx_gallery.gen_gallery")
    (HERE / "gallery" / "index.md").unlink(missing_ok=True)  # the placeholder below, if left over
    sphinx_gallery_conf = {
        "examples_dirs": "../examples",
        "gallery_dirs": "gallery",
        "filename_pattern": r"/plot_",
        "plot_gallery": "False",  # 3D runs take minutes: the pictures come from docs/_static/examples
        "download_all_examples": False,
        "remove_config_comments": True,
        "within_subsection_order": "FileNameSortKey",
        "show_memory": False,
        "show_signature": False,
        "write_computation_times": False,
    }
else:
    gallery_index = HERE / "gallery" / "index.md"
    gallery_index.parent.mkdir(exist_ok=True)
    text = "# Examples\n\nThe gallery is built from the scripts in `examples/`; there are none yet.\n"
    if not gallery_index.is_file() or gallery_index.read_text(encoding="utf-8") != text:
        gallery_index.write_text(text, encoding="utf-8")

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "_ext", "Thumbs.db", ".DS_Store", "gallery/*.ipynb", "gallery/*.py"]
templates_path: list[str] = []
# _static holds the examples' pictures once they have run; a fresh clone may have none
html_static_path = ["_static"] if (HERE / "_static").is_dir() else []

# Markdown
myst_enable_extensions = ["colon_fence", "deflist", "dollarmath", "amsmath", "attrs_inline"]
myst_heading_anchors = 3

# API from the numpy-style docstrings
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_default_options = {"show-inheritance": False}
autodoc_mock_imports: list[str] = []
napoleon_google_docstring = False
napoleon_numpy_docstring = True
napoleon_use_rtype = False
napoleon_use_ivar = True  # "Attributes" of a class with documented properties: no second entry

# a cross-reference to ngorgano that does not resolve is an error; other projects' names are
# not linked (no inventories are fetched: the build is offline)
nitpicky = True
nitpick_ignore_regex = [(r"py:.*", r"(?!ngorgano\b).*"), (r"py:.*", r".*\._\w+.*")]  # and private names

html_theme = "furo"
html_title = f"ngorgano {release}"
html_theme_options = {"source_repository": "", "navigation_with_keys": True}
html_show_sourcelink = False
