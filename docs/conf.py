"""Sphinx configuration of the jaxctcr documentation (``make docs``).

Sphinx with myst-nb: the notebooks in ``notebooks/`` are executed at build time through
jupyter-cache (a notebook whose code did not change is not run again), the API reference is
autodoc over every name in ``jaxctcr.__all__`` and the CLI reference walks
``jaxctcr.cli.build_parser()``, so new public names and new verbs appear without editing the site.
"""

import os
import pathlib
import sys

DOCS = pathlib.Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(DOCS / "_ext"))
sys.path.insert(0, str(ROOT))

# The notebooks' kernels inherit this process's environment: the reduced grids the test suite
# uses (unless the caller asks for the full ones), on the CPU, with figures inline.
os.environ.setdefault("JAXCTCR_NOTEBOOK_SMALL", "1")
if os.environ["JAXCTCR_NOTEBOOK_SMALL"] in ("", "0"):
    del os.environ["JAXCTCR_NOTEBOOK_SMALL"]
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ["MPLBACKEND"] = "module://matplotlib_inline.backend_inline"
os.environ["JAXCTCR_DOCS_EXT"] = str(DOCS / "_ext")

import generate  # noqa: E402  (docs/_ext/generate.py: the pages made from the code)

generate.all_pages(DOCS, ROOT)

project = "jaxctcr"
author = "the jaxctcr developers"
copyright = "the jaxctcr developers"
import jaxctcr  # noqa: E402

release = version = jaxctcr.__version__

extensions = [
    "myst_nb",
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "jaxctcr_cli",
    "public_refs",
    "plain_docstrings",
]

exclude_patterns = ["_build", "Thumbs.db", ".DS_Store", "**.ipynb_checkpoints"]
html_theme = "furo"
html_title = f"jaxctcr {release}"
html_static_path = []
nitpicky = True

# Markdown (MyST) and notebooks
myst_enable_extensions = ["colon_fence", "dollarmath", "deflist"]
myst_heading_anchors = 3
nb_execution_mode = "cache"
# one cache per grid size: the cache is keyed on the code, which is the same for both
nb_execution_cache_path = str(DOCS / "_build" / (".jupyter_cache-small" if os.environ.get("JAXCTCR_NOTEBOOK_SMALL")
                                                  else ".jupyter_cache-full"))
nb_execution_timeout = 900
nb_execution_raise_on_error = True        # a failing cell fails the build
nb_execution_show_tb = True
nb_merge_streams = True

# API reference
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_default_options = {"members": True, "undoc-members": True}
autodoc_inherit_docstrings = False
# docstrings: "Arguments:" / "Returns:" sections through napoleon's Google style, and plain text where
# a docstring is not reStructuredText (docs/_ext/plain_docstrings.py)
