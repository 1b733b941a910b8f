"""Reading images and masks; writing results atomically (complete or not at all)."""

from __future__ import annotations

import csv
import io as _io
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from .types import Model2D

__all__ = ["read_image", "read_mask", "write_model2d", "atomic_write_text", "read_atoms_csv",
           "write_reconstruction", "extxyz_text", "read_model3d"]


def read_image(path) -> np.ndarray:
    """Read a 2D image from ``.npy``, TIFF, or (with rosettasciio) microscope formats."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"no such image file: {p}")
    suffix = p.suffix.lower()
    if suffix == ".npy":
        arr = np.load(p, allow_pickle=False)
    elif suffix in (".tif", ".tiff"):
        import tifffile

        arr = tifffile.imread(p)
    else:
        try:
            import rsciio  # noqa: F401
        except ImportError:
            raise ValueError(
                f"cannot read {p.name}: use .npy or TIFF, or install rosettasciio "
                "(pip install 'napari-grain3d[io]') for microscope formats") from None
        arr = _read_with_rsciio(p)
    return np.asarray(arr)


def _read_with_rsciio(p: Path):
    import importlib

    from rsciio import IO_PLUGINS

    ext = p.suffix.lower().lstrip(".")
    for plugin in IO_PLUGINS:
        if ext in [e.lower() for e in plugin.get("file_extensions", [])]:
            mod = importlib.import_module(plugin["api"])
            return mod.file_reader(str(p))[0]["data"]
    raise ValueError(f"no rosettasciio reader for .{ext} files")


def read_mask(path, shape) -> np.ndarray:
    """Read a mask (``.npy`` or TIFF; true/non-zero = excluded) of the given shape."""
    m = read_image(path)
    if m.shape != tuple(shape):
        raise ValueError(f"mask {path} has shape {m.shape}, the image {tuple(shape)}: "
                         "they must match pixel for pixel.")
    return m.astype(bool)


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` via a temporary file and an atomic rename."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and an
    atomic rename, so readers see the old file or the new one, never a part."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        # mkstemp makes the file private (0600); give it the usual permissions
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def atoms_csv_text(model: Model2D, model_index=None) -> str:
    """CSV of a 2D model; with ``model_index`` ((N,) int, −1 = not in the 3D
    model) a column linking each atom to its row in ``model.extxyz``."""
    H, W = model.image_shape
    px = model.positions_px
    in_field = ((px[:, 0] >= -0.5) & (px[:, 0] <= W - 0.5)
                & (px[:, 1] >= -0.5) & (px[:, 1] <= H - 0.5))
    buf = _io.StringIO()
    w = csv.writer(buf)
    head = ["x_A", "y_A", "intensity", "sigma_x_A", "sigma_y_A", "Z", "in_field"]
    w.writerow(head + ([] if model_index is None else ["model_index"]))
    extra = np.full(model.n_atoms, -1) if model_index is None else np.asarray(model_index)
    for (x, y), a, (sx, sy), z, f, k in zip(model.positions, model.intensities,
                                            model.uncertainties, model.Z, in_field, extra):
        row = [f"{x:.5f}", f"{y:.5f}", f"{a:.4f}", f"{sx:.5f}", f"{sy:.5f}", int(z), int(f)]
        w.writerow(row + ([] if model_index is None else [int(k)]))
    return buf.getvalue()


def fit_json_dict(model: Model2D) -> dict:
    return _jsonable({
        "n_atoms": model.n_atoms,
        "residual": model.sigma,
        "residual_per_pixel": model.sigma / max(model.params.get("n_valid_pixels", 1), 1),
        "noise_model": model.params.get("noise_model"),
        "runtime_s": model.runtime_s,
        "pixel_size_A": model.pixel_size,
        "image_shape": list(model.image_shape),
        "probe": model.probe.to_dict(),
        "aberrations_A_deg": model.probe.aberrations.to_dict(),
        "aberrations_cartesian_A": dict(zip(
            ("C10", "C12a", "C12b", "C21a", "C21b", "C23a", "C23b"),
            model.probe.aberrations.to_vector())),
        "uncertainty": model.aberration_uncertainty,
        "background": model.background,
        "scale": model.scale,
        "trace": model.trace.to_dict(),
        "parameters": model.params,
    })


def write_model2d(model: Model2D, outdir, extra: dict | None = None) -> dict:
    """Write ``atoms.csv`` and ``fit.json`` into ``outdir`` (created); each file
    appears complete or not at all.  Returns the paths."""
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    info = fit_json_dict(model)
    if extra:
        info.update(_jsonable(extra))
    # everything is formatted before anything is written, so a failure while
    # preparing leaves no file behind, and each file is replaced atomically
    atoms = atoms_csv_text(model)
    fit = json.dumps(info, indent=2, allow_nan=False)
    atomic_write_text(out / "atoms.csv", atoms)
    atomic_write_text(out / "fit.json", fit)
    return {"atoms": out / "atoms.csv", "fit": out / "fit.json"}


def read_atoms_csv(path) -> np.ndarray:
    """(N, 2) ``(x, y)`` Å from an ``atoms.csv`` written by :func:`write_model2d`."""
    data = np.genfromtxt(path, delimiter=",", names=True)
    return np.c_[np.atleast_1d(data["x_A"]), np.atleast_1d(data["y_A"])]


def extxyz_text(model3d, info: dict | None = None) -> str:
    """The 3D model as extended XYZ (ASE): positions in Å in the sample frame,
    per-atom ``sigma_xyz`` (Å) and the atom's index in each view's 2D model."""
    from ase import Atoms
    from ase.io import write

    atoms = Atoms(numbers=model3d.Z, positions=model3d.positions)
    atoms.new_array("sigma_xyz", np.asarray(model3d.uncertainties, float))
    atoms.new_array("index_view1", np.asarray(model3d.index1, int))
    atoms.new_array("index_view2", np.asarray(model3d.index2, int))
    g1, g2 = model3d.geometry1, model3d.geometry2
    atoms.info.update(tilt1_deg=g1.tilt_deg, tilt2_deg=g2.tilt_deg, tilt_axis_deg=g2.axis_deg,
                      frame="sample at zero tilt, x/y of view 1, best-fit plane z = 0")
    for k, v in (info or {}).items():
        if isinstance(v, (int, float, str)) and v is not None:
            atoms.info[k] = v
    buf = _io.StringIO()
    write(buf, atoms, format="extxyz")
    return buf.getvalue()


def write_reconstruction(rec, outdir) -> dict:
    """Write ``model.extxyz``, ``atoms_view1.csv``, ``atoms_view2.csv`` and
    ``report.json`` into ``outdir``; everything is formatted first, then each
    file replaced atomically.  Returns the paths."""
    from .pipeline import report_dict

    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    m = rec.model
    report = _jsonable(report_dict(rec))
    idx = []
    for mm, ii in ((rec.model1, m.index1), (rec.model2, m.index2)):
        k = np.full(mm.n_atoms, -1)
        ok = np.asarray(ii) >= 0         # −1: added in 3D, not in this view's 2D model
        k[np.asarray(ii)[ok]] = np.arange(len(ii))[ok]
        idx.append(k)
    texts = {
        "model": ("model.extxyz", extxyz_text(m, {k: report[k] for k in (
            "theta_deg", "kink_angle_deg", "delta_z_A", "sigma_z_A") if report[k] is not None})),
        "atoms_view1": ("atoms_view1.csv", atoms_csv_text(rec.model1, idx[0])),
        "atoms_view2": ("atoms_view2.csv", atoms_csv_text(rec.model2, idx[1])),
        "report": ("report.json", json.dumps(report, indent=2, allow_nan=False)),
    }
    paths = {}
    for key, (name, text) in texts.items():
        atomic_write_text(out / name, text)
        paths[key] = out / name
    return paths


def read_model3d(path):
    """``(positions (N, 3) Å, sigma (N, 3) Å or None, info dict)`` from an extxyz file."""
    from ase.io import read

    atoms = read(path, format="extxyz")
    sig = atoms.arrays.get("sigma_xyz")
    return atoms.get_positions(), sig, dict(atoms.info)
