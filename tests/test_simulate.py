"""The image model: exact sub-pixel placement, integrals, synthetic data."""

import numpy as np
import pytest

from napari_grain3d.core.probe import footprint_table
from napari_grain3d.core.simulate import render, simulate_image, synthetic_view
from napari_grain3d.core.structures import graphene
from napari_grain3d.core.types import ProbeParams

P = 0.15625


@pytest.fixture(scope="module")
def table():
    return footprint_table(ProbeParams(), P)


def centroid(img):
    rows, cols = np.indices(img.shape)
    return (img * cols).sum() / img.sum(), (img * rows).sum() / img.sum()


@pytest.mark.parametrize("x,y", [(30.0, 31.0), (30.25, 31.6), (30.73, 30.11)])
def test_atoms_sit_at_their_exact_subpixel_position(table, x, y):
    img = render((64, 64), [[x, y]], 1.0, table)
    cx, cy = centroid(img)
    assert cx == pytest.approx(x, abs=2e-3)
    assert cy == pytest.approx(y, abs=2e-3)


def test_moving_an_atom_a_quarter_pixel_moves_its_image(table):
    a = render((64, 64), [[30.0, 30.0]], 1.0, table)
    b = render((64, 64), [[30.25, 30.0]], 1.0, table)
    assert centroid(b)[0] - centroid(a)[0] == pytest.approx(0.25, abs=1e-3)
    # and the image changes continuously (no jump at a pixel boundary)
    c1 = render((64, 64), [[30.4999, 30.0]], 1.0, table)
    c2 = render((64, 64), [[30.5001, 30.0]], 1.0, table)
    assert np.abs(c1 - c2).max() < 1e-3 * table.peak


def test_render_is_the_sum_of_footprints_and_background(table):
    img = render((64, 64), [[20.3, 30.1], [40.7, 33.9]], [2.0, 3.0], table, background=5.0)
    assert (img - 5.0).sum() == pytest.approx(5.0 * table.T.sum() / table.oversample**2,
                                              rel=2e-3)
    one = render((64, 64), [[20.3, 30.1]], 2.0, table) + render((64, 64), [[40.7, 33.9]], 3.0, table)
    assert np.allclose(img - 5.0, one)


def test_render_matches_direct_bilinear_evaluation(table):
    # independent reference: evaluate the tabulated footprint at each pixel
    x, y = 17.37, 21.81
    img = render((40, 40), [[x, y]], 1.0, table)
    S, R = table.oversample, table.radius
    rows, cols = np.indices(img.shape)
    q = lambda u: (u + R + 1) * S                      # table coordinate of offset u
    ref = np.zeros_like(img)
    for r, c in zip(rows.ravel(), cols.ravel()):
        qx, qy = q(c - x), q(r - y)
        if 0 <= qx < table.T.shape[1] - 1 and 0 <= qy < table.T.shape[0] - 1:
            i, j = int(qy), int(qx)
            fy, fx = qy - i, qx - j
            ref[r, c] = ((1 - fy) * ((1 - fx) * table.T[i, j] + fx * table.T[i, j + 1])
                         + fy * ((1 - fx) * table.T[i + 1, j] + fx * table.T[i + 1, j + 1]))
    assert np.allclose(img, ref, atol=1e-12)


def test_z_contrast(table):
    a = simulate_image([[5.0, 5.0]], (64, 64), P, Z=6, gamma=1.6)
    b = simulate_image([[5.0, 5.0]], (64, 64), P, Z=14, gamma=1.6)
    assert b.sum() / a.sum() == pytest.approx((14 / 6) ** 1.6, rel=1e-6)


def test_synthetic_view_dose_and_noise():
    st = graphene((30.0, 30.0))
    sv = synthetic_view(st, shape=(128, 128), pixel_size=P, peak_counts=15, background=3,
                        seed=0)
    img = sv.view.image
    assert np.all(img >= 0) and np.allclose(img, np.round(img))
    # Poisson: mean and variance of (data − expectation) match
    r = img - sv.expected
    assert abs(r.mean()) < 0.05
    assert np.var(r) == pytest.approx(sv.expected.mean(), rel=0.05)
    iso = synthetic_view(type(st)(np.array([[10.0, 10.0, 0.0]]), 6), shape=(128, 128),
                         pixel_size=P, peak_counts=15, background=3, noise="none")
    assert iso.expected.max() - 3 == pytest.approx(15, rel=0.02)
