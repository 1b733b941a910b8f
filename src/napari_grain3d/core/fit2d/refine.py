"""Joint Gauss–Newton / Levenberg–Marquardt refinement of atoms, background and probe."""

from __future__ import annotations

import numpy as np

from .. import kernels
from ..progress import drive
from ..image_model import GaussNewtonSystem, ImageModel, gauss_newton_weights, global_images
from .settings import N_PROBE

LAM0 = 1e-2                     # Levenberg–Marquardt damping at the first step
CONVERGED_PER_PARAMETER = 1e-3  # deviance gain per free parameter that is converged
WEAK_SWEEPS = 10                # Gauss–Seidel sweeps over the barely seen atoms per step, at most
WEAK_STEP_PX = 1.0              # a barely seen atom's step per sweep, at most


def _weak_sweeps(prob, pos, amp, table, model, idx, floor, tol):
    """Gauss–Seidel sweeps of damped Newton steps over the atoms the data
    barely see (``idx``: beyond the field's or the mask's edge, seen by a
    footprint's tail), each step priced exactly and kept only if the loss
    decreases, until a sweep gains less than ``tol`` or after
    ``WEAK_SWEEPS``.  Their loss is far from quadratic, so the joint step
    holds them; they are coupled to each other and to their neighbours in
    the field, and two Jacobi sweeps of half a pixel per joint step let them
    slide into place over tens of steps, dragging the probe (coma) along.
    ``floor`` (n, k) damps each atom's k parameters (k = 3: with its
    intensity).  Updates pos, amp and model in place; returns the loss
    gained."""
    if len(idx) == 0:
        return 0.0
    t = table
    gain = 0.0
    for _ in range(WEAK_SWEEPS):
        g = kernels.newton_sweep(model, prob.data, prob.valid, pos, amp, idx, t.T, t.Tx, t.Ty,
                                 t.oversample, t.radius, prob.poisson, floor, WEAK_STEP_PX)
        gain += g
        if g < tol:
            break
    return gain


def _refine(*args, **kwargs):
    """Run :func:`_iter_refine` to the end; returns (pos, amp, bg, pvec, loss, n_iter)."""
    return drive(_iter_refine(*args, **kwargs))


def _stepped(delta, N, k, pos, amp, bg, pvec, scale, per_atom, free_probe, Zg):
    """The parameters after a Gauss–Newton step ``delta``: (positions,
    intensities, background, probe vector, scale — None with per-atom
    intensities)."""
    da = delta[:N * k].reshape(N, k)
    dg = delta[N * k:]
    # a GN step of more than a pixel is not to be trusted: clip it
    p_new = np.ascontiguousarray(pos + np.clip(da[:, :2], -1.0, 1.0))
    # intensities change by at most a factor of two per step: a Gauss–Newton
    # step from a poor start can overshoot to zero, where the positions lose
    # their gradient for good
    a_new = np.ascontiguousarray(np.clip(amp + da[:, 2], 0.5 * amp, 2.0 * amp)
                                 if per_atom else amp)
    b_new = bg + dg[0]
    i = 1
    pv_new = pvec
    if free_probe is not None:
        pv_new = pvec.copy()
        nf = int(free_probe.sum())
        pv_new[free_probe] += dg[i:i + nf]
        pv_new[7] = max(pv_new[7], 0.0)
        i += nf
    s_new = None
    if not per_atom:
        s_new = float(np.clip(scale + dg[i], 0.5 * scale, 2.0 * scale))
        a_new = np.ascontiguousarray(s_new * Zg)
    return p_new, a_new, b_new, pv_new, s_new


def _iter_refine(prob: ImageModel, pos, amp, bg, pvec, *, with_probe, per_atom, Zg, maxiter,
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
        G = global_images(prob, pos, amp, table, free_probe, per_atom, Zg)
        system = GaussNewtonSystem(prob, pos, amp, table, G, gauss_newton_weights(prob, model), g, per_atom)
        improved = False
        for _ in range(6):
            delta = system.solve(lam)
            if not np.all(np.isfinite(delta)):      # a singular system at very low dose
                lam *= 8
                continue
            p_new, a_new, b_new, pv_new, s_new = _stepped(delta, N, k, pos, amp, bg, pvec,
                                                          scale, per_atom, free_probe, Zg)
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
                weak = system.weak
                if len(weak):
                    pos, amp = pos.copy(), amp.copy()
                    # the weak atoms' own step prior (the joint step held
                    # them); with one shared scale the intensities stay put
                    fl = np.ascontiguousarray(system.floor[:N * k].reshape(N, k)[weak] * 1e-6)
                    _weak_sweeps(prob, pos, amp, table, model, weak, fl, unit)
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
