"""Layers ↔ the core's data classes.  Only these functions know napari's axis
order: 2D layers hold ``(row, col)`` in pixels with ``scale = (P, P)`` (so the
viewer shows Å); 3D layers hold ``(z, y, x)`` in Å."""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..core.types import Model2D, Model3D, View


def upsert(viewer, name, kind, data, **kwargs):
    """Update the layer called ``name`` in place (data, features, scale, …) or
    add it: rerunning a stage never piles up duplicates."""
    import napari.layers

    if name in viewer.layers:
        layer = viewer.layers[name]
        if isinstance(layer, getattr(napari.layers, kind.capitalize())):
            with layer.events.blocker_all():
                for key in ("scale", "translate"):
                    if key in kwargs:
                        setattr(layer, key, kwargs[key])
            layer.data = data
            for key, v in kwargs.items():
                if key in ("scale", "translate", "name"):
                    continue
                try:
                    setattr(layer, key, v)
                except (AttributeError, TypeError, ValueError):
                    pass
            return layer
        viewer.layers.remove(name)
    return getattr(viewer, f"add_{kind}")(data, name=name, **kwargs)


def pixel_size_of(layer) -> float | None:
    """Å per pixel from a layer's scale (or the reader's metadata), if known."""
    meta = getattr(layer, "metadata", {}) or {}
    for key in ("pixel_size_A", "pixel_size"):
        if meta.get(key):
            return float(meta[key])
    s = np.asarray(layer.scale)[-2:]
    if np.allclose(s, s[0]) and not np.isclose(s[0], 1.0):
        return float(s[0])
    return None


def mask_from_shapes(shapes_layer, shape) -> np.ndarray | None:
    """Boolean mask (True = excluded) from the polygons/ellipses the user drew."""
    if shapes_layer is None or len(shapes_layer.data) == 0:
        return None
    m = shapes_layer.to_masks(mask_shape=shape)
    return np.any(m, axis=0) if len(m) else None


def view_from_layers(image_layer, pixel_size, tilt_deg, shapes_layer=None, name=None) -> View:
    img = np.asarray(image_layer.data, dtype=float)
    if img.ndim != 2:
        raise ValueError(f"layer '{image_layer.name}' is {img.ndim}D; pick a single 2D image "
                         f"(take one frame of a stack first)")
    return View(img, pixel_size, mask=mask_from_shapes(shapes_layer, img.shape),
                tilt_deg=tilt_deg, name=name or image_layer.name)


def atoms_features(model: Model2D) -> pd.DataFrame:
    return pd.DataFrame({
        "intensity": model.intensities, "sigma_x_A": model.uncertainties[:, 0],
        "sigma_y_A": model.uncertainties[:, 1], "Z": model.Z,
        "x_A": model.positions[:, 0], "y_A": model.positions[:, 1]})


def points_from_model(model: Model2D) -> np.ndarray:
    """(N, 2) ``(row, col)`` pixels for a Points layer with ``scale = (P, P)``."""
    return model.positions_px[:, ::-1].copy()


def points_edited(points_layer, model: Model2D) -> bool:
    """Has the user added, deleted or moved atoms since ``model`` was shown?"""
    d = np.asarray(points_layer.data)
    return d.shape != (model.n_atoms, 2) or not np.allclose(d, points_from_model(model))


def positions_from_points(points_layer, pixel_size) -> np.ndarray:
    """(N, 2) ``(x, y)`` Å of whatever the Points layer holds now (the user's edits)."""
    d = np.asarray(points_layer.data, float).reshape(-1, 2)
    return d[:, ::-1] * pixel_size


def points3d(model: Model3D) -> tuple[np.ndarray, pd.DataFrame]:
    r = model.positions
    feats = pd.DataFrame({"z": r[:, 2], "x": r[:, 0], "y": r[:, 1],
                          "sigma_z_A": model.uncertainties[:, 2],
                          "index_view1": model.index1, "index_view2": model.index2})
    return r[:, ::-1].copy(), feats


def bond_vectors3d(positions, bonds) -> tuple[np.ndarray, pd.DataFrame]:
    """Vectors layer data (M, 2, 3) in (z, y, x) with each bond's mean z."""
    p = np.asarray(positions)[:, ::-1]
    b = np.asarray(bonds, int).reshape(-1, 2)
    start = p[b[:, 0]]
    vec = p[b[:, 1]] - start
    z = 0.5 * (np.asarray(positions)[b[:, 0], 2] + np.asarray(positions)[b[:, 1], 2])
    return np.stack([start, vec], axis=1), pd.DataFrame({"z": z})


def bond_vectors2d(positions_A, bonds, pixel_size) -> np.ndarray:
    """Vectors layer data (M, 2, 2) in (row, col) pixels for ``scale = (P, P)``."""
    p = np.asarray(positions_A)[:, ::-1] / pixel_size
    b = np.asarray(bonds, int).reshape(-1, 2)
    return np.stack([p[b[:, 0]], p[b[:, 1]] - p[b[:, 0]]], axis=1)
