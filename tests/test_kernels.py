"""The fast kernels of the 2D fit against their definitions.

Each kernel that makes the fit fast (issue 10) has a slow, obvious
equivalent: the image derivative by finite differences of the render, the
adjoint by the dot-product test, a split's price by the trial-by-trial
pricing, the per-atom Cramér–Rao blocks by a dense inverse, and the
close-pair polish by where the atoms truly are.
"""

import math

import numpy as np
import pytest

from napari_grain3d.core import kernels as K
from napari_grain3d.core.image_model import _local_sd_by_inverse
from napari_grain3d.core.probe import footprint_table
from napari_grain3d.core.simulate import render
from napari_grain3d.core.structures import graphene
from napari_grain3d.core.types import ProbeParams

P = 0.15625
SHAPE = (64, 64)


@pytest.fixture(scope="module")
def table():
    return footprint_table(ProbeParams(), P)


@pytest.fixture(scope="module")
def atoms():
    xy = graphene((10.0, 10.0), angle_deg=7.0).positions[:, :2] / P
    rng = np.random.default_rng(3)
    return np.ascontiguousarray(xy + rng.normal(0, 0.3, xy.shape)), 1.0 + rng.random(len(xy))


def test_jvp_is_the_derivative_of_the_render(table, atoms):
    pos, amp = atoms
    rng = np.random.default_rng(0)
    dpos, damp = rng.normal(size=(1, len(pos), 2)), rng.normal(size=(1, len(pos)))
    F, org = K.footprint_patches(pos, amp, table.T, table.Tx, table.Ty, table.oversample,
                                 table.radius, table.radius)
    jv = K.jvp_patches(F, org, dpos, damp, SHAPE, 2)[:, :, 0]
    eps = 1e-4
    fd = (render(SHAPE, pos + eps * dpos[0], amp + eps * damp[0], table)
          - render(SHAPE, pos - eps * dpos[0], amp - eps * damp[0], table)) / (2 * eps)
    # bilinear interpolation of the tables: agreement to their resolution
    assert np.abs(jv - fd).max() < 0.02 * np.abs(fd).max()
    assert np.corrcoef(jv.ravel(), fd.ravel())[0, 1] > 0.9999


@pytest.mark.parametrize("m", [1, 3])
@pytest.mark.parametrize("nc", [2, 3])
def test_vjp_is_the_adjoint_of_jvp(table, atoms, m, nc):
    pos, amp = atoms
    rng = np.random.default_rng(m)
    F, org = K.footprint_patches(pos, amp, table.T, table.Tx, table.Ty, table.oversample,
                                 table.radius, table.radius - 3, nc)
    dpos, damp = rng.normal(size=(m, len(pos), 2)), rng.normal(size=(m, len(pos)))
    r = rng.normal(size=SHAPE + (m,))
    jv = K.jvp_patches(F, org, dpos, damp, SHAPE, 2)
    jtr = K.vjp_patches(r, F, org)
    for v in range(m):
        lhs = np.sum(jv[:, :, v] * r[:, :, v])
        rhs = np.sum(jtr[v, :, :2] * dpos[v]) + np.sum(jtr[v, :, 2] * damp[v])
        assert lhs == pytest.approx(rhs, rel=1e-5)
    if nc == 2:
        # two channels are the positions' part of the three-channel products
        F3, _ = K.footprint_patches(pos, amp, table.T, table.Tx, table.Ty, table.oversample,
                                    table.radius, table.radius - 3, 3)
        assert np.array_equal(F, F3[..., :2])
        no_amp = np.zeros_like(damp)
        np.testing.assert_allclose(jv, K.jvp_patches(F3, org, dpos, no_amp, SHAPE, 2),
                                   rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(jtr[:, :, :2], K.vjp_patches(r, F3, org)[:, :, :2],
                                   rtol=1e-12)
        assert not jtr[:, :, 2].any()


def test_patch_gram_is_each_atoms_own_curvature(table, atoms):
    pos, amp = atoms
    w = np.random.default_rng(1).random(SHAPE)
    F, org = K.footprint_patches(pos, amp, table.T, table.Tx, table.Ty, table.oversample,
                                 table.radius, table.radius)
    G = K.patch_gram(w, F, org)
    j = len(pos) // 2
    cols = []
    for u in range(3):                       # J e_u for atom j alone
        dpos, damp = np.zeros((1, len(pos), 2)), np.zeros((1, len(pos)))
        if u < 2:
            dpos[0, j, u] = 1.0
        else:
            damp[0, j] = 1.0
        cols.append(K.jvp_patches(F, org, dpos, damp, SHAPE, 1)[:, :, 0])
    dense = np.array([[np.sum(w * a * b) for b in cols] for a in cols])
    np.testing.assert_allclose(G[j], dense, rtol=1e-5, atol=1e-9 * np.abs(dense).max())


def test_split_prices_are_the_trial_by_trial_prices(table, atoms):
    pos, amp = atoms
    rng = np.random.default_rng(2)
    model = render(SHAPE, pos, amp, table, 0.5)
    data = rng.poisson(render(SHAPE, pos[::2], 2 * amp[::2], table, 0.5)).astype(float)
    valid = np.ones(SHAPE, bool)
    valid[:10] = False
    half = np.array([0.35, 0.71]) / P
    got = K.split_deltas(model, data, valid, pos, amp, 1.5, half, 6, table.T,
                         table.oversample, table.radius, True)
    for j in range(0, len(pos), 5):
        for k, h in enumerate(half):
            best = np.inf           # the best split, costly or not
            for d in range(6):
                u = h * np.array([math.cos(math.pi * d / 6), math.sin(math.pi * d / 6)])
                trial = np.array([pos[j], pos[j] + u, pos[j] - u])
                best = min(best, K.local_delta(model, data, valid, trial,
                                               np.array([-amp[j], 1.5, 1.5]), table.T,
                                               table.oversample, table.radius, True, False))
            assert got[j, k] == pytest.approx(best, rel=1e-9, abs=1e-9)


def test_polish_puts_misplaced_atoms_back_where_the_image_has_them(table):
    truth = np.array([[30.0, 32.0], [36.9, 32.4]])      # 1.09 Å apart
    a = 15.0 / table.peak                               # 15 counts at each atom's peak
    amp = np.array([a, a])
    data = np.random.default_rng(4).poisson(render(SHAPE, truth, amp, table, 3.0)).astype(float)
    fused, fused_amp = np.array([[33.4, 32.2]]), np.array([2 * a])
    model = render(SHAPE, fused, fused_amp, table, 3.0)     # the two seen as one atom
    valid = np.ones(SHAPE, bool)

    def price(q):
        return K.local_delta(model, data, valid, np.r_[fused, q], np.r_[-fused_amp, amp],
                             table.T, table.oversample, table.radius, True, False)

    start = np.array([[31.0, 31.0], [36.0, 33.5]])
    dL, q = K.polish_positions(model, data, valid, fused, fused_amp, start, amp, table.T,
                               table.Tx, table.Ty, table.oversample, table.radius, True,
                               1.0 / P, 12)
    assert dL == pytest.approx(price(q), abs=1e-6)      # the change it reports is real
    assert dL <= price(start) and dL <= price(truth) + 1.0
    assert np.abs(q - truth).max() < 0.3                # px; ~0.02 Å at this dose
    # never further than the reach from where it started
    far = start + [[-4.0, 3.0], [4.0, -3.0]]
    _, q2 = K.polish_positions(model, data, valid, fused, fused_amp, far, amp, table.T,
                               table.Tx, table.Ty, table.oversample, table.radius, True, 2.0,
                               12)
    assert np.all(np.hypot(*(q2 - far).T) <= 2.0 + 1e-9)


@pytest.mark.parametrize("k", [2, 3])
def test_newton_sweeps_bring_edge_atoms_back_and_keep_the_model_true(table, k):
    """Atoms across the field's edge, seen by part of their footprint and
    misplaced by 1-2 px (and, k = 3, 30 % too bright): Gauss–Seidel sweeps
    put them back, the model they update is the render of where they end,
    the gain they report is the loss's change, and no sweep loses."""
    rng = np.random.default_rng(5)
    truth = np.array([[2.0, 20.0], [-4.5, 24.0], [3.0, 40.0], [-3.0, 44.0], [30.0, 30.0]])
    a = 400.0 / table.peak
    amp_true = np.full(len(truth), a)
    data = rng.poisson(render(SHAPE, truth, amp_true, table, 3.0)).astype(float)
    valid = np.ones(SHAPE, bool)
    pos = truth + rng.uniform(-1.5, 1.5, truth.shape)
    amp = amp_true * (1.3 if k == 3 else 1.0)
    model = render(SHAPE, pos, amp, table, 3.0)

    def loss(m):
        return float(np.sum(2 * (np.where(data > 0, data * np.log(data / m), 0) - (data - m))))

    idx = np.arange(4)                        # the four at the edge; the inner one stays
    floor = np.full((4, k), 1e-6)
    L0, before = loss(model), pos.copy()
    gains = []
    for _ in range(10):
        gains.append(K.newton_sweep(model, data, valid, pos, amp, idx, table.T, table.Tx,
                                    table.Ty, table.oversample, table.radius, True, floor, 1.0))
    assert min(gains) >= 0.0
    np.testing.assert_allclose(model, render(SHAPE, pos, amp, table, 3.0), rtol=1e-9, atol=1e-9)
    assert L0 - loss(model) == pytest.approx(sum(gains), rel=1e-6)
    assert np.array_equal(pos[4], before[4])
    err = np.hypot(*(pos[:4] - truth[:4]).T)
    assert err[[0, 2]].max() < 0.1            # px; inside the field, ~0.01 Å at this dose
    assert err[[1, 3]].max() < 0.5            # 0.7 Å outside, seen by their tails
    if k == 3:
        assert np.abs(amp[[0, 2]] / a - 1).max() < 0.05
    else:
        assert np.array_equal(amp, amp_true)


def test_local_position_sd_is_the_dense_inverse(table, atoms):
    pos, amp = atoms
    from scipy.spatial import cKDTree

    iv = 1.0 / render(SHAPE, pos, amp, table, 0.5)
    nbrs = cKDTree(pos).query_ball_point(pos, 3.0 / P)
    ptr = np.zeros(len(pos) + 1, np.int64)
    ptr[1:] = np.cumsum([len(n) for n in nbrs])
    idx = np.fromiter((k for n in nbrs for k in sorted(n)), np.int64, count=ptr[-1])
    blocks = np.zeros((ptr[-1], 3, 3))
    K.fisher_blocks(pos, amp, table.T, table.Tx, table.Ty, table.oversample, table.radius,
                    iv, ptr, idx, blocks)
    sd = K.local_position_sd(ptr, idx, blocks)
    dense = np.array([_local_sd_by_inverse(i, ptr, idx, blocks) for i in range(len(pos))])
    ok = np.isfinite(sd[:, 0])
    assert ok.mean() > 0.9
    np.testing.assert_allclose(sd[ok], dense[ok], rtol=1e-8)


def test_probe_sd_is_the_dense_inverse_of_the_whole_fisher_information():
    """The probe's Cramér–Rao sd from the sparse, exact Schur complement of
    the atoms equals the dense inverse of the whole Fisher matrix (atoms,
    background and probe), built column by column from the matrix-free product."""
    from napari_grain3d.core.fit2d.settings import FitSettings
    from napari_grain3d.core.image_model import (GaussNewtonSystem, ImageModel,
                                                 fisher_uncertainties, global_images)
    from napari_grain3d.core.types import View

    xy = graphene((9.0, 9.0), angle_deg=11.0).positions[:, :2] / P + 4.0
    rng = np.random.default_rng(5)
    pos = np.ascontiguousarray(xy + rng.normal(0, 0.2, xy.shape))
    amp = 40.0 * (1.0 + 0.1 * rng.random(len(pos)))
    shape = (72, 72)
    t0 = footprint_table(ProbeParams(), P)
    image = rng.poisson(render(shape, pos, amp, t0, 3.0)).astype(float)
    prob = ImageModel(View(image, pixel_size=P), FitSettings(noise="poisson"))
    pvec = prob.probe_vector(ProbeParams())
    _, probe_sd, _ = fisher_uncertainties(prob, pos, amp, 3.0, pvec, True)

    table = prob.table(pvec, derivatives=True)
    model = prob.model(pos, amp, 3.0, table)
    iv = prob.inv_var(model, pos, amp)
    G = global_images(prob, pos, amp, table, np.ones(8, bool), True, None)
    fisher = GaussNewtonSystem(prob, pos, amp, table, G, iv, np.zeros_like(model), True,
                               floor_scale=1e-6, hessian_radius_A=None)
    n = 3 * len(pos) + len(G)
    F = fisher.matvec(np.eye(n), 0.0)
    cov = np.linalg.inv(0.5 * (F + F.T))
    dense = np.sqrt(np.diag(cov)[3 * len(pos):])
    keys = ("background", "C10", "C12a", "C12b", "C21a", "C21b", "C23a", "C23b",
            "source_sigma_A")
    got = np.array([probe_sd[k] for k in keys])
    np.testing.assert_allclose(got, dense, rtol=1e-6)
