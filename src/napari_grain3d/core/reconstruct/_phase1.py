"""Phase 1: the 3D atoms and the view geometry against both 2D models."""

from __future__ import annotations

import time

import numpy as np

from ..geometry import view_matrix
from ..types import ViewGeometry
from ._settings import N_GEOM


class _Geometry:
    """The view geometry of K views as one vector θ, with β1 fixed.

    θ holds one block of :data:`N_GEOM` numbers per view after the first,
    ``(β_k, φ_k, ψ_k, ln s_k, t_kx, t_ky)``: tilt, tilt axis, in-plane
    rotation, magnification and shift of view k.  View 1 defines the frame;
    with β1 ≠ 0 it is tilted about view 2's axis (``θ[1]``, the common axis of
    a single-tilt holder).  Projection matrices and their derivatives."""

    def __init__(self, tilt1, n_views=2):
        self.tilt1 = float(tilt1)
        self.n_views = int(n_views)
        self.n = N_GEOM * (self.n_views - 1)

    def block(self, k):
        """Slice of θ that belongs to view ``k`` (1-based, k ≥ 2)."""
        return slice(N_GEOM * (k - 2), N_GEOM * (k - 1))

    def gauge_index(self):
        """Indices of every view's tilt and axis in θ (what the gauge fixes)."""
        return np.array([N_GEOM * b + j for b in range(self.n_views - 1) for j in (0, 1)])

    def _matrix(self, th, k):
        if k == 1:
            return view_matrix(self.tilt1, th[1])
        o = N_GEOM * (k - 2)
        return view_matrix(th[o], th[o + 1], th[o + 2], np.exp(th[o + 3]))

    def matrices(self, th):
        return [self._matrix(th, k) for k in range(1, self.n_views + 1)]

    def shifts(self, th):
        return [np.zeros(2)] + [np.asarray(th[N_GEOM * b + 4:N_GEOM * b + 6], float)
                                for b in range(self.n_views - 1)]

    def _derivative(self, th, k, j):
        """dM_k/dθ_j by central differences."""
        h = (1e-4, 1e-4, 1e-4, 1e-6)[j % N_GEOM]
        tp, tm = np.array(th, float), np.array(th, float)
        tp[j] += h
        tm[j] -= h
        return (self._matrix(tp, k) - self._matrix(tm, k)) / (2 * h)

    def point_jacobians(self, th, r):
        """D_k (N, 2, n): derivative of each atom's projection in view k w.r.t. θ."""
        N = len(r)
        Ds = []
        for k in range(1, self.n_views + 1):
            D = np.zeros((N, 2, self.n))
            if k == 1:
                D[:, :, 1] = r @ self._derivative(th, 1, 1).T
            else:
                o = N_GEOM * (k - 2)
                for j in range(4):
                    D[:, :, o + j] = r @ self._derivative(th, k, o + j).T
                D[:, 0, o + 4] = D[:, 1, o + 5] = 1.0
            Ds.append(D)
        return Ds

    def views(self, th):
        gs = [ViewGeometry(self.tilt1, float(th[1]))]
        for b in range(self.n_views - 1):
            o = N_GEOM * b
            gs.append(ViewGeometry(float(th[o]), float(th[o + 1]), float(th[o + 2]),
                                   float(np.exp(th[o + 3])),
                                   (float(th[o + 4]), float(th[o + 5]))))
        return gs


def _gauge_rows(xy, level=True):
    """Rows (3, N) of the gauge: Σ z = Σ z x̃ = Σ z ỹ = 0 (x̃, ỹ view-1 positions,
    centred and scaled); only the first without ``level``."""
    c = xy - xy.mean(axis=0)
    c = c / max(float(np.std(c)), 1e-9)
    rows = np.vstack([np.ones(len(xy)), c[:, 0], c[:, 1]]) if level else np.ones((1, len(xy)))
    return rows / np.sqrt(len(xy))


# --------------------------------------------------------------------------
# phase 1: against the 2D positions


def _solve_atoms(geom, th, obs, w, F):
    """Atoms for a given geometry: per-atom weighted least squares with the
    gauge rows ``F`` (3, N) on z as exact constraints.  Returns (r, H)."""
    H = np.zeros((len(obs[0]), 3, 3))
    b = np.zeros((len(obs[0]), 3))
    # a view that does not see an atom has weight 0 there (any finite obs)
    for M, t, o, wk in zip(geom.matrices(th), geom.shifts(th), obs, w):
        H += np.einsum("ka,nk,kb->nab", M, wk, M)
        b += np.einsum("ka,nk,nk->na", M, wk, o - t)
    Hinv = np.linalg.inv(H)
    r = np.einsum("nab,nb->na", Hinv, b)
    G = (F * Hinv[:, 2, 2]) @ F.T
    lam = np.linalg.solve(G, F @ r[:, 2])
    r = r - Hinv[:, :, 2] * (F.T @ lam)[:, None]
    return r, H


def _phase1_residual(geom, th, obs, w, F):
    r, _ = _solve_atoms(geom, th, obs, w, F)
    res = [np.sqrt(wk) * (r @ M.T + t - o)
           for M, t, o, wk in zip(geom.matrices(th), geom.shifts(th), obs, w)]
    return np.concatenate([x.ravel() for x in res]), r


def _full_residual(geom, th, obs, w, F, terms=None):
    """Position residuals, then the gauge's prior and bond rows (if any)."""
    res, r = _phase1_residual(geom, th, obs, w, F)
    if terms is not None:
        res = np.concatenate([res, terms.residual(th, r)])
    return res, r


def _jacobian(geom, th, obs, w, F, idx, terms=None):
    steps = np.tile([1e-3, 1e-3, 1e-3, 1e-6, 1e-4, 1e-4], geom.n_views - 1)
    cols = []
    for j in idx:
        tp, tm = th.copy(), th.copy()
        tp[j] += steps[j]
        tm[j] -= steps[j]
        cols.append((_full_residual(geom, tp, obs, w, F, terms)[0]
                     - _full_residual(geom, tm, obs, w, F, terms)[0]) / (2 * steps[j]))
    return np.stack(cols, axis=1)


def geometry_covariance(geom, th, obs, w, F, free, terms=None):
    """Gauss–Newton covariance (n, n) of the geometry numbers (NaN where held),
    in the units of θ (degrees for the tilts, axes and rotations)."""
    idx = np.nonzero(free)[0]
    cov = np.full((geom.n, geom.n), np.nan)
    if len(idx):
        J = _jacobian(geom, np.array(th, float), obs, w, F, idx, terms)
        cov[np.ix_(idx, idx)] = np.linalg.pinv(J.T @ J)
    return cov


class GaugeTerms:
    """The goniometer as the gauge: Gaussian priors ``(β_k − β_k,nominal)/σβ``
    and ``(φ_k − φ_k,nominal)/σφ`` on each view's tilt and axis, which the
    positions cannot fix together with the sample's mean slope (see the
    package notes).  ``nominal_tilts``/``nominal_axes`` list views 2, 3, …

    Graphene's uniform 3D bond length is *not* used here: the spread of the
    model's 3D bond lengths includes the height noise, which shrinks with the
    height scale, so minimising it pulls β2 up (measured: 20° → 25.9° on a
    kinked boundary at the paper's noise).  It is reported as a check
    (:func:`bond_check`).
    """

    def __init__(self, nominal_tilts, nominal_axes, tilt_sd, axis_sd):
        tilts, axes = np.atleast_1d(nominal_tilts), np.atleast_1d(nominal_axes)
        self.mu = np.ravel(np.c_[tilts, axes]).astype(float)
        self.sd = np.tile([tilt_sd, axis_sd], len(tilts)).astype(float)
        self.index = np.array([N_GEOM * b + j for b in range(len(tilts)) for j in (0, 1)])

    def residual(self, th, r):
        return (np.asarray(th, float)[self.index] - self.mu) / self.sd


def bond_check(r, cov, bonds, xy1=None):
    """The model's 3D bond lengths, with the noise's bias removed.

    ``E|d + e|² = |d|² + tr Cov(e)``: the mean squared length over the bonds
    minus the summed per-atom covariance traces is unbiased.  Bonds longer
    than 1.8 Å or shorter than 1.1 Å in 3D are left out (wrong bonds).
    Returns the number of bonds, the mean 3D length (corrected), the mean
    projected length in view 1 (if ``xy1`` given), and the corrected rms
    spread of the squared lengths as a length (Å)."""
    if bonds is None or len(bonds) < 3:
        return None
    b = np.asarray(bonds)
    d = r[b[:, 0]] - r[b[:, 1]]
    L2 = np.einsum("ij,ij->i", d, d)
    keep = (L2 > 1.1**2) & (L2 < 1.8**2)
    if keep.sum() < 3:
        return None
    tr = np.einsum("nii->n", cov)
    bias = tr[b[:, 0]] + tr[b[:, 1]]
    out = dict(n_bonds=int(keep.sum()),
               mean_bond_length_3d_A=float(np.sqrt(max(np.mean(L2[keep] - bias[keep]), 0.0))),
               mean_bond_length_3d_uncorrected_A=float(np.mean(np.sqrt(L2[keep]))))
    if xy1 is not None:
        p = xy1[b[:, 0]] - xy1[b[:, 1]]
        out["mean_bond_length_view1_A"] = float(np.mean(np.hypot(*p[keep].T)))
    return out


def _iter_phase1(geom, th, obs, w, F, free, max_iter, trace, t0, terms=None):
    """Levenberg–Marquardt over the free geometry numbers; yields the χ²
    (positions, plus the gauge terms' if given)."""
    th = np.array(th, float)
    # the paper's start: view 1's 2D model as a flat sheet (z = 0)
    Ms, ts = geom.matrices(th), geom.shifts(th)
    flat = np.c_[np.linalg.solve(Ms[0][:, :2], (obs[0] - ts[0]).T).T, np.zeros(len(obs[0]))]
    res0 = np.concatenate([(np.sqrt(wk) * (flat @ M.T + t - o)).ravel()
                           for M, t, o, wk in zip(Ms, ts, obs, w)])
    trace.record(0, float(res0 @ res0), "flat start", len(flat), time.perf_counter() - t0)
    res, r = _full_residual(geom, th, obs, w, F, terms)
    chi2 = float(res @ res)
    trace.record(0, chi2, "positions", len(r), time.perf_counter() - t0)
    yield chi2
    lam = 1e-3
    idx = np.nonzero(free)[0]
    for it in range(1, max_iter + 1):
        if len(idx) == 0:
            break
        J = _jacobian(geom, th, obs, w, F, idx, terms)
        A = J.T @ J
        g = J.T @ res
        improved = False
        for _ in range(8):
            d = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
            tn = th.copy()
            tn[idx] += d
            rn, r_new = _full_residual(geom, tn, obs, w, F, terms)
            c2 = float(rn @ rn)
            if c2 < chi2:
                improved = True
                gain = chi2 - c2
                th, res, r, chi2 = tn, rn, r_new, c2
                lam = max(lam / 4, 1e-9)
                break
            lam *= 8
        trace.record(it, chi2, "positions", len(r), time.perf_counter() - t0)
        yield chi2
        if not improved or gain < 1e-6 * max(chi2, 1.0):
            break
    return th, r
