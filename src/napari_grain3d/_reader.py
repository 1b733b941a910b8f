"""npe2 readers: a saved napari-grain3d analysis folder, and ``.extxyz`` 3D models."""

from __future__ import annotations

from pathlib import Path


def get_reader(path):
    if isinstance(path, list):
        if len(path) != 1:
            return None
        path = path[0]
    p = Path(path)
    from ._widgets._project import is_analysis_folder

    if is_analysis_folder(p):
        return _read_folder
    if p.suffix.lower() == ".extxyz" and p.is_file():
        return _read_extxyz
    return None


def _one(path):
    return path[0] if isinstance(path, list) else path


def _read_folder(path):
    from ._widgets._project import read_analysis

    return read_analysis(_one(path))


def _read_extxyz(path):
    from ._widgets._project import read_extxyz

    return read_extxyz(_one(path))
