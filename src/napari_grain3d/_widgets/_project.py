"""A whole analysis in one folder: images, masks (as drawn), atoms as edited,
the 3D model and the report; and back into layers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.io import jsonable, atomic_write_bytes, atomic_write_text, extxyz_text
from ._layers import features3d, positions_from_points
from ._state import ATOMS_3D, atoms_name, mask_name, session

MARKER = "analysis.json"


def _npy_bytes(a) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, np.asarray(a))
    return buf.getvalue()


def save_analysis(viewer, folder) -> Path:
    """Write the viewer's analysis to ``folder`` (created); each file atomically."""
    s = session(viewer)
    if s.views[1] is None or s.views[2] is None:
        raise ValueError("nothing to save yet: set the two views first")
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    info = {"format": "napari-grain3d analysis", "version": 1, "axis_deg": s.axis_deg,
            "axes_deg": {str(k): a for k, a in s.axes_deg.items()}, "views": {}}
    files = {}
    for k in s.view_numbers():
        v = s.views[k]
        img = viewer.layers[v["layer"]].data
        files[f"view{k}.npy"] = _npy_bytes(img)
        entry = dict(v, image=f"view{k}.npy")
        if mask_name(k) in viewer.layers:
            sh = viewer.layers[mask_name(k)]
            entry["mask_shapes"] = [{"type": t, "vertices": np.asarray(d).tolist()}
                                    for t, d in zip(sh.shape_type, sh.data)]
        if atoms_name(k) in viewer.layers:
            pts = viewer.layers[atoms_name(k)]
            xy = positions_from_points(pts, v["pixel_size"])
            f = pts.features.copy() if len(pts.features) == len(xy) else pd.DataFrame()
            f = f.drop(columns=[c for c in ("x_A", "y_A") if c in f], errors="ignore")
            f.insert(0, "y_A", xy[:, 1])
            f.insert(0, "x_A", xy[:, 0])
            files[f"atoms_view{k}.csv"] = f.to_csv(index=False).encode()
            entry["atoms"] = f"atoms_view{k}.csv"
        m = s.models.get(k)
        if m is not None:
            entry["fit"] = {"probe": m.probe.to_dict(), "background": m.background,
                            "scale": m.scale, "params": m.params}
        info["views"][str(k)] = entry
    if s.model3d is not None:
        files["model.extxyz"] = extxyz_text(s.model3d).encode()
        info["model3d"] = {"file": "model.extxyz", "geometry1": s.model3d.geometry1.to_dict(),
                           "geometry2": s.model3d.geometry2.to_dict(),
                           "geometries": [g.to_dict() for g in s.model3d.geometries],
                           "residuals": s.model3d.residuals.to_dict(), "warnings": s.model3d.warnings}
    if s.report is not None:
        files["report.json"] = json.dumps(jsonable(s.report.to_dict()), indent=2,
                                          allow_nan=False).encode()
    # everything is formatted before anything is written
    text = json.dumps(jsonable(info), indent=2, allow_nan=False)
    for name, data in files.items():
        atomic_write_bytes(out / name, data)
    atomic_write_text(out / MARKER, text)
    return out


def is_analysis_folder(path) -> bool:
    return Path(path).is_dir() and (Path(path) / MARKER).exists()


def read_analysis(folder) -> list:
    """Layer data tuples for a saved analysis folder."""
    root = Path(folder)
    info = json.loads((root / MARKER).read_text())
    layers = []
    axes = info.get("axes_deg", {})
    for k in sorted(info["views"], key=int):
        v = info["views"][k]
        P = float(v["pixel_size"])
        meta = {"pixel_size_A": P, "tilt_deg": v["tilt_deg"],
                "axis_deg": axes.get(k, info["axis_deg"]), "grain3d_view": int(k)}
        image = np.load(root / v["image"])
        layers.append((image, {"name": v["layer"], "scale": (P, P), "metadata": meta},
                       "image"))
        shapes = v.get("mask_shapes") or []
        layers.append(([np.asarray(s["vertices"]) for s in shapes],
                       {"name": mask_name(int(k)), "scale": (P, P),
                        "shape_type": [s["type"] for s in shapes] or "polygon",
                        "face_color": [1, 1, 1, 0.35], "ndim": 2}, "shapes"))
        if v.get("atoms"):
            f = pd.read_csv(root / v["atoms"])
            rc = np.c_[f["y_A"], f["x_A"]] / P
            # the fit's probe and parameters travel with the atoms, so the 3D
            # stage can run on a reopened analysis without refitting
            pmeta = {"grain3d_fit": v.get("fit"), "pixel_size_A": P,
                     "image_shape": list(image.shape)}
            layers.append((rc, {"name": atoms_name(int(k)), "scale": (P, P), "features": f,
                                "face_color": "orange", "size": 0.8 / P,
                                "metadata": pmeta}, "points"))
    if (root / "model.extxyz").exists():
        layers += read_extxyz(root / "model.extxyz")
    return layers


def read_extxyz(path) -> list:
    """A 3D Points layer (z, y, x Å) coloured by z from an extended-XYZ model."""
    from ..core.io import read_model3d

    r, sig, _ = read_model3d(path)
    feats = features3d(r, sig)          # the bonds are found again on the atoms
    lo, hi = (np.percentile(r[:, 2], [1, 99]) if len(r) else (0.0, 1.0))
    return [(r[:, ::-1].copy(), {"name": ATOMS_3D, "features": feats, "face_color": "z",
                                 "face_colormap": "viridis",
                                 "face_contrast_limits": (float(lo), float(max(hi, lo + 1e-3))),
                                 "size": 0.7}, "points")]


def model_from_layer(layer):
    """The :class:`Model2D` of a reopened analysis: atoms as in the layer, the
    fit's probe, scale and background from its metadata; None if unknown."""
    from ..core.types import Model2D, ProbeParams

    meta = layer.metadata or {}
    fit = meta.get("grain3d_fit")
    if not fit:
        return None
    P = float(meta["pixel_size_A"])
    f = layer.features
    xy = np.asarray(layer.data, float)[:, ::-1] * P
    n = len(xy)
    if len(f) != n or not {"sigma_x_A", "sigma_y_A", "intensity"} <= set(f.columns):
        return None
    return Model2D(positions=xy, intensities=np.asarray(f["intensity"], float),
                   uncertainties=np.c_[f["sigma_x_A"], f["sigma_y_A"]].astype(float),
                   Z=np.asarray(f.get("Z", pd.Series(np.full(n, 6))), int),
                   probe=ProbeParams(**fit["probe"]), background=float(fit["background"]),
                   scale=float(fit["scale"]), pixel_size=P,
                   image_shape=tuple(meta["image_shape"]), params=dict(fit["params"]))
