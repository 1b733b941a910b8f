"""The paper's stochastic loop, faithfully (full re-simulation at every trial).

Notes on :func:`iter_fit_atoms_2d_paper`
----------------------------------------
Empty start, one random trial per step, full re-simulation of the image and the
squared error σ at every trial (Gaussian noise model, whatever the settings
say), accepted only if σ decreases; every ``aberration_every`` steps one
stochastic trial of the imaging parameters (aberrations, source size,
intensity scale, background) instead of a structure trial.  Stops at
``max_steps``, after ``max_time_s`` or when σ reaches ``target_sigma``.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from ..prepare import check_resolvable
from ..progress import Progress, drive
from ..types import FitTrace, View
from .aberration import _probe_steps
from .driver import _finish, _settings
from ..image_model import ImageModel
from .problem import _background_guess
from .settings import N_PROBE, FitSettings


def _imaging_trial(rng, steps, pvec, scale, bg):
    """One stochastic trial of the imaging parameters: an aberration or the
    source size, the intensity scale, or the background."""
    i = rng.integers(N_PROBE + 2)
    pv, sc, b = pvec.copy(), scale, bg
    if i < N_PROBE:
        pv[i] += steps[i] * rng.normal()
        pv[7] = max(pv[7], 0.0)
    elif i == N_PROBE:
        sc *= math.exp(0.05 * rng.normal())
    else:
        b += 0.05 * max(abs(bg), 1.0) * rng.normal()
    return pv, sc, b


def _structure_trial(rng, pos, W, H, r_cut, r_nbr):
    """The paper's structure trial: a uniform point moves the nearest atom
    there (within ``r_cut``) or is a new atom; two atoms closer than
    ``r_nbr`` merge at their midpoint (pixels)."""
    xy = np.array([rng.uniform(-0.5, W - 0.5), rng.uniform(-0.5, H - 0.5)])
    if not len(pos):
        return xy[None]
    trial = pos.copy()
    d = np.hypot(*(pos - xy).T)
    j = int(np.argmin(d))
    if d[j] <= r_cut:
        trial[j] = xy
        moved = j
    else:
        trial = np.vstack([trial, xy])
        moved = len(trial) - 1
    dn = np.hypot(*(trial - trial[moved]).T)
    dn[moved] = np.inf
    k = int(np.argmin(dn))
    if dn[k] < r_nbr:
        mid = (trial[k] + trial[moved]) / 2
        trial = np.vstack([np.delete(trial, [k, moved], axis=0), mid])
    return trial


def iter_fit_atoms_2d_paper(view: View, settings: FitSettings | None = None,
                            max_steps: int = 100_000, max_time_s: float = 600.0,
                            target_sigma: float | None = None, aberration_every: int = 50,
                            record_every: int = 100, **kwargs):
    """The paper's loop (see the module notes): generator form of :func:`fit_atoms_2d_paper`.

    Parameters
    ----------
    view : View
        The image, its pixel size in Å and an optional mask.
    settings : FitSettings, optional
        ``FitSettings()`` if None; the noise model is always Gaussian.
    max_steps, aberration_every, record_every : int, optional
        Steps at most; steps between imaging trials; steps between recorded states.
    max_time_s, target_sigma : float, optional
        Stop after this wall time (s), or once σ ≤ `target_sigma` (None: never).
    **kwargs
        :class:`FitSettings` fields that override those of `settings`.

    Yields
    ------
    Progress
        At the start, every `record_every` steps and at the end.

    Returns
    -------
    Model2D
        The model (``params["mode"] == "paper"``), with the steps done.
    """
    s = _settings(settings, kwargs)
    s = replace(s, noise="gaussian")             # the paper's σ = Σ (I_exp − I_sim)²
    check_resolvable(view.shape, view.pixel_size)
    t0 = time.perf_counter()
    rng = np.random.default_rng(s.seed)
    prob = ImageModel(view, s)
    trace = FitTrace()
    pvec = prob.probe_vector(s.probe)
    table = prob.table(pvec)
    bg = _background_guess(prob)
    scale = (np.percentile(prob.data[prob.valid], 99.5) - bg) / table.peak * 0.7
    pos = np.zeros((0, 2))
    H, W = prob.data.shape
    r_cut, r_nbr = s.r_cut_A / prob.P, s.r_nbr_A / prob.P

    def sim(p, sc, b, pv):
        return prob.loss(prob.model(p, np.full(len(p), sc), b, prob.table(pv)))

    sigma = sim(pos, scale, bg, pvec)
    trace.record(0, sigma, "init", 0, 0.0)
    yield Progress("init", 0, sigma, 0, 0.0)
    steps = _probe_steps(s.probe)
    step = 0
    for step in range(1, max_steps + 1):
        if step % aberration_every == 0:
            phase = "aberration"
            pv, sc, b = _imaging_trial(rng, steps, pvec, scale, bg)
            new = sim(pos, sc, b, pv)
            if new < sigma:
                sigma, pvec, scale, bg = new, pv, sc, b
        else:
            phase = "structure"
            trial = _structure_trial(rng, pos, W, H, r_cut, r_nbr)
            new = sim(trial, scale, bg, pvec)
            if new < sigma:
                sigma, pos = new, trial
        if step % record_every == 0:
            trace.record(step, sigma, phase, len(pos), time.perf_counter() - t0)
            yield Progress(phase, step, sigma, len(pos), step / max_steps)
        if time.perf_counter() - t0 > max_time_s or (target_sigma is not None and sigma <= target_sigma):
            break
    trace.record(step, sigma, "structure", len(pos), time.perf_counter() - t0)
    amp = np.full(len(pos), scale)
    model = _finish(prob, s, pos, amp, bg, pvec, False, trace, t0, mode="paper")
    model.params.update(max_steps=max_steps, max_time_s=max_time_s, steps_done=step,
                        target_sigma=target_sigma, aberration_every=aberration_every)
    yield Progress("done", step, model.sigma, model.n_atoms, 1.0)
    return model


def fit_atoms_2d_paper(view: View, settings: FitSettings | None = None, progress=None, **kw):
    """Run :func:`iter_fit_atoms_2d_paper` to the end and return its Model2D.

    Parameters
    ----------
    view : View
        The image, its pixel size in Å and an optional mask.
    settings : FitSettings, optional
        ``FitSettings()`` if None; the noise model is always Gaussian.
    progress : callable, optional
        Called with each :class:`Progress` as the fit runs.
    **kw
        The keyword arguments of :func:`iter_fit_atoms_2d_paper` (``max_steps``,
        ``max_time_s``, ``target_sigma``, ``aberration_every``,
        ``record_every``) and :class:`FitSettings` fields overriding `settings`.

    Returns
    -------
    Model2D
        Positions in Å with Cramér–Rao uncertainties, intensities, the probe
        (not refined by a gradient), the σ trace and every parameter used.
    """
    return drive(iter_fit_atoms_2d_paper(view, settings, **kw), progress)
