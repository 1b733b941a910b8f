"""The stochastic aberration phase (random single-parameter probe moves)."""

from __future__ import annotations

import numpy as np

from ..probe import wavelength_A
from ..types import ProbeParams


def _probe_steps(probe: ProbeParams) -> np.ndarray:
    """Typical trial steps of the probe parameters (Å): an even aberration
    changes the phase at the aperture edge by ~0.1 rad per ``λ/(20 α²)``, an
    odd one by ~0.1 rad per ``λ/(2 α³)``."""
    lam = wavelength_A(probe.voltage_kv)
    a = probe.semiangle_mrad * 1e-3
    even, odd = lam / a**2 / 20, lam / a**3 / 2 * 0.1
    return np.array([even, even, even, odd, odd, odd, odd, 0.05])


def _mirror_branch(pvec, probe: ProbeParams) -> np.ndarray:
    """The other branch of the even aberrations.  The probe intensity is
    unchanged by χ(k) → −χ(−k), i.e. (C10, C12, C30) → −(C10, C12, C30).  With
    C30 held, −C30 α⁴/4 is best matched over the aperture by C30 α⁴/4 plus a
    defocus −0.75 C30 α_max² (least squares of α⁴ by α² on the disc), so
    C10 → −C10 − 0.75 C30 α_max²."""
    a = probe.semiangle_mrad * 1e-3
    out = np.array(pvec, float).copy()
    out[0] = -out[0] - 0.75 * probe.aberrations.C30 * a**2
    out[1:3] *= -1
    return out


def _scaled_loss(prob, atoms_img, bg, iters=4):
    """Loss of ``b + s · atoms_img`` with ``s`` and ``b`` re-fitted (Gauss–Newton):
    a probe trial is judged after the intensity scale follows it."""
    v = prob.valid
    A = atoms_img[v]
    d = prob.data[v]
    s_, b_ = 1.0, bg
    for _ in range(iters):
        m = np.maximum(b_ + s_ * A, 1e-9)
        if prob.poisson:
            g = 1.0 - d / m
            w = 1.0 / m
        else:
            g = m - d
            w = np.ones_like(m)
        J = np.array([[np.sum(w * A * A), np.sum(w * A)], [np.sum(w * A), np.sum(w)]])
        step = np.linalg.solve(J + 1e-12 * np.trace(J) * np.eye(2), [np.sum(g * A), np.sum(g)])
        s_, b_ = s_ - step[0], b_ - step[1]
    img = np.full(prob.data.shape, b_)
    img[v] += s_ * A
    return prob.loss(img), s_, b_


def _aberration_round(prob, pos, amp, bg, pvec, rng, n_trials, fit_source, fit_aberrations=True):
    """Random single-parameter moves of the probe, accept if the error (with
    the intensity scale and background following) decreases; yields σ every
    ten trials and returns (pvec, amp, bg, σ, n_accepted)."""
    def trial_loss(pv):
        atoms = prob.model(pos, amp, 0.0, prob.table(pv))
        return _scaled_loss(prob, atoms, bg)

    best, s_best, b_best = trial_loss(pvec)
    steps = _probe_steps(prob.s.probe)
    free = (list(range(7)) if fit_aberrations else []) + ([7] if fit_source else [])
    if not free:
        return pvec, amp, bg, prob.loss(prob.model(pos, amp, bg, prob.table(pvec))), 0
    # The intensity barely sees the sign of the even aberrations (exactly
    # blind to it when C30 = 0), and at zero their gradient vanishes: try the
    # mirrored branch and a few symmetry-breaking starts explicitly.
    starts = [_mirror_branch(pvec, prob.s.probe)] if fit_aberrations else []
    for c10 in ((-3, 3) if fit_aberrations else ()):
        for phi in (0, 1, 2, 3):
            p = pvec.copy()
            p[0] += c10 * steps[0]
            p[1] += 3 * steps[1] * np.cos(phi * np.pi / 4)
            p[2] += 3 * steps[2] * np.sin(phi * np.pi / 4)
            starts.append(p)
    accepted = 0
    for t in range(len(starts) + n_trials):
        if t < len(starts):
            trial = starts[t]
        else:
            i = free[rng.integers(len(free))]
            trial = pvec.copy()
            trial[i] += steps[i] * rng.normal() * (3 if t < n_trials // 2 else 1)
        if trial[7] < 0:
            continue
        L, s_, b_ = trial_loss(trial)
        if L < best:
            best, pvec, s_best, b_best = L, trial, s_, b_
            accepted += 1
        if t % 10 == 9:
            yield best
    return pvec, amp * s_best, b_best, best, accepted
