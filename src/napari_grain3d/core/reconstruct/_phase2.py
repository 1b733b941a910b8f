"""Phase 2: the 3D atoms, the geometry and each view's globals against all images."""

from __future__ import annotations

import time

import numpy as np
from scipy import sparse

from ..fit2d import FitSettings
from ..image_model import (GaussNewtonSystem, ImageModel, gauss_newton_weights, global_images,
                           schur_preconditioner, solve_pcg)
from ..types import Model2D, View


class _ImageView:
    """One view's image model for phase 2: the model atoms (moved from 3D)
    first, then the background atoms (fixed at their 2D positions).  A model
    atom with index −1 is not in this view's 2D model (added in 3D).

    ``rows`` picks the model atoms this view images (default all): with more
    than two views an atom need not be in every field; ``index`` is then per
    row."""

    def __init__(self, view: View, model: Model2D, index, fit_probe: bool, rows=None):
        s = FitSettings.of_model(model)
        self.prob = ImageModel(view, s)
        self.P = view.pixel_size
        self.index = np.asarray(index)
        self.rows = np.arange(len(self.index)) if rows is None else np.asarray(rows, int)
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
        return np.ascontiguousarray(np.vstack([(r[self.rows] @ M.T + t) / self.P,
                                               self.bg_px]))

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
    """Normal equations of phase 2 over x = (r (3N), θ (n), globals of each
    view), applied matrix-free through each view's 2D system."""

    def __init__(self, views, geom, th, r, free_geom, Lz, rho_gauge, F):
        self.views, self.N = views, len(r)
        self.M = geom.matrices(th)
        ts = geom.shifts(th)
        n_geom = geom.n
        self.n_geom = n_geom
        fg = np.asarray(free_geom, float)
        # each view's jacobian on its own rows of model atoms
        self.D = [D[v.rows] * fg for D, v in zip(geom.point_jacobians(th, r), views)]
        self.systems, self.ng, self.loss = [], [], 0.0
        N = self.N
        grad_r = np.zeros((N, 3))
        grad_t = np.zeros(n_geom)
        grads_g = []
        H_aa = np.zeros((N, 3, 3))
        H_ga_geom = np.zeros((N, n_geom, 3))
        H_tt = np.zeros((n_geom, n_geom))
        H_ga_views, H_tg = [], []
        for v, M, t, D in zip(views, self.M, ts, self.D):
            pos, amp, table, model = v.state(M, t, r)
            L, g = v.prob.loss(model, grad=True)
            self.loss += L
            G = global_images(v.prob, pos, amp, table, v.free, False, v.Zg)
            sy = GaussNewtonSystem(v.prob, pos, amp, table, G, gauss_newton_weights(v.prob, model), g, False)
            self.systems.append(sy)
            self.ng.append(sy.ng)
            Nk = len(v.rows)
            ga = sy.grad[:2 * len(pos)].reshape(-1, 2)[:Nk] / v.P
            np.add.at(grad_r, v.rows, ga @ M)
            grad_t += np.einsum("nk,nkj->j", ga, D)
            grads_g.append(sy.grad[2 * len(pos):])
            haa = sy.H_aa[:Nk] / v.P**2
            np.add.at(H_aa, v.rows, np.einsum("ka,nkl,lb->nab", M, haa, M))
            MD = np.einsum("nkl,nlj->nkj", haa, D)              # (Nk, 2, n)
            np.add.at(H_ga_geom, v.rows, np.einsum("nkj,ka->nja", MD, M))
            H_tt += np.einsum("nki,nkj->ij", D, MD)
            hga = sy.H_ga[:Nk] / v.P                           # (Nk, ng, 2)
            hv = np.zeros((N, sy.ng, 3))
            hv[v.rows] = np.einsum("ngk,ka->nga", hga, M)
            H_ga_views.append(hv)
            H_tg.append(np.einsum("nki,ngk->ig", D, hga))
        self.grad = np.concatenate([grad_r.ravel(), grad_t] + grads_g)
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
        # globals' offsets: θ first, then each view's block
        self.offsets = np.cumsum([n_geom] + self.ng)
        G = int(self.offsets[-1])
        H_ga = np.zeros((N, G, 3))
        H_ga[:, :n_geom] = H_ga_geom
        H_gg = np.zeros((G, G))
        H_gg[:n_geom, :n_geom] = H_tt
        for k, sy in enumerate(self.systems):
            a, b = self.offsets[k], self.offsets[k + 1]
            H_ga[:, a:b] = H_ga_views[k]
            H_gg[a:b, a:b] = sy.H_gg
            H_gg[:n_geom, a:b] = H_tg[k]
            H_gg[a:b, :n_geom] = H_tg[k].T
        self.H_aa, self.H_ga, self.H_gg = H_aa, H_ga, H_gg
        self.diag = np.concatenate([np.einsum("nii->ni", H_aa).ravel(), np.diag(H_gg)])
        # held parameters (fixed geometry numbers) and a floor against null directions
        held = np.zeros(len(self.diag), bool)
        held[3 * N:3 * N + n_geom] = ~np.asarray(free_geom, bool)
        self.floor = 1e-9 * np.maximum(self.diag, 1e-300) + held * 1e30
        self.diag = np.maximum(self.diag, 1e-12 * float(np.median(self.diag[:3 * N])))

    def _split(self, V):
        N = self.N
        dr = V[:, :3 * N].reshape(len(V), N, 3)
        g = V[:, 3 * N:]
        dt = g[:, :self.n_geom]
        dg = tuple(g[:, self.offsets[k]:self.offsets[k + 1]] for k in range(len(self.ng)))
        return dr, dt, dg

    def matvec(self, v, lam):
        V = np.atleast_2d(v)
        m, N = len(V), self.N
        dr, dt, dg = self._split(V)
        out_r = np.zeros((m, N, 3))
        out_t = np.zeros((m, self.n_geom))
        out_g = []
        for sy, vw, M, D, dgk in zip(self.systems, self.views, self.M, self.D, dg):
            n_all = sy.N
            Nk = len(vw.rows)
            u = np.zeros((m, n_all, 2))
            u[:, :Nk] = (np.einsum("mna,ka->mnk", dr[:, vw.rows], M)
                         + np.einsum("nkj,mj->mnk", D, dt)) / vw.P
            o = sy.matvec(np.concatenate([u.reshape(m, -1), dgk], axis=1), 0.0)
            oa = o[:, :2 * n_all].reshape(m, n_all, 2)[:, :Nk] / vw.P
            out_r[:, vw.rows] += np.einsum("mnk,ka->mna", oa, M)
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
        base = schur_preconditioner(Haa, self.H_ga, Hgg)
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
        return solve_pcg(lambda v: self.matvec(v, lam), self.preconditioner(lam), -self.grad,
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
    Ls = [v.loss(M, t, r, *st)
          for v, M, t, st in zip(views, geom.matrices(th), geom.shifts(th), states)]
    z = r[:, 2]
    extra = rho * float(np.sum((F @ z) ** 2))
    if Lz is not None:
        extra += float(np.sum((Lz @ z) ** 2))
    return sum(Ls) + extra, Ls


def _iter_phase2(views, geom, th, r, free_geom, Lz, F, max_iter, trace, t0, label="images"):
    """Joint LM over 3D atoms, geometry and every view's globals; yields σ."""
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
