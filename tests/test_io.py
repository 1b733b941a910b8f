"""Results appear complete or not at all."""

import os

import pytest

from napari_grain3d.core import io as gio


def test_atomic_write_replaces_whole_file(tmp_path):
    p = tmp_path / "a.txt"
    gio.atomic_write_text(p, "old")
    gio.atomic_write_text(p, "new content")
    assert p.read_text() == "new content"


def test_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path, monkeypatch):
    p = tmp_path / "a.txt"
    gio.atomic_write_text(p, "old")

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        gio.atomic_write_text(p, "new")
    assert p.read_text() == "old"
    assert [f.name for f in tmp_path.iterdir()] == ["a.txt"]


def test_read_image_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        gio.read_image(tmp_path / "nope.npy")
    (tmp_path / "x.xyz").write_text("1")
    with pytest.raises(ValueError, match="rosettasciio|reader"):
        gio.read_image(tmp_path / "x.xyz")


def test_atomic_writes_have_ordinary_permissions(tmp_path):
    import os
    import stat

    from napari_grain3d.core.io import atomic_write_text

    atomic_write_text(tmp_path / "a.txt", "x")
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE((tmp_path / "a.txt").stat().st_mode) == 0o666 & ~umask
