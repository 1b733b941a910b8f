"""The Views dock on a microscopist's own files: an image written by
rosettasciio with its axes in nm, opened through napari-rosettasciio (or a
TIFF through napari's own reader), shows its pixel size in Å, and says where
it came from.  Real files, real readers, no mocks."""

import numpy as np
import pytest

napari = pytest.importorskip("napari")
pytest.importorskip("napari_rosettasciio")
pytest.importorskip("h5py")

from napari_grain3d._widgets import ViewsWidget  # noqa: E402
from test_file_calibration import write_rsciio  # noqa: E402

P_NM = 0.0117              # nm per pixel, as in the report of issue 9
P_A = 0.117                # the same in Å


@pytest.fixture(autouse=True)
def _settings_in_tmp(tmp_path, monkeypatch):
    monkeypatch.setenv("NAPARI_GRAIN3D_CONFIG", str(tmp_path / "config"))


def _image():
    return np.random.default_rng(0).poisson(5.0, (48, 40)).astype(np.float32) + 0.5


def test_rosettasciio_layer_in_nm_shows_angstrom(make_napari_viewer, tmp_path):
    write_rsciio(tmp_path / "nm.hspy", _image(), P_NM, "nm")
    write_rsciio(tmp_path / "ang.emd", _image(), P_A, "Å")
    viewer = make_napari_viewer()
    [nm] = viewer.open(str(tmp_path / "nm.hspy"), plugin="napari-rosettasciio")
    [ang] = viewer.open(str(tmp_path / "ang.emd"), plugin="napari-rosettasciio")
    # what the reader gives: the scale in the file's unit, the axes in metadata
    np.testing.assert_allclose(nm.scale, [P_NM, P_NM])
    assert [a["units"] for a in nm.metadata["axes"]] == ["nm", "nm"]
    w = ViewsWidget(viewer)
    w.image[1].value, w.image[2].value = nm.name, ang.name
    assert w.pixel[1].value == pytest.approx(P_A, rel=1e-6)       # not 0.0117 Å
    assert w.pixel[2].value == pytest.approx(P_A, rel=1e-6)
    said = w.pixel_source[1].value
    assert "0.0117 nm per pixel" in said and "napari-rosettasciio" in said
    assert w.pixel[1].tooltip == said
    # using the views puts the layers in Å; the dock still reads 0.117 Å
    w.apply()
    np.testing.assert_allclose(nm.scale, [P_A, P_A])
    v = w.views()
    assert v[1].pixel_size == pytest.approx(P_A, rel=1e-6)


def test_tiff_through_napari_and_layer_units(make_napari_viewer, tmp_path):
    write_rsciio(tmp_path / "nm.tif", _image(), P_NM, "nm")
    viewer = make_napari_viewer()
    [tif] = viewer.open(str(tmp_path / "nm.tif"), plugin="napari")
    # napari's own TIFF reader gives no scale; the file's tags do
    np.testing.assert_allclose(tif.scale, [1, 1])
    units = viewer.add_image(_image(), name="units", scale=(P_NM, P_NM), units=("nm", "nm"))
    bare = viewer.add_image(_image(), name="bare")
    w = ViewsWidget(viewer)
    w.image[1].value, w.image[2].value = tif.name, units.name
    assert w.pixel[1].value == pytest.approx(P_A, rel=1e-5)
    assert "TIFF" in w.pixel_source[1].value
    assert w.pixel[2].value == pytest.approx(P_A, rel=1e-6)
    assert "units" in w.pixel_source[2].value
    # a layer with no calibration leaves the box empty and says so
    w.image[2].value = bare.name
    assert w.pixel[2].value == 0.0
    assert "type it in" in w.pixel_source[2].value
    # so does one whose axes are not lengths (an FFT in 1/nm): its scale is no pixel size
    write_rsciio(tmp_path / "fft.hspy", _image(), 0.05, "1/nm")
    [fft] = viewer.open(str(tmp_path / "fft.hspy"), plugin="napari-rosettasciio")
    w.image[2].value = fft.name
    assert w.pixel[2].value == 0.0 and "type it in" in w.pixel_source[2].value
    # a typed pixel size is the user's: another layer does not overwrite it
    w.pixel[2].value = 0.2
    assert "typed in" in w.pixel_source[2].value
    w.image[2].value = units.name
    assert w.pixel[2].value == 0.2
    assert "typed in" in w.pixel_source[2].value and "0.117 Å" in w.pixel_source[2].value


def test_low_dose_counts_opened_as_labels_are_views_too(make_napari_viewer, tmp_path):
    """napari-rosettasciio opens integer images with < 1000 levels (raw low-dose
    counts, as this project's images) as Labels; the dock offers them as views."""
    counts = np.random.default_rng(1).poisson(8.0, (48, 40)).astype(np.int32)
    write_rsciio(tmp_path / "counts.hspy", counts, P_NM, "nm")
    viewer = make_napari_viewer()
    [layer] = viewer.open(str(tmp_path / "counts.hspy"), plugin="napari-rosettasciio")
    assert isinstance(layer, napari.layers.Labels)
    w = ViewsWidget(viewer)
    assert layer.name in w.image[1].choices
    w.image[1].value = layer.name
    assert w.pixel[1].value == pytest.approx(P_A, rel=1e-6)
    from napari_grain3d._widgets._layers import view_from_layers

    v = view_from_layers(layer, w.pixel[1].value, 0.0)     # what the fit gets
    np.testing.assert_array_equal(v.image, counts)
    assert v.pixel_size == pytest.approx(P_A, rel=1e-6)
