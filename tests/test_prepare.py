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
    from napari_grain3d.core.preparation import prepare_view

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
    from napari_grain3d.core.preparation import prepare_view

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
    from napari_grain3d.core.preparation import AUTO_HIGH_PASS_A, prepare_view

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
    # ... change the noise model, not the image: no slow background, no filter
    assert p2.settings.high_pass_A is None and p2.settings.noise == "gaussian"
    # non-count intensities over a slow background are filtered
    p2b = prepare_view(View(scaled + 40.0 * bg, P))
    assert p2b.settings.high_pass_A == AUTO_HIGH_PASS_A and p2b.settings.noise == "gaussian"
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


def _stretched_graphene(n=128, stretch=1.06, seed=2):
    """Graphene imaged with its rows 6 % too far apart (a scan distortion): the
    physical positions, and the synthetic view of the stretched ones."""
    from napari_grain3d.core.simulate import synthetic_view
    from napari_grain3d.core.structures import Structure, graphene

    P = 0.15625
    fov, margin = n * P, 4.0
    st = graphene((fov * 1.1 + 2 * margin,) * 2, angle_deg=7.0)
    st.positions[:, :2] -= margin
    pos = st.positions.copy()
    pos[:, 1] = stretch * pos[:, 1] - (stretch - 1) * fov / 2
    return synthetic_view(Structure(pos, 6), shape=(n, n), pixel_size=P, peak_counts=15.0,
                          background=3.0, seed=seed)


def test_resample_affine_round_trip_and_mapping():
    from napari_grain3d.core.prepare import resample_affine

    T = np.array([[1.03, 0.01], [0.01, 0.97]])
    img = np.random.default_rng(1).poisson(4.0, (40, 50)).astype(float)
    img[5, 7] = np.nan
    out, mask, c, c2 = resample_affine(img, None, T)
    assert out.shape == (40, 52) and np.nanmin(out) >= 0
    assert mask.shape == out.shape and (mask == ~np.isfinite(out)).all()
    # the given pixel (col 7, row 5) lands where T says, and is NaN there
    p2 = T @ (np.array([7.0, 5.0]) - c) + c2
    assert np.isnan(out[int(round(p2[1])), int(round(p2[0]))])
    # a smooth image is resampled where T says
    yy, xx = np.indices((40, 50), dtype=float)
    smooth = np.sin(xx / 6.0) + np.cos(yy / 5.0)
    out = resample_affine(smooth, None, T)[0]
    Y2, X2 = np.indices(out.shape, dtype=float)
    src = (np.c_[X2.ravel(), Y2.ravel()] - c2) @ np.linalg.inv(T).T + c
    want = (np.sin(src[:, 0] / 6.0) + np.cos(src[:, 1] / 5.0)).reshape(out.shape)
    ok = np.isfinite(out)
    ok[:3], ok[-3:], ok[:, :3], ok[:, -3:] = False, False, False, False
    assert np.abs(out - want)[ok].max() < 5e-3


def test_prepare_view_corrects_a_stretched_lattice_and_maps_back():
    """A 6 % stretch along y is detected and undone: the fit of the corrected
    image has graphene's own geometry, and its atoms map back onto the image
    as given."""
    from napari_grain3d.core.compare import match_points
    from napari_grain3d.core.prepare import to_original_pixels
    from napari_grain3d.core.preparation import prepare_view

    sv = _stretched_graphene()
    prep = prepare_view(sv.view, anisotropy="auto")
    a = prep.record["anisotropy"]
    assert a["corrected"] and abs(a["anisotropy"] - (1 - 1 / 1.06)) < 0.01, a
    assert any("corrected, the image resampled" in m for m in prep.messages)
    T = np.asarray(a["matrix_xy"])
    assert T[1, 1] < 1 < T[0, 0] and abs(np.linalg.det(T) - 1) < 1e-9
    assert prep.view.shape == tuple(a["corrected_shape"]) != sv.view.shape
    # the corrected lattice is isotropic, and the pixel size re-measured on it
    after = a["after"]
    assert abs(after["measured_compression"] - 1) < 0.01
    assert prep.view.pixel_size == pytest.approx(0.15625 / np.sqrt(1.06), rel=0.005)
    # the raw counts stay counts for the noise model
    assert prep.settings.noise == "poisson"
    m = fit_atoms_2d(prep.view, prep.settings)
    n = sv.view.shape[0]
    tp = sv.truth_px
    inner = tp[(tp > 4).all(1) & (tp < n - 5).all(1)]
    # in the corrected frame: the truth, with one pixel size for both directions
    c, c2 = np.asarray(a["centre_px"]), np.asarray(a["corrected_centre_px"])
    truth_corr = ((inner - c) @ T.T + c2) * prep.view.pixel_size
    mp = match_points(truth_corr, m.positions, 0.5)
    assert len(mp.pairs) >= 0.98 * len(inner)
    err = np.hypot(*mp.errors.T)
    assert np.median(err) < 0.05 and np.abs(mp.errors.mean(0)).max() < 0.01, err
    # mapped back onto the image as given
    back = to_original_pixels(m.positions, prep.view.pixel_size, prep.record)
    mb = match_points(inner * 0.15625, back * 0.15625, 0.5)
    assert len(mb.pairs) >= 0.98 * len(inner)
    assert np.median(np.hypot(*mb.errors.T)) < 0.05


def test_prepare_view_keeps_an_isotropic_lattice_and_can_leave_a_stretch_alone():
    from conftest import small_view
    from napari_grain3d.core.prepare import to_original_pixels
    from napari_grain3d.core.preparation import prepare_view

    sv = small_view(n_px=128, seed=2)
    prep = prepare_view(sv.view, anisotropy="auto")
    assert not prep.record["anisotropy"]["corrected"] and prep.view.shape == sv.view.shape
    pts = np.array([[1.0, 2.0], [3.0, 4.0]])
    assert (to_original_pixels(pts, 0.5, prep.record) == pts / 0.5).all()
    off = prepare_view(_stretched_graphene().view)           # the default: warn only
    assert not off.record["anisotropy"]["corrected"]
    assert any(m.startswith("warning") and "not corrected" in m for m in off.messages)
    with pytest.raises(ValueError, match="anisotropy"):
        prepare_view(sv.view, anisotropy="maybe")


def test_auto_high_pass_keeps_the_lattice_and_removes_a_contamination_halo():
    """The automatic filter is narrow, so it must still leave graphene's atomic
    contrast: the honeycomb's image after the filter correlates with the image
    before it, with ≥ 90 % of its amplitude, while a halo a few Å wide is mostly gone."""
    from napari_grain3d.core.preparation import AUTO_HIGH_PASS_A
    from napari_grain3d.core.simulate import simulate_image
    from napari_grain3d.core.structures import graphene

    P, n = 0.12, 256
    lattice = simulate_image(graphene((n * P, n * P)).positions[:, :2], (n, n), P)
    yy, xx = np.indices((n, n)) * P
    halo = 0.5 * lattice.max() * np.exp(-((xx - 15) ** 2 + (yy - 15) ** 2) / (2 * 4.0**2))
    inner = (slice(40, -40), slice(40, -40))
    atoms = (lattice - lattice[inner].mean())[inner]
    kept = high_pass(lattice, P, AUTO_HIGH_PASS_A)[inner]
    gain = float(np.sum(kept * atoms) / np.sum(atoms * atoms))
    assert 0.9 <= gain <= 1.0
    assert np.corrcoef(kept.ravel(), atoms.ravel())[0, 1] > 0.98
    left = high_pass(halo, P, AUTO_HIGH_PASS_A)[inner]
    assert np.sqrt(np.mean(left**2)) < 0.1 * np.sqrt(np.mean((halo[inner] - halo[inner].mean())**2))
