"""npe2 writers: atoms (a Points layer) → CSV in Å; a 3D Points layer →
extended XYZ via ASE."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from .core.io import atomic_write_text


def _positions_A(data, meta):
    """(N, D) ``(x, y[, z])`` Å from a layer's data and scale (napari order reversed)."""
    d = np.asarray(data, float)
    scale = np.asarray(meta.get("scale", np.ones(d.shape[1])), float)
    return (d * scale)[:, ::-1]


def write_points_csv(path: str, data, meta: dict) -> list[str]:
    xyz = _positions_A(data, meta)
    cols = ["x_A", "y_A", "z_A"][:xyz.shape[1]]
    f = pd.DataFrame(xyz, columns=cols)
    feats = meta.get("features")
    if feats is not None and len(feats) == len(f):
        feats = pd.DataFrame(feats).drop(columns=[c for c in cols if c in feats],
                                         errors="ignore")
        f = pd.concat([f, feats.reset_index(drop=True)], axis=1)
    atomic_write_text(Path(path), f.to_csv(index=False))
    return [path]


def write_points_extxyz(path: str, data, meta: dict) -> list[str]:
    import io

    from ase import Atoms
    from ase.io import write

    xyz = _positions_A(data, meta)
    if xyz.shape[1] != 3:
        raise ValueError("extended XYZ needs a 3D Points layer (the reconstructed atoms); "
                         "write 2D atoms as CSV")
    atoms = Atoms(numbers=np.full(len(xyz), 6), positions=xyz)
    feats = meta.get("features")
    if feats is not None and "sigma_z_A" in getattr(feats, "columns", []):
        atoms.new_array("sigma_z_A", np.asarray(feats["sigma_z_A"], float))
    buf = io.StringIO()
    write(buf, atoms, format="extxyz")
    atomic_write_text(Path(path), buf.getvalue())
    return [path]
