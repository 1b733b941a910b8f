"""Input validation and image preparation (high-pass, normalisation, masks).

The fit always works on the raw intensities (so that counting statistics stay
valid); the filtered image is for display and for finding starting positions.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

__all__ = [
    "validate_image", "validate_mask", "validate_pixel_size", "check_resolvable",
    "high_pass", "normalize", "estimate_noise_model", "contamination_mask",
]

# Carbon–carbon bond in graphene (Å); images must sample it.
_CC_BOND_A = 1.42


def validate_pixel_size(pixel_size) -> float:
    if pixel_size is None:
        raise ValueError(
            "pixel size is missing: pass the pixel size in Å per pixel "
            "(field of view in Å divided by the number of pixels).")
    try:
        p = float(pixel_size)
    except (TypeError, ValueError):
        raise ValueError(f"pixel size must be a number in Å per pixel, got {pixel_size!r}.")
    if not np.isfinite(p) or p <= 0:
        raise ValueError(
            f"pixel size must be a positive number of Å per pixel, got {pixel_size!r}.")
    return p


def validate_image(image) -> np.ndarray:
    """Return ``image`` as a float64 2D array or raise a ``ValueError`` saying why not."""
    arr = np.asarray(image)
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"image must be numeric, got dtype {arr.dtype}.")
    if arr.ndim != 2:
        if arr.ndim == 3 and arr.shape[-1] in (3, 4):
            hint = "it looks like an RGB(A) picture: load the raw detector image, or pick one channel"
        elif arr.ndim == 3:
            hint = "it looks like a stack: pick one frame (e.g. image[0]) or sum the frames"
        else:
            hint = "pass a single 2D image"
        raise ValueError(f"image must be 2D [row, col], got shape {arr.shape}; {hint}.")
    arr = arr.astype(np.float64, copy=True)
    finite = np.isfinite(arr)
    if not finite.any():
        raise ValueError("image has no finite pixels (all NaN/inf): nothing to fit.")
    vals = arr[finite]
    if np.ptp(vals) == 0:
        raise ValueError(
            f"image is constant ({vals[0]!r} everywhere): it carries no atomic contrast.")
    arr[~finite] = np.nan
    return arr


def validate_mask(mask, image: np.ndarray) -> np.ndarray | None:
    """Return a boolean mask (True = excluded) of ``image``'s shape, or None."""
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != image.shape:
        raise ValueError(
            f"mask has shape {m.shape} but the image has shape {image.shape}: "
            "draw or load the mask on the same image.")
    m = m.astype(bool)
    usable = ~m & np.isfinite(image)
    if not usable.any():
        raise ValueError(
            "the mask (together with NaN pixels) covers the whole image: "
            "nothing is left to fit; mask only the contaminated areas.")
    return m


def check_resolvable(shape, pixel_size: float) -> None:
    """Refuse images in which graphene's atoms cannot be told apart."""
    if pixel_size > _CC_BOND_A / 2:
        raise ValueError(
            f"pixel size {pixel_size:.3g} Å is too coarse to resolve carbon atoms "
            f"{_CC_BOND_A} Å apart (needs < {_CC_BOND_A / 2:.2f} Å/pixel); "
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
    """Scale valid pixels to zero median and unit robust spread (for display)."""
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
    """``"poisson"`` for non-negative integer counts, else ``"gaussian"``."""
    v = image[valid]
    if v.min() >= 0 and np.allclose(v, np.round(v)) and v.max() < 1e6:
        return "poisson"
    return "gaussian"


def contamination_mask(image, pixel_size: float, sigma_A: float = 3.0, n_mad: float = 5.0,
                       grow_A: float = 2.0, mask=None) -> np.ndarray:
    """Suggest a mask of bright contamination: where the image smoothed over
    ``sigma_A`` (Å) exceeds its median by ``n_mad`` robust spreads and by a
    fifth of the raw image's 5–95 % range, grown by ``grow_A``.  A starting point for the hand-drawn masks of the paper, not a
    replacement: look at it before fitting."""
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
    r = max(1, int(round(grow_A / p)))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    return ndi.binary_dilation(bright, structure=(xx**2 + yy**2) <= r * r)
