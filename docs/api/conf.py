"""Sphinx configuration of the napari-grain3d API reference.

Build: ``python -m sphinx -W --keep-going -b html docs/api <outdir>``.
"""

import os
import sys

# the package from this checkout (src layout), whether installed or not
sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", "src")))

project = "napari-grain3d"
author = "napari-grain3d developers"
copyright = "napari-grain3d developers"

extensions = ["sphinx.ext.autodoc", "numpydoc"]

html_theme = "alabaster"
exclude_patterns = ["_build"]

autodoc_member_order = "bysource"
autodoc_typehints = "none"           # the types are in the numpydoc sections

numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False

# every parameter documented (PR01), no unknown parameter documented (PR02),
# and a Returns section (RT01)
numpydoc_validation_checks = {"PR01", "PR02", "RT01"}
# RT01 may be waived only where nothing is returned; numpydoc already skips
# functions without a valued ``return`` (generators that return their result
# document it under Returns as well as Yields), so nothing is excluded
numpydoc_validation_exclude = set()


def _skip_class_fields(app, what, name, obj, skip, options):
    """Leave a class's data attributes (its dataclass fields) out of the member
    listing: the class docstring's Parameters section documents them."""
    if what == "class" and not (callable(obj) or isinstance(obj, property)):
        return True
    return None


def setup(app):
    app.connect("autodoc-skip-member", _skip_class_fields)
