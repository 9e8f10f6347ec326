"""Sphinx configuration of the koopman_place documentation.

Build (from the repository root)::

    python -m sphinx -W -b html docs docs/_build/html
"""

import os
import pathlib
import sys

DOCS = pathlib.Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(ROOT))      # this tree's packages win over an installed copy
sys.path.insert(0, str(DOCS))

# The gallery runs every example on the small budget (seconds each) and never
# opens a window; set these before sphinx-gallery imports anything.
os.environ.setdefault("KOOPMAN_PLACE_EXAMPLE_BUDGET", "small")
os.environ["SHOW"] = "0"
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

from _mdinclude import write_includes

import koopman_place

# The README is the one source of these texts.
write_includes(ROOT, DOCS / "_generated", {
    "decisions": ("README.md", "Decisions"),
    "matlab": ("README.md", "From MATLAB"),
    "reproducing": ("README.md", "Reproducing Table 1"),
    "deploy": ("README.md", "Deploy"),
})

project = "koopman_place"
author = "koopman_place developers"
copyright = "koopman_place developers"
release = koopman_place.__version__
version = release

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "numpydoc",
    "sphinx_gallery.gen_gallery",
]

templates_path = ["_templates"]
exclude_patterns = ["_build", "_generated", "img", "**/README.md"]
source_suffix = {".rst": "restructuredtext"}
nitpicky = False
default_role = "obj"

# API reference: one generated page per public object, following each module's __all__.
autosummary_generate = True
autosummary_ignore_module_all = False
autodoc_default_options = {"member-order": "bysource"}
autodoc_typehints = "none"
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False

sphinx_gallery_conf = {
    "examples_dirs": str(ROOT / "examples"),
    "gallery_dirs": "auto_examples",
    "filename_pattern": r".*\.py$",          # run every example ...
    "ignore_pattern": r"^_",                  # ... but not the shared _session.py
    "within_subsection_order": "FileNameSortKey",
    "image_scrapers": ("matplotlib",),
    "abort_on_example_error": True,
    "download_all_examples": False,
    "remove_config_comments": True,
    "show_memory": False,
}

html_theme = "alabaster"
html_static_path = []
html_title = f"koopman_place {release}"
