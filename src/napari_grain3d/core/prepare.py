"""Input validation and image preparation (high-pass, normalisation, masks).

The fit always works on the raw intensities (so that counting statistics stay
valid); the filtered image is for display and for finding starting positions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi

from .types import View

__all__ = [
    "validate_image", "validate_mask", "validate_pixel_size", "check_resolvable",
    "high_pass", "normalize", "estimate_noise_model", "contamination_mask",
    "slow_background", "Preparation", "prepare_view", "anisotropy_transform",
    "resample_affine", "to_original_pixels", "AUTO_HIGH_PASS_A",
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
        raise ValueError("image has no finite pixels (all NaN/inf): nothing to fit; check "
                         "the export (NaN marks masked pixels) and pass the recorded image.")
    vals = arr[finite]
    if np.ptp(vals) == 0:
        n_bad = int(arr.size - vals.size)
        if n_bad:
            kinds = "/".join(k for k, m in (("+inf", np.isposinf(arr)), ("-inf", np.isneginf(arr)),
                                            ("NaN", np.isnan(arr))) if m.any())
            raise ValueError(
                f"image has {n_bad} non-finite pixels ({kinds}) and all its finite pixels "
                f"are {float(vals[0]):g}: no atomic contrast is left; check the export "
                f"(saturated or overflowed pixels?) and pass the raw detector image.")
        raise ValueError(
            f"image is constant ({float(vals[0]):g} everywhere): it carries no atomic "
            f"contrast; pass the recorded image (not a blank or dark frame).")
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
# lattice anisotropy (scan distortion, or a tilt other than the nominal one)

#: relative anisotropy of the lattice, beyond the tilt's foreshortening, above
#: which ``prepare_view`` resamples the image (and above 3 standard errors)
ANISOTROPY_THRESHOLD = 0.02


def _sqrtm_spd(A):
    lam, vec = np.linalg.eigh(np.asarray(A, float))
    return (vec * np.sqrt(np.clip(lam, 0, None))) @ vec.T


def anisotropy_transform(metric_px, tilt_deg: float = 0.0, axis_deg: float = 0.0):
    """The symmetric 2×2 ``T`` (det 1, (x, y) order) that takes pixel vectors of
    an image whose lattice has metric ``metric_px`` (see
    :class:`~napari_grain3d.core.calibrate.LatticeCalibration`) to a grid on
    which the lattice shows only the tilt's foreshortening (isotropic at no
    tilt): ``p' = T p``.  Solves ``T G Tᵀ ∝ M Mᵀ`` (``M`` the foreshortening)."""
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
    Returns ``(image, mask, c, c')``."""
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
    """(N, 2) ``(x, y)`` Å of a fit of a prepared view (``atoms.csv``) → ``(col,
    row)`` pixels of the image as given, undoing the anisotropy correction
    recorded in ``record`` (``Preparation.record`` or ``fit.json["preparation"]``);
    without a correction this is ``positions_A / pixel_size``."""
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

#: high-pass width (Å) used when a background must go (see ``prepare_view``).
#: As narrow as keeps the lattice: the filter takes exp(−2π²σ²/d²) of the
#: honeycomb's first order (d = 2.13 Å), 6 % at 0.8 Å (2 Å: 0 %), and more of
#: what is not atoms (probe tails over the neighbours, contamination at a few Å).
#: Measured on the 6 nm AICrystallographer image, AtomNet's atoms found within
#: 0.5 Å (seed 0): 93.6 % at 2 Å, 94.1 % at 1.5, 94.9 % at 1.2, 94.8 % at 1.0,
#: 95.2 % at 0.9, 96.1 % at 0.8 (96.0 % seed 1), 96.8 % at 0.7; extra 2.7 %.
#: On abTEM held-out views made non-count with a slow background, 0.8 Å and
#: 2 Å gave the same recall and relative deviation (validation/README.md).
AUTO_HIGH_PASS_A = 0.8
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
                 background="auto", anisotropy: str = "off") -> Preparation:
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
    anisotropy : ``"auto"``: when the lattice, beyond the tilt's
        foreshortening, is anisotropic by more than ``ANISOTROPY_THRESHOLD``
        and by more than 3 standard errors (scan distortion, a wrong tilt),
        the image (and mask) is resampled onto the grid where it is not, and
        everything after (pixel size, fit, outputs) is in that corrected frame,
        recorded in ``record["anisotropy"]`` (map back with
        :func:`to_original_pixels`).  ``"off"`` (default): measure, record and
        warn only.  Off by default: on the 6 nm AICrystallographer image (5.8 %
        anisotropy) the correction does not raise the atoms found within 0.5 Å
        of AtomNet's (93.4 % uncorrected; 93.7 % against 93.6 % when the
        resampled field was cropped to the given shape, 88.9 % with this
        whole-field grid), and on the 4 nm image (5.0 %) it gave 99.0 %
        against 99.2 %.  A corrugated sheet also shows as anisotropy, which
        resampling would wrongly flatten.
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

    if anisotropy not in ("auto", "off"):
        raise ValueError(f"anisotropy must be 'auto' or 'off', got {anisotropy!r}")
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
    image, used0 = view.image, used
    rec["anisotropy"] = {"corrected": False, "requested": anisotropy}
    if cal.ok and np.isfinite(cal.measured_compression):
        expect = float(np.cos(np.radians(view.tilt_deg)))
        rec["pixel_size"]["expected_compression"] = expect
        T = anisotropy_transform(cal.metric_px, view.tilt_deg, axis_deg)
        tl = np.linalg.eigvalsh(T)
        aniso = float(1 - tl[0] / tl[1])
        sig = float(cal.compression_uncertainty)
        big = aniso > ANISOTROPY_THRESHOLD and not aniso <= 3 * sig
        txt = (f"the lattice looks compressed to {cal.measured_compression:.3f} "
               f"across {(cal.measured_compression_axis_deg + 90) % 180:.0f}° where a "
               f"{view.tilt_deg:g}° tilt gives {expect:.3f} (anisotropy {100 * aniso:.1f} ± "
               f"{100 * sig:.1f} % beyond the tilt): scan distortion or a tilt other than "
               f"the nominal one")
        rec["anisotropy"].update(
            measured_compression=cal.measured_compression,
            compression_axis_deg=cal.measured_compression_axis_deg,
            expected_compression=expect, anisotropy=aniso, uncertainty=sig,
            threshold=ANISOTROPY_THRESHOLD)
        if big and anisotropy == "auto":
            image, used, c, c2 = resample_affine(view.image, used, T)
            try:
                cal2 = measure_lattice(image, P0, view.tilt_deg, axis_deg, mask=used)
            except ValueError as exc:
                from .calibrate import LatticeCalibration

                cal2 = LatticeCalibration(given_pixel_size_A=P0,
                                          message=f"no lattice measured: {exc}")
            P, why = choose_pixel_size(cal2, pixel_size_from)
            rec["anisotropy"].update(
                corrected=True, matrix_xy=T.tolist(), centre_px=c.tolist(),
                corrected_centre_px=c2.tolist(), original_shape=list(view.shape),
                corrected_shape=list(image.shape),
                frame=("the fit's image is the given one resampled (cubic spline) onto "
                       "p' = T (p − c) + c', pixels (col, row), c = centre_px of the given "
                       "field, c' = corrected_centre_px of the corrected_shape field; every "
                       "output (atoms.csv x_A = col'·P, y_A = row'·P, the image shape, "
                       "mask.npy) is in that corrected frame; a position maps to the image "
                       "as given at p = T⁻¹ (p' − c') + c (to_original_pixels)"),
                after=cal2.to_dict())
            rec["pixel_size"].update(used_A=P, **{"from": why.split(" ")[0]}, reason=why)
            rec["mask"]["n_masked_pixels"] = int(used.sum()) if used is not None else 0
            msgs.append(f"{name}: {txt}: corrected, the image resampled onto an isotropic "
                        f"grid of {image.shape[0]}×{image.shape[1]} px (T = [[{T[0, 0]:.4f}, "
                        f"{T[0, 1]:.4f}], [{T[1, 0]:.4f}, {T[1, 1]:.4f}]] about the centre, "
                        f"(x, y) pixels); positions, mask and image shape are reported in "
                        f"that corrected frame (fit.json preparation.anisotropy maps back)")
            msgs.append(f"{name}: after the correction: {cal2.message}; pixel size "
                        f"{P:.5f} Å used: {why}")
            cal = cal2
        elif big:
            w = f"{name}: {txt} (not corrected: anisotropy {anisotropy!r})"
            rec["pixel_size"]["warning"] = w
            rec["anisotropy"]["reason"] = "not corrected on request"
            msgs.append("warning: " + w)
        else:
            rec["anisotropy"]["reason"] = (
                f"below {100 * ANISOTROPY_THRESHOLD:g} % or 3 standard errors")
    # 3. background and noise model
    # counts or not: a property of the image as given (interpolation makes non-integers)
    vfin = np.isfinite(view.image)
    counts, why_not = _raw_counts(view.image, vfin if used0 is None else vfin & ~used0)
    slow = slow_background(image, P, mask=used)
    if s.high_pass_A:
        hp, why_bg = float(s.high_pass_A), "high-pass as requested"
    elif background == "none":
        hp, why_bg = None, "raw image as requested"
    elif background == "auto":
        # only a slow background needs the filter: other intensities than counts
        # change the noise model, not the image (filtering them cost the
        # authors' simulated pair 0.01 in height correlation)
        if slow["ratio"] < SLOW_BACKGROUND_RATIO:
            hp, why_bg = None, ("raw counts" if counts else
                                f"intensities are not raw counts ({why_not})") + (
                f", no slow background (slow range {100 * slow['ratio']:.0f} % of the "
                f"atomic contrast)")
        else:
            hp = AUTO_HIGH_PASS_A
            why_bg = (f"a slow background (slow range {100 * slow['ratio']:.0f} % of the "
                      f"atomic contrast)" + ("" if counts else
                                              f"; intensities are not raw counts: {why_not}"))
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
    out_view = View(image, P, mask=used, tilt_deg=view.tilt_deg, name=view.name)
    return Preparation(out_view, replace(s, high_pass_A=hp, noise=noise), rec, msgs)
