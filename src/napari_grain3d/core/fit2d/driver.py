"""The default 2D fit: structure, aberration and refinement rounds, then uncertainties."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
from scipy import ndimage as ndi
from scipy.spatial import cKDTree

from ..prepare import check_resolvable
from ..threads import blas_one_thread
from ..progress import Progress, drive
from ..probe import PROBE_PARAM_KEYS
from ..types import FitTrace, Model2D, View
from .aberration import _aberration_round, _mirror_branch
from ..image_model import ImageModel, fisher_uncertainties
from .problem import _background_guess, _peak_start
from .refine import _iter_refine, _refine
from .settings import (BOND_A, BRANCH_CLEAR_DEVIANCE, BRANCH_DECISIVE_DEVIANCE,
                       BRANCH_REFINE_STEPS, FitSettings)
from .structure import _Structure, _drop_outside, _fused_bond_trials, _structure_round


def _settings(settings, kwargs):
    s = settings or FitSettings()
    return replace(s, **kwargs) if kwargs else s


def iter_fit_atoms_2d(view: View, settings: FitSettings | None = None, **kwargs):
    """Generator form of :func:`fit_atoms_2d`: yields :class:`Progress`, returns the model.

    Parameters
    ----------
    view : View
        The image, its pixel size in Å and an optional mask.
    settings : FitSettings, optional
        The fit's settings; ``FitSettings()`` if None.
    **kwargs
        :class:`FitSettings` fields that override those of `settings`.

    Yields
    ------
    Progress
        A report after each phase and refinement step.

    Returns
    -------
    Model2D
        The fitted model, as :func:`fit_atoms_2d` returns it.
    """
    with blas_one_thread():
        return (yield from _iter_fit(view, settings, **kwargs))


class _Fit:
    """The state of one 2D fit that its phases share: the image model, the
    settings, the atoms (pixels), background and probe vector, the trace."""

    def __init__(self, prob, s, pos, amp, bg, pvec, trace, t0):
        self.prob, self.s = prob, s
        self.pos, self.amp, self.bg, self.pvec = pos, amp, bg, pvec
        self.trace, self.t0, self.step = trace, t0, 0
        self.with_probe = s.fit_aberrations or s.fit_source_size
        self.free = np.r_[np.full(7, s.fit_aberrations), s.fit_source_size].astype(bool)

    def zg(self, n):
        return np.full(n, 6.0 ** self.s.gamma)

    def record(self, sigma, phase, n_atoms=None):
        self.trace.record(self.step, sigma, phase, len(self.pos) if n_atoms is None
                          else n_atoms, time.perf_counter() - self.t0)

    def iter_refine(self, probe_too, maxiter, fraction):
        """Joint refinement from the current state; yields progress, returns the loss."""
        gen = _iter_refine(self.prob, self.pos, self.amp, self.bg, self.pvec,
                           with_probe=probe_too, per_atom=self.s.per_atom_intensity,
                           Zg=self.zg(len(self.pos)), maxiter=maxiter, free_probe=self.free)
        while True:
            try:
                L = next(gen)
            except StopIteration as stop:
                self.pos, self.amp, self.bg, self.pvec, L, _ = stop.value
                return L
            self.step += 1
            self.record(L, "refine")
            yield Progress("refine", self.step, L, len(self.pos), fraction)


def _start(prob, s, table):
    """The starting atoms (pixels), intensities and background of ``s.init``."""
    if isinstance(s.init, str) and s.init == "peaks":
        return _peak_start(prob, table)
    if isinstance(s.init, str) and s.init == "empty":
        return np.zeros((0, 2)), np.zeros(0), _background_guess(prob)
    if isinstance(s.init, str):
        raise ValueError(f"init must be 'peaks', 'empty' or an (N, 2) array, got {s.init!r}")
    pos = np.asarray(s.init, float).reshape(-1, 2) / prob.P
    bg = _background_guess(prob)
    sm = ndi.gaussian_filter(prob.data - bg, 0.3 / prob.P)
    H, W = prob.data.shape
    ri = np.clip(np.round(pos[:, 1]).astype(int), 0, H - 1)
    ci = np.clip(np.round(pos[:, 0]).astype(int), 0, W - 1)
    amp = np.maximum(0.7 * sm[ri, ci] / table.peak, 1e-3)
    return pos, amp, bg


def _iter_fit(view, settings, **kwargs):
    s = _settings(settings, kwargs)
    if not isinstance(view, View):
        raise TypeError("view must be a napari_grain3d View (image, pixel size, mask)")
    check_resolvable(view.shape, view.pixel_size)
    t0 = time.perf_counter()
    rng = np.random.default_rng(s.seed)
    prob = ImageModel(view, s)
    pvec = prob.probe_vector(s.probe)
    table = prob.table(pvec)
    pos, amp, bg = _start(prob, s, table)
    f = _Fit(prob, s, pos, amp, bg, pvec, FitTrace(), t0)
    default_amp = (np.percentile(prob.data[prob.valid], 99.5) - bg) / table.peak * 0.7
    sigma = prob.loss(prob.model(pos, amp, bg, table))
    f.record(sigma, "init")
    yield Progress("init", 0, sigma, len(pos), 0.0, f"{len(pos)} starting atoms")
    if len(f.pos):
        yield from f.iter_refine(False, 4, 0.05)
    moves = {}                 # accepted structure moves, summed over the rounds
    for rnd in range(s.max_rounds):
        n_changed = yield from _iter_structure(f, rng, default_amp, rnd, moves)
        if len(f.pos) == 0:
            break
        # stochastic aberrations, once, on a structure refined for the current probe
        if f.with_probe and rnd == 0 and s.aberration_trials:
            yield from f.iter_refine(False, 3, 0.3 / s.max_rounds)
            yield from _iter_aberrations(f, rng, rnd)
        # joint refinement
        sigma = yield from f.iter_refine(f.with_probe, s.refine_maxiter,
                                         (rnd + 0.8) / s.max_rounds)
        f.pos, f.amp = _drop_outside(prob, f.pos, f.amp)
        yield Progress("refine", f.step, sigma, len(f.pos), (rnd + 1) / s.max_rounds,
                       f"round {rnd + 1}: {n_changed} atoms added/removed/merged in the field")
        if rnd >= 1 and n_changed <= max(2, 0.002 * len(f.pos)):
            break
    if len(f.pos) and s.max_rounds and s.close_pairs == "evidence":
        yield from _iter_fused_bonds(f, rng, moves)     # (a refinement changes no atom set)
    branch = {}
    if f.with_probe and s.fit_aberrations and len(f.pos):
        branch = yield from _iter_mirror_branch(f)
    model = _finish(prob, s, f.pos, f.amp, f.bg, f.pvec, f.with_probe, f.trace, t0,
                    mode="default")
    model.params.update(branch)
    model.params["structure_moves"] = moves
    if branch and not branch["even_aberration_sign_determined"] and model.aberration_uncertainty:
        _span_both_branches(model, branch, f.pvec)
    yield Progress("done", f.step, model.sigma, model.n_atoms, 1.0)
    return model


def _iter_structure(f, rng, default_amp, rnd, moves):
    """One round's stochastic structure moves; returns how many atoms changed
    in the field (``moves`` counts the accepted moves)."""
    s, prob = f.s, f.prob
    table = prob.table(f.pvec)
    gen = _structure_round(prob, table, f.pos, f.amp, f.bg, rng, s.uniform_trials, default_amp)
    while True:
        try:
            st = next(gen)
        except StopIteration as stop:
            st = stop.value
            break
        f.step += 1
        f.record(st.sigma, "structure", len(st.pos))
        yield Progress("structure", f.step, st.sigma, len(st.pos), (rnd + 0.3) / s.max_rounds)
    for k_, n_ in st.accepted.items():
        moves[k_] = moves.get(k_, 0) + n_
    pos, amp = st.arrays()
    f.pos, f.amp = _drop_outside(prob, pos, amp)
    return st.changed_in_field


def _iter_fused_bonds(f, rng, moves):
    """Atoms fused in pairs a projected bond apart, tried once more at the final
    probe and positions (the rounds' last trials ran before their refinement),
    then refined if any was split."""
    table = f.prob.table(f.pvec)
    st = _Structure(f.prob, table, f.pos, f.amp, f.bg, rng)
    _fused_bond_trials(st, f.prob, table, st.typical_amp())
    n = st.accepted.get("bond split", 0)
    if n:
        moves["bond split"] = moves.get("bond split", 0) + n
        f.pos, f.amp = st.arrays()
        yield from f.iter_refine(f.with_probe, 2, 0.95)


def _iter_aberrations(f, rng, rnd):
    """The stochastic aberration trials."""
    s = f.s
    gen = _aberration_round(f.prob, f.pos, f.amp, f.bg, f.pvec, rng, s.aberration_trials,
                            s.fit_source_size, s.fit_aberrations)
    while True:
        try:
            sig_ab = next(gen)
        except StopIteration as stop:
            f.pvec, f.amp, f.bg, _, _ = stop.value
            return
        f.step += 10
        f.record(sig_ab, "aberration")
        yield Progress("aberration", f.step, sig_ab, len(f.pos), (rnd + 0.5) / s.max_rounds)


def _iter_mirror_branch(f):
    """The mirrored branch of the even aberrations (C10, C12 → −C10, −C12)
    images almost alike: refine it too, keep the better, and say how well the
    data decide.  Both branches get the same refinement (the same number of
    steps: the edge atoms' sweeps gain tens of units over steps that are
    converged for the rest), so only the branch differs -- unless the mirrored
    one, refined, is still far worse than this one as it stands."""
    s, prob = f.s, f.prob
    pos, amp, bg, pvec = f.pos, f.amp, f.bg, f.pvec
    kw = dict(with_probe=True, per_atom=s.per_atom_intensity, Zg=f.zg(len(pos)),
              maxiter=BRANCH_REFINE_STEPS, free_probe=f.free, stop_early=False)
    alt = _refine(prob, pos, amp, bg, _mirror_branch(pvec, s.probe), **kw)
    L_now = prob.loss(prob.model(pos, amp, bg, prob.table(pvec)))
    if alt[4] - L_now > BRANCH_CLEAR_DEVIANCE:
        here = (pos, amp, bg, pvec, L_now, 0)
    else:
        here = _refine(prob, pos, amp, bg, pvec, **kw)
    f.step += here[5] + alt[5]
    L_here = here[4]
    best, other = (alt, here) if alt[4] < here[4] else (here, alt)
    f.pos, f.amp, f.bg, f.pvec = best[:4]
    delta = abs(alt[4] - L_here)
    # a binary choice between two modes: with equal prior odds the data favour
    # the better one by exp(Δ/2); only Δ > BRANCH_DECISIVE_DEVIANCE (odds
    # ~150:1) counts as determined, as fits differing only in the poorly seen
    # atoms at the field edge already move Δ by ~5
    branch = {"even_aberration_sign_delta_deviance": float(delta),
              "even_aberration_sign_determined": bool(delta > BRANCH_DECISIVE_DEVIANCE),
              "even_aberration_other_branch_A": dict(zip(("C10", "C12a", "C12b"),
                                                         map(float, other[3][:3]))),
              "even_aberration_other_branch_probe": dict(zip(PROBE_PARAM_KEYS,
                                                             map(float, other[3])))}
    f.record(min(alt[4], L_here), "refine")
    yield Progress("refine", f.step, min(alt[4], L_here), len(f.pos), 0.98,
                   f"mirrored even-aberration branch: Δdeviance {delta:.1f}")
    return branch


def _span_both_branches(model, branch, pvec):
    """Two modes the data cannot tell apart: the uncertainty of every probe
    parameter spans both (within-branch sd and half the distance, in
    quadrature) -- in the mirrored branch the fixed C30 is compensated only
    approximately, so the source size and the odd aberrations shift too."""
    unc = model.aberration_uncertainty
    model.params["even_aberration_sd_within_branch_A"] = {
        k: unc[k] for k in PROBE_PARAM_KEYS if k in unc}
    for k, other in branch["even_aberration_other_branch_probe"].items():
        if k not in unc:
            continue
        i = PROBE_PARAM_KEYS.index(k)
        half = 0.5 * abs(float(pvec[i]) - other)
        unc[k] = float(np.hypot(unc[k], half))


def _finish(prob, s, pos, amp, bg, pvec, with_probe, trace, t0, mode):
    table = prob.table(pvec)
    sigma = prob.loss(prob.model(pos, amp, bg, table))
    if len(pos):
        sig, probe_sig, common = fisher_uncertainties(prob, pos, amp, bg, pvec, with_probe)
    else:
        sig, probe_sig, common = np.zeros((0, 2)), {}, None
    Zs = np.full(len(pos), 6)
    scale = float(np.median(amp / 6.0 ** s.gamma)) if len(amp) else float("nan")
    params = s.to_dict()
    params.update(mode=mode, noise_model=prob.noise, pixel_size_A=prob.P,
                  image_shape=list(prob.data.shape), n_valid_pixels=prob.n_valid)
    params["dose"] = dose_record(prob, amp, bg, table, sigma,
                                 sig[prob.in_field(pos)] if len(pos) else None)
    if common is not None:
        # where the whole atom set sits is known less well than where its atoms
        # sit relative to each other (coma shifts every atom's image alike)
        params["position_common_cov_A2"] = common.tolist()
        params["position_common_sd_A"] = np.sqrt(np.diag(common)).tolist()
    # graphene's 1.42 Å bond checks the pixel size the user gave; the longest of
    # an atom's three bonds, as a tilt shortens only those across its axis
    if len(pos) > 10:
        d, _ = cKDTree(pos).query(pos, 4)
        nn = float(np.median(d[:, 3]) * prob.P)
        params["median_nearest_neighbour_A"] = nn
        if abs(nn / BOND_A - 1) > 0.03:
            params["warning"] = (f"nearest neighbours measure {nn:.3f} Å, not graphene's "
                                 f"{BOND_A} Å: is the pixel size {prob.P:.4g} Å right? "
                                 f"({prob.P * BOND_A / nn:.4g} Å would match)")
    return Model2D(
        positions=pos * prob.P, intensities=amp, uncertainties=sig, Z=Zs,
        probe=prob.probe_from(pvec), background=float(bg), scale=scale,
        pixel_size=prob.P, image_shape=tuple(prob.data.shape),
        aberration_uncertainty=probe_sig, sigma=float(sigma), trace=trace, params=params,
        runtime_s=time.perf_counter() - t0)


def dose_record(prob, amp, bg, table, loss, sigma_A=None) -> dict:
    """The dose an image was taken at, and the limit the fit reached there.

    Parameters
    ----------
    prob : ImageModel
        The view.
    amp : (N,) ndarray
        The atoms' fitted intensities.
    bg : float
        The fitted background.
    table : FootprintTable
        The fitted probe's footprint.
    loss : float
        The fit's loss (:meth:`ImageModel.loss`; for least squares the sum of
        squared residuals over the valid pixels).
    sigma_A : (M, 2) ndarray, optional
        The Cramér–Rao sd (Å) of the atoms in the field (those fitted beyond
        its edge, seen by a tail, are many on a small field and would set
        the median).

    Returns
    -------
    dict
        ``noise_model``; for raw counts ``mean_counts_per_px`` and
        ``counts_per_A2`` (the dose as detected), else ``noise_sd`` (the
        residual's, image units); ``atom_peak_over_background`` (an atom's
        footprint peak, median, image units), ``atom_peak_snr`` (that peak over
        the noise sd where it peaks) and ``median_position_sd_A``: the
        Cramér–Rao limit of a 2D position at this dose (it grows as 1/√dose).
    """
    d = prob.data[prob.valid]
    peak = float(np.median(amp) * table.peak) if len(amp) else float("nan")
    out = {"noise_model": prob.noise}
    if prob.poisson:
        out["mean_counts_per_px"] = float(d.mean())
        out["counts_per_A2"] = float(d.mean() / prob.P**2)
        # counting noise where the atom peaks (the background alone may be ~0)
        noise_sd = float(np.sqrt(max(bg, 0.0) + max(peak, 0.0)))
    else:
        noise_sd = float(np.sqrt(loss / max(prob.n_valid, 1)))
        out["noise_sd"] = noise_sd
    out["atom_peak_over_background"] = peak
    out["atom_peak_snr"] = peak / noise_sd if noise_sd > 0 else float("inf")
    out["median_position_sd_A"] = (float(np.median(sigma_A)) if sigma_A is not None
                                   and len(sigma_A) else None)
    return out


def fit_atoms_2d(view: View, settings: FitSettings | None = None, progress=None, **kwargs):
    """Fit atoms (and the probe) to one view.

    Parameters
    ----------
    view : View
        The image, its pixel size in Å and an optional mask.
    settings : FitSettings, optional
        The fit's settings; ``FitSettings()`` if None.
    progress : callable, optional
        Called with each :class:`Progress` as the fit runs.
    **kwargs
        :class:`FitSettings` fields that override those of `settings`.

    Returns
    -------
    Model2D
        Positions in Å with Cramér–Rao uncertainties, intensities, fitted
        probe with its uncertainties, the σ trace and every parameter used.

    Examples
    --------
    >>> from napari_grain3d import View, fit_atoms_2d
    >>> model = fit_atoms_2d(View(image, pixel_size=0.156), seed=1)  # doctest: +SKIP
    """
    return drive(iter_fit_atoms_2d(view, settings, **kwargs), progress)
