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


def _with_blob(sv, amp=40.0, r_px=12.0, centre=(90, 40), seed=1):
    """Amorphous contamination: a bright smooth blob, with its own counting noise."""
    img = sv.view.image.copy()
    yy, xx = np.indices(img.shape)
    blob = amp * np.exp(-((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2) / (2 * r_px**2))
    return img + np.random.default_rng(seed).poisson(blob), (xx, yy)


def test_prepare_view_masks_contamination_and_records_it():
    from conftest import small_view
    from napari_grain3d.core.prepare import prepare_view

    sv = small_view(n_px=128, seed=2)
    img, (xx, yy) = _with_blob(sv)
    prep = prepare_view(View(img, sv.view.pixel_size, name="blob"))
    m = prep.view.mask
    assert m is not None and m[40, 90] and m[40, 80]
    assert m[(xx - 90) ** 2 + (yy - 40) ** 2 > 45**2].mean() < 0.02
    rec = prep.record
    assert rec["mask"]["source"] == "auto" and 0.02 < rec["mask"]["masked_fraction"] < 0.4
    assert any("mask auto" in line for line in prep.messages)
    # "none" masks nothing; a given mask is used as it is
    assert prepare_view(View(img, sv.view.pixel_size), mask="none").view.mask is None
    given = np.zeros(img.shape, bool)
    given[:8] = True
    assert (prepare_view(View(img, sv.view.pixel_size), mask=given).view.mask == given).all()
    # a clean lattice: nothing masked, raw counts fitted raw, the right pixel size kept
    clean = prepare_view(sv.view)
    assert clean.view.mask is None and clean.record["mask"]["masked_fraction"] == 0.0
    assert clean.settings.high_pass_A is None and clean.settings.noise == "poisson"
    assert clean.view.pixel_size == sv.view.pixel_size


def test_prepare_view_corrects_a_wrong_pixel_size_and_says_so():
    from conftest import small_view
    from napari_grain3d.core.prepare import prepare_view

    sv = small_view(n_px=256, seed=4)
    P = sv.view.pixel_size
    prep = prepare_view(View(sv.view.image, 1.05 * P))
    assert abs(prep.view.pixel_size / P - 1) < 0.005
    assert prep.record["pixel_size"]["from"] == "lattice"
    assert prep.record["pixel_size"]["given_A"] == 1.05 * P
    assert any("1.05" not in m and "given" in m for m in prep.messages)
    kept = prepare_view(View(sv.view.image, 1.05 * P), pixel_size_from="given")
    assert kept.view.pixel_size == 1.05 * P
    assert abs(kept.record["pixel_size"]["lattice"]["pixel_size_A"] / P - 1) < 0.005


def test_prepare_view_background_and_noise_decisions():
    from conftest import small_view
    from napari_grain3d.core.prepare import AUTO_HIGH_PASS_A, prepare_view

    sv = small_view(n_px=128, seed=5)
    P = sv.view.pixel_size
    yy, xx = np.indices(sv.view.shape)
    # a slow background under raw counts (a ramp and a broad hump, 0–12 counts)
    bg = 6.0 * xx / 128 + 6.0 * np.exp(-((xx - 40) ** 2 + (yy - 80) ** 2) / (2 * 40.0**2))
    counts = np.random.default_rng(0).poisson(sv.expected + bg).astype(float)
    p1 = prepare_view(View(counts, P))
    assert p1.settings.high_pass_A == AUTO_HIGH_PASS_A and p1.settings.noise == "gaussian"
    assert p1.record["background"]["counts"]
    # non-count intensities (scaled to 0–255 floats with a negative offset)
    scaled = sv.view.image / sv.view.image.max() * 255.0 - 20.0
    p2 = prepare_view(View(scaled, P))
    assert not p2.record["background"]["counts"]
    assert p2.settings.high_pass_A == AUTO_HIGH_PASS_A and p2.settings.noise == "gaussian"
    # integers clipped at 255: a picture scaled for display, not counts
    picture = np.clip(np.round(sv.view.image * 12.0), 0, 255)
    assert (picture == 255).mean() > 1e-3
    p3 = prepare_view(View(picture, P))
    assert not p3.record["background"]["counts"] and p3.settings.noise == "gaussian"
    assert "display-scaled" in p3.record["background"]["reason"]
    # explicit choices win
    assert prepare_view(View(scaled, P), background="none").settings.high_pass_A is None
    assert prepare_view(View(counts, P), background=5.0).settings.high_pass_A == 5.0
    with pytest.raises(ValueError, match="counting statistics"):
        from napari_grain3d.core.fit2d import FitSettings
        prepare_view(View(counts, P), FitSettings(noise="poisson"))
