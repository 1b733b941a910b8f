"""The same atom in both views.

Two steps, as robust as the lattice allows:

1. **The map between the views** (:mod:`register`).  The tilt geometry
   predicts it up to view 2's rotation, magnification and shift; the lattice
   fixes the rotation modulo 60° and the magnification; whatever does not
   repeat (atoms of any non-hexagonal ring, atoms with other than three bonds:
   defects, boundaries, vacancies; never a field's or a mask's edge), seen in
   either view, votes for the shift; rotations are searched within a few
   degrees of the nominal map (``max_rotation_deg``).  Each candidate is grown along the bonds (step 2) and judged by
   the atoms it leaves unmatched or unlike their partner.
2. **Atoms by their place in the network.**  From seed atoms that the map puts
   on atoms, matches spread along bonds: a neighbour of a matched atom can only
   match a neighbour of its partner, in the direction of the mapped bond.
   Smooth parallax (height differences) never accumulates, because only
   bond vectors are compared, and a wrong match is caught when the bonds of
   its matched neighbours disagree with it.

Tilting about the axis u never moves a point along u, so in both views an
atom has the same coordinate along the axis (after view 2's rotation and
magnification are undone).  Every match must honour that, which stops the
growth from walking through a lattice that only nearly fits (a slightly
rotated grain) and rejects identifications of views that do not overlap.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .geometry import flat_compression
from .network import Network, bond_network
from .register import (candidate_maps, covered_by, interior_atoms, judge, marker_atoms,
                       register_views)

__all__ = ["Identification", "IdentificationError", "identify_atoms", "eligible_atoms",
           "EDGE_A", "MAX_ROTATION_DEG", "registration_text", "max_registration_mismatch"]

# A goniometer re-finds the area turned by a few degrees (1.5–3° in the
# held-out and bundled pairs); 10° leaves room and excludes every lattice
# symmetry (60°) and a symmetric defect's 180°.
MAX_ROTATION_DEG = 10.0
# Above this fraction of its expected atoms wrong a map is doubtful (right maps
# 1–3 % on the synthetic and held-out pairs; two different boundaries 9 %, a
# rotation beyond the search 31 %)
MAX_MISMATCH = 0.05


def max_registration_mismatch(tol_A: float) -> float:
    """The largest fraction of its expected atoms the best map may get wrong
    before the registration is refused.

    Parameters
    ----------
    tol_A : float
        The identification's tolerance (Å), which grows with the 2D fits'
        position uncertainty (six times its median, 0.45–1 Å).

    Returns
    -------
    float
        The fraction: 0.25 up to a tolerance of 0.6 Å, 0.12 from 0.75 Å up,
        linear between.

    Notes
    -----
    The marker atoms register the views only while the two networks agree on
    most atoms.  On the held-out pairs (validation/README, "Issue 23, session
    14") right maps got 0–20 % wrong up to a tolerance of 0.6 Å (a third of
    the paper's dose and above); at a tenth of it and at the 1/9-dose
    acceptance kink (tolerance 0.78–0.96 Å) every best map got 15–54 % wrong,
    17 of 31 were wrong maps, and neither their mismatch nor their lead over
    the rivals told which: the networks' noise-made markers outnumber the
    defects'.
    """
    return float(np.interp(tol_A, [0.6, 0.75], [0.25, 0.12]))


class IdentificationError(ValueError):
    """The two views could not be put in correspondence."""


@dataclass
class Identification:
    """Correspondence between the atoms of two 2D models.

    Parameters
    ----------
    pairs : (M, 2) int ndarray
        Indices ``(view-1 atom, view-2 atom)``.
    matrix : (2, 2) ndarray
        Linear part of the best affine map view 1 → view 2 (Å → Å).
    shift_A : (2,) ndarray
        Its shift (Å): ``p2 ≈ matrix @ p1 + shift_A``.
    rotation_deg : float
        Rotation (degrees) of the similarity part of that map (after the
        nominal tilt compression is taken out).
    scale : float
        Magnification of that similarity part.
    matched_fraction : float
        Matched atoms / atoms eligible in the overlap of both views.
    unmatched1, unmatched2 : int ndarray
        Indices of the eligible atoms in the overlap (of view 1, of view 2)
        that found no partner.
    n_anchors : int
        Marker atoms (non-hexagonal rings, other than three bonds) matched to
        marker atoms: what registered the views.
    anchor_margin : float
        How much worse (atoms unmatched or unlike their partner) the best
        rival map is, the rival pairing the atoms differently; ``inf`` when no
        rival was found. Small means ambiguous.
    ambiguous : bool
        The markers did not single out one map (a periodic boundary, a
        symmetric defect); the smaller rotation was taken.
    method : str, optional
        How the views were registered (``"marker atoms"`` or ``"guess"``).
    n_rejected : int, optional
        Pairs dropped as wrong partners (bond topology unlike their partner's,
        or along-axis outliers).
    warnings : list of str, optional
        What a user should know about this result.
    params : dict, optional
        The parameters used (tilts and axis in degrees, tolerances in Å) and
        the RMS along-axis misfit of the pairs.
    mismatch_fraction : float, optional
        Of the atoms the chosen map expects to have a partner (both views),
        the fraction it gets wrong (unpaired, or a marker paired with a
        non-marker): ≈ 1–3 % for a right map, far more for views of
        different areas or a rotation beyond the search; NaN for a guess.
    """

    pairs: np.ndarray
    matrix: np.ndarray
    shift_A: np.ndarray
    rotation_deg: float
    scale: float
    matched_fraction: float
    unmatched1: np.ndarray
    unmatched2: np.ndarray
    n_anchors: int
    anchor_margin: float
    ambiguous: bool
    method: str = "marker atoms"
    n_rejected: int = 0
    warnings: list = field(default_factory=list)
    params: dict = field(default_factory=dict)
    mismatch_fraction: float = float("nan")

    @property
    def n_pairs(self) -> int:
        return len(self.pairs)

    def summary(self) -> dict:
        return dict(n_pairs=self.n_pairs, matched_fraction=self.matched_fraction,
                    n_unmatched_view1=len(self.unmatched1),
                    n_unmatched_view2=len(self.unmatched2),
                    rotation_deg=self.rotation_deg, scale=self.scale,
                    shift_A=[float(v) for v in self.shift_A],
                    matrix=np.asarray(self.matrix).tolist(),
                    registered_by=self.method, registration=registration_text(self),
                    n_anchors=self.n_anchors,
                    anchor_margin=(None if not np.isfinite(self.anchor_margin)
                                   else float(self.anchor_margin)),
                    ambiguous=self.ambiguous, n_rejected=self.n_rejected,
                    mismatch_fraction=(None if not np.isfinite(self.mismatch_fraction)
                                       else float(self.mismatch_fraction)),
                    warnings=list(self.warnings))


def registration_text(idn: Identification) -> str:
    """One line on how the views were registered and how sure that is.

    Parameters
    ----------
    idn : Identification
        The identification.

    Returns
    -------
    str
        The line, for the terminal and the report.
    """
    if idn.method == "guess":
        return "views registered by the map given (guess)"
    m = idn.anchor_margin
    sure = ("no other map comes close" if not np.isfinite(m) else
            f"the best map pairing the atoms differently gets {m:.0f} more atoms wrong"
            if m > 0 else
            f"the best map pairing the atoms differently gets {-m:.0f} fewer atoms wrong, "
            f"within the scatter of the count" if m < 0 else
            "the best map pairing the atoms differently gets as many atoms wrong")
    return (f"views registered on {idn.n_anchors} marker atoms (defects, boundary, "
            f"vacancies) lined up in both; {sure}"
            + ("; ambiguous, see the warning" if idn.ambiguous else ""))


# Atoms this close to a field's edge or a mask are left out of the 3D model.
# The 2D fit places atoms down to 0.5 Å inside the field as well as elsewhere
# (2D recall there ≥ 99.8 % on the abTEM set); a 1.5 Å margin lost 11–15 % of
# the overlap's atoms and biased the grains' plane fits (α) toward the centre.
EDGE_A = 0.5


def eligible_atoms(positions_A, pixel_size, shape, valid=None, edge_A=EDGE_A):
    """Atoms whose fitted position the image really pins down.

    Parameters
    ----------
    positions_A : (N, 2) array_like
        The atoms' 2D positions (Å; ``x = col * pixel_size``).
    pixel_size : float
        The image's pixel size (Å/pixel).
    shape : tuple of int
        The image's ``(rows, cols)``.
    valid : (rows, cols) ndarray of bool, optional
        The valid pixels (False where masked); None for all valid.
    edge_A : float, optional
        The margin (Å).

    Returns
    -------
    (N,) ndarray of bool
        Atoms at least ``edge_A`` inside the image and from every invalid
        pixel.
    """
    p = np.asarray(positions_A, float).reshape(-1, 2) / pixel_size
    e = edge_A / pixel_size
    h, w = shape
    ok = (p[:, 0] >= e - 0.5) & (p[:, 0] <= w - 0.5 - e) & (p[:, 1] >= e - 0.5) & (
        p[:, 1] <= h - 0.5 - e)
    if valid is not None and not np.all(valid):
        from scipy import ndimage as ndi

        dist = ndi.distance_transform_edt(valid)
        c = np.clip(np.rint(p[:, 0]).astype(int), 0, w - 1)
        r = np.clip(np.rint(p[:, 1]).astype(int), 0, h - 1)
        ok &= dist[r, c] >= e
    return ok


def _similarity(src, dst):
    """Least-squares ``dst ≈ s Rot(ψ) src + t`` (Umeyama); returns (M, t)."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    cov = b.T @ a / len(src)
    U, S, Vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(U @ Vt)) or 1.0
    D = np.diag([1.0, d])
    R = U @ D @ Vt
    var = np.mean(np.sum(a * a, axis=1))
    s = np.trace(np.diag(S) @ D) / var if var > 0 else 1.0
    M = s * R
    return M, md - M @ ms


def _affine(src, dst):
    X = np.c_[src, np.ones(len(src))]
    sol, *_ = np.linalg.lstsq(X, dst, rcond=None)
    return sol[:2].T, sol[2]


def identify_atoms(positions1, positions2, tilt1_deg: float, tilt2_deg: float,
                   axis_deg: float, network1: Network | None = None,
                   network2: Network | None = None, eligible1=None, eligible2=None,
                   guess=None, tol_A: float = 0.45, seed: int = 0,
                   scale_range=(0.9, 1.1), drift_A: float = 1.0,
                   fields=None, max_rotation_deg: float = MAX_ROTATION_DEG,
                   max_mismatch: float | None = None) -> Identification:
    """Find the same atoms in two 2D models of one sample seen at two tilts.

    Parameters
    ----------
    positions1, positions2 : (N1, 2), (N2, 2) ``(x, y)`` in Å of each view's atoms.
    tilt1_deg, tilt2_deg, axis_deg : nominal tilts and tilt axis (view-1 frame).
    network1, network2 : their bond networks (built if not given).
    eligible1, eligible2 : (N,) bool, atoms that may be matched (default all;
        see :func:`eligible_atoms` to drop edge and masked atoms).
    guess : optional ``(matrix, shift)`` map view 1 → view 2 in Å, used instead
        of the defect anchors (e.g. for pristine lattices, which have none).
    tol_A : how far (Å) a mapped bond may miss its partner.
    seed : kept for reproducible calls (the registration is deterministic).
    scale_range : magnification of view 2 relative to view 1 that is searched
        (the pixel sizes are known to a few per cent).
    drift_A : largest difference (Å) of an atom's along-axis coordinate in the
        two views (under the current map) that a match may have.
    fields : optional ``((shape1, pixel_size1), (shape2, pixel_size2))``, the
        images' fields, each optionally with its valid pixels (False where
        masked) as a third item: markers are then taken 3 Å or more inside
        each image and from masks (a field's or a mask's edge is no feature of
        the sample); without it, 3 Å inside each view's convex hull.
    max_rotation_deg : in-plane rotation (degrees) of view 2 searched, at most (a
        goniometer turns by a few degrees); up to 180 for views rotated on purpose.
    max_mismatch : the largest fraction of its expected atoms the best map may get
        wrong (default: :func:`max_registration_mismatch` at ``tol_A``).

    Returns
    -------
    Identification

    Raises
    ------
    IdentificationError
        If no map between the views is found (no common defects and no ``guess``,
        or more atoms wrong than ``max_mismatch``) or the views do not overlap.
    """
    p1, p2 = _checked_positions(positions1, positions2)
    max_rotation_deg = 180.0 if max_rotation_deg is None else float(max_rotation_deg)
    max_mismatch = max_registration_mismatch(tol_A) if max_mismatch is None else max_mismatch
    net1, net2 = network1 or bond_network(p1), network2 or bond_network(p2)
    el1 = np.ones(len(p1), bool) if eligible1 is None else np.asarray(eligible1, bool)
    el2 = np.ones(len(p2), bool) if eligible2 is None else np.asarray(eligible2, bool)
    C = flat_compression(tilt1_deg, tilt2_deg, axis_deg)
    u = np.array([np.cos(np.radians(axis_deg)), np.sin(np.radians(axis_deg))])
    warnings = []
    if guess is not None:
        M0, t0 = np.asarray(guess[0], float), np.asarray(guess[1], float)
        n_anchor, margin, ambiguous, method, mismatch = 0, 0, False, "guess", float("nan")
    else:
        M0, t0, n_anchor, margin, ambiguous, mismatch = _register(
            p1, p2, net1, net2, el1, el2, C, scale_range, tol_A, u, drift_A, fields, warnings,
            max_rotation_deg, max_mismatch)
        method = "marker atoms"
    pairs, M, t, n_rej = _pairs_on_map(p1, p2, net1, net2, el1, el2, M0, t0, tol_A, u,
                                       drift_A, (tilt1_deg, tilt2_deg, axis_deg))
    along_rms = float(np.sqrt(np.mean(_along_axis(p1[pairs[:, 0]], p2[pairs[:, 1]], M, t,
                                                  u) ** 2)))
    rot, scale = _rotation_and_scale(p1[pairs[:, 0]] @ C.T, p2[pairs[:, 1]], scale_range)
    frac, unmatched1, unmatched2 = _coverage(p1, p2, el1, el2, M, t, pairs)
    if frac < 0.8:
        warnings.append(_few_identified_text(frac, guess is None and max_rotation_deg < 180,
                                             max_rotation_deg))
    return Identification(
        pairs=pairs, matrix=M, shift_A=t, rotation_deg=rot, scale=scale,
        matched_fraction=frac, unmatched1=unmatched1, unmatched2=unmatched2,
        n_anchors=n_anchor, anchor_margin=margin,
        ambiguous=ambiguous, method=method, n_rejected=n_rej, warnings=warnings,
        mismatch_fraction=mismatch,
        params=dict(tilt1_deg=tilt1_deg, tilt2_deg=tilt2_deg, axis_deg=axis_deg,
                    tol_A=tol_A, seed=seed, scale_range=list(scale_range), drift_A=drift_A,
                    max_rotation_deg=max_rotation_deg, max_mismatch=float(max_mismatch),
                    along_axis_rms_A=along_rms, guess=None if guess is None else "given"))


def _rotation_and_scale(src, dst, scale_range):
    """The rotation (degrees) and magnification of the similarity ``dst ≈ S
    src``; an error where the magnification is beyond ``scale_range``."""
    S, _ = _similarity(src, dst)
    rot = float(np.degrees(np.arctan2(S[1, 0], S[0, 0])))
    scale = float(np.sqrt(abs(np.linalg.det(S))))
    if not scale_range[0] <= scale <= scale_range[1]:
        raise IdentificationError(
            f"the best map between the views magnifies view 2 by {scale:.3f}, outside the "
            f"searched {scale_range[0]}–{scale_range[1]}: the pixel sizes of the two views are "
            f"probably inconsistent (check --pixel-size2), or the views do not overlap")
    return rot, scale


def _few_identified_text(frac, searched, max_rotation_deg):
    return (f"only {frac:.0%} of the atoms in the overlap were identified"
            + (f" (rotations searched within ±{max_rotation_deg:g}°: for a view turned "
               f"further raise max_rotation_deg, --max-rotation)" if searched else ""))


def _checked_positions(positions1, positions2):
    """Both views' positions as (N, 2) float arrays, at least 3 finite atoms each."""
    p1 = np.asarray(positions1, float).reshape(-1, 2)
    p2 = np.asarray(positions2, float).reshape(-1, 2)
    for name, p in (("view 1", p1), ("view 2", p2)):
        if len(p) < 3:
            raise IdentificationError(f"{name} has {len(p)} atoms: fit atoms first")
        if not np.all(np.isfinite(p)):
            raise IdentificationError(f"{name} has NaN positions; drop those atoms")
    return p1, p2


def _register(p1, p2, net1, net2, el1, el2, C, scale_range, tol_A, u, drift_A, fields,
              warnings, max_rotation_deg=None, max_mismatch=1.0):
    """The map view 1 → view 2 from the marker atoms: (matrix, shift, anchors
    that agree, the rival's margin, ambiguous, mismatch); a warning where
    another map fits as well, an error where it gets too many atoms wrong."""
    m1, m2 = marker_atoms(net1, p1), marker_atoms(net2, p2)

    # markers 3 Å inside the field and away from masks, the registration's
    # atoms 1.5 Å inside the field (atoms fitted at and beyond a field's edge
    # are placed poorly, and the two fields end at different places)
    def inside(b, masks):
        if fields is None:
            return [interior_atoms(p, b) for p in (p1, p2)]
        return [eligible_atoms(p, f[1], f[0], f[2] if masks and len(f) > 2 else None, edge_A=b)
                for p, f in zip((p1, p2), fields)]

    (in1, in2), (reg1, reg2) = inside(3.0, True), inside(1.5, False)
    exp1, exp2 = inside(1.5, True)
    m1, m2 = m1 & in1, m2 & in2
    cands = candidate_maps(p1, p2, net1, net2, el1, el2, C, scale_range, m1, m2,
                           max_rotation_deg=max_rotation_deg)
    if not cands:
        raise IdentificationError(
            f"nothing non-periodic to register the views on: no marker atoms (atoms of "
            f"non-hexagonal rings, or with other than three bonds, away from the field "
            f"edge and masks) line up between the views ({int(m1.sum())} in view 1, "
            f"{int(m2.sum())} in view 2; rotations searched within ±{max_rotation_deg:g}° "
            f"of the nominal map: raise max_rotation_deg for views turned on purpose). A "
            f"pristine lattice repeats itself, so the shift between the views is "
            f"undetermined: pass guess=(matrix, shift), or check that both views show the "
            f"same area.")

    # registration grows over every atom inside the fields, masked or not;
    # a candidate's map, refined near where its markers voted, can be off far
    # from there: grown once, refitted to its pairs, grown on (as the final
    # pairing does), so that the right map is not judged on a partial growth
    def grow(M, t):
        pairs = _grow(p1, p2, net1, net2, reg1, reg2, M, t, tol_A, u, drift_A)
        if len(pairs) < 6:
            return pairs
        M2, t2 = _affine(p1[pairs[:, 0]], p2[pairs[:, 1]])
        return _grow(p1, p2, net1, net2, reg1, reg2, M2, t2, tol_A, u, drift_A, pairs)

    # an atom is expected to have a partner where the other view has atoms
    # away from its field's edge and its masks (a 2D fit leaves atoms under a
    # mask, which no map should have to pair)
    def covered(M, t):
        inv = np.linalg.inv(M)
        return (covered_by(p2[exp2], p1 @ M.T + t) & exp1,
                covered_by(p1[exp1], (p2 - t) @ inv.T) & exp2)

    best, rival, ties = register_views(
        cands, grow, lambda c, pr: judge(c, pr, p1, p2, reg1, reg2, m1, m2, covered, in1, in2))
    why = _periodic(best, ties)
    if why:
        raise IdentificationError(
            f"the overlap of the two views looks periodic: {why} (marker atoms — of "
            f"non-hexagonal rings, or with other than three bonds — {int(m1.sum())} in "
            f"view 1, {int(m2.sum())} in view 2). A pristine lattice repeats itself, so "
            f"the shift between the views is undetermined: pass guess=(matrix, shift), "
            f"or check that both views show the same area.")
    margin = float("inf") if rival is None else rival.score
    if ties:
        r = ties[0]
        warnings.append(
            f"identification ambiguous: another map (rotation {r.rotation_deg:.1f}°, "
            f"shift {r.shift[0]:.1f}, {r.shift[1]:.1f} Å) pairs as many atoms "
            f"({len(r.pairs)} against {len(best.pairs)}) and gets as many wrong "
            f"({r.score:+.0f}; a symmetric defect, or a periodic field). "
            f"The smaller rotation was taken; check the pairs.")
    return (best.matrix, best.shift, best.n_marker_agree, margin, bool(ties),
            _mismatch(best, m1, m2, tol_A, max_mismatch, max_rotation_deg, warnings))


def _mismatch(best, m1, m2, tol_A, max_mismatch, max_rotation_deg, warnings):
    """The fraction of its expected atoms the best map gets wrong; an error
    above ``max_mismatch``, a warning above ``MAX_MISMATCH``."""
    n_exp = int(best.expected[0].sum() + best.expected[1].sum())
    mismatch = float(best.penalty / max(n_exp, 1))
    if mismatch > max_mismatch:
        raise IdentificationError(
            f"the views cannot be registered reliably: the best map gets {mismatch:.0%} of "
            f"the {n_exp} atoms it expects wrong (unpaired, or a marker atom in one view and "
            f"not in the other), above the {max_mismatch:.0%} allowed at this noise "
            f"(identification tolerance {tol_A:.2f} Å, from the 2D fits' position "
            f"uncertainties; marker atoms {int(m1.sum())} in view 1, {int(m2.sum())} in "
            f"view 2). Bonds broken by noise then outnumber the defects' marker atoms, and "
            f"a map a lattice vector off scores as well as the right one (at a tenth of "
            f"the paper's dose most such maps were wrong). Record more dose per image or a "
            f"larger field, check the 2D fits, check that view 2 is not turned beyond the "
            f"±{max_rotation_deg:g}° searched (max_rotation_deg, --max-rotation), or pass "
            f"guess=(matrix, shift); max_mismatch (--max-mismatch) raises the limit at "
            f"the risk of a wrong map.")
    if mismatch > MAX_MISMATCH:
        warnings.append(
            f"the best map gets {mismatch:.0%} of the atoms it expects wrong (unpaired, or "
            f"unlike their partner; a right map ≈ 1–3 %): the views may not show the same "
            f"structure, or view 2 is turned beyond the ±{max_rotation_deg:g}° searched "
            f"(max_rotation_deg, --max-rotation)")
    return mismatch


def _pairs_on_map(p1, p2, net1, net2, el1, el2, M0, t0, tol_A, u, drift_A, nominal):
    """The pairs grown along bonds from the map, the map refitted to them,
    islands and holes filled, wrong topology and along-axis outliers dropped:
    (pairs, matrix, shift, number rejected)."""
    pairs = _grow(p1, p2, net1, net2, el1, el2, M0, t0, tol_A, u, drift_A)
    if len(pairs) < 3:
        raise IdentificationError(
            f"only {len(pairs)} atoms could be identified in both views: the views may "
            f"not overlap, or the nominal tilts ({nominal[0]}°, {nominal[1]}°) and axis "
            f"({nominal[2]}°) are far from the truth")
    M, t = _affine(p1[pairs[:, 0]], p2[pairs[:, 1]])
    # second pass with the fitted map picks up islands cut off by masks
    pairs = _grow(p1, p2, net1, net2, el1, el2, M, t, tol_A, u, drift_A, pairs)
    # atoms the bonds did not reach (a bond missing in one view's network):
    # placed from their matched neighbours, wherever they are
    pairs = _fill_holes(p1, p2, el1, el2, M, t, tol_A, u, drift_A, pairs)
    pairs, n_rej = _check_topology(pairs, net1, net2)
    M, t = _affine(p1[pairs[:, 0]], p2[pairs[:, 1]])
    # the along-axis test with the final map: outliers are wrong partners
    e = _along_axis(p1[pairs[:, 0]], p2[pairs[:, 1]], M, t, u)
    spread = 1.4826 * np.median(np.abs(e - np.median(e)))
    good = np.abs(e - np.median(e)) < max(0.3, 5 * spread)
    n_rej += int((~good).sum())
    pairs = pairs[good]
    if len(pairs) < 3:
        raise IdentificationError("no consistent identification between the views")
    M, t = _affine(p1[pairs[:, 0]], p2[pairs[:, 1]])
    return pairs, M, t, n_rej


def _coverage(p1, p2, el1, el2, M, t, pairs):
    """The fraction of the eligible atoms mapped into the other view's eligible
    hull that are paired, and those unpaired in each view."""
    in2 = covered_by(p2[el2], p1 @ M.T + t) & el1
    inv = np.linalg.inv(M)
    in1 = covered_by(p1[el1], (p2 - t) @ inv.T) & el2
    m1 = np.zeros(len(p1), bool)
    m1[pairs[:, 0]] = True
    m2 = np.zeros(len(p2), bool)
    m2[pairs[:, 1]] = True
    frac = float(np.sum(m1 & in2) / max(int(in2.sum()), 1))
    return frac, np.nonzero(in2 & ~m1)[0], np.nonzero(in1 & ~m2)[0]


def _periodic(best, ties, min_agree=4):
    """Why the registration is undetermined, or ``""``: no marker lines up, or
    maps tie along two directions (a 2D-periodic overlap; ties along one
    direction are a periodic boundary, which the larger overlap settles)."""
    if best is None:
        return "no candidate map put atoms on atoms"
    if best.n_marker_agree < min_agree:
        return f"the best map lines up only {best.n_marker_agree} marker atoms"
    same = [c.shift - best.shift for c in ties
            if abs((c.rotation_deg - best.rotation_deg + 180) % 360 - 180) < 2.0]
    for a in range(len(same)):
        for b in range(a):
            ua, ub = same[a], same[b]
            cross = abs(ua[0] * ub[1] - ua[1] * ub[0])
            if cross > np.sin(np.radians(20)) * np.linalg.norm(ua) * np.linalg.norm(ub):
                return ("maps shifted along two directions fit as well as the best "
                        f"({len(same)} ties)")
    return ""


def _along_axis(p1, p2, M, t, u):
    """Difference of the along-axis coordinates of matched atoms (Å): zero up
    to noise for the same atom, whatever its height."""
    return (np.atleast_2d(p2 - t) @ np.linalg.inv(M).T - np.atleast_2d(p1)) @ u


def _grow(p1, p2, net1, net2, el1, el2, M, t, tol, u, drift_A, pairs=None):
    """Match atoms along bonds from seeds, breadth first."""
    adj1, adj2 = net1.neighbours(), net2.neighbours()
    Minv = np.linalg.inv(M)
    q1 = p1 @ u                      # along-axis coordinates
    q2 = (p2 - t) @ Minv.T @ u
    part1 = -np.ones(len(p1), int)
    part2 = -np.ones(len(p2), int)
    if pairs is not None:
        part1[pairs[:, 0]] = pairs[:, 1]
        part2[pairs[:, 1]] = pairs[:, 0]
    tree2 = cKDTree(p2)
    mapped = p1 @ M.T + t
    d, nn = tree2.query(mapped)
    back, _ = cKDTree(mapped).query(p2[nn])
    # seeds: mutual nearest atoms that land well within tolerance
    ok = (d < tol) & el1 & el2[nn] & np.isclose(back, d) & (np.abs(q2[nn] - q1) < drift_A)
    ok &= _bonds_agree_all(nn, p1, p2, adj1, adj2, M, tol)
    order = np.argsort(d)
    queue = deque()
    for i in order:
        if not ok[i]:
            continue
        j = nn[i]
        if part1[i] < 0 and part2[j] < 0:
            if not _has_matched_neighbour(i, adj1, part1):
                part1[i], part2[j] = j, i
                queue.append(i)
    queue.extend(np.nonzero(part1 >= 0)[0])
    while queue:
        a = queue.popleft()
        b = part1[a]
        for a2 in adj1[a]:
            if part1[a2] >= 0 or not el1[a2]:
                continue
            want = p2[b] + M @ (p1[a2] - p1[a])
            best, best_d = -1, tol
            for b2 in adj2[b]:
                dd = np.linalg.norm(p2[b2] - want)
                if (dd < best_d and part2[b2] < 0 and el2[b2]
                        and abs(q2[b2] - q1[a2]) < drift_A):
                    best, best_d = b2, dd
            if best >= 0:
                part1[a2], part2[best] = best, a2
                queue.append(a2)
    i = np.nonzero(part1 >= 0)[0]
    return np.c_[i, part1[i]].astype(int)


def _fill_holes(p1, p2, el1, el2, M, t, tol, u, drift_A, pairs, r_A=3.0, passes=5):
    """Match the eligible atoms left out by the growth from the partners of
    their matched spatial neighbours (within ``r_A``): each neighbour predicts
    the atom's place in view 2 through the mapped difference vector, and the
    nearest free eligible view-2 atom within ``tol`` of the mean prediction is
    taken, if its along-axis coordinate agrees."""
    part1 = -np.ones(len(p1), int)
    part2 = -np.ones(len(p2), int)
    part1[pairs[:, 0]] = pairs[:, 1]
    part2[pairs[:, 1]] = pairs[:, 0]
    tree1, tree2 = cKDTree(p1), cKDTree(p2)
    Minv = np.linalg.inv(M)
    q1 = p1 @ u
    q2 = (p2 - t) @ Minv.T @ u
    for _ in range(passes):
        added = 0
        for a in np.nonzero((part1 < 0) & el1)[0]:
            nb = [n for n in tree1.query_ball_point(p1[a], r_A) if part1[n] >= 0]
            if len(nb) < 2:
                continue
            want = np.mean([p2[part1[n]] + M @ (p1[a] - p1[n]) for n in nb], axis=0)
            d, b = tree2.query(want)
            if (d < tol and part2[b] < 0 and el2[b] and abs(q2[b] - q1[a]) < drift_A):
                part1[a], part2[b] = b, a
                added += 1
        if not added:
            break
    i = np.nonzero(part1 >= 0)[0]
    return np.c_[i, part1[i]].astype(int)


def _padded(adj):
    """Neighbour lists as an (n, max degree) array, −1 where there is none."""
    width = max((len(a) for a in adj), default=0)
    out = -np.ones((len(adj), max(width, 1)), int)
    for k, a in enumerate(adj):
        out[k, :len(a)] = list(a)
    return out


def _bonds_agree_all(nn, p1, p2, adj1, adj2, M, tol, need=2):
    """For each atom i of view 1 and its candidate partner ``nn[i]``: does the
    seed look like its partner up close, at least ``need`` of its mapped bonds
    ending on a neighbour of the partner?  Where the map is off by a bond (far
    from where it was fitted) the nearest atom is on the other sublattice,
    whose bonds point the other way."""
    A1, A2 = _padded(adj1), _padded(adj2)[nn]                # (n, k1), (n, k2)
    has1, has2 = A1 >= 0, A2 >= 0
    bond = (p1[A1] - p1[:, None, :]) @ M.T                   # mapped bonds, (n, k1, 2)
    want = p2[nn][:, None, :] + bond
    d = np.linalg.norm(p2[A2][:, None, :, :] - want[:, :, None, :], axis=-1)
    hit = ((d < tol) & has2[:, None, :]).any(axis=2) & has1  # (n, k1)
    return hit.sum(axis=1) >= np.minimum(need, has1.sum(axis=1))


def _has_matched_neighbour(i, adj, part):
    return any(part[j] >= 0 for j in adj[i])


def _check_topology(pairs, net1, net2):
    """Drop pairs whose matched neighbours are not bonded to the partner."""
    adj1 = net1.neighbours()
    adj2 = [set(a) for a in net2.neighbours()]
    total = 0
    while True:
        part = dict(map(tuple, pairs))
        bad = []
        for a, b in pairs:
            nb = [part[x] for x in adj1[a] if x in part]
            if nb and sum(x in adj2[b] for x in nb) * 2 < len(nb):
                bad.append(a)
        if not bad:
            return pairs, total
        total += len(bad)
        pairs = pairs[~np.isin(pairs[:, 0], bad)]
