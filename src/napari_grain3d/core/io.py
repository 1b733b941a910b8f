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

__all__ = ["read_image", "read_mask", "write_model2d", "atomic_write_text", "read_atoms_csv"]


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


def atoms_csv_text(model: Model2D) -> str:
    H, W = model.image_shape
    px = model.positions_px
    in_field = ((px[:, 0] >= -0.5) & (px[:, 0] <= W - 0.5)
                & (px[:, 1] >= -0.5) & (px[:, 1] <= H - 0.5))
    buf = _io.StringIO()
    w = csv.writer(buf)
    w.writerow(["x_A", "y_A", "intensity", "sigma_x_A", "sigma_y_A", "Z", "in_field"])
    for (x, y), a, (sx, sy), z, f in zip(model.positions, model.intensities,
                                         model.uncertainties, model.Z, in_field):
        w.writerow([f"{x:.5f}", f"{y:.5f}", f"{a:.4f}", f"{sx:.5f}", f"{sy:.5f}", int(z), int(f)])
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
