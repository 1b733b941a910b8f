"""The map between two views: which affine map takes view 1's atoms onto view 2's.

The tilt geometry predicts the map up to view 2's in-plane rotation, its
magnification and a shift: a flat sheet seen at β2 instead of β1 is view 1
compressed across the axis by ``cos β2 / cos β1`` (``C``), then rotated,
magnified and shifted as the sample was re-found.  Graphene's lattice repeats,
so the lattice alone fixes the rotation modulo 60° and the magnification, and
the shift only up to a lattice vector.  What pins the rest is whatever does not
repeat, seen in *either* view:

* **marker atoms**: atoms of any non-hexagonal ring (closed or not, a face
  too large to be a ring included), atoms with fewer or more than three bonds
  inside the field (vacancies, boundaries,
  dangling bonds at defects).  Field edges and mask edges are not markers:
  the two fields end at different places on the sample, and contamination
  moves with parallax, grows between exposures and is often masked in one
  view only.

Registration therefore goes:

1. the rotation modulo 60° from the bond directions of both views (view 1's
   compressed by ``C``), the magnification from their lengths;
2. for each rotation ``ψ + k·60°`` (all map the lattice onto itself), shifts
   voted for by every pair of marker atoms (one per view), the peaks refined
   on all atoms (nearest-neighbour affine fit);
3. each candidate map grown along the bonds (:mod:`identify`) and judged by a
   penalty that does not grow with the overlap: atoms that should have a
   partner but have none, and matched atoms that are markers in one view and
   not in the other.  A lattice vector off lines up the hexagons but not the
   markers, so it pays for every marker.

The best map wins; a rival with a penalty within ``margin`` of it that also
pairs as many atoms (and pairs them differently) makes the result ambiguous.
Of two maps a period apart along a periodic boundary, the one that pairs more
of the overlap wins.  Among tied maps the
smallest in-plane rotation wins, as a microscope's re-found view is rotated by
a few degrees at most.  With no markers agreeing under any map the overlap is
periodic and the shift cannot be known: that is refused here, and
:func:`identify.identify_atoms` refuses a best map that gets too many of its
atoms wrong for the noise (``max_mismatch``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi
from scipy.spatial import ConvexHull, cKDTree

from .network import Network

__all__ = ["Registration", "interior_atoms", "marker_atoms", "covered_by", "lattice_rotation", "register_views"]


@dataclass
class Registration:
    """One candidate map view 1 → view 2 (``p2 ≈ matrix @ p1 + shift``) with its score.

    Parameters
    ----------
    matrix : (2, 2) ndarray
        The map's linear part.
    shift : (2,) ndarray
        Its shift (Å).
    rotation_deg : float
        Its in-plane rotation (degrees, +x toward +y).
    votes : int, optional
        Marker-atom pairs that voted for its shift.
    pairs : (M, 2) ndarray of int or None, optional
        The pairs ``(view-1 index, view-2 index)`` grown from it; None until
        grown.
    penalty : float, optional
        The atoms it gets wrong (both views' bad atoms).
    score : float, optional
        For a rival: how many more atoms it gets wrong than the best map.
    n_marker_agree : int, optional
        Pairs whose two atoms are both markers.
    n_expected : int, optional
        View 1's atoms the map expects to have a partner.
    bad, expected : tuple of (ndarray of bool) or None, optional
        Per view, the bad atoms and the atoms expected to have a partner.
    tied : bool, optional
        Whether it ties with the best map.
    centre : (2,) ndarray or None, optional
        Mean view-1 position (Å) of the markers that voted for it, where
        the refinement starts.
    """

    matrix: np.ndarray
    shift: np.ndarray
    rotation_deg: float
    votes: int = 0
    pairs: np.ndarray | None = None
    penalty: float = np.inf
    score: float = np.inf
    n_marker_agree: int = 0
    n_expected: int = 0
    bad: tuple | None = None
    expected: tuple | None = None
    tied: bool = False
    centre: np.ndarray | None = None


def interior_atoms(positions, border_A: float = 3.0) -> np.ndarray:
    """Atoms away from the field's edge.

    Parameters
    ----------
    positions : (N, 2) or (N, 3) array_like
        Positions (Å); only x, y are used.
    border_A : float, optional
        The edge's width (Å).

    Returns
    -------
    (N,) ndarray of bool
        Atoms farther than ``border_A`` from the convex hull of all atoms.
    """
    p = np.asarray(positions, float)[:, :2]
    if len(p) < 4:
        return np.zeros(len(p), bool)
    hull = ConvexHull(p)
    # facet equations n·x + b ≤ 0 inside, with unit normals: −(n·x + b) is the
    # distance to that facet
    depth = -(p @ hull.equations[:, :2].T + hull.equations[:, 2]).max(axis=1)
    return depth > border_A


def marker_atoms(net: Network, positions, border_A: float = 3.0) -> np.ndarray:
    """(N,) bool: atoms that mark non-periodic content.

    Parameters
    ----------
    net : Network
        The view's bond network.
    positions : (N, 2) or (N, 3) array_like
        Its positions (Å).
    border_A : float, optional
        As for :func:`interior_atoms`.

    Returns
    -------
    (N,) ndarray of bool
        Atoms of a non-hexagonal ring, with a coordination other than three,
        or on a face too large to be a ring (a hole), away from the field's
        edge (which is not a feature of the sample; see
        :func:`interior_atoms`).
    """
    # an atom on fewer rings than bonds borders a face too large to be a ring:
    # inside the field that is a hole in the network (an open boundary core,
    # a pore), as non-periodic as any ring; whether a wide core closes as an
    # 11-ring or stays open differs between views and along the boundary
    n_rings = np.array([len(r) for r in net.atom_rings], int)
    odd = net.non_hexagonal() | (net.coordination != 3) | (n_rings < net.coordination)
    return odd & interior_atoms(positions, border_A)


def _bond_angles_lengths(net: Network, positions, keep, C=None):
    b = net.bonds
    b = b[keep[b[:, 0]] & keep[b[:, 1]]]
    v = positions[b[:, 1], :2] - positions[b[:, 0], :2]
    if C is not None:
        v = v @ C.T
    return np.degrees(np.arctan2(v[:, 1], v[:, 0])), np.hypot(v[:, 0], v[:, 1])


def lattice_rotation(net1: Network, p1, keep1, net2: Network, p2, keep2, C,
                     n_peaks: int = 3):
    """In-plane rotation(s) modulo 60° and the magnification of view 2.

    The bond directions of view 1 (compressed by ``C``) and of view 2, folded
    modulo 60°, are cross-correlated; each peak is a rotation that lines up a
    lattice of view 1 with one of view 2 (a grain boundary has two lattices,
    so the true rotation and, weaker, the rotations swapping the grains).

    Parameters
    ----------
    net1, net2 : Network
        The two views' bond networks.
    p1, p2 : (N1, 2), (N2, 2) ndarray
        Their positions (Å).
    keep1, keep2 : (N1,), (N2,) ndarray of bool
        The atoms whose bonds count (both ends kept).
    C : (2, 2) ndarray
        The tilt's compression of view 1 (see the module docstring).
    n_peaks : int, optional
        At most this many rotations.

    Returns
    -------
    rotations_deg : list of float
        Rotations in (−30, 30] (degrees), strongest first.
    scale : float
        Median bond length of view 2 over that of compressed view 1.
    """
    a1, l1 = _bond_angles_lengths(net1, p1, keep1, C)
    a2, l2 = _bond_angles_lengths(net2, p2, keep2)
    if len(a1) < 3 or len(a2) < 3:
        return [], 1.0
    nb = 240                                 # 0.25° bins over 60°
    h1 = np.bincount((np.mod(a1, 60.0) / 60.0 * nb).astype(int) % nb, minlength=nb)
    h2 = np.bincount((np.mod(a2, 60.0) / 60.0 * nb).astype(int) % nb, minlength=nb)
    h1 = ndi.gaussian_filter1d(h1.astype(float), 3.0, mode="wrap")
    h2 = ndi.gaussian_filter1d(h2.astype(float), 3.0, mode="wrap")
    # R[k] = Σ h2(θ) h1(θ − ψ_k), circular
    R = np.real(np.fft.ifft(np.fft.fft(h2) * np.conj(np.fft.fft(h1))))
    is_peak = (R == ndi.maximum_filter1d(R, 9, mode="wrap")) & (R > 0.3 * R.max())
    ks = np.nonzero(is_peak)[0]
    ks = ks[np.argsort(-R[ks])][:n_peaks]
    rots = []
    for k in ks:
        # sub-bin peak position (parabola through the three bins)
        y0, y1, y2 = R[(k - 1) % nb], R[k], R[(k + 1) % nb]
        den = y0 - 2 * y1 + y2
        off = 0.5 * (y0 - y2) / den if den != 0 else 0.0
        psi = (k + off) * 60.0 / nb
        rots.append(float((psi + 30.0) % 60.0 - 30.0))
    scale = float(np.median(l2) / np.median(l1))
    return rots, scale


def _rot(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s], [s, c]])


def _vote_shifts(q1, q2, bin_A=0.5, n_peaks=10, min_votes=2, p1=None):
    """Shifts ``t`` that put many marker atoms of view 1 (already mapped, ``q1``)
    onto marker atoms of view 2 (``q2``): a 2D histogram of all differences.
    Returns ``(t, votes, centre)`` per peak, ``centre`` the mean view-1
    position (``p1``) of the markers that voted for it."""
    if len(q1) == 0 or len(q2) == 0:
        return []
    d = (q2[None, :, :] - q1[:, None, :]).reshape(-1, 2)
    src = np.repeat(np.arange(len(q1)), len(q2))
    lo = d.min(axis=0) - bin_A
    idx = np.floor((d - lo) / bin_A).astype(int)
    shape = idx.max(axis=0) + 2
    H = np.zeros((shape[1], shape[0]))
    np.add.at(H, (idx[:, 1], idx[:, 0]), 1.0)
    # a shift may fall on a bin edge: count 2×2 neighbourhoods
    S = ndi.uniform_filter(H, 2, mode="constant") * 4
    peaks = (S == ndi.maximum_filter(S, 5, mode="constant")) & (S >= min_votes)
    r, c = np.nonzero(peaks)
    order = np.argsort(-S[r, c])[:n_peaks]
    out = []
    for k in order:
        centre = lo + (np.array([c[k], r[k]]) + 0.5) * bin_A
        near = np.all(np.abs(d - centre) < 1.5 * bin_A, axis=1)
        where = (q1 if p1 is None else p1)[src[near]].mean(axis=0)
        out.append((d[near].mean(axis=0), int(round(S[r[k], c[k]])), where))
    return out


def refine_affine(p1, p2, M, t, tol_A=0.5, centre=None,
                  radii=(8.0, 15.0, 25.0, 45.0, np.inf), min_pairs=6):
    """Nearest-neighbour refinement of ``p2 ≈ M p1 + t``, grown outward from
    ``centre`` (view-1 Å): a map a degree off is right near where the markers
    voted and a bond off far away, so the fit starts near and widens, with a
    similarity update while the area is small and a full affine one after."""
    tree2 = cKDTree(p2)
    centre = p1.mean(axis=0) if centre is None else np.asarray(centre, float)
    r1 = np.linalg.norm(p1 - centre, axis=1)
    for R in radii:
        for _ in range(2):
            sel = np.nonzero(r1 <= R)[0]
            d, j = tree2.query(p1[sel] @ M.T + t, distance_upper_bound=tol_A)
            ok = np.isfinite(d)
            if ok.sum() < min_pairs:
                break
            i, jj, dd = sel[ok], j[ok], d[ok]
            order = np.argsort(dd)          # each view-2 atom taken once, by its nearest
            _, first = np.unique(jj[order], return_index=True)
            i, jj = i[order][first], jj[order][first]
            if R < 30.0:
                S, u = _similarity_2d(p1[i] @ M.T + t, p2[jj])
                M, t = S @ M, S @ t + u
            else:
                X = np.c_[p1[i], np.ones(len(i))]
                sol, *_ = np.linalg.lstsq(X, p2[jj], rcond=None)
                M, t = sol[:2].T, sol[2]
    return M, t


def _similarity_2d(src, dst):
    """Least-squares ``dst ≈ S src + u`` with S a rotation times a scale."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    den = np.sum(a * a)
    if den <= 0:
        return np.eye(2), md - ms
    c = np.sum(a * b) / den
    s_ = np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) / den
    S = np.array([[c, -s_], [s_, c]])
    return S, md - S @ ms


def candidate_maps(p1, p2, net1, net2, el1, el2, C, scale_range=(0.9, 1.1),
                   marker1=None, marker2=None, max_candidates=24, max_rotation_deg=None):
    """Candidate maps view 1 → view 2, from the lattice and the marker atoms.

    Returns a list of :class:`Registration` (not yet grown), smallest in-plane
    rotation first among those with equal votes; with ``max_rotation_deg``
    only rotations within it of none (the lattice's rotation peak is found
    to a fraction of a degree, so 1° is allowed beyond it).
    """
    m1 = marker_atoms(net1, p1) if marker1 is None else marker1
    m2 = marker_atoms(net2, p2) if marker2 is None else marker2
    rots, scale = lattice_rotation(net1, p1, el1, net2, p2, el2, C)
    if not scale_range[0] <= scale <= scale_range[1]:
        scale = float(np.clip(scale, *scale_range))
    cands = []
    q1, q2 = p1[m1], p2[m2]
    for psi0 in rots:
        for k in range(6):
            psi = (psi0 + 60.0 * k + 180.0) % 360.0 - 180.0
            if max_rotation_deg is not None and abs(psi) > max_rotation_deg + 1.0:
                continue
            M = scale * _rot(psi) @ C
            for t, votes, centre in _vote_shifts(q1 @ M.T, q2, p1=q1):
                c = Registration(M, t, psi, votes)
                c.centre = centre
                cands.append(c)
    # many rotations × shifts: keep the best-voted, then refine on all atoms
    cands.sort(key=lambda c: (-c.votes, abs(c.rotation_deg)))
    out = []
    for c in cands[:3 * max_candidates]:
        M, t = refine_affine(p1[el1], p2[el2], c.matrix, c.shift, centre=c.centre)
        S = M @ np.linalg.inv(C)
        psi = float(np.degrees(np.arctan2(S[1, 0] - S[0, 1], S[0, 0] + S[1, 1])))
        dup = any(np.linalg.norm(o.shift - t) < 0.7 and abs(
            (o.rotation_deg - psi + 180) % 360 - 180) < 2.0 for o in out)
        if not dup:
            out.append(Registration(M, t, psi, c.votes))
        if len(out) >= max_candidates:
            break
    return out


def covered_by(ref, pts, r_A=2.0, min_near=3):
    """Points that land well inside the area covered by ``ref`` atoms.

    Parameters
    ----------
    ref : (N, 2) array_like
        The atoms covering the area (Å).
    pts : (K, 2) array_like
        The points (Å).
    r_A : float, optional
        The radius (Å) within which ``ref`` atoms are counted.
    min_near : int, optional
        The count needed (an atom site has its partner and three neighbours;
        a point beyond a field's last row has one or two).

    Returns
    -------
    (K,) ndarray of bool
        The points with at least ``min_near`` ``ref`` atoms within ``r_A``.
    """
    if len(ref) == 0:
        return np.zeros(len(pts), bool)
    n = cKDTree(ref).query_ball_point(pts, r_A, return_length=True)
    return np.asarray(n) >= min_near


def judge(cand: Registration, pairs, p1, p2, el1, el2, m1, m2, covered, in1=None, in2=None):
    """Fill in which atoms a grown candidate gets wrong.

    ``covered(M, t)`` returns ``(expected1, expected2)``: the eligible atoms of
    each view that the map puts well inside the other view's eligible area
    (see :func:`covered_by`).  An expected atom is *bad* when it found no
    partner, or when it is a marker and its partner is not (or the reverse).
    Marker disagreements count only between atoms interior to both fields
    (``in1``, ``in2``): next to a field's edge an atom lacks bonds whatever the
    map.
    """
    M, t = cand.matrix, cand.shift
    if len(pairs) >= 3:
        X = np.c_[p1[pairs[:, 0]], np.ones(len(pairs))]
        sol, *_ = np.linalg.lstsq(X, p2[pairs[:, 1]], rcond=None)
        M, t = sol[:2].T, sol[2]
    exp1, exp2 = covered(M, t)
    bad1, bad2 = exp1.copy(), exp2.copy()      # unmatched until matched
    agree = 0
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        a, b = m1[i], m2[j]
        both = np.ones(len(pairs), bool) if in1 is None else in1[i] & in2[j]
        wrong = (a ^ b) & both
        bad1[i] = wrong & exp1[i]
        bad2[j] = wrong & exp2[j]
        agree = int(np.sum(a & b))
    cand.pairs = pairs
    cand.bad = (bad1, bad2)
    cand.expected = (exp1, exp2)
    cand.penalty = float(bad1.sum() + bad2.sum())
    cand.n_marker_agree = agree
    cand.n_expected = int(exp1.sum())
    return cand


def compare(a: Registration, b: Registration):
    """How many more atoms ``a`` gets wrong than ``b`` where both expect a
    partner, and how many both get wrong there together.  Atoms that either
    map leaves outside the overlap do not count, so the 2D fits' own errors
    (the same under every map) cancel."""
    d, n = 0.0, 0.0
    for k in (0, 1):
        common = a.expected[k] & b.expected[k]
        na, nb = float(np.sum(a.bad[k] & common)), float(np.sum(b.bad[k] & common))
        d += na - nb
        n += na + nb
    return d, n


def register_views(cands, grow, judge_one, margin: float = 3.0, overlap_cost: float = 0.15,
                   pair_slack: float = 0.02):
    """Grow and judge every candidate; choose the best.

    Candidates are compared two at a time on the atoms both expect
    (:func:`compare`); one wins when it gets ``margin`` fewer atoms wrong.
    Ties go to the smaller in-plane rotation, then to the larger overlap (the
    microscopist re-found the same area; a periodic boundary ties along its
    period).

    Parameters
    ----------
    cands : list of Registration
        The candidate maps (:func:`candidate_maps`).
    grow : callable
        ``grow(M, t)`` → the pairs that map grows to.
    judge_one : callable
        ``judge_one(candidate, pairs)`` fills in its bad atoms and returns it.
    margin : float, optional
        Atoms fewer wrong for one candidate to beat another (beyond the
        count's scatter).
    overlap_cost : float, optional
        The cost of each expected atom a candidate's overlap lacks against
        the other's.
    pair_slack : float, optional
        A rival ties only when it also pairs as many atoms, to this fraction
        (or 3 atoms).

    Returns
    -------
    best : Registration or None
        The best map (None where no candidate grows to 3 pairs).
    rival : Registration or None
        The strongest other candidate pairing the atoms differently.
    ties : list of Registration
        Those of the others that tie with the best: no fewer atoms wrong and
        as many atoms paired.
    """
    judged = [judge_one(c, grow(c.matrix, c.shift)) for c in cands]
    judged = [c for c in judged if c.pairs is not None and len(c.pairs) >= 3]
    if not judged:
        return None, None, []

    def preferred(c):
        return (abs(c.rotation_deg) > 10.0, -c.n_expected)

    def beats(a, b):
        d, n = compare(a, b)
        # a map that overlaps less has fewer atoms to get wrong: overlap lost
        # costs (7 atoms ≈ one bad atom: a 2D fit's missed atom spoils ~10
        # atoms of a period's strip of ~100, which a map a period off leaves
        # out; held-out pairs at a third of the dose all right at 0.11-0.2),
        # and where the networks differ anyway (bonds near the 2 Å cut-off)
        # the count scatters: allow for it
        d += overlap_cost * max(b.n_expected - a.n_expected, 0)
        return d < -(margin + np.sqrt(n / 2))

    # the best is a candidate no other beats, the preferred one among those
    unbeaten = [c for c in judged if not any(beats(o, c) for o in judged if o is not c)]
    pool = unbeaten or judged
    best = min(pool, key=lambda c: (preferred(c), c.penalty))
    best_set = set(map(tuple, best.pairs.tolist()))
    others = []
    for c in judged:
        if c is best:
            continue
        common = sum(tuple(q) in best_set for q in c.pairs.tolist())
        if common < 0.5 * len(c.pairs):
            c.score = compare(c, best)[0]
            # a tie is a map as good on every count: as few atoms wrong and as
            # many paired (a map a period off along a periodic boundary pairs
            # a period's strip fewer: the overlap says which is right)
            c.tied = not beats(best, c) and len(c.pairs) >= len(best.pairs) - max(
                3.0, pair_slack * len(best.pairs))
            others.append(c)
    others.sort(key=lambda c: c.score)
    rival = others[0] if others else None
    ties = [c for c in others if c.tied]
    return best, rival, ties
