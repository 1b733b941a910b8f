"""Pairs that follow the sample: every atom's place in each view predicted from
the current 3D model.

The identification pairs atoms through one affine map per view, grown along
bonds; on a strongly corrugated field the parallax of the heights moves atoms
beyond any affine map (1 Å and more across an 80 Å field kinked by 14°), and
where the growth stops those atoms stay unpaired, or are taken for atoms that
changed between the exposures.  After phase 1 the heights are known: a model
atom's place in view k is its projection, an atom outside the model is lifted
to 3D at the height of the model atoms around it, and pairs are the mutual
nearest atoms within the 2D noise of those places.  The pairs grown along
bonds stay; what they missed is filled.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def lift_to_3d(points, matrix, shift, ref_xy, ref_z, radius_A: float = 4.0, k: int = 6):
    """3D positions of one view's 2D points at the heights of nearby model atoms.

    Parameters
    ----------
    points : (N, 2) array_like
        The view's 2D positions (Å).
    matrix, shift : (2, 3), (2,) array_like
        The view's projection ``p = matrix @ r + shift``.
    ref_xy, ref_z : (M, 2), (M,) array_like
        The model atoms' places in this view (Å) and their heights.
    radius_A : float, optional
        Model atoms farther than this do not count.
    k : int, optional
        At most this many model atoms, weighted by inverse distance.

    Returns
    -------
    (N, 3) ndarray
        The 3D positions; NaN where no model atom is near.
    """
    pts = np.asarray(points, float).reshape(-1, 2)
    ref_xy = np.asarray(ref_xy, float).reshape(-1, 2)
    out = np.full((len(pts), 3), np.nan)
    if len(ref_xy) == 0 or len(pts) == 0:
        return out
    kk = min(k, len(ref_xy))
    d, j = cKDTree(ref_xy).query(pts, k=kk, distance_upper_bound=radius_A)
    d, j = d.reshape(len(pts), kk), j.reshape(len(pts), kk)
    ok = np.isfinite(d)
    w = np.where(ok, 1.0 / (d + 0.5), 0.0)
    zs = np.asarray(ref_z, float)[np.minimum(j, len(ref_xy) - 1)]
    have = w.sum(axis=1) > 0
    z = np.where(have, np.sum(w * zs, axis=1) / np.maximum(w.sum(axis=1), 1e-300), np.nan)
    M = np.asarray(matrix, float)
    rhs = pts - np.asarray(shift, float) - np.outer(z, M[:, 2])
    xy = np.linalg.solve(M[:, :2], rhs[have].T).T
    out[have] = np.c_[xy, z[have]]
    return out


def atoms_in_3d(positions, column, r, matrix, shift):
    """Every 2D atom of one view in 3D: a model atom's own position, the
    others lifted (:func:`lift_to_3d`) to their model neighbours' heights.

    ``column`` is the view's column of the model's index (−1 where the
    view lacks the model atom); returns (N, 3), NaN where unknown."""
    p = np.asarray(positions, float).reshape(-1, 2)
    col = np.asarray(column, int)
    has = col >= 0
    ref_xy = r @ np.asarray(matrix, float).T + shift
    out = lift_to_3d(p, matrix, shift, ref_xy, r[:, 2])
    out[col[has]] = r[has]
    return out


def mutual_pairs(q, p, free_q, free_p, tol_A):
    """Pairs ``(i, j)`` of free predicted places ``q[i]`` and free atoms
    ``p[j]`` that are each other's nearest within ``tol_A``."""
    iq, ip = np.flatnonzero(free_q & np.isfinite(q).all(axis=1)), np.flatnonzero(free_p)
    if len(iq) == 0 or len(ip) == 0:
        return np.zeros((0, 2), int)
    d, j = cKDTree(p[ip]).query(q[iq], distance_upper_bound=tol_A)
    ok = np.isfinite(d)
    i, j = iq[ok], ip[j[ok]]
    _, back = cKDTree(q[iq]).query(p[j])
    mutual = iq[back] == i
    return np.c_[i[mutual], j[mutual]].astype(int)


def pair_by_heights(geom, th, r, index, models, eligible, kept_pairs, tol_A, rejected=(),
                    max_fronts: int = 40):
    """View 1's pairs with every other view at the places the heights predict.

    Parameters
    ----------
    geom, th : _Geometry, ndarray
        The views' geometry and its parameters (phase 1's).
    r : (N, 3) ndarray
        The model atoms (rows of ``index``).
    index : (N, K) int ndarray
        Each model atom's 2D index per view (−1 where absent).
    models : list of Model2D
        The 2D models.
    eligible : list of (N_k,) bool ndarray
        The atoms that may be in the model, per view.
    kept_pairs : list of (M_k, 2) int ndarray
        The pairs of view 1 with view k found along the bonds: they stay.
    tol_A : float
        How far an atom may be from its predicted place (Å).
    rejected : iterable of set, optional
        Per view k ≥ 2, the pairs ``(a, b)`` phase 1 found inconsistent:
        not paired again.
    max_fronts : int, optional
        How many times the pairs found are added to the heights that place
        the atoms further out (each front reaches ≈ 4 Å beyond the last).

    Returns
    -------
    pairs : list of (M_k, 2) int ndarray
        View 1 with each view k ≥ 2.
    places : list of tuple
        Per view k ≥ 2, ``(view-1 atoms' places in view k, view-k atoms'
        places in view 1)`` (Å, NaN where unknown), for the change test.
    """
    Ms, ts = geom.matrices(th), geom.shifts(th)
    p1 = np.asarray(models[0].positions, float)
    rejected = list(rejected) or [set() for _ in models[1:]]
    pairs, places = [], []
    for k in range(1, len(models)):
        pk = np.asarray(models[k].positions, float)
        kept = np.asarray(kept_pairs[k - 1], int).reshape(-1, 2)
        ref, ref_idx = r, index[:, [0, k]]
        new = np.zeros((0, 2), int)
        # the front grows: atoms paired here join the heights that place the next
        for _ in range(max_fronts):
            R1 = atoms_in_3d(p1, ref_idx[:, 0], ref, Ms[0], ts[0])
            Rk = atoms_in_3d(pk, ref_idx[:, 1], ref, Ms[k], ts[k])
            q1, qk = R1 @ Ms[k].T + ts[k], Rk @ Ms[0].T + ts[0]
            taken = np.vstack([kept, new])
            free1, freek = eligible[0].copy(), eligible[k].copy()
            free1[taken[:, 0]] = False
            freek[taken[:, 1]] = False
            more = mutual_pairs(q1, pk, free1, freek, tol_A)
            if rejected[k - 1] and len(more):
                more = more[[tuple(x) not in rejected[k - 1] for x in more.tolist()]]
            if not len(more):
                break
            new = np.vstack([new, more])
            ref = np.vstack([ref, R1[more[:, 0]]])
            ref_idx = np.vstack([ref_idx, more])
        pairs.append(np.vstack([kept, new]).astype(int))
        places.append((q1, qk))
    return pairs, places


__all__ = ["lift_to_3d", "atoms_in_3d", "mutual_pairs", "pair_by_heights"]
