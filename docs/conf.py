"""Sphinx configuration of the torchrl_cady documentation (``bash scripts/docs.sh`` builds it).

The build reads no network: intersphinx uses the inventories committed in ``_inv/`` (see
``_inv/make_inventories.py``), and the tutorials in ``tutorials_src/`` run on the CPU in seconds.
Every reference must resolve (``nitpicky``) and ``scripts/docs.sh`` turns warnings into errors.
"""
from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "_ext"))

import torchrl_cady  # noqa: E402

project = "torchrl_cady"
author = "torchrl_cady contributors"
copyright = "torchrl_cady contributors"
release = version = torchrl_cady.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.intersphinx",
    "sphinx.ext.mathjax",
    "sphinx-mathjax-offline",  # copies MathJax into _static: the pages need no network to show math
    "myst_parser",
    "sphinx_gallery.gen_gallery",
    "cady_api",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "_inv", "_ext", "tutorials_src"]
# the figures' CSV and Markdown tables beside the PNGs are data, not pages
exclude_patterns += ["figures/**", "results/**"]

nitpicky = True
nitpick_ignore_regex = [
    # gymnasium's docs have no inventory here (only torch, tensordict and torchrl do): our envs'
    # gymnasium base classes stay unlinked.
    ("py:class", r"gymnasium\..*"),
    # nor do Python's and numpy's: annotations naming these stay unlinked.
    ("py:class", r"pathlib\.Path"),
    ("py:class", r"numpy\.ndarray"),
]

# --- autodoc / napoleon: Google-style docstrings, annotations shown in the description ---------
autodoc_member_order = "bysource"
# An override without a docstring shows nothing, not the docstring of the torch / torchrl /
# gymnasium method it overrides (those name things of their own docs, in their own words).
autodoc_inherit_docstrings = False
autodoc_typehints = "description"
autodoc_typehints_description_target = "documented_params"
autosummary_generate = False  # the API pages are written by the cady_api extension
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False

# --- intersphinx: local inventories only ----------------------------------------------------------
intersphinx_mapping = {
    "torch": ("https://docs.pytorch.org/docs/stable/", str(HERE / "_inv" / "torch.inv")),
    "tensordict": ("https://docs.pytorch.org/tensordict/stable/", str(HERE / "_inv" / "tensordict.inv")),
    "torchrl": ("https://docs.pytorch.org/rl/stable/", str(HERE / "_inv" / "torchrl.inv")),
}

# --- MyST: the Markdown pages stay where they are -------------------------------------------------
myst_enable_extensions = ["dollarmath", "colon_fence"]
myst_heading_anchors = 3

# --- sphinx-gallery: the tutorials run at every build; one failing fails the build ----------------
sphinx_gallery_conf = {
    "examples_dirs": "tutorials_src",
    "gallery_dirs": "tutorials",
    "filename_pattern": r".*\.py$",  # run every tutorial, not only plot_*.py
    "run_stale_examples": True,  # the build executes them, always: they cannot drift from the code
    "abort_on_example_error": True,
    "write_computation_times": False,
    "download_all_examples": False,
    "reset_modules": ("matplotlib", "seaborn"),
    "within_subsection_order": "tutorial_order.quickstart_first",
    "remove_config_comments": True,
}
# The gallery's output is rewritten at every build anyway (run_stale_examples): clear it first, so
# a renamed or deleted tutorial leaves no stale page behind (an orphan page fails the -W build).
shutil.rmtree(HERE / sphinx_gallery_conf["gallery_dirs"], ignore_errors=True)
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("WANDB_SILENT", "true")

# --- HTML -----------------------------------------------------------------------------------------
html_theme = "furo"
html_title = f"torchrl_cady {version}"
html_static_path: list[str] = []
html_show_sourcelink = False
