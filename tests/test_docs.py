"""The API reference (docs/api, Sphinx + numpydoc) builds without a warning:
every public name documented, each parameter in its numpydoc section, none
unknown, and a Returns section wherever something is returned."""

from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs" / "api"


def test_api_reference_builds_without_warnings(tmp_path):
    pytest.importorskip("sphinx")
    pytest.importorskip("numpydoc")
    from sphinx.cmd.build import build_main

    assert build_main(["-W", "--keep-going", "-b", "html", "-q", str(DOCS), str(tmp_path)]) == 0
