"""The Views dock: the suggested contamination mask lands in the view's Shapes
layer as editable polygons, and the fit reads it back as the mask."""

import numpy as np
import pytest

napari = pytest.importorskip("napari")

from conftest import small_view  # noqa: E402
from napari_grain3d._widgets import ViewsWidget  # noqa: E402
from napari_grain3d._widgets._state import mask_layer  # noqa: E402


@pytest.fixture(autouse=True)
def _settings_in_tmp(tmp_path, monkeypatch):
    monkeypatch.setenv("NAPARI_GRAIN3D_CONFIG", str(tmp_path / "config"))


def test_suggested_mask_becomes_polygons_in_the_shapes_layer(make_napari_viewer):
    viewer = make_napari_viewer()
    sv = small_view(n_px=128, seed=2)
    P = sv.view.pixel_size
    img = sv.view.image.copy()
    yy, xx = np.indices(img.shape)
    blob = 40.0 * np.exp(-((xx - 90) ** 2 + (yy - 40) ** 2) / (2 * 12.0**2))
    img += np.random.default_rng(1).poisson(blob)
    viewer.add_image(img, name="dirty", scale=(P, P), metadata={"tilt_deg": 0.0})
    viewer.add_image(sv.view.image, name="clean", scale=(P, P), metadata={"tilt_deg": 20.0})
    _, w = viewer.window.add_plugin_dock_widget("napari-grain3d", "1. Views")
    assert isinstance(w, ViewsWidget)
    w.image[1].value, w.image[2].value = "dirty", "clean"
    w.apply()                                        # new mask layers start suggested
    dirty, clean = mask_layer(viewer, 1), mask_layer(viewer, 2)
    assert len(dirty.data) >= 1 and set(dirty.shape_type) == {"polygon"}
    assert len(clean.data) == 0                      # a clean lattice: nothing suggested
    # the polygons are in the layer's data coordinates (row, col pixels) ...
    m = np.any(dirty.to_masks(mask_shape=img.shape), axis=0)
    assert m[40, 90] and m[40, 80]
    assert m[(xx - 90) ** 2 + (yy - 40) ** 2 > 45**2].mean() < 0.02
    # ... and editable: the view the fit gets carries whatever is left of them
    views = w.views()
    assert views[1].mask[40, 90] and views[2].mask is None
    # asking again adds nothing where the polygons already are
    n = len(dirty.data)
    w.suggest_masks()
    assert len(dirty.data) == n
    dirty.data = []
    assert w.views()[1].mask is None
    w.suggest_masks()                                # and brings them back when deleted
    assert len(dirty.data) >= 1 and w.views()[1].mask[40, 90]
