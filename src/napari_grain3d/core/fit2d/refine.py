"""Joint Gauss–Newton / Levenberg–Marquardt refinement of atoms, background and probe."""

from __future__ import annotations

import numpy as np

from .. import _kernels
from ..progress import drive
from ..simulate import render
from .problem import _Problem
from .settings import N_PROBE

# The conjugate-gradient products use each footprint out to this radius only:
# beyond it lie 0.1 % of the position derivatives' energy, so the solve's
# curvature is as good while each product touches a third of the pixels.
# The gradient, the loss and every accepted step use the whole footprint.
HESSIAN_RADIUS_A = 1.75
LAM0 = 1e-2                     # Levenberg–Marquardt damping at the first step
CONVERGED_PER_PARAMETER = 1e-3  # deviance gain per free parameter that is converged
WEAK_SWEEPS = 2                 # sweeps over the barely seen atoms per step
PCG_RTOL = 1e-2                 # relative residual of each step's CG solve


def _global_images(prob, pos, amp, table, free_probe, per_atom, Zg):
    """Image derivatives w.r.t. the global parameters: background, the free
    probe parameters and (without per-atom intensities) the scale."""
    G = [prob.valid.astype(float)]
    if free_probe is not None and free_probe.any():
        dT = table.probe_derivative_tables()
        G += list(render(prob.data.shape, pos, amp, table, T=dT[np.nonzero(free_probe)[0]]))
    if not per_atom:
        G.append(render(prob.data.shape, pos, Zg, table))
    return np.ascontiguousarray(np.array(G))


def _gn_weights(prob, model):
    """Gauss–Newton (Fisher-scoring) curvature of the per-pixel loss."""
    if prob.poisson:
        return np.where(prob.valid, 2.0 / np.maximum(model, 1e-6), 0.0)
    return 2.0 * prob.valid


class _GNSystem:
    """The Gauss–Newton normal equations ``(JᵀWJ + λD) δ = −∇L`` at one point,
    applied matrix-free (render the perturbation, weight it, gather it back),
    so atoms are coupled to each other and to the globals; the products use
    the footprints out to ``hessian_radius_A`` (``None``: all of them, as the
    Fisher information of the uncertainties needs)."""

    def __init__(self, prob, pos, amp, table, G, w, g, per_atom, floor_scale=1.0,
                 hessian_radius_A=HESSIAN_RADIUS_A):
        self.hessian_radius_A = hessian_radius_A     # None: the whole footprint
        self.prob, self.pos, self.amp, self.table, self.G, self.w = prob, pos, amp, table, G, w
        self.k = 3 if per_atom else 2
        N, ng = len(pos), len(G)
        self.N, self.ng = N, ng
        grad_a = np.zeros((N, 3))
        H_aa = np.zeros((N, 3, 3))
        H_ga = np.zeros((N, ng, 3))
        self._full = None
        if N:
            # every atom's footprint and derivatives, sampled once for this system
            self._full = _kernels.footprint_patches(pos, amp, table.T, table.Tx, table.Ty,
                                                    table.oversample, table.radius, table.radius)
            grad_a = _kernels.vjp_patches(np.ascontiguousarray(g[:, :, None]), *self._full)[0]
            H_aa = _kernels.patch_gram(w, *self._full)
            if ng:
                GW = np.ascontiguousarray(np.moveaxis(G * w, 0, -1))
                H_ga = _kernels.vjp_patches(GW, *self._full).transpose(1, 0, 2)
        self.Gf = G.reshape(ng, -1)
        self.grad = np.concatenate([grad_a[:, :self.k].ravel(), self.Gf @ g.ravel()])
        self.H_aa = H_aa[:, :self.k, :self.k]
        self.H_ga = H_ga[:, :, :self.k]
        self.H_gg = (self.Gf * w.ravel()) @ self.Gf.T
        self.diag = np.concatenate([np.einsum("nii->ni", self.H_aa).ravel(), np.diag(self.H_gg)])
        # Parameters the data barely see (atoms at the very edge) get a floor of
        # curvature, a step prior of ~0.5 px and ~50 % intensity; the rest a
        # negligible one (~5 px).  In loss units: deviance, or squared counts
        # scaled by the noise variance.
        # (the Fisher system passes g = 0 and weights 1/variance: unit scale)
        v = (1.0 if prob.poisson or not np.any(g)
             else max(float(np.sum((g / 2) ** 2)) / max(prob.n_valid, 1), 1e-30))
        a_typ = float(np.median(amp)) if N else 1.0
        fl_atom = np.array([8.0, 8.0, 8.0 / (0.5 * a_typ) ** 2])[:self.k] * v * floor_scale
        d_atoms = self.diag[:N * self.k].reshape(N, self.k)
        med = np.median(d_atoms, axis=0) if N else np.ones(self.k)
        weak = d_atoms < 0.2 * med
        # weak atoms are held in the joint step and moved by _weak_sweep
        fl = np.where(weak, fl_atom * 1e6, 0.01 * fl_atom)
        self.weak = np.nonzero(weak.any(axis=1))[0]
        fl_g = 1e-9 * np.maximum(np.diag(self.H_gg), 1e-300)
        self.floor = np.concatenate([fl.ravel(), fl_g])
        self.diag = np.maximum(self.diag, self.floor)
        self._patches = None

    def patches(self):
        """Each atom's footprint and derivatives sampled once for this system."""
        if self._patches is None:
            R = Rh = self.table.radius
            if self.hessian_radius_A is not None:
                Rh = min(R, max(2, int(np.ceil(self.hessian_radius_A / self.prob.P))))
            F, org = self._full
            off = R - Rh                     # the central (2Rh+2)² of each patch
            self._patches = (np.ascontiguousarray(F[:, off:off + 2 * Rh + 2,
                                                    off:off + 2 * Rh + 2]), org + off)
        return self._patches

    def matvec(self, v, lam):
        """``(JᵀWJ + λD + floor) v`` for one vector (n,) or several (m, n)."""
        V = np.atleast_2d(v)
        m = len(V)
        N, k = self.N, self.k
        va = V[:, :N * k].reshape(m, N, k)
        dpos = np.ascontiguousarray(va[:, :, :2])
        damp = np.ascontiguousarray(va[:, :, 2]) if k == 3 else np.zeros((m, N))
        shape = self.prob.data.shape
        img = (V[:, N * k:] @ self.Gf).T.reshape(shape + (m,))
        if N:
            F, org = self.patches()
            img += _kernels.jvp_patches(F, org, dpos, damp, shape, _kernels.N_CHUNKS)
        r = np.ascontiguousarray(img * self.w[:, :, None])
        oa = (_kernels.vjp_patches(r, *self.patches())[:, :, :k] if N
              else np.zeros((m, 0, k)))
        r = r.reshape(-1, m).T
        out = (np.concatenate([oa.reshape(m, -1), r.reshape(m, -1) @ self.Gf.T], axis=1)
               + (lam * self.diag + self.floor) * V)
        return out if np.ndim(v) == 2 else out[0]

    def preconditioner(self, lam):
        """Exact inverse of the system with the atom–atom coupling dropped."""
        N, k = self.N, self.k
        dg = self.diag[:N * k].reshape(N, k)
        fa = self.floor[:N * k].reshape(N, k)
        Haa = self.H_aa + (lam * dg + fa)[:, :, None] * np.eye(k)
        Hgg = self.H_gg + np.diag(lam * self.diag[N * k:] + self.floor[N * k:])
        return schur_preconditioner(Haa, self.H_ga, Hgg)

    def solve(self, lam, maxiter=30, rtol=None):
        """The damped GN step by preconditioned conjugate gradients."""
        rtol = PCG_RTOL if rtol is None else rtol
        return _pcg(lambda v: self.matvec(v, lam), self.preconditioner(lam), -self.grad,
                    maxiter, rtol)

    def atom_matvec(self, va):
        """``H_aa · v`` (atoms only, no damping) for (m, N·k) vectors."""
        v = np.concatenate([va, np.zeros((len(va), self.ng))], axis=1)
        return self.matvec(v, 0.0)[:, :self.N * self.k]

    def atom_preconditioner(self):
        k, N = self.k, self.N
        fa = self.floor[:N * k].reshape(N, k)
        eps = 1e-12 * float(self.diag.max()) + 1e-300
        inv_aa = np.linalg.inv(self.H_aa + (fa + eps)[:, :, None] * np.eye(k))
        return lambda r: np.einsum("nij,mnj->mni", inv_aa, r.reshape(len(r), N, k)).reshape(len(r), -1)


def schur_preconditioner(H_aa, H_ga, H_gg):
    """Inverse of a block system with per-atom blocks ``H_aa`` (N, k, k), dense
    globals ``H_gg`` (g, g) and their coupling ``H_ga`` (N, g, k), the
    atom–atom coupling dropped: joined exactly by the globals' Schur
    complement.  Returns ``apply(r)`` for (n,) or (m, n) vectors ordered
    (atoms, globals)."""
    N, k = H_aa.shape[0], H_aa.shape[-1]
    inv_aa = np.linalg.inv(H_aa) if N else np.zeros((0, k, k))
    Y = np.einsum("nij,ngj->nig", inv_aa, H_ga)            # H_aa⁻¹ H_ag, (N, k, g)
    inv_s = np.linalg.inv(H_gg - np.einsum("ngi,nih->gh", H_ga, Y))

    def apply(r):
        R2 = np.atleast_2d(r)
        ra = R2[:, :N * k].reshape(len(R2), N, k)
        xa = np.einsum("nij,mnj->mni", inv_aa, ra)
        xg = (R2[:, N * k:] - np.einsum("ngi,mni->mg", H_ga, xa)) @ inv_s.T
        xa = xa - np.einsum("nig,mg->mni", Y, xg)
        out = np.concatenate([xa.reshape(len(R2), -1), xg], axis=1)
        return out if np.ndim(r) == 2 else out[0]
    return apply


def _pcg(matvec, M, b, maxiter, rtol):
    """Preconditioned conjugate gradients for ``A x = b`` (A symmetric
    positive definite); ``b`` may hold several right-hand sides (m, n),
    solved in lockstep so each operator application serves all of them."""
    B = np.atleast_2d(b)
    X = M(B)
    Rr = B - matvec(X)
    Z = M(Rr)
    Pp = Z.copy()
    rz = np.einsum("mi,mi->m", Rr, Z)
    b_norm = np.sqrt(np.maximum(np.einsum("mi,mi->m", B, M(B)), 0.0))
    for _ in range(maxiter):
        active = np.sqrt(np.abs(rz)) > rtol * b_norm
        if not active.any():
            break
        Ap = matvec(Pp)
        pAp = np.einsum("mi,mi->m", Pp, Ap)
        alpha = np.where(active, rz / np.where(pAp != 0, pAp, 1.0), 0.0)
        X += alpha[:, None] * Pp
        Rr -= alpha[:, None] * Ap
        Z = M(Rr)
        rz_new = np.einsum("mi,mi->m", Rr, Z)
        beta = np.where(active, rz_new / np.where(rz != 0, rz, 1.0), 0.0)
        Pp = Z + beta[:, None] * Pp
        rz = rz_new
    return X if np.ndim(b) == 2 else X[0]


def _weak_sweep(prob, pos, amp, table, model, idx, floor, sweeps=2):
    """Move the atoms the data barely see one at a time (their loss is far from
    quadratic): a damped Newton step each (``floor`` (n, 3) its damping),
    priced exactly over the pixels it touches, kept only if the loss
    decreases.  Updates pos, amp, model in place; returns the loss gained."""
    if len(idx) == 0:
        return 0.0
    t = table
    gain = 0.0
    for _ in range(sweeps):
        _, g = prob.loss(model, grad=True)
        w = _gn_weights(prob, model)
        sub_pos = np.ascontiguousarray(pos[idx])
        sub_amp = np.ascontiguousarray(amp[idx])
        grad_a = np.zeros((len(idx), 3))
        H_aa = np.zeros((len(idx), 3, 3))
        H_ga = np.zeros((len(idx), 0, 3))
        _kernels.gauss_newton_terms(g, w, sub_pos, sub_amp, t.T, t.Tx, t.Ty, t.oversample,
                                    t.radius, np.zeros((0,) + model.shape), grad_a, H_aa, H_ga)
        H_aa[:, np.arange(3), np.arange(3)] += floor
        steps = -np.linalg.solve(H_aa, grad_a[..., None])[..., 0]
        steps[:, :2] = np.clip(steps[:, :2], -0.5, 0.5)
        for n, j in enumerate(idx):
            new_p = pos[j] + steps[n, :2]
            new_a = max(amp[j] + steps[n, 2], 1e-6)
            pair = np.array([pos[j], new_p])
            dL = _kernels.local_delta(model, prob.data, prob.valid, pair,
                                      np.array([-amp[j], new_a]), t.T, t.oversample,
                                      t.radius, prob.poisson, False)
            if dL < 0:
                _kernels.local_delta(model, prob.data, prob.valid, pair,
                                     np.array([-amp[j], new_a]), t.T, t.oversample,
                                     t.radius, prob.poisson, True)
                pos[j] = new_p
                amp[j] = new_a
                gain -= dL
    return gain


def _refine(*args, **kwargs):
    """Run :func:`_iter_refine` to the end; returns (pos, amp, bg, pvec, loss, n_iter)."""
    return drive(_iter_refine(*args, **kwargs))


def _iter_refine(prob: _Problem, pos, amp, bg, pvec, *, with_probe, per_atom, Zg, maxiter,
                 free_probe=None, stop_early=True):
    """Joint Gauss–Newton / Levenberg–Marquardt refinement of every atom's
    position and intensity, the background, the probe and (without per-atom
    intensities) the scale, with analytic Jacobians; each step is solved by
    preconditioned conjugate gradients over all parameters together.
    With ``stop_early=False`` it runs all ``maxiter`` iterations (unless a step
    gains nothing), so that two fits compared by their loss got the same work.
    Yields the loss after each iteration; returns (pos, amp, bg, pvec, loss, n_iter)."""
    pos = np.ascontiguousarray(pos, float)
    amp = np.ascontiguousarray(amp, float)
    if not with_probe:
        free_probe = None
    elif free_probe is None:
        free_probe = np.ones(N_PROBE, bool)
    derivs = free_probe is not None
    scale = float(np.median(amp / Zg)) if len(amp) else 1.0
    if not per_atom and len(amp):
        amp = np.ascontiguousarray(scale * Zg)
    k = 3 if per_atom else 2
    lam = LAM0
    table = prob.table(pvec, derivatives=derivs)
    model = prob.model(pos, amp, bg, table)
    L, g = prob.loss(model, grad=True)
    # converged when the joint step gains less than CONVERGED_PER_PARAMETER
    # units of deviance per free parameter (at least one unit), or moves no
    # well-seen atom by more than 0.005 px.  Near the optimum the gain of a
    # Gauss–Newton step is about the remaining Σ(δ/σ)² over the parameters,
    # so what is left is ~3 % of the Cramér–Rao limit, rms (0.05 % added to
    # the error in quadrature)
    N = len(pos)
    n_free = N * k + 1 + (int(free_probe.sum()) if derivs else 0) + (0 if per_atom else 1)
    unit = 1.0 if prob.poisson else L / max(prob.n_valid, 1)
    tol = unit * max(1.0, CONVERGED_PER_PARAMETER * n_free)
    n_iter = 0
    for it in range(maxiter):
        n_iter += 1
        G = _global_images(prob, pos, amp, table, free_probe, per_atom, Zg)
        system = _GNSystem(prob, pos, amp, table, G, _gn_weights(prob, model), g, per_atom)
        improved = False
        for _ in range(6):
            delta = system.solve(lam)
            if not np.all(np.isfinite(delta)):      # a singular system at very low dose
                lam *= 8
                continue
            da = delta[:N * k].reshape(N, k)
            dg = delta[N * k:]
            # a GN step of more than a pixel is not to be trusted: clip it
            p_new = np.ascontiguousarray(pos + np.clip(da[:, :2], -1.0, 1.0))
            # intensities change by at most a factor of two per step: a
            # Gauss–Newton step from a poor start can overshoot to zero, where
            # the positions lose their gradient for good
            a_new = np.ascontiguousarray(np.clip(amp + da[:, 2], 0.5 * amp, 2.0 * amp)
                                         if per_atom else amp)
            b_new = bg + dg[0]
            i = 1
            pv_new = pvec
            if derivs:
                pv_new = pvec.copy()
                nf = int(free_probe.sum())
                pv_new[free_probe] += dg[i:i + nf]
                pv_new[7] = max(pv_new[7], 0.0)
                i += nf
            if not per_atom:
                s_new = float(np.clip(scale + dg[i], 0.5 * scale, 2.0 * scale))
                a_new = np.ascontiguousarray(s_new * Zg)
            t_new = prob.table(pv_new, derivatives=derivs)
            m_new = prob.model(p_new, a_new, b_new, t_new)
            L_new = prob.loss(m_new)
            if L_new < L:
                improved = True
                dL = L - L_new
                strong = np.ones(N, bool)
                strong[system.weak] = False
                max_step = float(np.abs(p_new - pos)[strong].max()) if strong.any() else 0.0
                pos, amp, bg, pvec, table, model = p_new, a_new, b_new, pv_new, t_new, m_new
                if not per_atom:
                    scale = s_new
                if len(system.weak):
                    pos, amp = pos.copy(), amp.copy()
                    # the weak atoms' own step prior (the joint step held them)
                    fl = system.floor[:N * k].reshape(N, k)[system.weak] * 1e-6
                    if k < 3:      # one shared scale: intensities stay put
                        fl = np.c_[fl, np.full(len(fl), 1e30)]
                    _weak_sweep(prob, pos, amp, table, model, system.weak, fl, sweeps=WEAK_SWEEPS)
                L, g = prob.loss(model, grad=True)
                lam = max(lam / 4, 1e-5)
                break
            lam *= 8
        if not improved:
            break
        yield L
        if stop_early and (dL < tol or max_step < 0.005):
            break
    return pos, amp, bg, np.array(pvec, float), float(L), n_iter
