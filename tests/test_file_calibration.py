"""Pixel size from the file: real files written by rosettasciio and tifffile
(axes in nm, Å, µm), read by the core and by ``grain3d fit2d`` (no mocks).

The ground truth is the pixel size the synthetic image was simulated at
(``P_SMALL`` Å): whatever unit a file writes it in, it must come back in Å,
and atoms fitted with it must sit on the simulated atoms."""

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
import tifffile
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import P_SMALL, small_view
from napari_grain3d.cli import main
from napari_grain3d.core.io import (Calibration, calibration_from_axes, read_calibration,
                                    read_image, read_image_calibrated, resolve_pixel_size,
                                    to_angstrom)

rsciio = pytest.importorskip("rsciio")
pytest.importorskip("h5py")

# P_SMALL (0.15625 Å) in each unit a file may use
IN_UNIT = {"nm": P_SMALL / 10, "Å": P_SMALL, "pm": P_SMALL * 100, "µm": P_SMALL / 1e4}


def signal_dict(image, scale, units):
    """A rosettasciio signal dictionary of a 2D image with square pixels."""
    H, W = image.shape
    axes = [dict(name="y", units=units, scale=scale, offset=0.0, size=H, navigate=False),
            dict(name="x", units=units, scale=scale, offset=0.0, size=W, navigate=False)]
    return dict(data=image, axes=axes,
                metadata={"General": {"title": "graphene"}, "Signal": {"signal_type": ""},
                          "_HyperSpy": {}},
                original_metadata={}, attributes={"_lazy": False}, tmp_parameters={},
                package_info={"package": "napari-grain3d", "package_version": "test"},
                learning_results={}, models={})


def write_rsciio(path, image, scale, units):
    """Write ``image`` with rosettasciio's own writer for ``path``'s format."""
    import importlib

    api = {".hspy": "rsciio.hspy", ".zspy": "rsciio.zspy", ".emd": "rsciio.emd",
           ".tif": "rsciio.tiff"}[Path(path).suffix]
    importlib.import_module(api).file_writer(str(path), signal_dict(image, scale, units))
    return path


@pytest.fixture(scope="module")
def graphene72():
    return small_view(n_px=72, seed=5)   # enough for the lattice


# --------------------------------------------------------------------------
# units

@pytest.mark.parametrize("unit,factor", [
    ("Å", 1.0), ("A", 1.0), ("\u212b", 1.0), ("angstrom", 1.0), ("Angstrom", 1.0),
    ("nm", 10.0), ("nanometer", 10.0), ("pm", 0.01), ("picometer", 0.01),
    ("µm", 1e4), ("μm", 1e4), ("um", 1e4), ("micron", 1e4), ("micrometer", 1e4),
    ("mm", 1e7), ("m", 1e10)])
def test_to_angstrom_knows_the_length_units(unit, factor):
    assert to_angstrom(0.5, unit) == pytest.approx(0.5 * factor, rel=1e-12)


@pytest.mark.parametrize("unit,why", [("px", "uncalibrated pixels"), ("mrad", "not a length"),
                                      ("1/nm", "reciprocal"), ("eV", "not a length")])
def test_to_angstrom_refuses_what_is_not_a_length(unit, why):
    with pytest.raises(ValueError, match=why) as e:
        to_angstrom(1.0, unit)
    assert "Å per pixel" in str(e.value)


def test_calibration_from_axes():
    cal = calibration_from_axes([{"units": "nm", "scale": 0.0117, "navigate": False},
                                 {"units": "nm", "scale": 0.0117, "navigate": False}])
    assert cal.pixel_size_A == pytest.approx(0.117)
    assert (cal.unit_in_file, cal.value_in_file) == ("nm", 0.0117)
    # uncalibrated axes (HyperSpy's default) are no calibration, not 1 Å
    assert calibration_from_axes([{"units": "<undefined>", "scale": 1.0}] * 2) is None
    # a navigation axis (a stack) does not count
    axes = [{"units": "s", "scale": 2.0, "navigate": True},
            {"units": "Å", "scale": 0.2, "navigate": False},
            {"units": "Å", "scale": 0.2, "navigate": False}]
    assert calibration_from_axes(axes).pixel_size_A == pytest.approx(0.2)
    with pytest.raises(ValueError, match="not square"):
        calibration_from_axes([{"units": "nm", "scale": 0.01}, {"units": "nm", "scale": 0.02}])


# --------------------------------------------------------------------------
# files written by rosettasciio and tifffile, read back

def _zspy_or_skip():
    try:
        import rsciio.zspy  # noqa: F401
    except ImportError as exc:     # rsciio's zspy needs zarr < 3; abTEM needs zarr >= 3
        pytest.skip(f"rosettasciio cannot write zspy here: {exc}")


@pytest.mark.parametrize("ext", [".hspy", ".emd", ".tif", ".zspy"])
@pytest.mark.parametrize("unit", ["nm", "Å", "µm"])
def test_rosettasciio_files_carry_the_pixel_size_in_angstrom(tmp_path, graphene72, ext, unit):
    if ext == ".zspy":
        _zspy_or_skip()
    img = graphene72.view.image.astype(np.float32)
    path = write_rsciio(tmp_path / f"img{ext}", img, IN_UNIT[unit], unit)
    arr, cal = read_image_calibrated(path)
    np.testing.assert_array_equal(arr, img)
    assert isinstance(cal, Calibration)
    assert cal.pixel_size_A == pytest.approx(P_SMALL, rel=1e-6)
    assert cal.value_in_file == pytest.approx(IN_UNIT[unit], rel=1e-6)
    assert to_angstrom(1, cal.unit_in_file) == to_angstrom(1, unit)
    np.testing.assert_array_equal(read_image(path), img)     # read_image keeps working


@pytest.mark.parametrize("unit,per_unit", [("nm", 10 / P_SMALL), ("micron", 1e4 / P_SMALL),
                                           ("\\u00B5m", 1e4 / P_SMALL)])
def test_imagej_tiff_unit_and_resolution(tmp_path, graphene72, unit, per_unit):
    img = graphene72.view.image.astype(np.float32)
    p = tmp_path / "ij.tif"
    tifffile.imwrite(p, img, imagej=True, resolution=(per_unit, per_unit),
                     metadata={"unit": unit})
    cal = read_calibration(p)
    assert cal.pixel_size_A == pytest.approx(P_SMALL, rel=1e-5)
    assert "ImageJ" in cal.source


def test_tiff_centimetre_resolution_and_no_calibration(tmp_path, graphene72):
    img = graphene72.view.image.astype(np.float32)
    tifffile.imwrite(tmp_path / "cm.tif", img, resolution=(1e8 / P_SMALL, 1e8 / P_SMALL),
                     resolutionunit="CENTIMETER")
    assert read_calibration(tmp_path / "cm.tif").pixel_size_A == pytest.approx(P_SMALL, 1e-5)
    # a printing DPI (inch) is not a calibration, nor is a plain TIFF or .npy
    tifffile.imwrite(tmp_path / "dpi.tif", img, resolution=(72, 72), resolutionunit="INCH")
    tifffile.imwrite(tmp_path / "plain.tif", img)
    np.save(tmp_path / "plain.npy", img)
    for name in ("dpi.tif", "plain.tif", "plain.npy"):
        assert read_calibration(tmp_path / name) is None, name
    # hspy without units (HyperSpy's '<undefined>') has none either
    write_rsciio(tmp_path / "nounits.hspy", img, 1.0, "<undefined>")
    assert read_calibration(tmp_path / "nounits.hspy") is None


def test_reciprocal_axes_are_refused_naming_the_file(tmp_path, graphene72):
    p = write_rsciio(tmp_path / "fft.hspy", graphene72.view.image, 0.05, "1/nm")
    with pytest.raises(ValueError, match=r"fft\.hspy.*not in a length unit.*reciprocal"):
        read_image_calibrated(p)


def test_resolve_pixel_size():
    cal = Calibration(0.117, "nm", 0.0117, "test")
    assert resolve_pixel_size(None, cal)[0] == 0.117
    P, rec, msgs = resolve_pixel_size(0.118, cal)          # 0.85 %: agrees
    assert (P, rec["from"], msgs) == (0.118, "given", [])
    P, rec, msgs = resolve_pixel_size(0.125, cal, name="a.dm4")
    assert P == 0.125 and rec["from"] == "given" and rec["file"]["unit_in_file"] == "nm"
    assert "a.dm4" in msgs[0] and "disagrees" in msgs[0] and "+6.8 %" in msgs[0]
    with pytest.raises(ValueError, match="has no pixel-size calibration.*--pixel-size"):
        resolve_pixel_size(None, None, name="a.npy")


# --------------------------------------------------------------------------
# the command line on real files

# the quickest fit the command offers (the pixel size, not the fit, is tested)
FAST = ["--no-fit-aberrations", "--high-pass", "none", "--mask", "none", "--seed", "1"]


def _median_distance_to_truth(out, truth_A):
    import csv

    with open(out / "atoms.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["in_field"] == "1"]
    xy = np.array([[float(r["x_A"]), float(r["y_A"])] for r in rows])
    d = np.hypot(*(xy[:, None, :] - truth_A[None]).transpose(2, 0, 1)).min(axis=1)
    return float(np.median(d))


@pytest.fixture(scope="module")
def nm_hspy(tmp_path_factory, graphene72):
    d = tmp_path_factory.mktemp("filecal")
    return write_rsciio(d / "graphene_nm.hspy", graphene72.view.image, P_SMALL / 10, "nm")


def test_fit2d_takes_the_pixel_size_from_an_nm_file(nm_hspy, graphene72, capsys):
    out = nm_hspy.parent / "out_file"
    rc = main(["fit2d", str(nm_hspy), "-o", str(out), "-q", *FAST])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "0.015625 nm per pixel" in err and "from the file" in err
    info = json.loads((out / "fit.json").read_text())
    cal = info["pixel_size_calibration"]
    assert cal["from"] == "file" and cal["given_A"] is None
    # the lattice, measured too, agrees with the file (within its 2 %)
    assert cal["lattice_A"] == pytest.approx(P_SMALL, rel=0.01)
    assert cal["file"]["unit_in_file"] == "nm"
    assert cal["file"]["value_in_file"] == pytest.approx(P_SMALL / 10)
    assert info["pixel_size_A"] == pytest.approx(P_SMALL, rel=1e-9)
    # the atoms, in Å, are where the simulation put them
    assert _median_distance_to_truth(out, graphene72.truth_A) < 0.1


def test_fit2d_says_when_given_and_file_disagree_and_records_all_three(nm_hspy, capsys):
    out = nm_hspy.parent / "out_given"
    rc = main(["fit2d", str(nm_hspy), "--pixel-size", "0.17", "-o", str(out), "-q", *FAST])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "disagrees with the file's" in err and "+8.8 %" in err
    assert "using the given 0.17" in err
    cal = json.loads((out / "fit.json").read_text())["pixel_size_calibration"]
    assert cal["given_A"] == 0.17 and cal["nominal_from"] == "given"
    assert cal["file"]["pixel_size_A"] == pytest.approx(P_SMALL)
    assert cal["given_vs_file"] == pytest.approx(0.17 / P_SMALL - 1)
    # graphene's lattice knows better than a wrong given size: it is used
    assert cal["lattice_A"] == pytest.approx(P_SMALL, rel=0.01)
    assert cal["from"] == "lattice" and cal["used_A"] == pytest.approx(P_SMALL, rel=0.01)


def test_fit2d_without_any_calibration_says_so(tmp_path, graphene72, capsys):
    np.save(tmp_path / "img.npy", graphene72.view.image)
    out = tmp_path / "never"
    rc = main(["fit2d", str(tmp_path / "img.npy"), "-o", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    assert "img.npy has no pixel-size calibration" in err and "pass --pixel-size" in err
    assert not out.exists()


def test_reconstruct_reads_each_views_calibration(tmp_path, graphene72, capsys):
    """Pixel sizes are settled (and disagreements said) before any fitting; a
    mask of the wrong shape then stops the command before it fits."""
    img = graphene72.view.image
    v1 = write_rsciio(tmp_path / "v1.emd", img, P_SMALL / 10, "nm")
    v2 = write_rsciio(tmp_path / "v2.tif", img, P_SMALL * 1.05, "Å")
    np.save(tmp_path / "v2.npy", img)
    np.save(tmp_path / "badmask.npy", np.zeros((3, 3), bool))
    base = ["--tilt1", "0", "--tilt2", "20", "--tilt-axis", "80", "-o", str(tmp_path / "o")]
    rc = main(["reconstruct", str(v1), str(v2), "--pixel-size2", str(P_SMALL),
               "--mask2", str(tmp_path / "badmask.npy"), *base])
    err = capsys.readouterr().err
    assert rc == 2 and "mask" in err
    assert "view 1 (v1.emd): pixel size 0.15625 Å (0.015625 nm per pixel" in err
    assert "view 2 (v2.tif)" in err and "disagrees" in err and "-4.8 %" in err
    rc = main(["reconstruct", str(v1), str(tmp_path / "v2.npy"), *base])
    err = capsys.readouterr().err
    assert rc == 2
    assert "view 2 (v2.npy) has no pixel-size calibration" in err and "--pixel-size2" in err


# --------------------------------------------------------------------------
# broken files: a clear error naming the file, never another traceback

def _assert_clear_read_error(path):
    try:
        arr, _ = read_image_calibrated(path)
    except (ValueError, OSError) as exc:
        assert path.name in str(exc), str(exc)
        return None
    return arr


HYPO = settings(max_examples=50, deadline=None, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


@HYPO
@given(data=st.binary(min_size=0, max_size=600), ext=st.sampled_from([".tif", ".npy", ".hspy",
                                                                       ".emd"]))
def test_random_bytes_give_a_clear_error(data, ext):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"junk{ext}"
        p.write_bytes(data)
        arr = _assert_clear_read_error(p)
        assert arr is None or arr.size > 0


@pytest.fixture(scope="module")
def valid_files(tmp_path_factory, graphene72):
    d = tmp_path_factory.mktemp("valid")
    img = graphene72.view.image.astype(np.float32)
    np.save(d / "v.npy", img)
    tifffile.imwrite(d / "v.tif", img)
    write_rsciio(d / "v.hspy", img, P_SMALL / 10, "nm")
    write_rsciio(d / "v.emd", img, P_SMALL / 10, "nm")
    return {p.suffix: p.read_bytes() for p in d.iterdir()}, img


@HYPO
@given(frac=st.floats(0.0, 0.999), ext=st.sampled_from([".tif", ".npy", ".hspy", ".emd"]))
def test_truncated_files_give_a_clear_error(valid_files, frac, ext):
    blobs, img = valid_files
    blob = blobs[ext]
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"cut{ext}"
        p.write_bytes(blob[:int(frac * len(blob))])
        arr = _assert_clear_read_error(p)
        # whatever is read from a truncated file is never an empty array
        assert arr is None or arr.size > 0


def test_corrupt_tiff_and_inf_image_messages(tmp_path, capsys):
    p = tmp_path / "broken.tif"
    good = tmp_path / "good.tif"
    tifffile.imwrite(good, np.ones((32, 32), np.float32))
    p.write_bytes(good.read_bytes()[:200])            # header and no pixel data
    rc = main(["fit2d", str(p), "--pixel-size", "0.15", "-o", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "cannot read broken.tif" in err and "got shape" not in err
    a = np.ones((32, 32))
    a[::3] = np.inf
    np.save(tmp_path / "inf.npy", a)
    rc = main(["fit2d", str(tmp_path / "inf.npy"), "--pixel-size", "0.15", "-o",
               str(tmp_path / "o2")])
    err = capsys.readouterr().err
    assert rc == 2 and "non-finite" in err and "+inf" in err and "np.float64" not in err
    assert os.path.exists(tmp_path) and not (tmp_path / "o2").exists()
