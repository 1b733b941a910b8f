"""Do the stated tilts agree with what the views show?

A flat sheet tilted by β about an in-plane axis is foreshortened by ``cos β``
across the axis and not along it, so each view's lattice tells its own tilt,
up to sign.  Two exposures at one tilt labelled 0° and 20° still reconstruct
(a sheet sloped −10° seen at ±10° fits them), but the lattices then show one
compression twice where the stated tilts predict 0 % and 6 %.  This module
reads each view's compression from its 2D model and compares the readings with
the stated tilts and with the reconstruction's measured slope.

The compression is measured on the hexagons: a regular hexagon's atoms make
an isotropic tensor ``Σ (a − c)(a − c)ᵀ`` about its centre whatever its
orientation, so ``sqrt(λ_min / λ_max)`` of the measured tensor is ``cos β`` of
a flat sheet (1 untilted), and its eigenvector the direction of the
compression.  A real sheet has an anisotropy of its own (a ripple, a kink,
strain at a boundary: a few per cent), so each view is compared with view 1's
tensor foreshortened as the stated tilts would foreshorten it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .geometry import flat_compression
from .network import Network

__all__ = ["SLOPE_WARN_DEG", "COMPRESSION_TOL", "LatticeCompression", "lattice_compression",
           "TiltCheck", "check_tilts"]

#: a flat film is rarely sloped beyond this across the tilt axis (degrees)
SLOPE_WARN_DEG = 5.0
#: how far a view's compression may miss its prediction (2 % is 3° of tilt at 20°)
COMPRESSION_TOL = 0.02
MIN_HEXAGONS = 20     # fewer give no useful compression


@dataclass
class LatticeCompression:
    """How much one view's lattice is foreshortened.

    Parameters
    ----------
    tensor : list
        2×2 (nested lists) mean ``(a − c)(a − c)ᵀ`` of the hexagons' atoms
        about their centres (Å², the view's frame); empty when too few.
    compression : float
        ``sqrt(λ_min / λ_max)`` of that tensor: ``cos β`` for a flat sheet at
        tilt β, 1 untilted; NaN when too few hexagons.
    direction_deg : float
        The compressed direction, degrees from +x toward +y (mod 180); across
        the tilt axis for a tilted flat sheet; NaN when too few hexagons.
    n_hexagons : int
        The hexagons measured.
    """

    tensor: list
    compression: float
    direction_deg: float
    n_hexagons: int


def _ratio(T):
    """sqrt(λ_min / λ_max) of a 2×2 tensor and the compressed direction (degrees)."""
    lam, vec = np.linalg.eigh(np.asarray(T, float))
    c = float(np.sqrt(max(lam[0], 0.0) / lam[1]))
    return c, float(np.degrees(np.arctan2(vec[1, 0], vec[0, 0])) % 180.0)


def lattice_compression(network: Network, uncertainties=None,
                        max_sigma_A: float = 0.5) -> LatticeCompression:
    """Measure the foreshortening of a view's lattice from its bond network.

    Parameters
    ----------
    network : Network
        The bond network of one view's 2D model (positions in Å).
    uncertainties : (N, 2) array, optional
        The atoms' position standard deviations (Å): hexagons with an atom
        less sure than ``max_sigma_A`` (at edges and masks) are left out.
    max_sigma_A : float, optional
        See ``uncertainties`` (Å).

    Returns
    -------
    LatticeCompression
        The compression (NaN with fewer than 20 usable hexagons).

    Notes
    -----
    Each hexagon's own tensor ``Σ (a − c)(a − c)ᵀ`` over its six atoms about
    their centre is isotropic for a regular hexagon whatever its orientation,
    so every hexagon counts once and a field's edge, which cuts bonds of some
    directions more than others, biases nothing.
    """
    pos = np.asarray(network.positions, float)[:, :2]
    ok = np.ones(network.n_atoms, bool)
    if uncertainties is not None:
        sig = np.asarray(uncertainties, float)
        if sig.shape != (network.n_atoms, 2):
            raise ValueError(f"uncertainties must have shape ({network.n_atoms}, 2), the "
                             f"network's atoms, got {sig.shape}")
        ok &= np.all(np.isfinite(sig) & (sig < max_sigma_A), axis=1)
    hexagons = [r for r in network.rings if len(r) == 6 and ok[r].all()]
    if len(hexagons) < MIN_HEXAGONS:
        return LatticeCompression([], float("nan"), float("nan"), len(hexagons))
    d = np.array([pos[r] - pos[r].mean(axis=0) for r in hexagons])       # (H, 6, 2)
    T = np.einsum("hvi,hvj->ij", d, d) / (6 * len(hexagons))
    c, direction = _ratio(T)
    return LatticeCompression(T.tolist(), c, direction, len(hexagons))


@dataclass
class TiltCheck:
    """The stated tilts against the lattices and the measured slope.

    Parameters
    ----------
    tilts_deg : list of float
        The stated tilts in degrees, view 1 first.
    axes_deg : list of float
        The stated tilt axes in degrees, one per view after the first.
    compressions : list of LatticeCompression
        Each view's lattice compression.
    predicted_compression : list of float
        Per view after the first, the compression that view 1's lattice,
        foreshortened as the stated tilts foreshorten a flat sheet, would
        show (view 1's own anisotropy, a ripple or strain, is carried along,
        so only the tilts are tested).
    consistent : bool or None
        Every view within ``COMPRESSION_TOL`` of its prediction (None when a
        view has too few hexagons).  Where it is False but one slope of at most
        ``SLOPE_WARN_DEG`` explains every view (a gently sloped sample), no
        warning is given.
    lattice_tilts_deg : list of float
        Per view after the first, the tilt (degrees) that would match its
        lattice, view 1 held at its stated tilt (the 'mislabelled tilt'
        reading; of the two signs, the one nearer the stated tilt).
    lattice_slope_deg : float or None
        The one slope (degrees) across the tilt axis at which the stated
        tilts match every lattice best (the 'sloped sample' reading).
    lattice_slope_miss : float or None
        The worst miss of a compression at that slope.
    slope_across_axis_deg, slope_across_axis_sd_deg : float or None
        The reconstruction's measured slope across the tilt axis and its
        standard deviation, degrees (None when the gauge assumes it is zero).
    warnings : list of str
        What a user should be told, naming both readings.
    """

    tilts_deg: list
    axes_deg: list
    compressions: list
    predicted_compression: list
    consistent: bool | None
    lattice_tilts_deg: list
    lattice_slope_deg: float | None
    lattice_slope_miss: float | None
    slope_across_axis_deg: float | None
    slope_across_axis_sd_deg: float | None
    warnings: list

    def to_dict(self) -> dict:
        """The check as plain data.

        Returns
        -------
        dict
            Every field, the compressions as dicts too.
        """
        d = asdict(self)
        d["compressions"] = [asdict(c) for c in self.compressions]
        return d


def _predicted(T1, tilt1, tilt_k, axis_deg):
    """The compression of view 1's tensor mapped as a flat sheet from tilt1 to tilt_k."""
    A = flat_compression(tilt1, tilt_k, axis_deg)
    return _ratio(A @ np.asarray(T1) @ A.T)[0]


_SCAN = np.arange(-60.0, 60.0001, 0.1)


def _lattice_warning(c, pred, tilts, lat_tilts, slope, slope_miss, tol):
    """The warning when the lattices contradict the stated tilts: both readings."""
    tilt_txt = ", ".join(f"{t:g}°" for t in tilts)
    seen = ", ".join(f"{100 * (1 - x):.1f} % in view {k}" for k, x in enumerate(c, 1))
    want = ", ".join(f"{100 * (1 - p):.1f} % in view {k}" for k, p in enumerate(pred, 2))
    mislabel = "; ".join(f"view {k} at {t:+.0f}° (stated {tilts[k - 1]:g}°)"
                         for k, t in enumerate(lat_tilts, 2))
    fits = ("" if slope_miss <= tol else
            f", though no slope fits every view within {100 * tol:.1f} %")
    return (f"the views' lattices contradict the stated tilts ({tilt_txt}): they are "
            f"foreshortened {seen}, where view 1's lattice tilted as stated would be "
            f"foreshortened {want}. Either a tilt is mislabelled or a file is not the view "
            f"meant (with view 1 at {tilts[0]:g}° the lattices put {mislabel}), or the sample "
            f"is sloped about {slope:+.0f}° across the tilt axis{fits}. Check --tilt1/--tilt2 "
            f"(or --tilts) and the files.")


def check_tilts(compressions, tilts_deg, axes_deg, slope_across_deg=None, slope_sd_deg=None,
                tol=COMPRESSION_TOL, slope_warn_deg=SLOPE_WARN_DEG) -> TiltCheck:
    """Compare the stated tilts with the views' lattices and the measured slope.

    Parameters
    ----------
    compressions : list of LatticeCompression
        One per view, view 1 first (:func:`lattice_compression`).
    tilts_deg : sequence of float
        The stated (nominal) tilts, degrees, view 1 first.
    axes_deg : sequence of float
        The tilt axis of each view after the first (degrees, view 1's frame).
    slope_across_deg, slope_sd_deg : float, optional
        The reconstruction's mean slope across the tilt axis and its standard
        deviation (degrees); None where the gauge assumes no slope.
    tol : float, optional
        How far a compression may miss its prediction.
    slope_warn_deg : float, optional
        A measured slope beyond this (degrees, and 3 sd) is worth a warning.

    Returns
    -------
    TiltCheck
        The readings and the warnings.
    """
    tilts = [float(t) for t in tilts_deg]
    axes = [float(a) for a in axes_deg]
    if len(compressions) != len(tilts) or len(axes) != len(tilts) - 1:
        raise ValueError(f"{len(compressions)} compressions, {len(tilts)} tilts and "
                         f"{len(axes)} axes: give one compression and tilt per view and one "
                         f"axis per view after the first")
    c = [x.compression for x in compressions]
    tilt_txt = ", ".join(f"{t:g}°" for t in tilts)
    warnings = []
    pred, lat_tilts = [], []
    ok = slope = slope_miss = None
    if np.isfinite(c).all():
        T1 = compressions[0].tensor
        pred = [_predicted(T1, tilts[0], tilts[k], axes[k - 1]) for k in range(1, len(c))]
        ok = bool(all(abs(c[k] - p) <= tol for k, p in enumerate(pred, 1)))
        for k in range(1, len(c)):
            miss = np.array([abs(_predicted(T1, tilts[0], t, axes[k - 1]) - c[k])
                             for t in _SCAN])
            best = np.flatnonzero(miss <= miss.min() + 1e-4)
            lat_tilts.append(float(_SCAN[best[np.argmin(np.abs(_SCAN[best] - tilts[k]))]]))
        worst = np.array([max(abs(_predicted(T1, tilts[0] + s, tilts[k] + s, axes[k - 1])
                                  - c[k]) for k in range(1, len(c))) for s in _SCAN])
        near = np.flatnonzero(worst <= worst.min() + 0.1 * tol)    # cos is even: the least slope
        i = int(near[np.argmin(np.abs(_SCAN[near]))])
        slope, slope_miss = float(_SCAN[i]), float(worst[i])
        # a lattice that a gentle slope explains is a sloped sample, not a wrong tilt
        gentle = slope_miss <= tol and abs(slope) <= slope_warn_deg
        if not ok and not gentle:
            warnings.append(_lattice_warning(c, pred, tilts, lat_tilts, slope, slope_miss, tol))
    if slope_across_deg is not None and np.isfinite(slope_across_deg):
        sd = slope_sd_deg if slope_sd_deg is not None and np.isfinite(slope_sd_deg) else 0.0
        if abs(slope_across_deg) > max(slope_warn_deg, 3 * sd):
            lattice = ("" if ok is None else
                       "; the views' lattices agree with the stated tilts" if ok else
                       "; the views' lattices contradict the stated tilts (see the "
                       "lattice warning)")
            warnings.append(
                f"the reconstruction finds the sample sloped {slope_across_deg:+.1f}° across "
                f"the tilt axis at the stated tilts ({tilt_txt}), beyond the few degrees a "
                f"flat film has: either a tilt is mislabelled (a view's tilt, or the file "
                f"given for it, is not the one stated) or the sample really is sloped "
                f"there{lattice}. Check --tilt1/--tilt2 (or --tilts) and the files.")
    return TiltCheck(tilts_deg=tilts, axes_deg=axes, compressions=list(compressions),
                     predicted_compression=[float(p) for p in pred], consistent=ok,
                     lattice_tilts_deg=lat_tilts, lattice_slope_deg=slope,
                     lattice_slope_miss=slope_miss,
                     slope_across_axis_deg=(None if slope_across_deg is None
                                            else float(slope_across_deg)),
                     slope_across_axis_sd_deg=(None if slope_sd_deg is None
                                               else float(slope_sd_deg)),
                     warnings=warnings)
