"""The objective of the 2D fit (data, noise model, image model, loss) and the start."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy import ndimage as ndi
from scipy.spatial import cKDTree

from ..prepare import estimate_noise_model, high_pass
from ..probe import FootprintTable, footprint_table
from ..simulate import render
from ..types import Aberrations, ProbeParams, View
from .settings import FitSettings


class _Problem:
    """Data, noise model and the image model for one view, in pixel units."""

    def __init__(self, view: View, settings: FitSettings):
        self.view = view
        self.s = settings
        self.P = view.pixel_size
        valid = view.valid
        self.valid = valid
        image = view.image
        noise = settings.noise
        if settings.high_pass_A:
            image = high_pass(image, view.pixel_size, settings.high_pass_A, mask=view.mask)
            if noise == "poisson":
                raise ValueError("a high-pass filtered image has no counting statistics: "
                                 "use noise='gaussian' (or 'auto') with high_pass_A")
            noise = "gaussian"
        self.data = np.where(valid, image, 0.0)
        if noise == "auto":
            noise = estimate_noise_model(view.image, valid)
        self.noise = noise
        self.poisson = noise == "poisson"
        if self.poisson and view.image[valid].min() < 0:
            raise ValueError("noise='poisson' needs non-negative counts; use noise='gaussian' "
                             "for background-subtracted or filtered images.")
        self.n_valid = int(valid.sum())
        self.C30 = settings.probe.aberrations.C30
        self._cache = None

    # probe parameter vector ↔ ProbeParams
    def probe_vector(self, probe: ProbeParams) -> np.ndarray:
        return np.r_[probe.aberrations.to_vector(), probe.source_sigma_A]

    def probe_from(self, v) -> ProbeParams:
        return replace(self.s.probe, aberrations=Aberrations.from_vector(v[:7], self.C30),
                       source_sigma_A=float(max(v[7], 0.0)))

    def table(self, v, derivatives=False) -> FootprintTable:
        key = (tuple(np.round(v, 12)), derivatives)
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        if self._cache is not None and derivatives is False and self._cache[0][0] == key[0]:
            return self._cache[1]
        t = footprint_table(self.probe_from(v), self.P, self.s.radius_A, self.s.oversample,
                            derivatives=derivatives)
        self._cache = (key, t)
        return t

    def model(self, pos, amp, bg, table):
        return render(self.data.shape, pos, amp, table, bg)

    def loss(self, model, grad=False):
        d, v = self.data, self.valid
        if self.poisson:
            m = np.maximum(model, 1e-9)
            with np.errstate(divide="ignore", invalid="ignore"):
                term = np.where(d > 0, d * np.log(d / m), 0.0) - (d - m)
            L = 2.0 * float(np.sum(term[v]))
            if grad:
                g = np.where(v, 2.0 * (1.0 - d / m), 0.0)
                # below the floor the deviance is flat; push the model up again
                g = np.where(model < 1e-9, -2.0 * d / 1e-9, g) * v
                return L, g
            return L
        r = np.where(v, model - d, 0.0)
        L = float(np.sum(r * r))
        return (L, 2.0 * r) if grad else L

    def inv_var(self, model, pos=None, amp=None):
        """Inverse noise variance per pixel (0 where masked)."""
        if self.poisson:
            return np.where(self.valid, 1.0 / np.maximum(model, 1e-6), 0.0)
        r = np.where(self.valid, model - self.data, 0.0)
        n_par = 3 * (0 if pos is None else len(pos)) + 1
        var = float(np.sum(r * r)) / max(self.n_valid - n_par, 1)
        return np.where(self.valid, 1.0 / max(var, 1e-30), 0.0)


# --------------------------------------------------------------------------
# initialisation


def _background_guess(prob: _Problem) -> float:
    sm = ndi.uniform_filter(np.where(prob.valid, prob.data, np.nan), 3, mode="nearest")
    vals = sm[prob.valid & np.isfinite(sm)]
    return float(np.percentile(vals, 2)) if vals.size else 0.0


def _find_peaks(prob: _Problem, image, min_sep_A=1.0, smooth_A=0.3):
    """Local maxima of a lightly smoothed image, at least ``min_sep_A`` apart
    (the higher one kept), on valid pixels; returns (rows, cols, values)."""
    from skimage.feature import peak_local_max

    sm = ndi.gaussian_filter(np.where(prob.valid, image, 0.0), smooth_A / prob.P)
    norm = ndi.gaussian_filter(prob.valid.astype(float), smooth_A / prob.P)
    with np.errstate(invalid="ignore", divide="ignore"):
        sm = np.where(norm > 0.5, sm / norm, 0.0)
    pk = peak_local_max(sm, min_distance=max(1, int(round(0.4 / prob.P))),
                        threshold_abs=0.0, exclude_border=False)
    pk = pk[prob.valid[pk[:, 0], pk[:, 1]]]
    vals = sm[pk[:, 0], pk[:, 1]]
    order = np.argsort(-vals)
    pk, vals = pk[order], vals[order]
    keep = np.ones(len(pk), bool)
    if len(pk):
        tree = cKDTree(pk)
        for i in range(len(pk)):
            if keep[i]:
                for j in tree.query_ball_point(pk[i], min_sep_A / prob.P):
                    if j > i:
                        keep[j] = False
    return pk[keep, 0], pk[keep, 1], vals[keep]


def _peak_start(prob: _Problem, table):
    bg = _background_guess(prob)
    rows, cols, vals = _find_peaks(prob, prob.data - bg)
    if len(vals) == 0:
        return np.zeros((0, 2)), np.zeros(0), bg
    typical = np.median(vals[vals >= np.median(vals)])
    keep = vals > 0.35 * typical
    pos = np.c_[cols[keep], rows[keep]].astype(float)
    # peak height / footprint peak overestimates (neighbours overlap): scale down
    amp = np.full(len(pos), 0.7 * typical / table.peak)
    return pos, amp, bg
