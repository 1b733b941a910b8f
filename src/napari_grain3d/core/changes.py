"""Atoms that changed between two exposures (the beam rotates bonds, removes
and adds atoms).

After the identification, each atom's neighbourhood is compared across the
two views.  An atom is flagged where the views disagree on what it is bonded
to (a bond rotated), or where it is in one view only (gone, added, or moved
too far to be identified):

* **gone / added**: an atom well inside the overlap with no partner and no
  atom of the other view within :data:`GONE_RADIUS_A` of where the map puts it
  (an atom the identification merely missed has one there);
* **moved**: a gone atom and an added atom within :data:`MOVED_RADIUS_A` of
  each other are one atom that moved (paired by the least total distance, ties
  to the pairing that keeps more bonds to matched neighbours);
* **bonds changed**: an atom next to a moved, gone or added one whose bonded
  neighbours, mapped through the pairing, are not the partner's bonded
  neighbours — counted only where the two atoms are clearly bonded in one view
  (< :data:`BONDED_A`) and clearly apart in the other (> :data:`APART_A`), so
  that a bond the 2D network drops in projection (a steep slope, the neighbour
  rules) is not a change.  A bond that differs with no atom moved, gone or
  added next to it is not flagged: a local misfit of one 2D fit (0.3–0.45 Å at
  a boundary core, measured on 128² px synthetic views) does that, a bond
  rotation cannot (its two atoms move by 1 Å).

A Stone–Wales rotation flags four atoms: the rotated pair and the two
neighbours that swap partners.  Moved atoms and their changed neighbours are
left out of the 3D fit (each view keeps its own 2D positions of them as
background).

A gone or added atom cannot be told from an atom one 2D fit missed (or
invented) until the images are consulted: it stays a candidate (and so do its
neighbours), and the reconstruction's 3D phase, which proposes every atom seen
in one view and keeps it where both images need it, decides.  An atom it
keeps was a fit miss, not a change; the others are confirmed
(:meth:`ChangedAtoms.confirmed`).  The candidates' neighbours stay in the fit
(present in both views, their positions agree within the noise).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from .identify import eligible_atoms

__all__ = ["changed_atoms", "ChangedAtoms", "CHANGE_MARGIN_A"]

GONE_RADIUS_A = 0.7     # the partner of a missed atom sits this close to its mapped place
MOVED_RADIUS_A = 1.6    # a gone and an added atom this close are one atom that moved
BONDED_A = 1.75         # clearly bonded in projection (graphene's bond: ≤ 1.42 Å)
APART_A = 2.05          # clearly not bonded (the network's cut is 2 Å)
CHANGE_MARGIN_A = 2.5   # atoms judged: this far inside both fields, so neighbours are seen


class ChangedAtoms:
    """The atoms flagged between view 1 and one other view.

    Parameters
    ----------
    view : int
        The other view's number (2, 3, …).
    n1, nk : int
        The number of 2D atoms of view 1 and of the other view.
    records : list of dict
        One dict per flagged atom: ``kind`` (``"bonds changed"``,
        ``"moved"``, ``"gone"``, ``"added"``), ``view1_index`` and
        ``view_index`` (2D indices, ``None`` where the atom is not there),
        ``views`` (the two views that differ), ``excluded_from_fit`` (moved
        atoms and their neighbours) and ``origin``: for a gone or added atom
        and its neighbours, ``(view, 2D index)`` of that atom (a candidate
        until the images decide), else None.

    Attributes
    ----------
    flagged1, flagged_k : (N1,), (Nk,) ndarray of bool
        The flagged atoms of view 1 and of the other view.
    exclude1, exclude_k : (N1,), (Nk,) ndarray of bool
        The flagged atoms to leave out of the 3D fit.
    """

    def __init__(self, view, n1, nk, records):
        self.view = int(view)
        self.records = records
        self.flagged1, self.flagged_k = np.zeros(n1, bool), np.zeros(nk, bool)
        self.exclude1, self.exclude_k = np.zeros(n1, bool), np.zeros(nk, bool)
        for r in records:
            for idx, flag, excl in ((r["view1_index"], self.flagged1, self.exclude1),
                                    (r["view_index"], self.flagged_k, self.exclude_k)):
                if idx is not None:
                    flag[idx] = True
                    excl[idx] |= r["excluded_from_fit"]

    @property
    def n_flagged(self) -> int:
        """The number of flagged atoms (records)."""
        return len(self.records)

    def confirmed(self, in_model1=(), in_model_k=(), unmoved1=()) -> "ChangedAtoms":
        """Without the gone and added atoms (and their neighbours) that the 3D
        model took in after all, and the moved atoms (and the bonds judged
        changed around them) that both images explain as one atom.

        Parameters
        ----------
        in_model1 : sequence of int, optional
            2D indices of view 1's atoms that the images needed.
        in_model_k : sequence of int, optional
            2D indices of the other view's atoms that the images needed.
        unmoved1 : sequence of int, optional
            2D indices (view 1) of "moved" atoms that one 3D atom explains in
            both images: a misplaced 2D fit, not a change.

        Returns
        -------
        ChangedAtoms
            The confirmed changes.
        """
        kept = {(1, int(i)) for i in in_model1} | {(self.view, int(i)) for i in in_model_k}
        unmoved = {int(i) for i in unmoved1}
        recs = [r for r in self.records
                if (r["origin"] is None or tuple(r["origin"]) not in kept)
                and r.get("moved_atom") not in unmoved]
        return ChangedAtoms(self.view, len(self.flagged1), len(self.flagged_k), recs)


def _neighbour_sets(net, n):
    nb = [set() for _ in range(n)]
    for a, b in np.asarray(net.bonds, int).reshape(-1, 2):
        nb[a].add(int(b))
        nb[b].add(int(a))
    return nb


def _flag_neighbours(kind, kinds, other_kinds, neighbours, judged, partner, origin,
                     view):
    """Flag the judged, paired neighbours of every atom of ``kind`` (in this
    view's records ``kinds``, their partners in ``other_kinds``); ``origin``
    records which atom (``(view, index)``) each was flagged for."""
    for a, k in list(kinds.items()):
        if k != kind:
            continue
        origin[(view, a)] = (view, a)
        for n in neighbours[a]:
            if judged[n] and partner[n] >= 0 and int(n) not in kinds:
                kinds[int(n)] = "bonds changed"
                other_kinds.setdefault(int(partner[n]), "bonds changed")
                origin[(view, int(n))] = (view, a)


def changed_atoms(positions1, positions_k, network1, network_k, pairs, matrix, shift_A,
                  fields, valid=(None, None), view=2,
                  margin_A: float = CHANGE_MARGIN_A, places=None) -> ChangedAtoms:
    """Atoms whose neighbourhood differs between view 1 and view ``view``.

    Parameters
    ----------
    positions1, positions_k : (N1, 2), (Nk, 2) array_like
        The two views' 2D positions (Å).
    network1, network_k : Network
        Their bond networks.
    pairs : (M, 2) array_like of int
        Identified pairs ``(view-1 index, view-k index)``.
    matrix, shift_A : (2, 2), (2,) array_like
        The identification's affine map view 1 → view k (shift in Å).
    fields : tuple
        ``((shape1, pixel_size1), (shape_k, pixel_size_k))``.
    valid : tuple of (ndarray of bool or None), optional
        Each view's valid-pixel map (masks), or None.
    view : int, optional
        The other view's number, for the records.
    margin_A : float, optional
        Only atoms this far inside both fields (and from masks) are judged (Å).
    places : tuple of two (N, 2) array_like, optional
        Where each view-1 atom is expected in view k and each view-k atom in
        view 1 (Å; from the 3D model's heights, the parallax an affine map
        misses); by default the affine map's.  NaN: never judged.

    Returns
    -------
    ChangedAtoms
        The flagged atoms and their records.
    """
    p1 = np.asarray(positions1, float).reshape(-1, 2)
    pk = np.asarray(positions_k, float).reshape(-1, 2)
    M, t = np.asarray(matrix, float), np.asarray(shift_A, float)
    q1, qk = _places(p1, pk, M, t, places)
    (sh1, P1), (shk, Pk) = fields
    judged1 = (eligible_atoms(p1, P1, sh1, valid[0], margin_A)
               & eligible_atoms(q1, Pk, shk, valid[1], margin_A))
    judgedk = (eligible_atoms(pk, Pk, shk, valid[1], margin_A)
               & eligible_atoms(qk, P1, sh1, valid[0], margin_A))
    part1 = -np.ones(len(p1), int)
    partk = -np.ones(len(pk), int)
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    part1[pairs[:, 0]] = pairs[:, 1]
    partk[pairs[:, 1]] = pairs[:, 0]
    nb1 = _neighbour_sets(network1, len(p1))
    nbk = _neighbour_sets(network_k, len(pk))

    # gone and added: no partner, and nothing of the other view where it should be
    d1, _ = cKDTree(pk).query(q1)
    dk, _ = cKDTree(q1).query(pk)
    gone = np.nonzero(judged1 & (part1 < 0) & (d1 > GONE_RADIUS_A))[0]
    added = np.nonzero(judgedk & (partk < 0) & (dk > GONE_RADIUS_A))[0]
    kind1, kindk = {}, {}
    if len(gone) and len(added):
        _pair_moved(gone, added, q1, pk, part1, partk, nb1, nbk, kind1, kindk)
    for g in gone:
        kind1.setdefault(int(g), "gone")
    for c in added:
        kindk.setdefault(int(c), "added")

    moved_of = _bonds_changed_near_moved(kind1, kindk, judged1, p1, pk, part1, partk, nb1, nbk)
    # a gone or added atom's bonded neighbours lost or gained a bond (candidates:
    # the images decide whether the atom is there, see the module notes)
    origin = {}
    _flag_neighbours("gone", kind1, kindk, nb1, judged1, part1, origin, 1)
    _flag_neighbours("added", kindk, kind1, nbk, judgedk, partk, origin, int(view))

    records = _records(kind1, kindk, part1, origin, int(view))
    for rec in records:         # which moved atom a changed bond was judged for
        a = rec["view1_index"]
        rec["moved_atom"] = (a if rec["kind"] == "moved" else moved_of.get(a)
                             if a is not None else None)
    return ChangedAtoms(view, len(p1), len(pk), records)


def _places(p1, pk, M, t, places):
    """View 1's atoms in view k and view k's in view 1: ``places`` or the
    affine map's; an atom without a prediction far away (never judged)."""
    if places is None:
        q1, qk = p1 @ M.T + t, (pk - t) @ np.linalg.inv(M).T
    else:
        q1, qk = (np.asarray(q, float).reshape(-1, 2) for q in places)
    return np.where(np.isfinite(q1), q1, -1e6), np.where(np.isfinite(qk), qk, -1e6)


def _bonds_changed_near_moved(kind1, kindk, judged1, p1, pk, part1, partk, nb1, nbk):
    """Flag the atoms bonded to a moved atom in either view whose bonds differ
    (kinds set in place); returns each flagged view-1 atom's moved atom."""
    near = {}
    for g, kind in kind1.items():
        if kind == "moved":
            for a in nb1[g] | {partk[m] for m in nbk[part1[g]] if partk[m] >= 0}:
                near.setdefault(int(a), int(g))
    moved_of = {}
    for a in sorted(near):
        if (judged1[a] and part1[a] >= 0 and int(a) not in kind1
                and _bonds_differ(a, p1, pk, part1, partk, nb1, nbk)):
            kind1[int(a)] = "bonds changed"
            kindk.setdefault(int(part1[a]), "bonds changed")
            moved_of[int(a)] = near[a]
    return moved_of


def _pair_moved(gone, added, q1, pk, part1, partk, nb1, nbk, kind1, kindk):
    """Gone and added atoms that are one atom moved: least total distance, ties
    to more bonds kept to matched neighbours (partners and kinds set in place)."""
    D = np.linalg.norm(q1[gone][:, None, :] - pk[added][None, :, :], axis=-1)
    shared = np.array([[sum(part1[b] in nbk[c] for b in nb1[g] if part1[b] >= 0)
                        for c in added] for g in gone], float)
    cost = np.where(D < MOVED_RADIUS_A, D - 0.05 * shared, 1e6)
    rows, cols = linear_sum_assignment(cost)
    for i, j in zip(rows, cols):
        if cost[i, j] < 1e5:
            g, c = gone[i], added[j]
            part1[g], partk[c] = c, g
            kind1[int(g)] = kindk[int(c)] = "moved"


def _bonds_differ(a, p1, pk, part1, partk, nb1, nbk):
    """Bonds changed at view-1 atom ``a``: a neighbour in one view that is
    clearly not one in the other."""
    b = part1[a]
    for n in nb1[a]:
        m = part1[n]
        if m >= 0 and m not in nbk[b] and np.linalg.norm(pk[m] - pk[b]) > APART_A \
                and np.linalg.norm(p1[n] - p1[a]) < BONDED_A:
            return True
    for m in nbk[b]:
        n = partk[m]
        if n >= 0 and n not in nb1[a] and np.linalg.norm(p1[n] - p1[a]) > APART_A \
                and np.linalg.norm(pk[m] - pk[b]) < BONDED_A:
            return True
    return False


def _records(kind1, kindk, part1, origin, view):
    """One record per flagged atom: view 1's first, then view k's alone."""
    records = []
    seen_k = set()
    for a, kind in sorted(kind1.items()):
        b = int(part1[a]) if part1[a] >= 0 else None
        if b is not None:
            seen_k.add(b)
        o = origin.get((1, a)) or (origin.get((view, b)) if b is not None else None)
        records.append(dict(kind=kind, view1_index=a, view_index=b, views=[1, view],
                            excluded_from_fit=o is None, origin=o))
    for c, kind in sorted(kindk.items()):
        if c not in seen_k:
            o = origin.get((view, c))
            records.append(dict(kind=kind, view1_index=None, view_index=c,
                                views=[1, view], excluded_from_fit=o is None, origin=o))
    return records
