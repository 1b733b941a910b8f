"""Two-view 3D reconstruction (the paper's two 3D optimisation phases).

Geometry (see :mod:`geometry`): view k sees ``p = A_k P(R_u(β_k) r) + t_k``.
View 1 defines the frame (``A_1 = 1``, ``t_1 = 0``, β1 fixed at its nominal
value); view 2's tilt β2, the common axis φ, view 2's rotation ψ,
magnification s and shift t2 are refined with the atoms.

Two projections fix a shape only up to a gauge (the two-view ambiguity of
orthographic projection): a height offset is a shift of t2; a planar slope
of the sheet across the axis together with a scaling of all heights is
exactly a change of β2 (``z' = (sin β/sin β') z + ((cos β' − cos β)/sin β')
v·r`` gives the same two images); a slope along the axis is, to first order,
a change of φ and ψ.  So the tilt angle and the axis cannot both be refined
and the sample's mean slope be measured.  ``tilt_gauge`` picks one:

* ``"level"`` (default): the least-squares plane of the heights over view 1's
  (x, y) is z = 0; β2 and φ are refined (relative to the sample's mean plane).
  A sample whose mean plane is tilted by γ across the axis in view 1 comes out
  level, with its heights scaled by about ``sin β/sin(β + γ)``.
* ``"nominal"``: β2 and φ are held at the goniometer's values; only the mean
  height is fixed (Σz = 0) and the mean slopes are measured.

* **Phase 1** fits the 3D positions so that their projections match both 2D
  models.  For a given view geometry this is linear in the atoms, each atom a
  3×3 weighted least-squares problem (weights from the 2D Cramér–Rao
  uncertainties) plus the three gauge constraints; the six geometry numbers
  are fitted around it by Levenberg–Marquardt (variable projection).
* **Phase 2** fits both images at once: each view is simulated from the
  projected 3D atoms with its own probe, scale and background, atoms seen in
  only one view kept as fixed background.  Joint Gauss–Newton over all 3D
  positions, the geometry and each view's globals, solved matrix-free by
  preconditioned CG (the same machinery as the 2D refinement).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace

import numpy as np
from scipy import sparse

from . import fit2d as _f
from .fit2d import FitSettings, Progress, _drive, _global_images, _gn_weights, _pcg, relay
from .geometry import view_matrix
from .identify import Identification, eligible_atoms, identify_atoms
from .network import bond_network
from .types import FitTrace, Model2D, Model3D, View, ViewGeometry

__all__ = ["ReconstructSettings", "reconstruct_3d", "iter_reconstruct_3d",
           "ReconstructionError"]

N_GEOM = 6      # β2, φ, ψ2, ln s2, t2x, t2y


class ReconstructionError(ValueError):
    """The two views cannot give a 3D model."""


@dataclass
class ReconstructSettings:
    """Parameters of the 3D reconstruction (degrees and Å).

    Attributes
    ----------
    tilt1_deg, tilt2_deg : nominal sample tilts of the two views.
    axis_deg : nominal tilt axis, from +x toward +y in view 1's frame.
    refine_geometry : refine β2, φ and view 2's rotation, scale and shift.
    image_phase : run phase 2 (fit against both images).
    fit_aberrations : refine each view's probe in phase 2.
    edge_A : atoms closer than this to an image edge or a masked pixel are
        background, not model (their positions are poorly pinned).
    min_pairs : fewer identified atoms than this is an error.
    min_matched_fraction : identifying fewer of the atoms in the overlap than
        this is a failed identification (an error, not a flat model).
    outlier_chi2 : an atom whose four projected coordinates miss their 2D
        positions by more than this χ² is a wrong partner (left out).
    max_reduced_chi2 : above this reduced χ² of phase 1 the two models cannot
        be one structure seen twice: an error.
    max_iter_positions, max_iter_images : iteration caps of the two phases.
    prior : ``None`` (default) or ``"bending"``: a penalty on each atom's
        height above the mean of its bonded neighbours (the discrete
        Laplacian of z, graphene's bending energy), of width ``prior_sigma_A``.
    tilt_gauge : ``"level"`` (refine β2 and φ, the atoms' best-fit plane is
        z = 0) or ``"nominal"`` (hold β2 and φ, measure the mean slope); see
        the module notes for why both cannot be had.
    identify_tol_A : how far a mapped bond may miss its partner (Å); by default
        from the 2D models' uncertainties (0.45 Å at low noise, up to 1 Å).
    seed : for the identification's RANSAC.
    """

    tilt1_deg: float = 0.0
    tilt2_deg: float = 20.0
    axis_deg: float = 0.0
    refine_geometry: bool = True
    image_phase: bool = True
    fit_aberrations: bool = True
    edge_A: float = 1.5
    min_pairs: int = 20
    min_matched_fraction: float = 0.5
    outlier_chi2: float = 25.0
    max_reduced_chi2: float = 4.0
    max_iter_positions: int = 50
    max_iter_images: int = 12
    prior: str | None = None
    prior_sigma_A: float = 0.1
    identify_tol_A: float | None = None
    tilt_gauge: str = "level"
    seed: int = 0

    def __post_init__(self):
        for name in ("tilt1_deg", "tilt2_deg", "axis_deg"):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise ValueError(f"{name} must be a finite angle in degrees, got {v!r}")
        if abs(self.tilt1_deg) >= 80 or abs(self.tilt2_deg) >= 80:
            raise ValueError("tilts must be within ±80° (the projection degenerates)")
        if abs(self.tilt2_deg - self.tilt1_deg) < 1.0:
            raise ValueError(
                f"the tilts differ by {abs(self.tilt2_deg - self.tilt1_deg):.2g}°: two views "
                f"at (nearly) the same tilt have no parallax and give no heights. Image the "
                f"second view at a different tilt (the paper uses ~20°).")
        if self.tilt_gauge not in ("level", "nominal"):
            raise ValueError(f"tilt_gauge must be 'level' or 'nominal', got {self.tilt_gauge!r}")
        if self.prior not in (None, "bending"):
            raise ValueError(f"prior must be None or 'bending', got {self.prior!r}")

    def to_dict(self) -> dict:
        return asdict(self)


# --------------------------------------------------------------------------
# geometry parameterisation


class _Geometry:
    """θ = (β2, φ, ψ2, ln s2, t2x, t2y) with β1 fixed; projection matrices and
    their derivatives."""

    def __init__(self, tilt1):
        self.tilt1 = float(tilt1)

    def matrices(self, th):
        M1 = view_matrix(self.tilt1, th[1])
        M2 = view_matrix(th[0], th[1], th[2], np.exp(th[3]))
        return M1, M2

    def shifts(self, th):
        return np.zeros(2), np.asarray(th[4:6], float)

    def derivatives(self, th):
        """dM1/dθ_j, dM2/dθ_j for the four angle-like parameters (2, 3) each."""
        h = np.array([1e-4, 1e-4, 1e-4, 1e-6])
        d1, d2 = [], []
        for j in range(4):
            tp, tm = np.array(th, float), np.array(th, float)
            tp[j] += h[j]
            tm[j] -= h[j]
            (a1, a2), (b1, b2) = self.matrices(tp), self.matrices(tm)
            d1.append((a1 - b1) / (2 * h[j]))
            d2.append((a2 - b2) / (2 * h[j]))
        return d1, d2

    def point_jacobians(self, th, r):
        """D_k (N, 2, 6): derivative of each atom's projection in view k w.r.t. θ."""
        d1, d2 = self.derivatives(th)
        N = len(r)
        D1, D2 = np.zeros((N, 2, N_GEOM)), np.zeros((N, 2, N_GEOM))
        for j in range(4):
            D1[:, :, j] = r @ d1[j].T
            D2[:, :, j] = r @ d2[j].T
        D2[:, 0, 4] = D2[:, 1, 5] = 1.0
        return D1, D2

    def views(self, th):
        g1 = ViewGeometry(self.tilt1, float(th[1]))
        g2 = ViewGeometry(float(th[0]), float(th[1]), float(th[2]), float(np.exp(th[3])),
                          (float(th[4]), float(th[5])))
        return g1, g2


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
    (M1, M2), (t1, t2) = geom.matrices(th), geom.shifts(th)
    H = np.zeros((len(obs[0]), 3, 3))
    b = np.zeros((len(obs[0]), 3))
    for M, t, o, wk in ((M1, t1, obs[0], w[0]), (M2, t2, obs[1], w[1])):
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
    (M1, M2), (t1, t2) = geom.matrices(th), geom.shifts(th)
    res = [np.sqrt(w[0]) * (r @ M1.T + t1 - obs[0]), np.sqrt(w[1]) * (r @ M2.T + t2 - obs[1])]
    return np.concatenate([x.ravel() for x in res]), r


def _iter_phase1(geom, th, obs, w, F, free, max_iter, trace, t0):
    """Levenberg–Marquardt over the free geometry numbers; yields the χ²."""
    th = np.array(th, float)
    # the paper's start: view 1's 2D model as a flat sheet (z = 0)
    (M1, M2), (t1, t2) = geom.matrices(th), geom.shifts(th)
    flat = np.c_[np.linalg.solve(M1[:, :2], (obs[0] - t1).T).T, np.zeros(len(obs[0]))]
    res0 = np.concatenate([(np.sqrt(w[0]) * (flat @ M1.T + t1 - obs[0])).ravel(),
                           (np.sqrt(w[1]) * (flat @ M2.T + t2 - obs[1])).ravel()])
    trace.record(0, float(res0 @ res0), "flat start", len(flat), time.perf_counter() - t0)
    res, r = _phase1_residual(geom, th, obs, w, F)
    chi2 = float(res @ res)
    trace.record(0, chi2, "positions", len(r), time.perf_counter() - t0)
    yield chi2
    steps = np.array([1e-3, 1e-3, 1e-3, 1e-6, 1e-4, 1e-4])
    lam = 1e-3
    idx = np.nonzero(free)[0]
    for it in range(1, max_iter + 1):
        if len(idx) == 0:
            break
        J = np.zeros((len(res), len(idx)))
        for c, j in enumerate(idx):
            tp, tm = th.copy(), th.copy()
            tp[j] += steps[j]
            tm[j] -= steps[j]
            J[:, c] = (_phase1_residual(geom, tp, obs, w, F)[0]
                       - _phase1_residual(geom, tm, obs, w, F)[0]) / (2 * steps[j])
        A = J.T @ J
        g = J.T @ res
        improved = False
        for _ in range(8):
            d = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
            tn = th.copy()
            tn[idx] += d
            rn, r_new = _phase1_residual(geom, tn, obs, w, F)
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


# --------------------------------------------------------------------------
# phase 2: against both images


class _ImageView:
    """One view's image model for phase 2: the model atoms (moved from 3D)
    first, then the background atoms (fixed at their 2D positions)."""

    def __init__(self, view: View, model: Model2D, index, fit_probe: bool):
        p = model.params
        s = FitSettings(probe=model.probe, noise=p.get("noise_model", "auto"),
                        gamma=p.get("gamma", 1.6), radius_A=p.get("radius_A", 2.5),
                        oversample=p.get("oversample", 8), high_pass_A=p.get("high_pass_A"))
        if s.high_pass_A:
            s = replace(s, noise="gaussian")
        self.prob = _f._Problem(view, s)
        self.P = view.pixel_size
        self.index = np.asarray(index)
        bgmask = np.ones(model.n_atoms, bool)
        bgmask[self.index] = False
        self.bg_px = np.ascontiguousarray(model.positions_px[bgmask])
        self.N = len(self.index)
        n_all = self.N + len(self.bg_px)
        self.Zg = np.full(n_all, 6.0 ** s.gamma)
        self.pvec = self.prob.probe_vector(model.probe)
        self.bg = float(model.background)
        self.scale = float(model.scale)
        self.free = np.r_[np.full(7, fit_probe), fit_probe].astype(bool)

    def positions_px(self, M, t, r):
        return np.ascontiguousarray(np.vstack([(r @ M.T + t) / self.P, self.bg_px]))

    def state(self, M, t, r, pvec=None, bg=None, scale=None, derivs=True):
        pvec = self.pvec if pvec is None else pvec
        bg = self.bg if bg is None else bg
        scale = self.scale if scale is None else scale
        pos = self.positions_px(M, t, r)
        amp = np.ascontiguousarray(scale * self.Zg)
        table = self.prob.table(pvec, derivatives=derivs)
        model = self.prob.model(pos, amp, bg, table)
        return pos, amp, table, model

    def loss(self, M, t, r, pvec=None, bg=None, scale=None):
        return self.prob.loss(self.state(M, t, r, pvec, bg, scale, derivs=False)[3])

    def update_globals(self, dg):
        """New (pvec, bg, scale) after a step ``dg`` on this view's globals."""
        bg = self.bg + dg[0]
        pv = self.pvec.copy()
        nf = int(self.free.sum())
        if nf:
            pv[self.free] += dg[1:1 + nf]
            pv[7] = max(pv[7], 0.0)
        s = float(np.clip(self.scale + dg[1 + nf], 0.5 * self.scale, 2.0 * self.scale))
        return pv, bg, s


class _Joint:
    """Normal equations of phase 2 over x = (r (3N), θ (6), globals view 1,
    globals view 2), applied matrix-free through each view's 2D system."""

    def __init__(self, views, geom, th, r, free_geom, Lz, rho_gauge, F):
        self.views, self.N = views, len(r)
        M1, M2 = geom.matrices(th)
        t1, t2 = geom.shifts(th)
        self.M = (M1, M2)
        D1, D2 = geom.point_jacobians(th, r)
        fg = np.asarray(free_geom, float)
        self.D = (D1 * fg, D2 * fg)
        self.systems, self.ng, self.loss = [], [], 0.0
        grad = np.zeros(3 * self.N + N_GEOM)
        grads_g = []
        N = self.N
        H_aa = np.zeros((N, 3, 3))
        H_ga_geom = np.zeros((N, N_GEOM, 3))
        H_tt = np.zeros((N_GEOM, N_GEOM))
        H_ga_views, H_tg = [], []
        for v, M, t, D in zip(views, self.M, (t1, t2), self.D):
            pos, amp, table, model = v.state(M, t, r)
            L, g = v.prob.loss(model, grad=True)
            self.loss += L
            G = _global_images(v.prob, pos, amp, table, v.free, False, v.Zg)
            sy = _f._GNSystem(v.prob, pos, amp, table, G, _gn_weights(v.prob, model), g, False)
            self.systems.append(sy)
            self.ng.append(sy.ng)
            ga = sy.grad[:2 * len(pos)].reshape(-1, 2)[:N] / v.P
            grad[:3 * N] += (ga @ M).ravel()
            grad[3 * N:] += np.einsum("nk,nkj->j", ga, D)
            grads_g.append(sy.grad[2 * len(pos):])
            haa = sy.H_aa[:N] / v.P**2
            H_aa += np.einsum("ka,nkl,lb->nab", M, haa, M)
            MD = np.einsum("nkl,nlj->nkj", haa, D)              # (N, 2, 6)
            H_ga_geom += np.einsum("nkj,ka->nja", MD, M)
            H_tt += np.einsum("nki,nkj->ij", D, MD)
            hga = sy.H_ga[:N] / v.P                            # (N, ng, 2)
            H_ga_views.append(np.einsum("ngk,ka->nga", hga, M))
            H_tg.append(np.einsum("nki,ngk->ig", D, hga))
        self.grad = np.concatenate([grad] + grads_g)
        # physical prior and gauge act on z only: (Lz, rho F) as sparse/low-rank terms;
        # the gauge's stiffness is far above any atom's curvature, so it holds
        if rho_gauge is None:
            rho_gauge = 1e3 * float(np.median(H_aa[:, 2, 2])) * N
        self.Lz, self.F, self.rho = Lz, F, rho_gauge
        z = r[:, 2]
        if Lz is not None:
            pz = Lz.T @ (Lz @ z)
            self.grad[2:3 * N:3] += 2 * pz
            self.loss += float(np.sum((Lz @ z) ** 2))
            H_aa[:, 2, 2] += 2 * np.asarray(Lz.multiply(Lz).sum(axis=0)).ravel()
        self.grad[2:3 * N:3] += 2 * rho_gauge * (F.T @ (F @ z))
        ng1, ng2 = self.ng
        G = N_GEOM + ng1 + ng2
        H_ga = np.zeros((N, G, 3))
        H_ga[:, :N_GEOM] = H_ga_geom
        H_ga[:, N_GEOM:N_GEOM + ng1] = H_ga_views[0]
        H_ga[:, N_GEOM + ng1:] = H_ga_views[1]
        H_gg = np.zeros((G, G))
        H_gg[:N_GEOM, :N_GEOM] = H_tt
        s1, s2 = self.systems
        H_gg[N_GEOM:N_GEOM + ng1, N_GEOM:N_GEOM + ng1] = s1.H_gg
        H_gg[N_GEOM + ng1:, N_GEOM + ng1:] = s2.H_gg
        H_gg[:N_GEOM, N_GEOM:N_GEOM + ng1] = H_tg[0]
        H_gg[:N_GEOM, N_GEOM + ng1:] = H_tg[1]
        H_gg[N_GEOM:, :N_GEOM] = H_gg[:N_GEOM, N_GEOM:].T
        self.H_aa, self.H_ga, self.H_gg = H_aa, H_ga, H_gg
        self.diag = np.concatenate([np.einsum("nii->ni", H_aa).ravel(), np.diag(H_gg)])
        # held parameters (fixed geometry numbers) and a floor against null directions
        held = np.zeros(len(self.diag), bool)
        held[3 * N:3 * N + N_GEOM] = ~np.asarray(free_geom, bool)
        self.floor = 1e-9 * np.maximum(self.diag, 1e-300) + held * 1e30
        self.diag = np.maximum(self.diag, 1e-12 * float(np.median(self.diag[:3 * N])))

    def _split(self, V):
        N = self.N
        ng1, _ = self.ng
        dr = V[:, :3 * N].reshape(len(V), N, 3)
        dt = V[:, 3 * N:3 * N + N_GEOM]
        dg = (V[:, 3 * N + N_GEOM:3 * N + N_GEOM + ng1], V[:, 3 * N + N_GEOM + ng1:])
        return dr, dt, dg

    def matvec(self, v, lam):
        V = np.atleast_2d(v)
        m, N = len(V), self.N
        dr, dt, dg = self._split(V)
        out_r = np.zeros((m, N, 3))
        out_t = np.zeros((m, N_GEOM))
        out_g = []
        for sy, vw, M, D, dgk in zip(self.systems, self.views, self.M, self.D, dg):
            n_all = sy.N
            u = np.zeros((m, n_all, 2))
            u[:, :N] = (np.einsum("mna,ka->mnk", dr, M) + np.einsum("nkj,mj->mnk", D, dt)) / vw.P
            o = sy.matvec(np.concatenate([u.reshape(m, -1), dgk], axis=1), 0.0)
            oa = o[:, :2 * n_all].reshape(m, n_all, 2)[:, :N] / vw.P
            out_r += np.einsum("mnk,ka->mna", oa, M)
            out_t += np.einsum("mnk,nkj->mj", oa, D)
            out_g.append(o[:, 2 * n_all:])
        z = dr[:, :, 2]
        if self.Lz is not None:
            out_r[:, :, 2] += 2 * (self.Lz.T @ (self.Lz @ z.T)).T
        out_r[:, :, 2] += 2 * self.rho * (self.F.T @ (self.F @ z.T)).T
        out = np.concatenate([out_r.reshape(m, -1), out_t] + out_g, axis=1)
        out += (lam * self.diag + self.floor) * V
        return out if np.ndim(v) == 2 else out[0]

    def preconditioner(self, lam):
        N = self.N
        d = lam * self.diag + self.floor
        Haa = self.H_aa + d[:3 * N].reshape(N, 3)[:, :, None] * np.eye(3)
        Hgg = self.H_gg + np.diag(d[3 * N:])
        base = _f.schur_preconditioner(Haa, self.H_ga, Hgg)
        # the gauge penalty couples every atom's z: add it back exactly (Woodbury)
        n = len(self.diag)
        k = len(self.F)
        U = np.zeros((k, n))
        U[:, 2:3 * N:3] = np.sqrt(2 * self.rho) * self.F
        BU = base(U)
        small = np.linalg.inv(np.eye(k) + U @ BU.T)

        def apply(r):
            x = base(r)
            return x - (x @ U.T) @ small @ BU if np.ndim(r) == 2 else x - BU.T @ (small @ (U @ x))
        return apply

    def solve(self, lam, maxiter=40, rtol=1e-2):
        return _pcg(lambda v: self.matvec(v, lam), self.preconditioner(lam), -self.grad,
                    maxiter, rtol)


def _laplacian(n, bonds, sigma):
    """Sparse (N, N) rows ``(z_i − mean of bonded z_j) / σ``."""
    if len(bonds) == 0:
        return None
    i = np.r_[bonds[:, 0], bonds[:, 1]]
    j = np.r_[bonds[:, 1], bonds[:, 0]]
    A = sparse.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    deg = np.asarray(A.sum(axis=1)).ravel()
    has = deg > 0
    Dinv = sparse.diags(np.where(has, 1.0 / np.maximum(deg, 1), 0.0))
    L = sparse.diags(has.astype(float)) - Dinv @ A
    return (L / sigma).tocsr()


def _total_loss(views, geom, th, r, states, Lz, rho, F):
    (M1, M2), (t1, t2) = geom.matrices(th), geom.shifts(th)
    Ls = [v.loss(M, t, r, *st) for v, M, t, st in zip(views, (M1, M2), (t1, t2), states)]
    z = r[:, 2]
    extra = rho * float(np.sum((F @ z) ** 2))
    if Lz is not None:
        extra += float(np.sum((Lz @ z) ** 2))
    return sum(Ls) + extra, Ls


def _iter_phase2(views, geom, th, r, free_geom, Lz, F, max_iter, trace, t0):
    """Joint LM over 3D atoms, geometry and both views' globals; yields σ."""
    r = np.array(r, float)
    th = np.array(th, float)
    N = len(r)
    states = [(v.pvec, v.bg, v.scale) for v in views]
    lam = 1e-2
    rho = None
    L_prev = None
    for it in range(max_iter):
        for v, st in zip(views, states):
            v.pvec, v.bg, v.scale = st
        J = _Joint(views, geom, th, r, free_geom, Lz, rho, F)
        rho = J.rho
        L = J.loss + rho * float(np.sum((F @ r[:, 2]) ** 2))
        if L_prev is None:
            trace.record(0, L, "images", N, time.perf_counter() - t0)
            yield L
        tol = 1.0 if all(v.prob.poisson for v in views) else L / sum(
            v.prob.n_valid for v in views)
        improved = False
        for _ in range(6):
            x = J.solve(lam)
            dr, dt, dg = J._split(x[None])
            r_new = r + np.clip(dr[0], -0.5, 0.5)
            th_new = th + dt[0]
            st_new = [v.update_globals(d[0]) for v, d in zip(views, dg)]
            L_new, _ = _total_loss(views, geom, th_new, r_new, st_new, Lz, rho, F)
            if L_new < L:
                improved = True
                gain = L - L_new
                max_step = float(np.abs(r_new - r).max())
                r, th, states = r_new, th_new, st_new
                lam = max(lam / 4, 1e-5)
                L_prev = L_new
                break
            lam *= 8
        if not improved:
            break
        trace.record(it + 1, L_prev, "images", N, time.perf_counter() - t0)
        yield L_prev
        if gain < tol or max_step < 0.002:
            break
    for v, st in zip(views, states):
        v.pvec, v.bg, v.scale = st
    return th, r


# --------------------------------------------------------------------------
# the driver


def _check_views(view1, model1, view2, model2):
    for k, (v, m) in enumerate(((view1, model1), (view2, model2)), 1):
        if not isinstance(v, View):
            raise TypeError(f"view{k} must be a napari_grain3d View")
        if not isinstance(m, Model2D):
            raise TypeError(f"model{k} must be the Model2D fitted to view {k}")
        if tuple(m.image_shape) != tuple(v.shape) or not np.isclose(m.pixel_size,
                                                                    v.pixel_size):
            raise ReconstructionError(
                f"model{k} was fitted to a {m.image_shape} image at {m.pixel_size} Å/px, "
                f"but view{k} is {v.shape} at {v.pixel_size} Å/px: pass the view the model "
                f"was fitted to")


def iter_reconstruct_3d(view1: View, model1: Model2D, view2: View, model2: Model2D,
                        settings: ReconstructSettings | None = None,
                        identification: Identification | None = None, **kwargs):
    """Generator form of :func:`reconstruct_3d`: yields :class:`Progress`,
    returns the :class:`Model3D`."""
    s = settings or ReconstructSettings()
    if kwargs:
        s = replace(s, **kwargs)
    _check_views(view1, model1, view2, model2)
    t0 = time.perf_counter()
    timings = {}
    warnings = []

    # identification
    el1 = eligible_atoms(model1.positions, view1.pixel_size, view1.shape, view1.valid, s.edge_A)
    el2 = eligible_atoms(model2.positions, view2.pixel_size, view2.shape, view2.valid, s.edge_A)
    net1 = bond_network(model1.positions)
    if identification is None:
        net2 = bond_network(model2.positions)
        # a mapped bond's end moves by the noise of four coordinates
        sig = float(np.nanmedian(np.r_[model1.uncertainties.ravel(),
                                       model2.uncertainties.ravel()]))
        sig = sig if np.isfinite(sig) else 0.05
        tol = s.identify_tol_A or float(np.clip(6 * sig, 0.45, 1.0))
        identification = identify_atoms(
            model1.positions, model2.positions, s.tilt1_deg, s.tilt2_deg, s.axis_deg,
            net1, net2, el1, el2, tol_A=tol, seed=s.seed,
            drift_A=max(1.0, 5 * np.sqrt(2) * sig))
    idn = identification
    warnings += idn.warnings
    if idn.matched_fraction < s.min_matched_fraction:
        raise ReconstructionError(
            f"identification failed: only {idn.matched_fraction:.0%} of the atoms in the "
            f"overlap of the two views were identified (at least "
            f"{s.min_matched_fraction:.0%} needed). Check the tilts and axis, the masks, and "
            f"that the 2D models are clean (spurious atoms break the bond network).")
    pairs = idn.pairs[el1[idn.pairs[:, 0]] & el2[idn.pairs[:, 1]]]
    if len(pairs) < s.min_pairs:
        raise ReconstructionError(
            f"only {len(pairs)} atoms are identified in both views (at least {s.min_pairs} "
            f"needed): do the views show the same area, and are the nominal tilts and axis "
            f"right?")
    timings["identify"] = time.perf_counter() - t0
    yield Progress("identify", 0, float("nan"), len(pairs), 0.05,
                   f"{len(pairs)} atoms identified ({idn.matched_fraction:.1%} of the overlap)")

    i1, i2 = pairs[:, 0], pairs[:, 1]
    obs = (model1.positions[i1], model2.positions[i2])
    w = []
    for m, i in ((model1, i1), (model2, i2)):
        sig = np.asarray(m.uncertainties, float)[i]
        sig = np.where(np.isfinite(sig), np.maximum(sig, 0.005), 1.0)
        w.append(1.0 / sig**2)
    F = _gauge_rows(obs[0], s.tilt_gauge == "level")
    geom = _Geometry(s.tilt1_deg)
    # start: nominal tilt and axis, view 2's rotation/scale/shift from the identification
    th0 = np.array([s.tilt2_deg, s.axis_deg, idn.rotation_deg, np.log(idn.scale),
                    *idn.shift_A])
    free = np.full(N_GEOM, s.refine_geometry)
    if s.tilt_gauge == "nominal":
        free[:2] = False
    trace1, trace2 = FitTrace(), FitTrace()

    # phase 1; then atoms whose two views disagree (a wrong partner) go to the
    # background and phase 1 runs again without them
    t1 = time.perf_counter()
    n_outliers = 0
    for attempt in range(2):
        th, r = yield from relay(
            _iter_phase1(geom, th0, obs, w, F, free, s.max_iter_positions, trace1, t0),
            lambda chi2: Progress("positions", len(trace1.step), chi2, len(pairs), 0.1,
                                  f"phase 1: χ² {chi2:.4g} over {4 * len(pairs)} "
                                  f"coordinates"))
        per_atom = _phase1_residual(geom, th, obs, w, F)[0].reshape(2, -1, 2)
        per_atom = np.sum(per_atom**2, axis=(0, 2))
        bad = per_atom > s.outlier_chi2
        if attempt or not bad.any() or bad.mean() > 0.2:
            break
        n_outliers = int(bad.sum())
        keep = ~bad
        pairs, i1, i2 = pairs[keep], i1[keep], i2[keep]
        obs = (obs[0][keep], obs[1][keep])
        w = [w[0][keep], w[1][keep]]
        F = _gauge_rows(obs[0], s.tilt_gauge == "level")
        th0 = th
    timings["phase1_positions"] = time.perf_counter() - t1
    chi2_1 = float(trace1.sigma[-1])
    # 4 coordinates per atom fix 3: one redundant number per atom (its position
    # along the tilt axis, the same in both views) measures the consistency
    red = chi2_1 / max(len(pairs) - N_GEOM, 1)
    if red > s.max_reduced_chi2:
        raise ReconstructionError(
            f"the two 2D models are not two views of one 3D structure: the reduced χ² of "
            f"phase 1 is {red:.3g} (≈ 1 or less expected; the along-axis positions disagree "
            f"by {np.sqrt(red):.2g}× their noise). The identification is probably wrong (views "
            f"that do not overlap, a periodic boundary, inconsistent pixel sizes) or the tilt "
            f"axis is off; check --tilt-axis, --pixel-size2 and the identified pairs.")
    if n_outliers:
        warnings.append(f"{n_outliers} identified atoms disagreed between the views by more "
                        f"than {np.sqrt(s.outlier_chi2):.0f}σ and were left out of the model")

    # phase 2
    bonds = _model_bonds(net1, i1)
    Lz = None
    if s.prior == "bending":
        # in the loss's units: deviance, or squared counts for Gaussian noise
        var = [1.0 if m.params.get("noise_model") == "poisson" else
               m.sigma / max(m.params.get("n_valid_pixels", 1), 1) for m in (model1, model2)]
        Lz = _laplacian(len(r), bonds, s.prior_sigma_A / np.sqrt(np.mean(var)))
    views = None
    if s.image_phase:
        t2 = time.perf_counter()
        views = [_ImageView(view1, model1, i1, s.fit_aberrations),
                 _ImageView(view2, model2, i2, s.fit_aberrations)]
        th, r = yield from relay(
            _iter_phase2(views, geom, th, r, free, Lz, F, s.max_iter_images, trace2, t0),
            lambda L: Progress("images", len(trace2.step), L, len(pairs), 0.5,
                               f"phase 2: image error {L:.6g}"))
        timings["phase2_images"] = time.perf_counter() - t2

    # uncertainties: the two-view Cramér–Rao limit from both 2D fits
    _, H = _solve_atoms(geom, th, obs, w, F)
    cov = np.linalg.inv(H)
    unc = np.sqrt(np.einsum("nii->ni", cov))
    g1, g2 = geom.views(th)
    residuals = {}
    for k, (g, o, m, vw) in enumerate(((g1, obs[0], model1, view1), (g2, obs[1], model2,
                                                                        view2)), 1):
        d = g.project(r) - o
        res = dict(position_rms_A=float(np.sqrt(np.mean(d**2))),
                   position_chi2_per_coord=float(np.mean(d**2 * w[k - 1])))
        if views is not None:
            v = views[k - 1]
            M, t = (g.matrix(), np.asarray(g.shift_A))
            res["image_sigma"] = float(v.loss(M, t, r))
            res["image_sigma_2d_fit"] = float(m.sigma)
            res["n_valid_pixels"] = int(v.prob.n_valid)
            res["noise_model"] = v.prob.noise
        residuals[f"view{k}"] = res
    residuals["phase1_chi2"] = chi2_1
    residuals["phase1_reduced_chi2"] = red
    residuals["n_outliers"] = n_outliers
    if abs(g2.scale - 1) > 0.05:
        warnings.append(f"view 2 appears magnified {g2.scale:.3f}× relative to view 1: the "
                        f"pixel sizes given ({view1.pixel_size:.4g}, {view2.pixel_size:.4g} Å) "
                        f"are inconsistent; view 2's is about "
                        f"{view2.pixel_size * g2.scale:.4g} Å")
    d_axis = (g2.axis_deg - s.axis_deg + 180.0) % 360.0 - 180.0
    if abs(d_axis) > 15:
        raise ReconstructionError(
            f"the refined tilt axis ({g2.axis_deg:.1f}°) is {abs(d_axis):.0f}° from the nominal "
            f"{s.axis_deg}°: the identification is almost surely wrong (a lattice symmetry), "
            f"or the axis given is. Check --tilt-axis; with tilt_gauge='nominal' the axis is "
            f"held.")
    if abs(d_axis) > 5:
        warnings.append(f"refined tilt axis {g2.axis_deg:.2f}° is {abs(d_axis):.1f}° from the "
                        f"nominal {s.axis_deg}° (a mean slope of the sample along the axis "
                        f"does this in the 'level' gauge; see docs/conventions.md)")
    if abs(g2.tilt_deg - s.tilt2_deg) > 3:
        warnings.append(f"refined tilt {g2.tilt_deg:.2f}° is far from the nominal "
                        f"{s.tilt2_deg}°: check the tilt values and their signs")
    probes = [v.prob.probe_from(v.pvec) for v in views] if views else [model1.probe,
                                                                       model2.probe]
    params = s.to_dict()
    params.update(identification=idn.summary(), n_model_atoms=int(len(r)),
                  n_background_view1=int(model1.n_atoms - len(r)),
                  n_background_view2=int(model2.n_atoms - len(r)),
                  gauge=("least-squares plane of z over view 1's (x, y) is z = 0; tilt2 and "
                         "axis refined" if s.tilt_gauge == "level" else
                         "mean z = 0; tilt2 and axis held at nominal, mean slope measured"),
                  pixel_size1_A=view1.pixel_size, pixel_size2_A=view2.pixel_size)
    timings["total"] = time.perf_counter() - t0
    model = Model3D(
        positions=r, uncertainties=unc, Z=np.asarray(model1.Z)[i1], index1=i1, index2=i2,
        bonds=bonds, geometry1=g1, geometry2=g2, probes=probes,
        backgrounds=[v.bg for v in views] if views else [model1.background, model2.background],
        scales=[v.scale for v in views] if views else [model1.scale, model2.scale],
        trace1=trace1, trace2=trace2, residuals=residuals, timings_s=timings,
        params=params, warnings=warnings, runtime_s=timings["total"])
    yield Progress("done", 0, float(trace2.sigma[-1] if trace2.sigma else chi2_1), len(r), 1.0,
                   f"3D model of {len(r)} atoms")
    return model


def _model_bonds(net, index):
    """Bonds of the view-1 network between model atoms, in model indices."""
    where = -np.ones(net.n_atoms, int)
    where[index] = np.arange(len(index))
    b = where[net.bonds]
    return b[(b >= 0).all(axis=1)]


def reconstruct_3d(view1: View, model1: Model2D, view2: View, model2: Model2D,
                   settings: ReconstructSettings | None = None,
                   identification: Identification | None = None, progress=None,
                   **kwargs) -> Model3D:
    """Reconstruct the 3D atom positions from two views and their 2D models.

    Parameters
    ----------
    view1, view2 : the two :class:`View` s (images, pixel sizes, masks).
    model1, model2 : their :class:`Model2D` from :func:`fit_atoms_2d`.
    settings : :class:`ReconstructSettings` (nominal tilts and axis, …);
        keyword arguments override its fields.
    identification : a ready :class:`Identification` (e.g. corrected by hand);
        found by :func:`identify_atoms` if not given.
    progress : optional callable receiving each :class:`Progress`.

    Returns
    -------
    Model3D

    Examples
    --------
    >>> m3 = reconstruct_3d(v1, fit_atoms_2d(v1), v2, fit_atoms_2d(v2),
    ...                     tilt1_deg=0, tilt2_deg=20, axis_deg=90)   # doctest: +SKIP
    """
    return _drive(iter_reconstruct_3d(view1, model1, view2, model2, settings,
                                      identification, **kwargs), progress)
