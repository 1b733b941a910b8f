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
from .structure import _drop_outside, _structure_round


def _settings(settings, kwargs):
    s = settings or FitSettings()
    return replace(s, **kwargs) if kwargs else s


def iter_fit_atoms_2d(view: View, settings: FitSettings | None = None, **kwargs):
    """Generator form of :func:`fit_atoms_2d`: yields :class:`Progress`, returns the model."""
    with blas_one_thread():
        return (yield from _iter_fit(view, settings, **kwargs))


def _iter_fit(view, settings, **kwargs):
    s = _settings(settings, kwargs)
    if not isinstance(view, View):
        raise TypeError("view must be a napari_grain3d View (image, pixel size, mask)")
    check_resolvable(view.shape, view.pixel_size)
    t0 = time.perf_counter()
    rng = np.random.default_rng(s.seed)
    prob = ImageModel(view, s)
    trace = FitTrace()
    moves = {}                 # accepted structure moves, summed over the rounds
    step = 0
    pvec = prob.probe_vector(s.probe)
    table = prob.table(pvec)
    Zval = 6.0

    def zg(n):
        return np.full(n, Zval ** s.gamma)

    # 1. start
    if isinstance(s.init, str) and s.init == "peaks":
        pos, amp, bg = _peak_start(prob, table)
    elif isinstance(s.init, str) and s.init == "empty":
        pos, amp, bg = np.zeros((0, 2)), np.zeros(0), _background_guess(prob)
    elif isinstance(s.init, str):
        raise ValueError(f"init must be 'peaks', 'empty' or an (N, 2) array, got {s.init!r}")
    else:
        pos = np.asarray(s.init, float).reshape(-1, 2) / prob.P
        bg = _background_guess(prob)
        sm = ndi.gaussian_filter(prob.data - bg, 0.3 / prob.P)
        H, W = prob.data.shape
        ri = np.clip(np.round(pos[:, 1]).astype(int), 0, H - 1)
        ci = np.clip(np.round(pos[:, 0]).astype(int), 0, W - 1)
        amp = np.maximum(0.7 * sm[ri, ci] / table.peak, 1e-3)
    default_amp = (np.percentile(prob.data[prob.valid], 99.5) - bg) / table.peak * 0.7
    sigma = prob.loss(prob.model(pos, amp, bg, table))
    trace.record(step, sigma, "init", len(pos), time.perf_counter() - t0)
    yield Progress("init", step, sigma, len(pos), 0.0, f"{len(pos)} starting atoms")

    with_probe = s.fit_aberrations or s.fit_source_size
    free = np.r_[np.full(7, s.fit_aberrations), s.fit_source_size].astype(bool)

    def refine(probe_too, maxiter, fraction):
        nonlocal pos, amp, bg, pvec, step
        gen = _iter_refine(prob, pos, amp, bg, pvec, with_probe=probe_too,
                           per_atom=s.per_atom_intensity, Zg=zg(len(pos)), maxiter=maxiter,
                           free_probe=free)
        while True:
            try:
                L = next(gen)
            except StopIteration as stop:
                pos, amp, bg, pvec, L, _ = stop.value
                return L
            step += 1
            trace.record(step, L, "refine", len(pos), time.perf_counter() - t0)
            yield Progress("refine", step, L, len(pos), fraction)

    if len(pos):
        yield from refine(False, 4, 0.05)

    for rnd in range(s.max_rounds):
        # 2. stochastic structure
        table = prob.table(pvec)
        gen = _structure_round(prob, table, pos, amp, bg, rng, s.uniform_trials, default_amp)
        while True:
            try:
                st = next(gen)
            except StopIteration as stop:
                st = stop.value
                break
            step += 1
            trace.record(step, st.sigma, "structure", len(st.pos), time.perf_counter() - t0)
            yield Progress("structure", step, st.sigma, len(st.pos), (rnd + 0.3) / s.max_rounds)
        n_changed = st.changed_in_field
        for k_, n_ in st.accepted.items():
            moves[k_] = moves.get(k_, 0) + n_
        pos, amp = st.arrays()
        pos, amp = _drop_outside(prob, pos, amp)
        if len(pos) == 0:
            break
        # 3. stochastic aberrations, once, on a structure refined for the current probe
        if with_probe and rnd == 0 and s.aberration_trials:
            yield from refine(False, 3, 0.3 / s.max_rounds)
            gen = _aberration_round(prob, pos, amp, bg, pvec, rng, s.aberration_trials,
                                    s.fit_source_size, s.fit_aberrations)
            while True:
                try:
                    sig_ab = next(gen)
                except StopIteration as stop:
                    pvec, amp, bg, sigma, _ = stop.value
                    break
                step += 10
                trace.record(step, sig_ab, "aberration", len(pos), time.perf_counter() - t0)
                yield Progress("aberration", step, sig_ab, len(pos), (rnd + 0.5) / s.max_rounds)
        # 4. joint refinement
        sigma = yield from refine(with_probe, s.refine_maxiter, (rnd + 0.8) / s.max_rounds)
        pos, amp = _drop_outside(prob, pos, amp)
        yield Progress("refine", step, sigma, len(pos), (rnd + 1) / s.max_rounds,
                       f"round {rnd + 1}: {n_changed} atoms added/removed/merged in the field")
        if rnd >= 1 and n_changed <= max(2, 0.002 * len(pos)):
            break

    # 5. the mirrored branch of the even aberrations (C10, C12 → −C10, −C12)
    # images almost alike; refine it too and say how well the data decide
    branch = {}
    if with_probe and s.fit_aberrations and len(pos):
        # both branches get the same refinement (the same number of steps: the
        # edge atoms' sweeps gain tens of units over steps that are converged
        # for the rest), so only the branch differs -- unless the mirrored one,
        # refined, is still far worse than this one as it stands
        kw = dict(with_probe=True, per_atom=s.per_atom_intensity, Zg=zg(len(pos)),
                  maxiter=BRANCH_REFINE_STEPS, free_probe=free, stop_early=False)
        alt = _refine(prob, pos, amp, bg, _mirror_branch(pvec, s.probe), **kw)
        L_now = prob.loss(prob.model(pos, amp, bg, prob.table(pvec)))
        if alt[4] - L_now > BRANCH_CLEAR_DEVIANCE:
            here = (pos, amp, bg, pvec, L_now, 0)
        else:
            here = _refine(prob, pos, amp, bg, pvec, **kw)
        step += here[5] + alt[5]
        L_here = here[4]
        best, other = (alt, here) if alt[4] < here[4] else (here, alt)
        pos, amp, bg, pvec = best[:4]
        delta = abs(alt[4] - L_here)
        # a binary choice between two modes: with equal prior odds the data
        # favour the better one by exp(Δ/2); only Δ > BRANCH_DECISIVE_DEVIANCE
        # (odds ~150:1) counts as determined, as fits differing only in the
        # poorly seen atoms at the field edge already move Δ by ~5
        branch = {"even_aberration_sign_delta_deviance": float(delta),
                  "even_aberration_sign_determined": bool(delta > BRANCH_DECISIVE_DEVIANCE),
                  "even_aberration_other_branch_A": dict(zip(("C10", "C12a", "C12b"),
                                                             map(float, other[3][:3]))),
                  "even_aberration_other_branch_probe": dict(zip(PROBE_PARAM_KEYS,
                                                                 map(float, other[3])))}
        trace.record(step, min(alt[4], L_here), "refine", len(pos), time.perf_counter() - t0)
        yield Progress("refine", step, min(alt[4], L_here), len(pos), 0.98,
                       f"mirrored even-aberration branch: Δdeviance {delta:.1f}")
    model = _finish(prob, s, pos, amp, bg, pvec, with_probe, trace, t0, mode="default")
    model.params.update(branch)
    model.params["structure_moves"] = moves
    if branch and not branch["even_aberration_sign_determined"] and model.aberration_uncertainty:
        # two modes the data cannot tell apart: the uncertainty of every probe
        # parameter spans both (within-branch sd and half the distance, in
        # quadrature) -- in the mirrored branch the fixed C30 is compensated
        # only approximately, so the source size and the odd aberrations shift too
        unc = model.aberration_uncertainty
        model.params["even_aberration_sd_within_branch_A"] = {
            k: unc[k] for k in PROBE_PARAM_KEYS if k in unc}
        for k, other in branch["even_aberration_other_branch_probe"].items():
            if k not in unc:
                continue
            i = PROBE_PARAM_KEYS.index(k)
            half = 0.5 * abs(float(pvec[i]) - other)
            unc[k] = float(np.hypot(unc[k], half))
    yield Progress("done", step, model.sigma, model.n_atoms, 1.0)
    return model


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


def fit_atoms_2d(view: View, settings: FitSettings | None = None, progress=None, **kwargs):
    """Fit atoms (and the probe) to one view.

    Parameters
    ----------
    view : :class:`View` (image, pixel size in Å, optional mask).
    settings : :class:`FitSettings`; keyword arguments override its fields.
    progress : optional callable receiving each :class:`Progress`.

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
