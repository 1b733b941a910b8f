"""Input validation and image preparation (high-pass, normalisation, masks).

The fit always works on the raw intensities (so that counting statistics stay
valid); the filtered image is for display and for finding starting positions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi

from .types import View

__all__ = [
    "validate_image", "validate_mask", "validate_pixel_size", "check_resolvable",
    "high_pass", "normalize", "estimate_noise_model", "contamination_mask",
    "slow_background", "Preparation", "prepare_view",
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
                       grow_A: float = 2.0, mask=None, min_area_A2: float = 20.0) -> np.ndarray:
    """Suggest a mask of bright contamination.

    Pixels where the image smoothed over ``sigma_A`` (Å) exceeds its median by
    ``n_mad`` robust spreads *and* by a fifth of the raw image's 5–95 % range;
    specks smaller than ``min_area_A2`` (Å²) are dropped, holes filled, and
    the rest grown by ``grow_A``.  A starting point for the hand-drawn masks
    of the paper, not a replacement: look at it before fitting.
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

    Returns the 2–98 % range of the image smoothed over ``sigma_A`` (Å, the
    lattice averages out) and of the lightly smoothed image (the atomic
    contrast), and their ratio.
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
# the preparation of one view before its fit: every decision, recorded

#: high-pass width (Å) used when a background must go (see ``prepare_view``)
AUTO_HIGH_PASS_A = 2.0
#: slow variation over atomic contrast above which counts count as having a background
SLOW_BACKGROUND_RATIO = 0.15


def _raw_counts(image, valid) -> tuple[bool, str]:
    """Whether the intensities look like raw detector counts, and if not, why."""
    v = image[valid]
    if estimate_noise_model(image, valid) != "poisson":
        return False, ("negative values" if v.min() < 0 else "not integers")
    # an 8- or 16-bit picture scaled for display clips at its top value (often
    # under the contamination, so look at every finite pixel, masked or not)
    allv = image[np.isfinite(image)]
    top = float(allv.max())
    if top in (255.0, 65535.0) and np.mean(allv == top) > 1e-3:
        return False, f"integers clipped at {top:g} (a display-scaled picture)"
    return True, ""


@dataclass
class Preparation:
    """A view made ready for its fit, and why it looks the way it does.

    Attributes
    ----------
    view : the :class:`View` to fit (pixel size used, mask used).
    settings : the :class:`FitSettings` to fit it with (``high_pass_A`` and
        ``noise`` decided).
    record : the decisions as plain JSON (``fit.json``'s ``"preparation"``).
    messages : one line per decision, for the terminal.
    """

    view: View
    settings: object
    record: dict
    messages: list

    @property
    def mask(self):
        return self.view.mask


def prepare_view(view: View, settings=None, *, axis_deg: float = 0.0,
                 pixel_size_from: str = "lattice", mask="auto",
                 background="auto") -> Preparation:
    """Decide, from the image itself, how to fit it; say and record why.

    Parameters
    ----------
    view : :class:`View` with the *nominal* pixel size, its tilt, and any
        mask the user gave (kept).
    settings : :class:`FitSettings` to start from (default: the defaults).
    axis_deg : tilt axis of this view (degrees, +x toward +y), so that the
        lattice measurement can undo the tilt's foreshortening.
    pixel_size_from : ``"lattice"`` (default) uses the pixel size measured on
        graphene's reciprocal lattice where the given one is more than 2 % off;
        ``"given"`` keeps the given one (the lattice is still measured and
        reported).
    mask : ``"auto"`` (default) adds the suggested contamination mask to the
        view's own mask; ``"none"`` uses only the view's own mask; a boolean
        array replaces it (true = excluded).
    background : ``"auto"`` (default): counts with no slow background are
        fitted raw (Poisson); anything else (non-count intensities, offsets,
        or a slow background) is fitted high-pass filtered at
        ``AUTO_HIGH_PASS_A`` with the Gaussian noise model.  ``"none"`` fits
        the raw image; a number is the high-pass width in Å.  An explicit
        ``settings.high_pass_A`` wins over ``"auto"``.

    Returns
    -------
    Preparation
    """
    from dataclasses import replace

    from .calibrate import choose_pixel_size, measure_lattice
    from .fit2d import FitSettings

    if not isinstance(view, View):
        raise TypeError("prepare_view needs a View (image, nominal pixel size, tilt)")
    s = settings or FitSettings()
    msgs, rec = [], {}
    name = view.name
    P0 = view.pixel_size
    check_resolvable(view.shape, P0)
    # 1. contamination (with the nominal pixel size: a few % do not matter here)
    user_mask = view.mask
    if isinstance(mask, str):
        if mask not in ("auto", "none"):
            raise ValueError(f"mask must be 'auto', 'none' or a boolean array, got {mask!r}")
        source = mask
    else:
        user_mask = validate_mask(mask, view.image)
        source = "given"
    auto = None
    if source == "auto":
        auto = contamination_mask(view.image, P0, mask=user_mask)
        if user_mask is not None:
            auto &= ~user_mask
    used = user_mask
    if auto is not None and auto.any():
        used = auto if used is None else (used | auto)
    if used is not None and not used.any():
        used = None
    finite = np.isfinite(view.image)
    n_auto = int(auto.sum()) if auto is not None else 0
    frac = float(used[finite].mean()) if used is not None else 0.0
    if used is not None and not (~used & finite).any():
        raise ValueError(f"{name}: the mask covers the whole image; use --mask none or a "
                         f"smaller mask")
    rec["mask"] = {"source": source, "masked_fraction": frac,
                   "n_masked_pixels": int(used.sum()) if used is not None else 0,
                   "n_auto_masked_pixels": n_auto,
                   "n_user_masked_pixels": int(user_mask.sum()) if user_mask is not None else 0}
    msgs.append(f"{name}: mask {source}: {100 * frac:.1f} % of the image masked"
                + (f" ({n_auto} px suggested as contamination)" if source == "auto" else ""))
    # 2. pixel size from graphene's lattice, the tilt's foreshortening undone
    try:
        cal = measure_lattice(view.image, P0, view.tilt_deg, axis_deg, mask=used)
    except ValueError as exc:
        from .calibrate import LatticeCalibration

        cal = LatticeCalibration(given_pixel_size_A=P0, message=f"no lattice measured: {exc}")
    P, why = choose_pixel_size(cal, pixel_size_from)
    rec["pixel_size"] = {"given_A": P0, "used_A": P, "from": why.split(" ")[0],
                         "requested": pixel_size_from, "reason": why,
                         "lattice": cal.to_dict()}
    msgs.append(f"{name}: pixel size {P:.5f} Å used, {P0:.5f} Å given: {why}")
    msgs.append(f"{name}: {cal.message}")
    if cal.ok and np.isfinite(cal.measured_compression):
        expect = float(np.cos(np.radians(view.tilt_deg)))
        rec["pixel_size"]["expected_compression"] = expect
        if abs(cal.measured_compression - expect) > 0.02:
            w = (f"{name}: the lattice looks compressed to {cal.measured_compression:.3f} "
                 f"across {(cal.measured_compression_axis_deg + 90) % 180:.0f}° where a "
                 f"{view.tilt_deg:g}° tilt gives {expect:.3f}: scan distortion or a tilt "
                 f"other than the nominal one (not corrected; one pixel size for both "
                 f"directions)")
            rec["pixel_size"]["warning"] = w
            msgs.append("warning: " + w)
    # 3. background and noise model
    valid = finite & (~used if used is not None else True)
    counts, why_not = _raw_counts(view.image, valid)
    slow = slow_background(view.image, P, mask=used)
    if s.high_pass_A:
        hp, why_bg = float(s.high_pass_A), "high-pass as requested"
    elif background == "none":
        hp, why_bg = None, "raw image as requested"
    elif background == "auto":
        if counts and slow["ratio"] < SLOW_BACKGROUND_RATIO:
            hp, why_bg = None, (f"raw counts, no slow background (slow range "
                                f"{100 * slow['ratio']:.0f} % of the atomic contrast)")
        else:
            hp = AUTO_HIGH_PASS_A
            why_bg = ("counts with a slow background (slow range "
                      f"{100 * slow['ratio']:.0f} % of the atomic contrast)" if counts else
                      f"intensities are not raw counts: {why_not}")
    else:
        try:
            hp = float(background)
        except (TypeError, ValueError):
            raise ValueError(f"background must be 'auto', 'none' or a high-pass width in Å, "
                             f"got {background!r}")
        why_bg = "high-pass as requested"
        if not hp > 0:
            hp, why_bg = None, "raw image as requested"
    noise = s.noise
    if hp:
        if noise == "poisson":
            raise ValueError(f"{name}: a high-pass filtered image has no counting statistics: "
                             f"use noise 'auto' or 'gaussian', or background 'none'")
        noise = "gaussian"
    elif noise == "auto":
        noise = "poisson" if counts else "gaussian"
    rec["background"] = {"high_pass_A": hp, "reason": why_bg, "counts": counts,
                         "slow_background": slow, "requested": background}
    rec["noise_model"] = noise
    msgs.append(f"{name}: " + (f"high-pass {hp:g} Å" if hp else "no background filter")
                + f" ({why_bg}); noise model {noise}")
    out_view = View(view.image, P, mask=used, tilt_deg=view.tilt_deg, name=view.name)
    return Preparation(out_view, replace(s, high_pass_A=hp, noise=noise), rec, msgs)
