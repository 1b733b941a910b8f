"""Preparing a view for its fit: every decision taken from the image itself
(pixel size on the lattice, contamination mask, background and noise model),
said and recorded.

Above the 2D fit (it starts from :class:`FitSettings`), below the pipeline.

The anisotropy correction (``prepare_view(..., anisotropy="auto")``): when the
lattice, beyond the tilt's foreshortening, is anisotropic by more than
``ANISOTROPY_THRESHOLD`` and by more than 3 standard errors (scan distortion, a
wrong tilt), the image (and mask) is resampled onto the grid where it is not,
and everything after (pixel size, fit, outputs) is in that corrected frame,
recorded in ``record["anisotropy"]`` (map back with
:func:`napari_grain3d.core.prepare.to_original_pixels`).

Why the anisotropy correction is off by default: on the 6 nm
AICrystallographer image (5.8 % anisotropy) the correction does not raise the
atoms found within 0.5 Å of AtomNet's (93.4 % uncorrected; 93.7 % against
93.6 % when the resampled field was cropped to the given shape, 88.9 % with
this whole-field grid), and on the 4 nm image (5.0 %) it gave 99.0 % against
99.2 %.  A corrugated sheet also shows as anisotropy, which resampling would
wrongly flatten.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .calibrate import LatticeCalibration, choose_pixel_size, measure_lattice
from .fit2d import FitSettings
from .prepare import (ANISOTROPY_THRESHOLD, anisotropy_transform, check_resolvable,
                      contamination_mask, estimate_noise_model, resample_affine,
                      slow_background)
from .types import View, validate_mask

__all__ = ["AUTO_HIGH_PASS_A", "SLOW_BACKGROUND_RATIO", "Preparation", "prepare_view"]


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

    Parameters
    ----------
    view : View
        The view to fit (pixel size used, mask used).
    settings : FitSettings
        The settings to fit it with (``high_pass_A`` and ``noise`` decided).
    record : dict
        The decisions as plain JSON (``fit.json``'s ``"preparation"``).
    messages : list of str
        One line per decision, for the terminal.
    """

    view: View
    settings: object
    record: dict
    messages: list

    @property
    def mask(self):
        """The mask used, ``view.mask``."""
        return self.view.mask


def prepare_view(view: View, settings=None, *, axis_deg: float = 0.0,
                 pixel_size_from: str = "lattice", mask="auto",
                 background="auto", anisotropy: str = "off") -> Preparation:
    """Decide, from the image itself, how to fit it; say and record why.

    Parameters
    ----------
    view : View
        With the *nominal* pixel size, its tilt, and any mask the user gave.
    settings : FitSettings, optional
        The settings to start from (default: the defaults).
    axis_deg : float, optional
        This view's tilt axis (degrees, +x toward +y), so that the lattice
        measurement can undo the tilt's foreshortening.
    pixel_size_from : {"lattice", "given"}, optional
        ``"lattice"`` (default) uses the pixel size measured on graphene's
        reciprocal lattice where the given one is more than 2 % off;
        ``"given"`` keeps the given one (the lattice still measured).
    mask : {"auto", "none"} or ndarray of bool, optional
        ``"auto"`` (default) adds the suggested contamination mask to the
        view's own; ``"none"`` uses only the view's own; a boolean array
        replaces it (true = excluded).
    background : {"auto", "none"} or float, optional
        ``"auto"`` (default): counts with no slow background are fitted raw
        (Poisson); anything else (non-count intensities, offsets, or a slow
        background) high-pass filtered at ``AUTO_HIGH_PASS_A`` with the
        Gaussian noise model.  ``"none"`` fits the raw image; a number is the
        high-pass width in Å.  An explicit ``settings.high_pass_A`` wins.
    anisotropy : {"off", "auto"}, optional
        ``"off"`` (default) measures, records and warns only; ``"auto"``
        resamples an anisotropic image (see the module's notes).

    Returns
    -------
    Preparation
        The view and settings to fit, and the decisions taken.
    """
    if anisotropy not in ("auto", "off"):
        raise ValueError(f"anisotropy must be 'auto' or 'off', got {anisotropy!r}")
    if not isinstance(view, View):
        raise TypeError("prepare_view needs a View (image, nominal pixel size, tilt)")
    s = settings or FitSettings()
    msgs, rec = [], {}
    name, P0 = view.name, view.pixel_size
    check_resolvable(view.shape, P0)
    # 1. contamination (with the nominal pixel size: a few % do not matter here)
    used = _mask_decision(view, mask, rec, msgs)
    # 2. pixel size from graphene's lattice, the tilt's foreshortening undone
    cal = _lattice(view.image, P0, view.tilt_deg, axis_deg, used)
    P, why = choose_pixel_size(cal, pixel_size_from)
    rec["pixel_size"] = {"given_A": P0, "used_A": P, "from": why.split(" ")[0],
                         "requested": pixel_size_from, "reason": why,
                         "lattice": cal.to_dict()}
    msgs += [f"{name}: pixel size {P:.5f} Å used, {P0:.5f} Å given: {why}",
             f"{name}: {cal.message}"]
    image, used0, rec["anisotropy"] = view.image, used, {"corrected": False,
                                                          "requested": anisotropy}
    if cal.ok and np.isfinite(cal.measured_compression):
        image, used, P = _anisotropy(view, cal, used, P, axis_deg, anisotropy,
                                     pixel_size_from, rec, msgs)
    # 3. background and noise model
    # counts or not: a property of the image as given (interpolation makes non-integers)
    counts, why_not = _raw_counts(view.image, np.isfinite(view.image) & (
        True if used0 is None else ~used0))
    slow = slow_background(image, P, mask=used)
    hp, why_bg = _background_decision(s, background, slow, counts, why_not)
    noise = _noise_model(s.noise, hp, counts, name)
    rec["background"] = {"high_pass_A": hp, "reason": why_bg, "counts": counts,
                         "slow_background": slow, "requested": background}
    rec["noise_model"] = noise
    msgs.append(f"{name}: " + (f"high-pass {hp:g} Å" if hp else "no background filter")
                + f" ({why_bg}); noise model {noise}")
    out_view = View(image, P, mask=used, tilt_deg=view.tilt_deg, name=view.name)
    return Preparation(out_view, replace(s, high_pass_A=hp, noise=noise), rec, msgs)


def _mask_decision(view, mask, rec, msgs):
    """The mask used: the view's own, with the suggested contamination added
    (``"auto"``), alone (``"none"``), or one given; recorded and said."""
    name, P0 = view.name, view.pixel_size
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
    return used


def _lattice(image, P0, tilt_deg, axis_deg, mask):
    """:func:`measure_lattice`, its refusal turned into a calibration that says why."""
    try:
        return measure_lattice(image, P0, tilt_deg, axis_deg, mask=mask)
    except ValueError as exc:
        return LatticeCalibration(given_pixel_size_A=P0, message=f"no lattice measured: {exc}")


def _anisotropy(view, cal, used, P, axis_deg, anisotropy, pixel_size_from, rec, msgs):
    """The lattice's anisotropy beyond the tilt's foreshortening: recorded,
    warned, or (``"auto"``) corrected by resampling; returns (image, mask,
    pixel size) to fit."""
    name, P0 = view.name, view.pixel_size
    image = view.image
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
        cal2 = _lattice(image, P0, view.tilt_deg, axis_deg, used)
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
    elif big:
        w = f"{name}: {txt} (not corrected: anisotropy {anisotropy!r})"
        rec["pixel_size"]["warning"] = w
        rec["anisotropy"]["reason"] = "not corrected on request"
        msgs.append("warning: " + w)
    else:
        rec["anisotropy"]["reason"] = (
            f"below {100 * ANISOTROPY_THRESHOLD:g} % or 3 standard errors")
    return image, used, P


def _noise_model(noise, hp, counts, name):
    """Poisson for raw counts, Gaussian otherwise and for a filtered image."""
    if hp:
        if noise == "poisson":
            raise ValueError(f"{name}: a high-pass filtered image has no counting statistics: "
                             f"use noise 'auto' or 'gaussian', or background 'none'")
        return "gaussian"
    if noise == "auto":
        return "poisson" if counts else "gaussian"
    return noise


def _background_decision(s, background, slow, counts, why_not):
    """The high-pass width (or None) and why: as requested, or (``"auto"``)
    only where a slow background needs the filter."""
    if s.high_pass_A:
        return float(s.high_pass_A), "high-pass as requested"
    if background == "none":
        return None, "raw image as requested"
    if background == "auto":
        # only a slow background needs the filter: other intensities than counts
        # change the noise model, not the image (filtering them cost the
        # authors' simulated pair 0.01 in height correlation)
        if slow["ratio"] < SLOW_BACKGROUND_RATIO:
            return None, ("raw counts" if counts else
                          f"intensities are not raw counts ({why_not})") + (
                f", no slow background (slow range {100 * slow['ratio']:.0f} % of the "
                f"atomic contrast)")
        return AUTO_HIGH_PASS_A, (f"a slow background (slow range {100 * slow['ratio']:.0f} "
                                  f"% of the atomic contrast)" + (
                                      "" if counts else
                                      f"; intensities are not raw counts: {why_not}"))
    try:
        hp = float(background)
    except (TypeError, ValueError):
        raise ValueError(f"background must be 'auto', 'none' or a high-pass width in Å, "
                         f"got {background!r}")
    if not hp > 0:
        return None, "raw image as requested"
    return hp, "high-pass as requested"
