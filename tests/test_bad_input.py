"""Every bad input and what it gets (docs/bad_input.md lists each row with its test).

Each test checks the message names the problem (and the fix), that the CLI
exits with 2 and a one-line error (no traceback), and that nothing is
written or overwritten; in the widgets, that the error shows in the dock's
status line and the layers there survive."""

import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import tifffile

from conftest import P_SMALL, small_view
from napari_grain3d.cli import main
from napari_grain3d.core.types import Model2D, ProbeParams, View

PREVIOUS = "x_A,y_A\n1.0,2.0\n"          # an earlier run's atoms.csv, to be kept


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Good and bad input files next to each other."""
    d = tmp_path_factory.mktemp("bad")
    g = small_view(n_px=48, seed=11).view.image
    np.save(d / "good.npy", g)
    np.save(d / "stack.npy", np.stack([g, g, g]))
    np.save(d / "rgb.npy", np.stack([g, g, g], -1))
    np.save(d / "line.npy", g[0])
    np.save(d / "text.npy", np.array([["a", "b"], ["c", "d"]]))
    np.save(d / "constant.npy", np.full_like(g, 3.0))
    np.save(d / "all_nan.npy", np.full_like(g, np.nan))
    a = np.ones_like(g)
    a[::3] = np.inf
    np.save(d / "inf_constant.npy", a)
    blob = (d / "good.npy").read_bytes()
    (d / "truncated.npy").write_bytes(blob[:len(blob) // 2])
    (d / "garbage.npy").write_bytes(b"hello, not an array")
    tifffile.imwrite(d / "good.tif", g.astype(np.float32))
    blob = (d / "good.tif").read_bytes()
    (d / "truncated.tif").write_bytes(blob[:len(blob) // 3])
    (d / "header_only.tif").write_bytes(blob[:200])
    (d / "empty.tif").write_bytes(b"")
    (d / "atoms.xyz").write_text("1\n\nC 0 0 0\n")
    np.save(d / "mask_small.npy", np.zeros((10, 10), bool))
    np.save(d / "mask_all.npy", np.ones(g.shape, bool))
    tifffile.imwrite(d / "px_units.tif", g.astype(np.float32), imagej=True,
                     resolution=(6.4, 6.4), metadata={"unit": "px"})
    return d


def previous_run(tmp_path):
    """An output folder holding an earlier run's results."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "atoms.csv").write_text(PREVIOUS)
    return out


def run_cli(args, out, capsys):
    """``grain3d ARGS -o OUT``: (exit code, stderr); a traceback fails the test."""
    rc = main([*args, "-o", str(out), "-q"])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return rc, err


def assert_untouched(out):
    assert sorted(p.name for p in out.iterdir()) == ["atoms.csv"]
    assert (out / "atoms.csv").read_text() == PREVIOUS


def one_error_line(err, command="fit2d"):
    lines = [ln for ln in err.splitlines() if ln.startswith(f"grain3d {command}: error:")]
    assert len(lines) == 1, err
    return lines[0]


# --------------------------------------------------------------------------
# images

IMAGE_ROWS = {
    "stack": ("stack.npy", [r"must be 2D", r"\(3, 48, 48\)", r"pick one frame"]),
    "rgb": ("rgb.npy", [r"must be 2D", r"RGB", r"raw detector image|one channel"]),
    "1d": ("line.npy", [r"must be 2D", r"\(48,\)", r"single 2D image"]),
    "text": ("text.npy", [r"must be numeric", r"<U1"]),
    "constant": ("constant.npy", [r"constant \(3 everywhere\)", r"no atomic contrast",
                                  r"pass the recorded image"]),
    "all_nan": ("all_nan.npy", [r"no finite pixels", r"check the export"]),
    "inf_constant": ("inf_constant.npy", [r"non-finite pixels \(\+inf\)", r"all its finite "
                                          r"pixels are 1", r"raw detector image"]),
}


def fit2d_refuses(path, patterns, tmp_path, capsys):
    """``grain3d fit2d PATH`` exits 2 with one error line matching every pattern
    and leaves an earlier run's results as they were; returns the line."""
    out = previous_run(tmp_path)
    rc, err = run_cli(["fit2d", str(path), "--pixel-size", str(P_SMALL)], out, capsys)
    assert rc == 2
    line = one_error_line(err)
    for pat in patterns:
        assert re.search(pat, line), (pat, line)
    assert_untouched(out)
    return line


@pytest.mark.parametrize("row", list(IMAGE_ROWS))
def test_cli_bad_image(files, tmp_path, capsys, row):
    name, patterns = IMAGE_ROWS[row]
    fit2d_refuses(files / name, patterns, tmp_path, capsys)


@pytest.mark.parametrize("row", ["stack", "rgb", "1d", "text", "constant", "all_nan",
                                 "inf_constant"])
def test_api_bad_image(files, row):
    name, patterns = IMAGE_ROWS[row]
    with pytest.raises(ValueError) as exc:
        View(np.load(files / name), P_SMALL)
    for pat in patterns:
        assert re.search(pat, str(exc.value)), (pat, str(exc.value))


def test_api_inf_pixels_among_good_ones_are_masked_like_nan(files):
    img = np.load(files / "good.npy")
    img[3, 4] = np.inf
    img[5, 6] = -np.inf
    img[7, 8] = np.nan
    v = View(img, P_SMALL)
    assert (~v.valid).sum() == 3 and not v.valid[3, 4] and not v.valid[5, 6]


# --------------------------------------------------------------------------
# files

FILE_ROWS = {
    "truncated_npy": ("truncated.npy", [r"cannot read truncated\.npy", r"corrupt, truncated",
                                        r"re-export"]),
    "garbage_npy": ("garbage.npy", [r"cannot read garbage\.npy", r"corrupt", r"re-export"]),
    "truncated_tif": ("truncated.tif", [r"cannot read truncated\.tif", r"corrupt, truncated",
                                        r"re-export"]),
    "header_only_tif": ("header_only.tif", [r"cannot read header_only\.tif", r"re-export"]),
    "empty_tif": ("empty.tif", [r"cannot read empty\.tif", r"re-export"]),
    "unknown_format": ("atoms.xyz", [r"cannot read atoms\.xyz", r"no reader for \.xyz",
                                     r"use \.npy, TIFF"]),
    "folder": (".", [r"it is a folder, not an image file"]),
    "missing": ("nope.npy", [r"no such image file: .*nope\.npy"]),
}


@pytest.mark.parametrize("row", list(FILE_ROWS))
def test_cli_unreadable_file(files, tmp_path, capsys, row):
    name, patterns = FILE_ROWS[row]
    line = fit2d_refuses(files / name, patterns, tmp_path, capsys)
    assert "got shape (0" not in line


def test_cli_corrupt_tiff_prints_only_the_error(files, tmp_path):
    """A TIFF whose first-page offset points nowhere: the error line and nothing
    else on the terminal (no reader's log lines before it)."""
    bad = tmp_path / "bad_offset.tif"
    bad.write_bytes(b"II*\x00garbage")
    r = subprocess.run([sys.executable, "-m", "napari_grain3d.cli", "fit2d", str(bad),
                        "--pixel-size", str(P_SMALL), "-o", str(tmp_path / "out"), "-q"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.startswith("grain3d fit2d: error: cannot read bad_offset.tif")
    assert r.stderr.count("\n") == 1, r.stderr


def test_cli_unreadable_mask_and_second_view(files, tmp_path, capsys):
    """A bad mask file or a bad second view is named as such, before any fit."""
    out = previous_run(tmp_path)
    rc, err = run_cli(["fit2d", str(files / "good.npy"), "--pixel-size", str(P_SMALL),
                       "--mask", str(files / "truncated.npy")], out, capsys)
    assert rc == 2 and "truncated.npy" in one_error_line(err)
    rc, err = run_cli(["reconstruct", str(files / "good.npy"), str(files / "empty.tif"),
                       "--pixel-size", str(P_SMALL), "--tilt1", "0", "--tilt2", "20",
                       "--tilt-axis", "0"], out, capsys)
    assert rc == 2 and "cannot read empty.tif" in one_error_line(err, "reconstruct")
    assert_untouched(out)


# --------------------------------------------------------------------------
# pixel size

PIXEL_ROWS = {
    "zero": (["--pixel-size", "0"], [r"pixel size must be a positive number of Å per pixel",
                                     r"got 0"]),
    "negative": (["--pixel-size", "-0.15"], [r"positive number of Å per pixel", r"-0\.15"]),
    "nan": (["--pixel-size", "nan"], [r"positive number of Å per pixel", r"nan"]),
    "missing": ([], [r"good\.npy has no pixel-size calibration", r"pass --pixel-size in Å per "
                     r"pixel"]),
    "too_coarse": (["--pixel-size", "2.0"], [r"too coarse to resolve carbon atoms",
                                             r"higher magnification or check the pixel size"]),
}


@pytest.mark.parametrize("row", list(PIXEL_ROWS))
def test_cli_bad_pixel_size(files, tmp_path, capsys, row):
    extra, patterns = PIXEL_ROWS[row]
    out = previous_run(tmp_path)
    rc, err = run_cli(["fit2d", str(files / "good.npy"), *extra], out, capsys)
    assert rc == 2
    line = one_error_line(err)
    for pat in patterns:
        assert re.search(pat, line), (pat, line)
    assert_untouched(out)


@pytest.mark.parametrize("P", [0.0, -0.15, float("nan"), None, "0.15 nm"],
                         ids=["zero", "negative", "nan", "missing", "text"])
def test_api_bad_pixel_size(files, P):
    from napari_grain3d.core.pipeline import reconstruct_pair

    img = np.load(files / "good.npy")
    with pytest.raises(ValueError, match=r"pixel size .*(Å per pixel)"):
        if P is None:
            reconstruct_pair(img, img, None)
        else:
            View(img, P)


def test_cli_calibration_in_px_is_no_calibration(files, tmp_path, capsys):
    """A file whose axes are in 'px' carries no pixel size: asked for, not taken as Å."""
    out = previous_run(tmp_path)
    rc, err = run_cli(["fit2d", str(files / "px_units.tif")], out, capsys)
    assert rc == 2
    line = one_error_line(err)
    assert "px_units.tif has no pixel-size calibration" in line and "--pixel-size" in line
    assert_untouched(out)


def test_cli_calibration_in_reciprocal_units_is_refused(files, tmp_path, capsys):
    """An FFT / diffraction pattern (axes in 1/nm) is named as not a real-space image."""
    pytest.importorskip("rsciio")
    pytest.importorskip("h5py")
    from rsciio.hspy import file_writer

    g = np.load(files / "good.npy")
    axes = [dict(name=n, units="1/nm", scale=0.05, offset=0.0, size=s, navigate=False)
            for n, s in zip("yx", g.shape)]
    file_writer(str(tmp_path / "fft.hspy"), dict(
        data=g, axes=axes, metadata={"General": {"title": "fft"}, "Signal": {"signal_type": ""},
                                     "_HyperSpy": {}},
        original_metadata={}, attributes={"_lazy": False}, tmp_parameters={},
        package_info={"package": "napari-grain3d", "package_version": "test"},
        learning_results={}, models={}))
    out = previous_run(tmp_path)
    rc, err = run_cli(["fit2d", str(tmp_path / "fft.hspy"), "--pixel-size", str(P_SMALL)], out,
                      capsys)
    assert rc == 2
    line = one_error_line(err)
    assert "fft.hspy" in line and "reciprocal" in line and "not a real-space image" in line
    assert_untouched(out)


# --------------------------------------------------------------------------
# masks

@pytest.mark.parametrize("row,patterns", [
    ("wrong_shape", [r"mask .*mask_small\.npy has shape \(10, 10\)", r"\(48, 48\)",
                     r"must match pixel for pixel"]),
    ("covers_everything", [r"covers the whole image", r"mask only the contaminated areas"]),
], ids=["wrong_shape", "covers_everything"])
def test_cli_bad_mask(files, tmp_path, capsys, row, patterns):
    name = {"wrong_shape": "mask_small.npy", "covers_everything": "mask_all.npy"}[row]
    out = previous_run(tmp_path)
    rc, err = run_cli(["fit2d", str(files / "good.npy"), "--pixel-size", str(P_SMALL),
                       "--mask", str(files / name)], out, capsys)
    assert rc == 2
    line = one_error_line(err)
    for pat in patterns:
        assert re.search(pat, line), (pat, line)
    assert_untouched(out)


@pytest.mark.parametrize("mask,pattern", [
    (np.zeros((10, 10), bool), r"mask has shape \(10, 10\) but the image has shape \(48, 48\)"
                               r".*same image"),
    (np.ones((48, 48), bool), r"covers the whole image.*mask only the contaminated areas"),
], ids=["wrong_shape", "covers_everything"])
def test_api_bad_mask(files, mask, pattern):
    with pytest.raises(ValueError, match=pattern):
        View(np.load(files / "good.npy"), P_SMALL, mask=mask)


# --------------------------------------------------------------------------
# two views: tilts, overlap, atoms

@pytest.mark.parametrize("tilts,pattern", [
    (("0", "0.5"), r"tilts differ by 0\.5°.*no parallax.*different tilt"),
    (("0", "85"), r"within ±80°, got 0° and 85°.*tilts in degrees"),
], ids=["too_close", "beyond_80"])
def test_cli_bad_tilts(files, tmp_path, capsys, tilts, pattern):
    out = previous_run(tmp_path)
    g = str(files / "good.npy")
    rc, err = run_cli(["reconstruct", g, g, "--pixel-size", str(P_SMALL), "--tilt1", tilts[0],
                       "--tilt2", tilts[1], "--tilt-axis", "0"], out, capsys)
    assert rc == 2
    assert re.search(pattern, one_error_line(err, "reconstruct"))
    assert_untouched(out)


@pytest.fixture(scope="module")
def pair96():
    from napari_grain3d.core.samples import sample_pair

    return sample_pair(size_px=96, fov_A=15.0)


def as_model(pos, view):
    n = len(pos)
    return Model2D(positions=np.asarray(pos, float).reshape(-1, 2), intensities=np.ones(n),
                   uncertainties=np.full((n, 2), 0.02), Z=np.full(n, 6), probe=ProbeParams(),
                   background=0.0, scale=1.0, pixel_size=view.pixel_size,
                   image_shape=view.shape)


def models(pair, pos1=None, pos2=None):
    v1, v2 = pair.view1.view, pair.view2.view
    return (as_model(pair.view1.truth_A if pos1 is None else pos1, v1),
            as_model(pair.view2.truth_A if pos2 is None else pos2, v2))


def test_api_views_that_do_not_overlap(pair96):
    from napari_grain3d.core.reconstruct import reconstruct_3d
    from napari_grain3d.core.structures import graphene

    other = graphene((15.0, 15.0), angle_deg=33.0).positions[:, :2]   # another grain
    m1, m2 = models(pair96, pos2=other)
    with pytest.raises(ValueError, match=r"check that both views show the same area"):
        reconstruct_3d(pair96.view1.view, m1, pair96.view2.view, m2, tilt1_deg=0,
                       tilt2_deg=20, axis_deg=pair96.axis_deg, image_phase=False)


def test_api_tilts_too_close():
    from napari_grain3d.core.reconstruct import ReconstructSettings

    with pytest.raises(ValueError, match=r"differ by 0\.3°.*no parallax.*at a different tilt"):
        ReconstructSettings(tilt1_deg=10.0, tilt2_deg=10.3)


@pytest.mark.parametrize("which", [1, 2])
def test_api_no_atoms(pair96, which):
    from napari_grain3d.core.reconstruct import reconstruct_3d

    empty = np.zeros((0, 2))
    m1, m2 = models(pair96, *((empty, None) if which == 1 else (None, empty)))
    with pytest.raises(ValueError, match=rf"view {which} has 0 atoms: fit atoms first"):
        reconstruct_3d(pair96.view1.view, m1, pair96.view2.view, m2, tilt1_deg=0,
                       tilt2_deg=20, axis_deg=pair96.axis_deg, image_phase=False)


def test_api_model_of_another_image(pair96):
    """A 2D model passed with a view it was not fitted to."""
    from napari_grain3d.core.reconstruct import reconstruct_3d

    m1, m2 = models(pair96)
    small = View(pair96.view1.view.image[:64, :64], pair96.view1.view.pixel_size)
    with pytest.raises(ValueError, match=r"model1 was fitted to a \(96, 96\) image.*pass the "
                                         r"view the model was fitted to"):
        reconstruct_3d(small, m1, pair96.view2.view, m2, tilt1_deg=0, tilt2_deg=20,
                       axis_deg=pair96.axis_deg)


# --------------------------------------------------------------------------
# output folder, interrupt

@pytest.mark.parametrize("row", ["under_a_file", "read_only"])
def test_cli_unwritable_output_folder(files, tmp_path, capsys, row):
    """An output folder that cannot be made (a file is in the way, or no
    permission) is named, before any fit runs."""
    if row == "read_only" and os.geteuid() == 0:
        pytest.skip("root writes anywhere")
    if row == "under_a_file":
        (tmp_path / "a_file").write_text("not a folder")
        out, want = tmp_path / "a_file" / "out", "a_file is a file, not a folder"
    else:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        out, want = ro / "out", "is not writable (permission denied)"
    try:
        rc, err = run_cli(["fit2d", str(files / "good.npy"), "--pixel-size", str(P_SMALL)],
                          out, capsys)
    finally:
        if row == "read_only":
            ro.chmod(0o700)
    assert rc == 2
    line = one_error_line(err)
    assert f"cannot write {out}" in line and want in line
    assert "choose an output folder you can write to (-o)" in line
    assert not out.exists()


@pytest.mark.parametrize("command", ["fit2d", "reconstruct"])
def test_cli_interrupt_leaves_the_previous_results(files, tmp_path, command):
    """Ctrl-C during the (first) fit: exit 130, one line saying so, no traceback,
    and the output folder as an earlier run left it."""
    out = previous_run(tmp_path)
    g = str(files / "good.npy")
    args = (["fit2d", g, "--mask", "none"] if command == "fit2d" else
            ["reconstruct", g, g, "--tilt1", "0", "--tilt2", "20", "--tilt-axis", "0",
             "--mask1", "none", "--mask2", "none"])
    # Ctrl-C as at a terminal: a child of a background job (the suite run with
    # `&`) would otherwise inherit SIGINT ignored
    p = subprocess.Popen([sys.executable, "-m", "napari_grain3d.cli", *args,
                          "--pixel-size", str(P_SMALL), "-o", str(out), "--verbose"],
                         stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    err = ""
    t0 = time.time()
    while "starting atoms" not in err and time.time() - t0 < 120:   # the fit has begun
        line = p.stderr.readline()
        if not line:
            break
        err += line
    assert "starting atoms" in err, err
    p.send_signal(signal.SIGINT)
    err += p.stderr.read()                             # to the end (the child exits)
    p.wait(timeout=60)
    assert p.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    assert f"grain3d {command}: interrupted; no results were written" in err
    assert_untouched(out)


# --------------------------------------------------------------------------
# widgets

napari = pytest.importorskip("napari")


@pytest.fixture(autouse=True)
def _settings_in_tmp(tmp_path, monkeypatch):
    monkeypatch.setenv("NAPARI_GRAIN3D_CONFIG", str(tmp_path / "config"))


@pytest.fixture
def docks(make_napari_viewer, pair96):
    """A viewer with the two views of the 96 px pair set, and the five docks."""
    from napari_grain3d._widgets import (AnalyzeWidget, FitWidget, NetworkWidget,
                                         ReconstructWidget, ViewsWidget)

    viewer = make_napari_viewer()
    for k, sv in ((1, pair96.view1), (2, pair96.view2)):
        P = sv.view.pixel_size
        viewer.add_image(sv.view.image, name=f"img{k}", scale=(P, P),
                         metadata={"tilt_deg": sv.view.tilt_deg, "axis_deg": pair96.axis_deg})
    w = {cls: cls(viewer) for cls in (ViewsWidget, FitWidget, NetworkWidget, ReconstructWidget,
                                      AnalyzeWidget)}
    vw = w[ViewsWidget]
    vw.image[1].value, vw.image[2].value = "img1", "img2"
    return viewer, w


def layer_state(viewer):
    return {ly.name: np.asarray(ly.data).copy() for ly in viewer.layers
            if not isinstance(ly.data, list)}


def same_layers(viewer, before):
    now = layer_state(viewer)
    return set(now) == set(before) and all(np.array_equal(now[k], before[k]) for k in now)


def show_models(viewer, w, pair, pos1=None, pos2=None):
    from napari_grain3d._widgets import FitWidget
    from napari_grain3d._widgets._state import current_views

    views = current_views(viewer)
    for k, m in zip((1, 2), models(pair, pos1, pos2)):
        w[FitWidget].show_model(k, m, views[k])


def test_widget_offers_only_2d_images(docks):
    from napari_grain3d._widgets import ViewsWidget

    viewer, w = docks
    g = np.zeros((3, 32, 32))
    viewer.add_image(g, name="stack")
    viewer.add_image(np.zeros((32, 32, 3), np.uint8), name="rgb", rgb=True)
    choices = w[ViewsWidget].image[1].choices
    assert "img1" in choices and "stack" not in choices and "rgb" not in choices


@pytest.mark.parametrize("row", ["missing_pixel_size", "same_layer", "constant_image"])
def test_widget_views_error_in_status(docks, row):
    from napari_grain3d._widgets import ViewsWidget

    viewer, w = docks
    vw = w[ViewsWidget]
    if row == "missing_pixel_size":
        vw.pixel[2].value = 0.0
        want = "the pixel size of view 2 is missing: type it in Å per pixel"
    elif row == "constant_image":
        P = viewer.layers["img2"].scale[-1]
        viewer.add_image(np.full((96, 96), 5.0), name="blank", scale=(P, P))
        vw.image[2].value = "blank"
        want = "image is constant (5 everywhere): it carries no atomic contrast; pass the"
    else:
        vw.image[2].value = "img1"
        want = "views 1 and 2 are the same layer: pick the two images"
    before = layer_state(viewer)
    vw.apply()
    assert want in vw.status.value and vw.status.value.startswith("⚠")
    assert same_layers(viewer, before)                  # no mask layers added


def test_widget_fit_before_views_error_in_status(docks):
    from napari_grain3d._widgets import FitWidget

    viewer, w = docks
    before = layer_state(viewer)
    w[FitWidget].run()
    assert "set the two views first" in w[FitWidget].status.value
    assert w[FitWidget].worker is None and same_layers(viewer, before)


def test_widget_mask_covering_everything(docks, qtbot):
    from napari_grain3d._widgets import FitWidget, ViewsWidget
    from napari_grain3d._widgets._state import mask_layer

    viewer, w = docks
    w[ViewsWidget].apply()
    H, W = viewer.layers["img1"].data.shape
    mask_layer(viewer, 1).add_rectangles(np.array([[-1, -1], [H + 1, W + 1]]))
    before = layer_state(viewer)
    fw = w[FitWidget]
    fw.run()
    assert fw.worker is None
    assert "covers the whole image" in fw.status.value
    assert "mask only the contaminated areas" in fw.status.value
    assert same_layers(viewer, before)


@pytest.mark.parametrize("row", ["no_overlap", "no_atoms"])
def test_widget_network_error_in_status(docks, pair96, row):
    from napari_grain3d._widgets import NetworkWidget, ViewsWidget
    from napari_grain3d._widgets._state import atoms_name
    from napari_grain3d.core.structures import graphene

    viewer, w = docks
    w[ViewsWidget].apply()
    if row == "no_overlap":
        show_models(viewer, w, pair96, pos2=graphene((15.0, 15.0), angle_deg=33.0)
                    .positions[:, :2])
        want = "check that both views show the same area"
    else:
        show_models(viewer, w, pair96)
        viewer.layers[atoms_name(1)].data = np.zeros((0, 2))
        want = "view 1 has 0 atoms: fit atoms first"
    before = layer_state(viewer)
    w[NetworkWidget].run()
    assert want in w[NetworkWidget].status.value
    assert same_layers(viewer, before)


def test_widget_reconstruct_edited_atoms(docks, pair96):
    from napari_grain3d._widgets import ReconstructWidget, ViewsWidget
    from napari_grain3d._widgets._state import ATOMS_3D, atoms_name

    viewer, w = docks
    w[ViewsWidget].apply()
    show_models(viewer, w, pair96)
    pts = viewer.layers[atoms_name(2)]
    pts.data = np.asarray(pts.data)[:-3]               # three atoms deleted by hand
    before = layer_state(viewer)
    rw = w[ReconstructWidget]
    rw.run()
    assert rw.worker is None
    assert ("the atoms of view 2 were edited: press 'Refine from current points'"
            in rw.status.value)
    assert ATOMS_3D not in viewer.layers and same_layers(viewer, before)


def test_widget_reconstruct_tilts_too_close(docks, pair96, qtbot):
    from napari_grain3d._widgets import ReconstructWidget, ViewsWidget
    from napari_grain3d._widgets._state import ATOMS_3D

    viewer, w = docks
    w[ViewsWidget].tilt[2].value = w[ViewsWidget].tilt[1].value + 0.4
    w[ViewsWidget].apply()
    show_models(viewer, w, pair96)
    before = layer_state(viewer)
    rw = w[ReconstructWidget]
    rw.run()
    qtbot.waitUntil(lambda: rw.worker is None, timeout=60_000)
    assert "3D reconstruction failed" in rw.status.value and "no parallax" in rw.status.value
    assert ATOMS_3D not in viewer.layers and same_layers(viewer, before)
    assert rw.run_btn.enabled


def test_widget_cancel_reconstruct_keeps_the_last_model(docks, pair96, qtbot):
    """Cancel while the 3D reconstruction runs: the previous 3D model and its
    layers stay as they were."""
    from napari_grain3d._widgets import ReconstructWidget, ViewsWidget
    from napari_grain3d._widgets._state import ATOMS_3D, session
    from napari_grain3d.core.types import Model3D, ViewGeometry

    viewer, w = docks
    w[ViewsWidget].apply()
    show_models(viewer, w, pair96)
    rw = w[ReconstructWidget]
    n = 12
    prev = Model3D(positions=np.random.default_rng(0).normal(0, 3, (n, 3)),
                   uncertainties=np.full((n, 3), 0.1), Z=np.full(n, 6),
                   indices=np.c_[np.arange(n), np.arange(n)], bonds=np.zeros((0, 2), int),
                   geometries=[ViewGeometry(0, 0), ViewGeometry(20, 0)])
    rw.show_model(prev)
    before = layer_state(viewer)
    rw.run()
    assert rw.worker is not None
    rw.worker.yielded.connect(lambda _: rw.cancel())   # at its first progress report
    qtbot.waitUntil(lambda: rw.worker is None, timeout=120_000)
    assert "cancelled: the previous 3D model is kept" in rw.status.value
    assert session(viewer).model3d is prev
    assert same_layers(viewer, before)
    assert np.allclose(viewer.layers[ATOMS_3D].features["z"], prev.positions[:, 2])


# --------------------------------------------------------------------------
# the table itself

def test_the_table_names_tests_that_exist_and_lists_every_test_here():
    """docs/bad_input.md: every test it names exists, and every test of this file
    is in it."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    doc = (root / "docs" / "bad_input.md").read_text()
    named, f = set(), None
    for ref in re.findall(r"`((?:test_\w+\.py)?::\w+|test_\w+\.py::\w+)(?:\[[^\]]*\])?`", doc):
        if "::" in ref and not ref.startswith("::"):
            f = ref.split("::")[0]
        named.add((f, ref.split("::")[1]))
    defined = {}
    for fname in {f for f, _ in named} | {"test_bad_input.py"}:
        tree = ast.parse((root / "tests" / fname).read_text())
        defined[fname] = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)
                          and n.name.startswith("test_")}
    missing = sorted(f"{f}::{t}" for f, t in named if t not in defined[f])
    assert not missing, f"the table names tests that do not exist: {missing}"
    here = {t for f, t in named if f == "test_bad_input.py"}
    unlisted = sorted(defined["test_bad_input.py"] - here
                      - {"test_the_table_names_tests_that_exist_and_lists_every_test_here"})
    assert not unlisted, f"tests missing from docs/bad_input.md: {unlisted}"
