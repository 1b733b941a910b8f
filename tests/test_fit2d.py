"""2D fitting on small synthetic images of known structure."""

import numpy as np
import pytest

from conftest import P_SMALL, small_view
from napari_grain3d.core.compare import detection_score, in_field
from napari_grain3d.core.fit2d import FitSettings, fit_atoms_2d, fit_atoms_2d_paper
from napari_grain3d.core.types import Aberrations, ProbeParams, View

START = ProbeParams(aberrations=Aberrations(C30=1.0e4))


def score(sv, model):
    return detection_score(sv.truth_A, model.positions, sv.view.pixel_size, sv.view.shape)


def crb_ratio(sv, model):
    """RMS position error per coordinate over its Cramér–Rao bound, in the field."""
    ds = score(sv, model)
    pairs = ds.match.pairs
    sel = in_field(sv.truth_A[pairs[:, 0]], sv.view.pixel_size, sv.view.shape, 0.5)
    err = ds.match.errors[sel]
    crb = model.uncertainties[pairs[sel, 1]]
    return np.sqrt(np.mean(err**2)) / np.sqrt(np.mean(crb**2))


def test_finds_every_atom_at_the_noise_limit(small_gb, small_gb_fit):
    ds = score(small_gb, small_gb_fit)
    assert ds.recall >= 0.99 and ds.precision >= 0.99
    # errors consistent with the reported uncertainty; part of the bound is
    # common to all atoms (the probe's uncertainty: coma looks like a shift),
    # and one small image draws that part once, so the ratio may fall lower
    assert 0.5 < crb_ratio(small_gb, small_gb_fit) < 1.3


def test_reports_uncertainties_trace_and_parameters(small_gb_fit):
    m = small_gb_fit
    inside = in_field(m.positions, P_SMALL, m.image_shape, 0.5)
    assert np.all(np.isfinite(m.uncertainties[inside])) and np.all(m.uncertainties[inside] > 0)
    assert {"C10", "C12a", "C21a", "C23b", "source_sigma_A"} <= set(m.aberration_uncertainty)
    assert {"init", "structure", "aberration", "refine"} <= set(m.trace.phase)
    assert m.params["seed"] == 1 and m.params["noise_model"] == "poisson"
    assert m.params["pixel_size_A"] == P_SMALL


def test_same_seed_same_result():
    sv = small_view(n_px=96, seed=5)
    a = fit_atoms_2d(sv.view, FitSettings(probe=START, seed=7, max_rounds=1))
    b = fit_atoms_2d(sv.view, FitSettings(probe=START, seed=7, max_rounds=1))
    assert np.array_equal(a.positions, b.positions)


def test_masked_pixels_never_count():
    sv = small_view(n_px=96, seed=6)
    mask = np.zeros(sv.view.shape, bool)
    mask[10:80, 15:85] = True
    clean = View(sv.view.image, P_SMALL, mask=mask)
    spoiled_img = sv.view.image.copy()
    spoiled_img[mask] = 1000.0
    spoiled = View(spoiled_img, P_SMALL, mask=mask)
    a = fit_atoms_2d(clean, FitSettings(probe=START, seed=2, max_rounds=2))
    b = fit_atoms_2d(spoiled, FitSettings(probe=START, seed=2, max_rounds=2))
    assert np.allclose(a.positions, b.positions) and a.sigma == pytest.approx(b.sigma)
    # atoms are kept only where their footprint reaches valid pixels: none
    # deeper inside the masked area than the footprint radius (2.5 Å = 16 px)
    px = a.positions_px
    deep = (px[:, 0] > 15 + 17) & (px[:, 0] < 85 - 17) & (px[:, 1] > 10 + 17) & (px[:, 1] < 80 - 17)
    assert not deep.any()


def test_works_from_an_empty_model_as_in_the_paper():
    sv = small_view(n_px=80, seed=8)
    m = fit_atoms_2d(sv.view, FitSettings(probe=START, init="empty", seed=3,
                                          uniform_trials=6000))
    ds = score(sv, m)
    assert ds.recall >= 0.97 and ds.precision >= 0.97


def test_refine_from_given_points_keeps_them_and_fixes_errors():
    sv = small_view(n_px=80, seed=9)
    truth = sv.truth_A
    inside = in_field(truth, P_SMALL, sv.view.shape, 2.0)
    given = truth[inside][1:]                          # one atom missing
    given = np.vstack([given, [[6.0, 6.0]]]) + 0.1     # a spurious one, all shifted
    m = fit_atoms_2d(sv.view, FitSettings(probe=START, init=given, seed=0))
    ds = score(sv, m)
    assert ds.recall >= 0.99 and ds.precision >= 0.99


def test_paper_style_loop_only_ever_lowers_sigma():
    sv = small_view(n_px=64, seed=4)
    m = fit_atoms_2d_paper(sv.view, FitSettings(probe=START, seed=0), max_steps=3000,
                           record_every=50)
    s = np.array(m.trace.sigma)
    assert np.all(np.diff(s) <= 1e-9 * s[0])
    assert s[-1] < 0.5 * s[0]
    assert m.n_atoms > 20
    assert {"structure", "aberration"} <= set(m.trace.phase)
    assert m.params["mode"] == "paper"
