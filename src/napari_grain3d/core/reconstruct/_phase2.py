"""Phase 2: the 3D atoms, the geometry and each view's globals against both images."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
from scipy import sparse

from .. import fit2d as _f
from ..fit2d import FitSettings, _global_images, _gn_weights, _pcg
from ..types import Model2D, View
from ._settings import N_GEOM


class _ImageView:
    """One view's image model for phase 2: the model atoms (moved from 3D)
    first, then the background atoms (fixed at their 2D positions).  A model
    atom with index −1 is not in this view's 2D model (added in 3D)."""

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
        bgmask[self.index[self.index >= 0]] = False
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


def _iter_phase2(views, geom, th, r, free_geom, Lz, F, max_iter, trace, t0, label="images"):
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
            trace.record(0, L, label, N, time.perf_counter() - t0)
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
        trace.record(it + 1, L_prev, label, N, time.perf_counter() - t0)
        yield L_prev
        if gain < tol or max_step < 0.002:
            break
    for v, st in zip(views, states):
        v.pvec, v.bg, v.scale = st
    return th, r
