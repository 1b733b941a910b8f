"""Image preparation (high-pass, normalisation, masks) and the resolvability check.

(The validators of images, masks and pixel sizes live beside ``View`` in
:mod:`~napari_grain3d.core.types`.)

The fit always works on the raw intensities (so that counting statistics stay
valid); the filtered image is for display and for finding starting positions.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage as ndi

from .constants import CC_BOND_A
from .types import validate_image, validate_mask, validate_pixel_size

__all__ = [
    "check_resolvable",
    "high_pass", "normalize", "estimate_noise_model", "contamination_mask",
    "slow_background", "anisotropy_transform", "resample_affine", "to_original_pixels",
]

def check_resolvable(shape, pixel_size: float) -> None:
    """Refuse images in which graphene's atoms cannot be told apart.

    Parameters
    ----------
    shape : tuple of int
        ``(rows, cols)`` of the image.
    pixel_size : float
        Pixel size in Å.

    Raises
    ------
    ValueError
        If the pixel size is coarser than half the C–C bond, or the image is
        smaller than 16 pixels or 5 Å per side.
    """
    if pixel_size > CC_BOND_A / 2:
        raise ValueError(
            f"pixel size {pixel_size:.3g} Å is too coarse to resolve carbon atoms "
            f"{CC_BOND_A} Å apart (needs < {CC_BOND_A / 2:.2f} Å/pixel); "
            "record at a higher magnification or check the pixel size.")
    fov = min(shape) * pixel_size
    if min(shape) < 16 or fov < 5.0:
        raise ValueError(
            f"image of {shape[0]}×{shape[1]} pixels ({fov:.3g} Å across) is too small "
            "to fit atoms: use at least 16 pixels and 5 Å per side.")


def _nan_gaussian(image, sigma_px, valid):
    w = valid.astype(float)
    num = ndi.gaussian_filter(np.where(valid, image, 0.0), sigma_px, mode="nearest")
    den = ndi.gaussian_filter(w, sigma_px, mode="nearest")
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / den


def high_pass(image, pixel_size: float, sigma_A: float = 8.0, mask=None) -> np.ndarray:
    """Remove intensity variations longer than ``sigma_A`` (Å).

    Subtracts a Gaussian-smoothed copy computed only from valid pixels (NaN
    and masked pixels are ignored and come back as NaN), so contamination
    edges do not bleed into the result.

    Parameters
    ----------
    image : (rows, cols) array_like
        The image (NaN = invalid).
    pixel_size : float
        Pixel size in Å.
    sigma_A : float, optional
        Standard deviation of the smoothing in Å.
    mask : (rows, cols) bool array_like, optional
        True for excluded pixels.

    Returns
    -------
    (rows, cols) ndarray
        The high-passed image, NaN at invalid pixels.
    """
    img = validate_image(image)
    p = validate_pixel_size(pixel_size)
    valid = np.isfinite(img)
    if mask is not None:
        valid &= ~validate_mask(mask, img)
    out = img - _nan_gaussian(img, sigma_A / p, valid)
    out[~valid] = np.nan
    return out


def normalize(image, mask=None) -> np.ndarray:
    """Scale valid pixels to zero median and unit robust spread (for display).

    Parameters
    ----------
    image : (rows, cols) array_like
        The image (NaN = invalid).
    mask : (rows, cols) bool array_like, optional
        True for excluded pixels.

    Returns
    -------
    (rows, cols) ndarray
        ``(image − median) / (1–99 % range)`` of the valid pixels, NaN at
        invalid ones.
    """
    img = validate_image(image)
    valid = np.isfinite(img)
    if mask is not None:
        valid &= ~validate_mask(mask, img)
    v = img[valid]
    med = np.median(v)
    spread = np.percentile(v, 99) - np.percentile(v, 1)
    out = (img - med) / (spread if spread > 0 else 1.0)
    out[~valid] = np.nan
    return out


def estimate_noise_model(image, valid) -> str:
    """The noise model the valid pixels suggest.

    Parameters
    ----------
    image : (rows, cols) ndarray
        The image.
    valid : (rows, cols) bool ndarray
        The pixels to look at.

    Returns
    -------
    {"poisson", "gaussian"}
        ``"poisson"`` for non-negative integer counts (below 10⁶), else
        ``"gaussian"``.
    """
    v = image[valid]
    if v.min() >= 0 and np.allclose(v, np.round(v)) and v.max() < 1e6:
        return "poisson"
    return "gaussian"


def contamination_mask(image, pixel_size: float, sigma_A: float = 3.0, n_mad: float = 5.0,
                       grow_A: float = 2.0, mask=None, min_area_A2: float = 20.0) -> np.ndarray:
    """Suggest a mask of bright contamination.

    Pixels where the image smoothed over ``sigma_A`` (Å) exceeds its median by
    ``n_mad`` robust spreads *and* by a fifth of the raw image's 5–95 % range;
    specks smaller than ``min_area_A2`` (Å²) are dropped, holes filled, and
    the rest grown by ``grow_A``.  A starting point for the hand-drawn masks
    of the paper, not a replacement: look at it before fitting.

    Parameters
    ----------
    image : (rows, cols) array_like
        The image (NaN = invalid).
    pixel_size : float
        Pixel size in Å.
    sigma_A : float, optional
        Standard deviation of the smoothing in Å.
    n_mad : float, optional
        Threshold in robust spreads (1.4826 MAD) above the median.
    grow_A : float, optional
        Dilation of the mask in Å.
    mask : (rows, cols) bool array_like, optional
        Pixels already excluded (True), ignored in the statistics.
    min_area_A2 : float, optional
        Bright specks smaller than this (Å²) are dropped.

    Returns
    -------
    (rows, cols) bool ndarray
        True on the suggested contamination.
    """
    img = validate_image(image)
    p = validate_pixel_size(pixel_size)
    valid = np.isfinite(img)
    if mask is not None:
        valid &= ~validate_mask(mask, img)
    sm = _nan_gaussian(img, sigma_A / p, valid)
    v = sm[valid & np.isfinite(sm)]
    med = np.median(v)
    mad = 1.4826 * np.median(np.abs(v - med))
    # a clean lattice smooths to nearly flat, so its spread alone would flag
    # every ripple: also require a fifth of the raw image's intensity range
    raw = img[valid]
    floor = 0.2 * (np.percentile(raw, 95) - np.percentile(raw, 5))
    bright = np.nan_to_num(sm, nan=med) > med + max(n_mad * mad, floor)
    lab, n = ndi.label(bright)
    if n:
        area = ndi.sum(bright, lab, np.arange(1, n + 1)) * p * p
        bright = np.isin(lab, 1 + np.flatnonzero(area >= min_area_A2))
    bright = ndi.binary_fill_holes(bright)
    r = max(1, int(round(grow_A / p)))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    return ndi.binary_dilation(bright, structure=(xx**2 + yy**2) <= r * r)


def slow_background(image, pixel_size: float, mask=None, sigma_A: float = 5.0) -> dict:
    """How much the image varies over lengths much longer than the lattice.

    Parameters
    ----------
    image : (rows, cols) array_like
        The image (NaN = invalid).
    pixel_size : float
        Pixel size in Å.
    mask : (rows, cols) bool array_like, optional
        True for excluded pixels.
    sigma_A : float, optional
        Smoothing over which the lattice averages out, Å.

    Returns
    -------
    dict
        ``slow_range``, the 2–98 % range of the image smoothed over
        ``sigma_A``; ``atomic_contrast``, that of the lightly (0.3 Å)
        smoothed image; their ``ratio``; and ``sigma_A``.
    """
    img = validate_image(image)
    p = validate_pixel_size(pixel_size)
    valid = np.isfinite(img)
    if mask is not None:
        valid &= ~validate_mask(mask, img)
    # normalised convolution with nothing outside the field: replicating the
    # edge rows (mode "nearest") would make a lattice edge look like background
    w = ndi.gaussian_filter(valid.astype(float), sigma_A / p, mode="constant")
    with np.errstate(invalid="ignore", divide="ignore"):
        sm = ndi.gaussian_filter(np.where(valid, img, 0.0), sigma_A / p, mode="constant") / w
    sm = sm[valid]
    fine = _nan_gaussian(img, 0.3 / p, valid)[valid]
    slow = float(np.percentile(sm, 98) - np.percentile(sm, 2))
    contrast = float(np.percentile(fine, 98) - np.percentile(fine, 2))
    return {"slow_range": slow, "atomic_contrast": contrast,
            "ratio": slow / contrast if contrast > 0 else float("inf"), "sigma_A": sigma_A}


# --------------------------------------------------------------------------
# lattice anisotropy (scan distortion, or a tilt other than the nominal one)

#: relative anisotropy of the lattice, beyond the tilt's foreshortening, above
#: which :func:`~napari_grain3d.core.preparation.prepare_view` resamples the image (and above 3 standard errors)
ANISOTROPY_THRESHOLD = 0.02


def _sqrtm_spd(A):
    lam, vec = np.linalg.eigh(np.asarray(A, float))
    return (vec * np.sqrt(np.clip(lam, 0, None))) @ vec.T


def anisotropy_transform(metric_px, tilt_deg: float = 0.0, axis_deg: float = 0.0):
    """The symmetric 2×2 ``T`` (det 1, (x, y) order) that takes pixel vectors of
    an image whose lattice has metric ``metric_px`` (see
    :class:`~napari_grain3d.core.calibrate.LatticeCalibration`) to a grid on
    which the lattice shows only the tilt's foreshortening (isotropic at no
    tilt): ``p' = T p``.  Solves ``T G Tᵀ ∝ M Mᵀ`` (``M`` the foreshortening).

    Parameters
    ----------
    metric_px : (2, 2) array_like
        The lattice's metric ``G`` in pixels, (x, y) order.
    tilt_deg : float, optional
        The view's tilt in degrees.
    axis_deg : float, optional
        Tilt-axis angle in degrees, +x toward +y.

    Returns
    -------
    (2, 2) ndarray
        The symmetric ``T`` with determinant 1.
    """
    from .calibrate import _foreshortening

    G = np.asarray(metric_px, float)
    M = _foreshortening(tilt_deg, axis_deg)
    E = M @ M.T
    Gh = _sqrtm_spd(G)
    Ghi = np.linalg.inv(Gh)
    T = Ghi @ _sqrtm_spd(Gh @ E @ Gh) @ Ghi
    T = 0.5 * (T + T.T)
    return T / math.sqrt(np.linalg.det(T))


def _centre(shape):
    return np.array([(shape[1] - 1) / 2.0, (shape[0] - 1) / 2.0])


def _resampled_shape(shape, T):
    """The smallest grid that holds the whole field after ``T`` (about the centre)."""
    c = _centre(shape)
    corners = np.array([[-0.5, -0.5], [shape[1] - 0.5, -0.5], [-0.5, shape[0] - 0.5],
                        [shape[1] - 0.5, shape[0] - 0.5]]) - c
    ext = np.abs(corners @ np.asarray(T, float).T).max(axis=0)        # half-widths (x, y)
    return int(math.ceil(2 * ext[1] - 1e-6)), int(math.ceil(2 * ext[0] - 1e-6))


def resample_affine(image, mask, T, order: int = 3, shape=None):
    """Resample ``image`` (NaN = invalid) and ``mask`` (True = excluded, or None) onto the
    grid ``p' = T (p − c) + c'`` (pixels, (col, row); ``c`` and ``c'`` the centres
    of the given and of the new field, whose ``shape`` is by default just large
    enough to hold the whole given field).  Pixels whose interpolation reaches
    outside the field or into NaN pixels come back NaN; those reaching into
    masked pixels come back masked, and the mask covers the NaN pixels too.
    A non-negative image stays non-negative (the spline's undershoot is clipped).

    Parameters
    ----------
    image : (rows, cols) array_like
        The image, NaN at invalid pixels.
    mask : (rows, cols) bool array_like or None
        True for excluded pixels.
    T : (2, 2) array_like
        The map in pixels, (x, y) order.
    order : int, optional
        Spline order of the image's interpolation.
    shape : tuple of int, optional
        ``(rows, cols)`` of the new grid.

    Returns
    -------
    image : ndarray
        The resampled image (NaN where invalid).
    mask : bool ndarray
        The resampled mask, covering the NaN pixels too.
    c, c2 : (2,) ndarray
        ``c`` and ``c'``, the ``(col, row)`` centres of the given and the new
        grid.
    """
    img = np.asarray(image, float)
    shape = tuple(shape) if shape is not None else _resampled_shape(img.shape, T)
    c, c2 = _centre(img.shape), _centre(shape)
    Ti = np.linalg.inv(np.asarray(T, float))
    S = np.array([[0.0, 1.0], [1.0, 0.0]])            # (x, y) ↔ (row, col)
    A = S @ Ti @ S
    off = c[::-1] - A @ c2[::-1]
    finite = np.isfinite(img)
    fill = np.where(finite, img, np.mean(img[finite]))
    kw = dict(output_shape=shape, offset=off)
    out = ndi.affine_transform(fill, A, order=order, mode="nearest", prefilter=True, **kw)
    ok = ndi.affine_transform(finite.astype(float), A, order=1, mode="constant", cval=0.0,
                              **kw)
    if fill.min() >= 0:
        # the spline overshoots next to sharp peaks: no negative counts from it
        np.clip(out, 0.0, None, out=out)
    out[ok < 0.999] = np.nan
    new_mask = None
    if mask is not None:
        m = ndi.affine_transform(np.asarray(mask, float), A, order=1, mode="constant",
                                 cval=0.0, **kw)
        new_mask = m > 1e-3
    else:
        new_mask = np.zeros(shape, bool)
    # the corners outside the given field are excluded too (not only NaN), so
    # that the mask alone says which pixels of the new grid carry data
    new_mask |= ~np.isfinite(out)
    return out, new_mask, c, c2


def to_original_pixels(positions_A, pixel_size: float, record: dict) -> np.ndarray:
    """Positions of a fit of a prepared view → pixels of the image as given.

    Undoes the anisotropy correction recorded in ``record``; without a
    correction this is ``positions_A / pixel_size``.

    Parameters
    ----------
    positions_A : (N, 2) array_like
        ``(x, y)`` in Å of the fit (``atoms.csv``).
    pixel_size : float
        The prepared view's pixel size in Å.
    record : dict or None
        ``Preparation.record`` or ``fit.json["preparation"]``.

    Returns
    -------
    (N, 2) ndarray
        ``(col, row)`` pixels of the image as given.
    """
    px = np.asarray(positions_A, float).reshape(-1, 2) / float(pixel_size)
    a = (record or {}).get("anisotropy") or {}
    if not a.get("corrected"):
        return px
    T = np.asarray(a["matrix_xy"], float)
    c = np.asarray(a["centre_px"], float)
    c2 = np.asarray(a["corrected_centre_px"], float)
    return (px - c2) @ np.linalg.inv(T).T + c


# --------------------------------------------------------------------------
# the preparation of one view before its fit: every decision, recorded
