"""Input validation with errors that name the problem, and the high-pass filter."""

import numpy as np
import pytest

from napari_grain3d import View, fit_atoms_2d, high_pass
from napari_grain3d.core.prepare import check_resolvable

rng = np.random.default_rng(0)
IMG = rng.poisson(5, (64, 64)).astype(float)


@pytest.mark.parametrize("image,match", [
    (np.zeros((64, 64, 3)), "RGB"),
    (np.zeros((5, 64, 64)), "stack"),
    (np.zeros(64), "2D"),
    (np.full((64, 64), np.nan), "no finite pixels"),
    (np.full((64, 64), 7.0), "constant"),
    (np.array([["a"]]), "numeric"),
])
def test_bad_images(image, match):
    with pytest.raises(ValueError, match=match):
        View(image, 0.15)


@pytest.mark.parametrize("p", [0, -0.1, None, float("nan"), "abc"])
def test_bad_pixel_size(p):
    with pytest.raises(ValueError, match="pixel size"):
        View(IMG, p)


def test_bad_masks():
    with pytest.raises(ValueError, match="shape"):
        View(IMG, 0.15, mask=np.zeros((10, 10), bool))
    with pytest.raises(ValueError, match="covers the whole image"):
        View(IMG, 0.15, mask=np.ones((64, 64), bool))
    img = IMG.copy()
    img[:, :32] = np.nan
    with pytest.raises(ValueError, match="covers the whole image"):
        View(img, 0.15, mask=np.pad(np.ones((64, 32), bool), ((0, 0), (32, 0))))


def test_unresolvable_images():
    with pytest.raises(ValueError, match="too coarse"):
        check_resolvable((512, 512), 0.9)
    with pytest.raises(ValueError, match="too small"):
        check_resolvable((12, 12), 0.1)
    with pytest.raises(ValueError, match="too coarse"):
        fit_atoms_2d(View(IMG, 0.9))


def test_nan_pixels_are_masked():
    img = IMG.copy()
    img[:5] = np.nan
    v = View(img, 0.15)
    assert not v.valid[:5].any() and v.valid[5:].all()


def test_high_pass_removes_long_range_variation_and_keeps_nan():
    yy, xx = np.indices((128, 128))
    ramp = 0.5 * xx + 100.0
    atoms = np.sin(xx * 2.0) * np.sin(yy * 2.0)
    img = ramp + atoms
    img[:10, :10] = np.nan
    out = high_pass(img, 0.15, sigma_A=3.0)
    assert np.isnan(out[:10, :10]).all()
    inner = out[30:-30, 30:-30]
    assert abs(np.nanmean(inner)) < 0.05
    assert np.corrcoef(inner.ravel(), atoms[30:-30, 30:-30].ravel())[0, 1] > 0.95


def test_contamination_mask_finds_a_bright_blob_and_little_else():
    from conftest import small_view
    from napari_grain3d.core.prepare import contamination_mask

    sv = small_view(n_px=128, seed=2)
    img = sv.view.image.copy()
    yy, xx = np.indices(img.shape)
    blob = 40.0 * np.exp(-((xx - 90) ** 2 + (yy - 40) ** 2) / (2 * 12.0**2))
    img += np.random.default_rng(1).poisson(blob)
    m = contamination_mask(img, sv.view.pixel_size)
    assert m[40, 90] and m[40, 80]
    far = (xx - 90) ** 2 + (yy - 40) ** 2 > 45**2
    assert m[far].mean() < 0.02
    assert not contamination_mask(sv.view.image, sv.view.pixel_size).mean() > 0.02
