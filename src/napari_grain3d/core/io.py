"""Reading images (with their pixel-size calibration) and masks; writing results
atomically (complete or not at all)."""

from __future__ import annotations

import contextlib
import csv
import io as _io
import json
import logging
import math
import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .geometry import in_field
from .types import Model2D

__all__ = ["read_image", "read_image_calibrated", "read_calibration", "Calibration",
           "to_angstrom", "calibration_from_axes", "resolve_pixel_size",
           "read_mask", "write_model2d", "atomic_write_text", "read_atoms_csv",
           "write_reconstruction", "reconstruction_files", "write_files", "extxyz_text",
           "read_model3d", "mask_argument", "load_view_file", "ViewFile", "pixel_size_record",
           "atomic_write_bytes", "mask_npy_bytes", "pixel_size_calibration", "jsonable"]


# --------------------------------------------------------------------------
# units

#: Ångström per unit, for the spellings files and napari use.
_A_PER_UNIT = {
    "å": 1.0, "\u212b": 1.0, "angstrom": 1.0, "angstroms": 1.0, "ångström": 1.0,
    "ångströms": 1.0, "angstroem": 1.0,
    "pm": 1e-2, "picometer": 1e-2, "picometers": 1e-2, "picometre": 1e-2, "picometres": 1e-2,
    "nm": 10.0, "nanometer": 10.0, "nanometers": 10.0, "nanometre": 10.0, "nanometres": 10.0,
    "um": 1e4, "µm": 1e4, "μm": 1e4, "micron": 1e4, "microns": 1e4, "micrometer": 1e4,
    "micrometers": 1e4, "micrometre": 1e4, "micrometres": 1e4,
    "mm": 1e7, "millimeter": 1e7, "millimeters": 1e7, "millimetre": 1e7,
    "cm": 1e8, "centimeter": 1e8, "centimeters": 1e8, "centimetre": 1e8,
    "m": 1e10, "meter": 1e10, "meters": 1e10, "metre": 1e10, "metres": 1e10,
}
# what files and napari write for "not calibrated"
_NO_UNITS = {"", "px", "pixel", "pixels", "pix", "<undefined>", "undefined", "none",
             "unknown", "<auto>", "n/a"}

# formats stored as a folder (a zarr directory store): read like files
FOLDER_FORMATS = (".zspy",)


def _unit_key(unit) -> str:
    u = str(unit).strip().replace("\\u00B5", "µ").replace("\\u00b5", "µ")
    return "å" if u == "A" else u.lower()


def _is_no_unit(unit) -> bool:
    return unit is None or _unit_key(unit) in _NO_UNITS


def to_angstrom(value, unit) -> float:
    """Convert a length ``value`` in ``unit`` to Ångström.

    Parameters
    ----------
    value : float
        The length (e.g. a pixel size) in ``unit``.
    unit : str or pint.Unit
        ``'Å'`` (also ``'A'``, ``'angstrom'``), ``'pm'``, ``'nm'``, ``'µm'``
        (also ``'um'``, ``'μm'``, ``'micron'``), ``'mm'``, ``'cm'``, ``'m'``,
        or their spelled-out names (``'nanometer'`` …, as pint writes them).

    Returns
    -------
    float
        ``value`` in Å.

    Raises
    ------
    ValueError
        If ``unit`` is not a length (``'px'``, ``'mrad'``, ``'1/nm'`` …).
    """
    key = _unit_key(unit)
    if key not in _A_PER_UNIT:
        if key in _NO_UNITS:
            why = "it means uncalibrated pixels, not a length"
        elif "/" in key or key.startswith("1") or "^-1" in key:
            why = ("it is a reciprocal length: a diffraction pattern or FFT, not a "
                   "real-space image")
        else:
            why = "it is not a length unit this reader knows"
        raise ValueError(
            f"cannot convert {value!r} {str(unit)!r} to Å: {why}; known units are Å "
            f"(A, angstrom), pm, nm, µm (um, micron), mm, cm, m. Pass the pixel size "
            f"in Å per pixel instead.")
    return float(value) * _A_PER_UNIT[key]


@dataclass(frozen=True)
class Calibration:
    """The pixel size an image file (or a napari layer) carries.

    Parameters
    ----------
    pixel_size_A : float
        Å per pixel.
    unit_in_file : str
        The unit as the file writes it (``'nm'``, ``'µm'``, ``'Å'`` …).
    value_in_file : float
        The pixel size in that unit.
    source : str
        Where it was found, e.g. ``'rosettasciio axes (hspy)'``,
        ``'TIFF ImageJ unit + XResolution'``.
    """

    pixel_size_A: float
    unit_in_file: str
    value_in_file: float
    source: str

    def to_dict(self) -> dict:
        """The calibration as plain data.

        Returns
        -------
        dict
            JSON-ready, the attribute names as keys.
        """
        return asdict(self)

    def describe(self) -> str:
        """The calibration in one line, for messages.

        Returns
        -------
        str
            E.g. ``'0.117 Å (0.0117 nm per pixel, rosettasciio axes (hspy))'``.
        """
        return (f"{self.pixel_size_A:.6g} Å ({self.value_in_file:.6g} {self.unit_in_file} "
                f"per pixel, {self.source})")


def calibration_from_axes(axes, source: str = "rosettasciio axes") -> Calibration | None:
    """The pixel size of a 2D image from rosettasciio/HyperSpy axes dicts.

    Parameters
    ----------
    axes : list of dict
        As rosettasciio's ``file_reader`` returns them (and napari-rosettasciio
        stores them in ``layer.metadata['axes']``): each with ``'scale'``,
        ``'units'`` and optionally ``'navigate'``, in the order of the data's
        dimensions.
    source : str, optional
        Recorded in :attr:`Calibration.source`.

    Returns
    -------
    Calibration or None
        None when the axes carry no length unit (``'<undefined>'``, ``'px'``)
        or no usable scale.

    Raises
    ------
    ValueError
        If the image axes are in a unit that is not a length (``'1/nm'``,
        ``'mrad'``), or the two pixel sides differ by more than 1 %.
    """
    axes = [a for a in (axes or []) if isinstance(a, dict)]
    sig = [a for a in axes if not a.get("navigate", False)]
    use = (sig if len(sig) == 2 else axes)[-2:]
    if len(use) != 2:
        return None
    units = [a.get("units") for a in use]
    try:
        scales = [float(a.get("scale", 1.0)) for a in use]
    except (TypeError, ValueError):
        return None
    if any(_is_no_unit(u) for u in units):
        return None
    if not all(math.isfinite(s) and s != 0 for s in scales):
        return None
    sizes = [abs(to_angstrom(s, u)) for s, u in zip(scales, units)]
    if abs(sizes[0] - sizes[1]) > 0.01 * max(sizes):
        raise ValueError(
            f"the pixels are not square ({scales[0]:g} {units[0]} by {scales[1]:g} "
            f"{units[1]}, {source}): the fit needs square pixels; resample the image "
            f"to square pixels first.")
    unit = str(units[1])
    return Calibration(pixel_size_A=float(np.mean(sizes)), unit_in_file=unit,
                       value_in_file=abs(scales[1]), source=source)


def _tiff_calibration(p: Path) -> Calibration | None:
    """Pixel size from a TIFF's tags: HyperSpy's own tags (rosettasciio), ImageJ's
    ``unit`` with X/YResolution, or a centimetre ResolutionUnit (an inch one is a
    printing DPI, not a calibration)."""
    import tifffile

    try:
        with tifffile.TiffFile(p) as tf:
            page = tf.pages[0]
            tags = {t.code: t.value for t in page.tags.values()}
            ij = tf.imagej_metadata or {}
    except Exception:  # noqa: BLE001 - odd tags in a readable TIFF: no calibration
        return None
    # rosettasciio/HyperSpy: 65003/65004 units, 65009/65010 scales of x/y
    if 65003 in tags and 65009 in tags:
        axes = [{"units": tags.get(65004, tags[65003]), "scale": tags.get(65010, tags[65009])},
                {"units": tags[65003], "scale": tags[65009]}]
        cal = calibration_from_axes(axes, source="TIFF HyperSpy tags")
        if cal is not None:
            return cal

    def per_unit(code):
        v = tags.get(code)
        try:
            num, den = (v if isinstance(v, tuple) else (v, 1))
            r = float(num) / float(den)                      # pixels per unit
        except (TypeError, ValueError, ZeroDivisionError):
            return None
        return r if math.isfinite(r) and r > 0 else None

    rx, ry = per_unit(282), per_unit(283)
    if rx is None:
        return None
    ry = ry or rx
    unit, source = None, None
    if ij.get("unit") is not None:
        unit, source = str(ij["unit"]), "TIFF ImageJ unit + XResolution"
    elif int(tags.get(296, 2)) == 3:
        unit, source = "cm", "TIFF XResolution (centimetre)"
    if unit is None or _is_no_unit(unit):
        return None
    return calibration_from_axes([{"units": unit, "scale": 1.0 / ry},
                                  {"units": unit, "scale": 1.0 / rx}], source=source)


def _rsciio_plugin(p: Path):
    import importlib

    from rsciio import IO_PLUGINS

    ext = p.suffix.lower().lstrip(".")
    for plugin in IO_PLUGINS:
        if ext in [e.lower() for e in plugin.get("file_extensions", [])]:
            return importlib.import_module(plugin["api"]), plugin["name"]
    raise ValueError(f"cannot read {p.name}: rosettasciio has no reader for .{ext} files; "
                     "use .npy, TIFF or a microscope format rosettasciio reads")


def _read_with_rsciio(p: Path):
    mod, fmt = _rsciio_plugin(p)
    signals = mod.file_reader(str(p))
    if not signals:
        raise ValueError(f"cannot read {p.name}: the file holds no image")
    sig = signals[0]
    axes = sig.get("axes") or []
    return np.asarray(sig["data"]), calibration_from_axes(axes, f"rosettasciio axes ({fmt})")


def read_image_calibrated(path) -> tuple[np.ndarray, Calibration | None]:
    """Read an image and the pixel size its file carries.

    Parameters
    ----------
    path : str or Path
        ``.npy``, TIFF (calibration from HyperSpy, ImageJ or resolution
        tags), or any format rosettasciio reads (DM3/DM4, EMD, hspy, zspy …; calibration from its
        axes).

    Returns
    -------
    image : ndarray
        The pixel data as stored.
    calibration : Calibration or None
        None when the file has none (a ``.npy``, a TIFF without length
        units, axes in pixels).

    Raises
    ------
    FileNotFoundError
        If there is no such file.
    ValueError
        If the file cannot be read (naming the file and why), or its axes are
        not in a length unit.
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"no such image file: {p}")
    suffix = p.suffix.lower()
    if p.is_dir() and suffix not in FOLDER_FORMATS:
        raise ValueError(f"cannot read {p}: it is a folder, not an image file (of the "
                         f"folder formats, {', '.join(FOLDER_FORMATS)} is read)")
    if suffix not in (".npy", ".tif", ".tiff"):
        try:
            import rsciio  # noqa: F401
        except ImportError:
            raise ValueError(
                f"cannot read {p.name}: use .npy or TIFF, or install rosettasciio "
                "(pip install rosettasciio, or '.[io]' from a clone) for microscope "
                "formats") from None
    cal = None
    try:
        if suffix == ".npy":
            arr = np.load(p, allow_pickle=False)
        elif suffix in (".tif", ".tiff"):
            import tifffile

            # tifffile logs what it finds wrong before it raises: the error
            # below says it once, naming the file
            with _quiet_logger("tifffile"):
                arr = tifffile.imread(p)
                cal = _tiff_calibration(p)
        else:
            arr, cal = _read_with_rsciio(p)
    except Exception as exc:  # noqa: BLE001 - third-party readers raise anything on bad files
        if isinstance(exc, ValueError) and str(exc).startswith(f"cannot read {p.name}"):
            raise
        if isinstance(exc, ValueError) and "pixels are not square" in str(exc):
            raise ValueError(f"{p.name}: {exc}") from None
        if isinstance(exc, ValueError) and "cannot convert" in str(exc):
            raise ValueError(f"{p.name}: its image axes are not in a length unit: {exc}") \
                from None
        raise ValueError(
            f"cannot read {p.name}: the file is corrupt, truncated or not a "
            f"{suffix or 'known'} image ({type(exc).__name__}: {exc}); re-export it "
            f"from the microscope software") from None
    arr = np.asarray(arr)
    if arr.size == 0:
        raise ValueError(f"cannot read {p.name}: it holds no pixel data (shape {arr.shape}); "
                         "the file is corrupt or truncated: re-export it")
    return arr, cal


@contextlib.contextmanager
def _quiet_logger(name):
    log = logging.getLogger(name)
    level = log.level
    log.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        log.setLevel(level)


def read_image(path) -> np.ndarray:
    """Read a 2D image from ``.npy``, TIFF, or (with rosettasciio) microscope
    formats; see :func:`read_image_calibrated` for its pixel size too.

    Parameters
    ----------
    path : str or Path
        The image file.

    Returns
    -------
    ndarray
        The pixel data.

    Raises
    ------
    FileNotFoundError, ValueError
        As :func:`read_image_calibrated`.
    """
    return read_image_calibrated(path)[0]


def read_calibration(path) -> Calibration | None:
    """The pixel size an image file carries (see :func:`read_image_calibrated`).

    Parameters
    ----------
    path : str or Path
        The image file.

    Returns
    -------
    Calibration or None
        None when the file carries no length calibration.
    """
    return read_image_calibrated(path)[1]


def resolve_pixel_size(given_A, calibration: Calibration | None, name: str = "image",
                       option: str = "--pixel-size", tolerance: float = 0.01):
    """Choose between a pixel size given by the user and the file's.

    Parameters
    ----------
    given_A : float or None
        The pixel size given (Å), or None.
    calibration : Calibration or None
        The file's (from :func:`read_image_calibrated`).
    name : str, optional
        The image's name, for messages.
    option : str, optional
        How the user gives it, for messages (``'--pixel-size'``).
    tolerance : float, optional
        Relative disagreement above which a warning is given (1 %).

    Returns
    -------
    pixel_size_A : float
        The given one when given, else the file's.
    record : dict
        Which (``from``: ``'given'`` or ``'file'``), with both values and
        their disagreement.
    messages : list of str
        Lines for the user (the file's value used, a disagreement).

    Raises
    ------
    ValueError
        If neither is there: the message says the file has no calibration and
        to pass ``option``.
    """
    record = {"given_A": None if given_A is None else float(given_A),
              "file": None if calibration is None else calibration.to_dict()}
    msgs = []
    if given_A is None:
        if calibration is None:
            raise ValueError(
                f"{name} has no pixel-size calibration (no length units on its axes or "
                f"resolution tags): pass {option} in Å per pixel (field of view in Å / "
                f"number of pixels).")
        record.update(used_A=calibration.pixel_size_A, **{"from": "file"})
        msgs.append(f"{name}: pixel size {calibration.describe()} from the file")
        return calibration.pixel_size_A, record, msgs
    P = float(given_A)
    record.update(used_A=P, **{"from": "given"})
    if calibration is not None and math.isfinite(P) and P > 0:
        off = (P - calibration.pixel_size_A) / calibration.pixel_size_A
        record["given_vs_file"] = off
        if abs(off) > tolerance:
            msgs.append(
                f"warning: {name}: {option} {P:.6g} Å disagrees with the file's "
                f"{calibration.describe()} by {100 * off:+.1f} %; using the given "
                f"{P:.6g} Å as the nominal pixel size (leave out {option} to use the "
                f"file's)")
    return P, record, msgs


def read_mask(path, shape) -> np.ndarray:
    """Read a mask (``.npy`` or TIFF; true/non-zero = excluded) of the given shape.

    Parameters
    ----------
    path : str or Path
        The mask file.
    shape : tuple of int
        ``(rows, cols)`` of the image it masks.

    Returns
    -------
    (rows, cols) bool ndarray
        True for excluded pixels.

    Raises
    ------
    ValueError
        If the mask's shape is not ``shape``.
    """
    m = read_image(path)
    if m.shape != tuple(shape):
        raise ValueError(f"mask {path} has shape {m.shape}, the image {tuple(shape)}: "
                         "they must match pixel for pixel.")
    return m.astype(bool)


def mask_argument(value, shape):
    """A mask as the CLI and batch tables give it.

    Parameters
    ----------
    value : str, Path or None
        ``"auto"`` (suggest one from the image), ``"none"``/empty/None (mask
        nothing), or a mask file of the image's shape.
    shape : tuple of int
        ``(rows, cols)`` of the image.

    Returns
    -------
    str or (rows, cols) bool ndarray
        ``"auto"``, ``"none"``, or the mask read (true = excluded).
    """
    if value is None or (isinstance(value, str) and value.strip().lower() in ("", "none")):
        return "none"
    if isinstance(value, str) and value.strip().lower() == "auto":
        return "auto"
    return read_mask(value, shape)


@dataclass
class ViewFile:
    """One view read from its file (made by :func:`load_view_file`).

    Parameters
    ----------
    view : View
        The image, pixel size, mask and tilt.
    auto_mask : bool
        Whether its contamination mask is to be suggested.
    pixel_size : dict
        Where its pixel size came from (:func:`resolve_pixel_size`'s record).
    messages : list of str
        The messages for the user.
    """

    view: object
    auto_mask: bool
    pixel_size: dict
    messages: list


def load_view_file(path, pixel_size=None, *, tilt_deg: float = 0.0, mask="auto",
                   name: str | None = None, option: str = "--pixel-size",
                   say=None) -> ViewFile:
    """Read an image file into a :class:`View` ready for the pipeline.

    Parameters
    ----------
    path : str or Path
        Image file (.npy, TIFF, or any format rosettasciio reads).
    pixel_size : float, optional
        Å per pixel, or None to take the file's calibration.
    tilt_deg : float, optional
        The view's nominal sample tilt (degrees).
    mask : str or Path, optional
        ``"auto"``, ``"none"`` or a mask file (see :func:`mask_argument`).
    name : str, optional
        The view's name (messages, the View); default the file's name.
    option : str, optional
        How the user gives the pixel size, for messages.
    say : callable, optional
        Receives the messages (a list of lines) as soon as the pixel size is
        settled, before the mask is read.

    Returns
    -------
    ViewFile
        The view (a mask file applied; ``auto_mask`` set for ``"auto"``),
        the pixel size's record and the messages.

    Raises
    ------
    ValueError
        Unreadable file, no pixel size anywhere, or a mask of another shape.
    """
    from .types import View

    name = name or Path(path).name
    image, calibration = read_image_calibrated(path)
    P, record, msgs = resolve_pixel_size(pixel_size, calibration,
                                         name=f"{name} ({Path(path).name})", option=option)
    if say is not None:
        say(list(msgs))
    m = mask_argument(mask, np.shape(image))
    view = View(image, P, mask=None if isinstance(m, str) else m, tilt_deg=tilt_deg, name=name)
    return ViewFile(view, isinstance(m, str) and m == "auto", record, list(msgs))


def pixel_size_record(chosen: dict, prep_record: dict | None) -> dict:
    """Where a view's pixel size came from, for ``fit.json`` / ``report.json``:
    the given one, the file's (unit and value), the lattice's, and the one
    used.

    Parameters
    ----------
    chosen : dict
        :func:`resolve_pixel_size`'s record.
    prep_record : dict or None
        :func:`~napari_grain3d.core.preparation.prepare_view`'s record.

    Returns
    -------
    dict
        ``used_A`` and where it is ``from`` (``'given'``, ``'file'`` or
        ``'lattice'``), ``given_A``, ``file``, the nominal one, and the
        lattice's measurement (Å) if it succeeded.
    """
    ps = (prep_record or {}).get("pixel_size", {})
    lat = ps.get("lattice") or {}
    used_from = ps.get("from", chosen["from"])
    return {"used_A": ps.get("used_A", chosen["used_A"]),
            "from": "lattice" if used_from == "lattice" else chosen["from"],
            "given_A": chosen["given_A"], "file": chosen["file"],
            "nominal_A": chosen["used_A"], "nominal_from": chosen["from"],
            "given_vs_file": chosen.get("given_vs_file"),
            "lattice_A": lat.get("pixel_size_A") if lat.get("ok") else None,
            "lattice_uncertainty_A": lat.get("uncertainty_A") if lat.get("ok") else None,
            "lattice_requested": ps.get("requested")}


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` via a temporary file and an atomic rename.

    Parameters
    ----------
    path : str or Path
        The file to write.
    text : str
        Its content.
    """
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and an
    atomic rename, so readers see the old file or the new one, never a part.

    Parameters
    ----------
    path : str or Path
        The file to write (its folder must exist).
    data : bytes
        Its content.
    """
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


def jsonable(obj):
    """``obj`` with numpy arrays, scalars and tuples turned into JSON's lists,
    numbers and strings (dict keys as strings), recursively.

    Parameters
    ----------
    obj : object
        A dict, list, tuple, array, number or anything else (kept as is).

    Returns
    -------
    object
        The converted value; non-finite floats become None.
    """
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def atoms_csv_text(model: Model2D, model_index=None) -> str:
    """CSV of a 2D model; with ``model_index`` ((N,) int, −1 = not in the 3D
    model) a column linking each atom to its row in ``model.extxyz``."""
    inside = in_field(model.positions, model.pixel_size, model.image_shape)
    buf = _io.StringIO()
    w = csv.writer(buf)
    head = ["x_A", "y_A", "intensity", "sigma_x_A", "sigma_y_A", "Z", "in_field"]
    w.writerow(head + ([] if model_index is None else ["model_index"]))
    extra = np.full(model.n_atoms, -1) if model_index is None else np.asarray(model_index)
    for (x, y), a, (sx, sy), z, f, k in zip(model.positions, model.intensities,
                                            model.uncertainties, model.Z, inside, extra):
        row = [f"{x:.5f}", f"{y:.5f}", f"{a:.4f}", f"{sx:.5f}", f"{sy:.5f}", int(z), int(f)]
        w.writerow(row + ([] if model_index is None else [int(k)]))
    return buf.getvalue()


def fit_json_dict(model: Model2D) -> dict:
    return jsonable({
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
    appears complete or not at all.

    Parameters
    ----------
    model : Model2D
        The 2D fit.
    outdir : str or Path
        The output folder.
    extra : dict, optional
        Added to ``fit.json``.

    Returns
    -------
    dict of str to Path
        ``{"atoms": ..., "fit": ...}``, the paths written.
    """
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    info = fit_json_dict(model)
    if extra:
        info.update(jsonable(extra))
    # everything is formatted before anything is written, so a failure while
    # preparing leaves no file behind, and each file is replaced atomically
    atoms = atoms_csv_text(model)
    fit = json.dumps(info, indent=2, allow_nan=False)
    atomic_write_text(out / "atoms.csv", atoms)
    atomic_write_text(out / "fit.json", fit)
    return {"atoms": out / "atoms.csv", "fit": out / "fit.json"}


def read_atoms_csv(path) -> np.ndarray:
    """The atom positions of an ``atoms.csv`` written by :func:`write_model2d`.

    Parameters
    ----------
    path : str or Path
        The CSV file.

    Returns
    -------
    (N, 2) ndarray
        ``(x, y)`` in Å.
    """
    data = np.genfromtxt(path, delimiter=",", names=True)
    return np.c_[np.atleast_1d(data["x_A"]), np.atleast_1d(data["y_A"])]


def extxyz_text(model3d, info: dict | None = None) -> str:
    """The 3D model as extended XYZ (ASE).

    Parameters
    ----------
    model3d : Model3D
        The 3D model.
    info : dict, optional
        Scalar entries (int, float, str) are added to the header.

    Returns
    -------
    str
        Positions in Å in the sample frame, per-atom ``sigma_xyz`` (Å) and
        ``index_view<k>``, the atom's index in each view's 2D model; the
        header holds the views' tilts and axes.
    """
    from ase import Atoms
    from ase.io import write

    atoms = Atoms(numbers=model3d.Z, positions=model3d.positions)
    atoms.new_array("sigma_xyz", np.asarray(model3d.uncertainties, float))
    for k in range(model3d.n_views):
        atoms.new_array(f"index_view{k + 1}", np.asarray(model3d.indices[:, k], int))
    g1, g2 = model3d.geometry1, model3d.geometry2
    atoms.info.update(tilt1_deg=g1.tilt_deg, tilt2_deg=g2.tilt_deg, tilt_axis_deg=g2.axis_deg,
                      frame="sample at zero tilt, x/y of view 1, best-fit plane z = 0")
    for k, g in enumerate(model3d.geometries[2:], 3):
        atoms.info[f"tilt{k}_deg"] = g.tilt_deg
        atoms.info[f"tilt_axis{k}_deg"] = g.axis_deg
    for k, v in (info or {}).items():
        if isinstance(v, (int, float, str)) and v is not None:
            atoms.info[k] = v
    buf = _io.StringIO()
    write(buf, atoms, format="extxyz")
    return buf.getvalue()


def pixel_size_calibration(rec, view_files) -> dict:
    """Per view, where the pixel size of a reconstruction came from
    (:func:`pixel_size_record`), for ``report.json``'s
    ``pixel_size_calibration``.

    Parameters
    ----------
    rec : Reconstruction
        The reconstruction (its ``preparation`` records).
    view_files : sequence of ViewFile
        The files the views were read from, view 1 first.

    Returns
    -------
    dict
        ``{"view1": record, "view2": record, ...}``.
    """
    preps = {p.get("view"): p for p in rec.preparation}
    return {f"view{k}": pixel_size_record(vf.pixel_size, preps.get(k))
            for k, vf in enumerate(view_files, 1)}


def mask_npy_bytes(mask, shape=None) -> bytes:
    """A mask (true = excluded) as the bytes of a ``.npy`` file.

    Parameters
    ----------
    mask : array_like or None
        The mask; None is an all-false mask of ``shape``.
    shape : tuple of int, optional
        ``(rows, cols)`` for a None mask (default an empty one).

    Returns
    -------
    bytes
        The ``.npy`` file's content (bool).
    """
    buf = _io.BytesIO()
    m = np.zeros(shape if shape is not None else (0, 0), bool) if mask is None else mask
    np.save(buf, np.asarray(m, bool))
    return buf.getvalue()


def reconstruction_files(rec, extra: dict | None = None) -> dict:
    """The files of a reconstruction's output folder, formatted and not yet
    written: ``{key: (file name, bytes)}`` for ``model.extxyz``,
    ``atoms_view1.csv``, ``atoms_view2.csv`` (…, one per view), ``report.json``
    and the masks used (``mask_view1.npy``, ``mask_view2.npy``, …).

    Parameters
    ----------
    rec : Reconstruction
        The reconstruction.
    extra : dict, optional
        Added to ``report.json``.

    Returns
    -------
    dict
        ``{key: (file name, bytes)}``, ready for :func:`write_files`.
    """
    from .pipeline import report_dict

    m = rec.model
    report = jsonable(report_dict(rec))
    if extra:
        report.update(jsonable(extra))
    texts = {"model": ("model.extxyz", extxyz_text(m, {k: report[k] for k in (
        "theta_deg", "kink_angle_deg", "delta_z_A", "sigma_z_A") if report[k] is not None}))}
    for v, (mm, ii) in enumerate(zip(rec.models, m.indices.T), 1):
        k = np.full(mm.n_atoms, -1)
        ok = ii >= 0                     # −1: not in this view's 2D model
        k[ii[ok]] = np.arange(len(ii))[ok]
        texts[f"atoms_view{v}"] = (f"atoms_view{v}.csv", atoms_csv_text(mm, k))
    texts["report"] = ("report.json", json.dumps(report, indent=2, allow_nan=False))
    files = {k: (name, text.encode("utf-8")) for k, (name, text) in texts.items()}
    for k, v in enumerate(rec.views, 1):
        files[f"mask{k}"] = (f"mask_view{k}.npy", mask_npy_bytes(v.mask, v.shape))
    return files


def write_files(outdir, files: dict) -> dict:
    """Write files into ``outdir`` (created), each replaced atomically.

    Parameters
    ----------
    outdir : str or Path
        The output folder.
    files : dict
        ``{key: (file name, bytes)}`` (e.g. :func:`reconstruction_files`).

    Returns
    -------
    dict of str to Path
        ``{key: path}`` of each file written.
    """
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for key, (name, data) in files.items():
        atomic_write_bytes(out / name, data)
        paths[key] = out / name
    return paths


def write_reconstruction(rec, outdir, extra: dict | None = None) -> dict:
    """Write ``model.extxyz``, ``atoms_view1.csv``, ``atoms_view2.csv`` (…, one
    per view), ``report.json`` and the masks used into ``outdir``; everything is
    formatted first, then each file replaced atomically.

    Parameters
    ----------
    rec : Reconstruction
        The reconstruction.
    outdir : str or Path
        The output folder (created).
    extra : dict, optional
        Added to ``report.json``.

    Returns
    -------
    dict of str to Path
        The paths written, by key (see :func:`reconstruction_files`).
    """
    return write_files(outdir, reconstruction_files(rec, extra))


def read_model3d(path):
    """Read a 3D model from an extended XYZ file (as :func:`extxyz_text` writes).

    Parameters
    ----------
    path : str or Path
        The extxyz file.

    Returns
    -------
    positions : (N, 3) ndarray
        Atom positions in Å.
    sigma : (N, 3) ndarray or None
        ``sigma_xyz`` in Å, None if the file has none.
    info : dict
        The header's entries.
    """
    from ase.io import read

    atoms = read(path, format="extxyz")
    sig = atoms.arrays.get("sigma_xyz")
    return atoms.get_positions(), sig, dict(atoms.info)
