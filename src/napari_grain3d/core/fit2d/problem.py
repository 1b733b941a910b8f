"""The start of the 2D fit: a background guess and starting atoms from the
image's peaks (the objective itself is :class:`~napari_grain3d.core.image_model.ImageModel`)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi
from scipy.spatial import cKDTree

from ..image_model import ImageModel


def _background_guess(prob: ImageModel) -> float:
    sm = ndi.uniform_filter(np.where(prob.valid, prob.data, np.nan), 3, mode="nearest")
    vals = sm[prob.valid & np.isfinite(sm)]
    return float(np.percentile(vals, 2)) if vals.size else 0.0


def _find_peaks(prob: ImageModel, image, min_sep_A=1.0, smooth_A=0.3):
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


def _peak_start(prob: ImageModel, table):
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
