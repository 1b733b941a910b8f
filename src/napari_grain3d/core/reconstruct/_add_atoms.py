"""Atoms that one view's 2D model missed, added in 3D where both images need them.

Beyond the paper, which never adds atoms in 3D.  After phase 2, every atom of
one view's 2D model that is not in the 3D model, well inside its own image
(``eligible``) and predicted well inside the other image, is proposed:

* its height is the mean height of its bonded neighbours in that view's
  network that are model atoms (else of the model atoms within 3 Å);
* its x, y are its 2D position back-projected from that view at that height;
* if the other view has an unidentified atom within 0.7 Å of the predicted
  position, the two are taken as one atom seen twice.

The proposal's 3D position is refined against both images (the rest held),
and it is kept when the images' loss (deviance, or χ² for Gaussian noise, so
in noise units) drops by at least ``add_atoms_min_gain`` in the view that did
not have it, and the view that had it is not worse by more than 3σ (its 2D
position is now a projection).  A noise blob fitted as an atom in one view
fails: the other image has nothing there, and an atom of a carbon's
intensity costs far more than it gains.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from scipy.optimize import minimize
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..identify import eligible_atoms
from ..simulate import render
from ._parallax import lift_to_3d

PAIR_RADIUS_A = 0.7     # an unidentified atom of the other view this close is the same atom
MISPLACED_RADIUS_A = 1.2  # ... this close, the same atom if both images agree (a 2D fit off)
MIN_SEPARATION_A = 0.9  # closer than this to a model atom in 3D: a duplicate
DISTINCT_A = 1.2        # two atoms refined together must end this far apart (else one atom)
VIEW_COST_MAX = 9.0     # 3σ: the view that saw it may not object more than this


def _units(v, loss):
    """The loss's noise unit: 1 for the deviance, σ² per pixel for least squares."""
    return 1.0 if v.prob.poisson else max(loss / max(v.prob.n_valid, 1), 1e-300)


class _Local:
    """One view's image model around a proposal: the current model image plus
    or minus single atoms, and the loss on a window (exact: nothing else
    changes outside the footprints)."""

    def __init__(self, v, M, t, r):
        self.v, self.M, self.t = v, M, t
        pos, amp, table, model = v.state(M, t, r, derivs=False)
        self.base, self.table = model, table
        self.amp = float(v.scale * v.Zg[0])
        self.rad = int(np.ceil(table.radius)) + 2

    def window(self, pts_px, slack_px):
        p = np.asarray(pts_px, float).reshape(-1, 2)
        H, W = self.base.shape
        lo = np.floor(p.min(axis=0) - self.rad - slack_px).astype(int)
        hi = np.ceil(p.max(axis=0) + self.rad + slack_px).astype(int) + 1
        c0, r0 = max(lo[0], 0), max(lo[1], 0)
        c1, r1 = min(hi[0], W), min(hi[1], H)
        return r0, r1, c0, c1

    def loss(self, win, add_px=(), remove_px=()):
        r0, r1, c0, c1 = win
        img = self.base[r0:r1, c0:c1].copy()
        off = np.array([c0, r0], float)
        for sign, pts in ((1.0, add_px), (-1.0, remove_px)):
            pts = np.asarray(pts, float).reshape(-1, 2)
            if len(pts):
                img += sign * render(img.shape, pts - off, self.amp, self.table, 0.0)
        prob = self.v.prob
        d, ok = prob.data[r0:r1, c0:c1], prob.valid[r0:r1, c0:c1]
        if prob.poisson:
            m = np.maximum(img, 1e-9)
            with np.errstate(divide="ignore", invalid="ignore"):
                term = np.where(d > 0, d * np.log(d / m), 0.0) - (d - m)
            return 2.0 * float(np.sum(term[ok]))
        res = np.where(ok, img - d, 0.0)
        return float(np.sum(res * res))


def image_context(views, geom, th, r):
    """What the image tests share: each view's projection matrix and shift,
    its local image model (:class:`_Local`, the model image rendered once)
    and its loss's noise unit.  Build it once for several tests at one state."""
    Ms, ts = geom.matrices(th), geom.shifts(th)
    loc = [_Local(v, M, t, r) for v, M, t in zip(views, Ms, ts)]
    return Ms, ts, loc, [_units(v, v.prob.loss(lc.base)) for v, lc in zip(views, loc)]


def propose_atoms(views, geom, th, r, models, indices, networks, valid_views, edge_A,
                  min_gain, exclude=None, context=None):
    """Test every one-view atom as a 3D atom; return the accepted ones.

    Parameters
    ----------
    views : the two phase-2 image views (their current probe/scale/background).
    geom, th : the geometry parameterisation and its values.
    r : (N, 3) model atoms.
    models, indices : the two Model2D and the model atoms' index in each.
    networks : each view's bond network (of all its 2D atoms).
    valid_views : the two :class:`View` (shape, pixel size, valid pixels).
    edge_A : atoms closer than this to an edge or mask are not proposed.
    min_gain : the loss drop (noise units) the other view must show.
    exclude : optional per view (N_k,) bool, 2D atoms never proposed nor taken
        as partners (atoms that changed between the exposures).
    context : optional, :func:`image_context` of this state (built if None).

    Returns
    -------
    list of dict, one per tested proposal: ``view`` (1 or 2, the view that saw
    it), ``index`` (its 2D index there), ``partner`` (the other view's 2D index,
    or −1), ``position_A`` (refined 3D), ``gain`` per view, ``accepted``.
    """
    Ms, ts, loc, units = image_context(views, geom, th, r) if context is None else context
    out = []
    for k in (0, 1):
        j = 1 - k
        mk, mj = models[k], models[j]
        in_model = [np.zeros(m.n_atoms, bool) for m in models]
        for m, idx, flag in zip(models, indices, in_model):
            flag[idx[idx >= 0]] = True
        if exclude is not None:         # as if in the model: neither proposed nor partner
            in_model = [f | np.asarray(x, bool) for f, x in zip(in_model, exclude)]
        where_k = -np.ones(mk.n_atoms, int)
        ok_idx = indices[k] >= 0
        where_k[indices[k][ok_idx]] = np.nonzero(ok_idx)[0]
        vk, vj = valid_views[k], valid_views[j]
        el = eligible_atoms(mk.positions, vk.pixel_size, vk.shape, vk.valid, edge_A)
        cand = np.nonzero(el & ~in_model[k])[0]
        if not len(cand):
            continue
        proj_k = r @ Ms[k].T + ts[k]
        tree_k = cKDTree(proj_k)
        free_j = np.nonzero(~in_model[j])[0]
        tree_free_j = cKDTree(mj.positions[free_j]) if len(free_j) else None
        # background rows: model k's atoms not in the model, in order
        nbrs = _neighbours(networks[k], mk.n_atoms)
        ctx = SimpleNamespace(k=k, j=j, mk=mk, mj=mj, r=r, Ms=Ms, ts=ts, views=views, loc=loc,
                              units=units, where_k=where_k, nbrs=nbrs, tree_k=tree_k,
                              free_j=free_j, tree_free_j=tree_free_j, vj=vj, edge_A=edge_A,
                              min_gain=min_gain)
        out += [p for p in (_propose_one(int(c), ctx) for c in cand) if p is not None]
    return _resolve(out)


def _propose_one(c, x):
    """View ``x.k``'s atom ``c`` as a 3D atom: at its neighbours' mean height,
    refined against both images' local windows; None where it cannot be
    tested (no height to start from, outside view j, a pair seen from view 2)."""
    k, j, mk, mj, r, Ms, ts, views, loc = x.k, x.j, x.mk, x.mj, x.r, x.Ms, x.ts, x.views, x.loc
    zs = [r[x.where_k[b], 2] for b in x.nbrs[c] if x.where_k[b] >= 0]
    if not zs:
        zs = [r[i, 2] for i in x.tree_k.query_ball_point(mk.positions[c], 3.0)]
    if not zs:
        return None
    z = float(np.mean(zs))
    M, t = Ms[k], ts[k]
    r_c = np.r_[np.linalg.solve(M[:, :2], mk.positions[c] - t - M[:, 2] * z), z]
    pj = Ms[j] @ r_c + ts[j]
    if not eligible_atoms(pj[None], x.vj.pixel_size, x.vj.shape, x.vj.valid, x.edge_A)[0]:
        return None
    partner = -1
    if x.tree_free_j is not None:
        d, i = x.tree_free_j.query(pj)
        if d < PAIR_RADIUS_A:
            partner = int(x.free_j[i])
    if partner >= 0 and k == 1:
        return None             # a pair is proposed once, from view 1
    # what the status quo has: the atom as view k's background; the partner as j's
    removes = [[], []]
    removes[k] = [mk.positions_px[c]]
    if partner >= 0:
        removes[j] = [mj.positions_px[partner]]
    x_best, gain = _refined_against_images(loc, Ms, ts, [views[0].P, views[1].P], x.units,
                                           r_c, removes)
    dup = float(np.min(np.linalg.norm(r - x_best, axis=1))) < MIN_SEPARATION_A
    if partner >= 0:        # seen twice: the 3D atom must not contradict either view
        accepted = min(gain) >= -VIEW_COST_MAX
    else:
        accepted = gain[j] >= x.min_gain and gain[k] >= -VIEW_COST_MAX
    moved = None
    if partner < 0 and not accepted:
        x_best, gain, moved, accepted = _with_neighbour_refined(c, r_c, removes, x, gain)
        dup = False
    if partner < 0 and not accepted:
        x_best, gain, partner, moved, accepted = _with_misplaced_partner(c, r_c, pj, removes,
                                                                         x, gain)
    return dict(view=k + 1, index=int(c), partner=partner, position_A=[float(v) for v in x_best],
                start_A=[float(v) for v in r_c], gain_view1=float(gain[0]),
                gain_view2=float(gain[1]), accepted=bool(accepted and not dup),
                duplicate=bool(dup), neighbour_moved=moved)


def _with_neighbour_refined(c, r_c, removes, x, gain, seen_twice=False, reach_A=1.6):
    """A one-view atom the images rejected next to model atoms: a 2D fit may
    have fused it with a neighbour into one atom between them, or spread its
    neighbours into its place (in the view that lacks it), so model atoms sit
    off their own places.  Refined together with each of its nearest model
    atoms in turn, then with all of them, against both images' windows;
    accepted on the same terms (``seen_twice``: as a pair, neither image
    objecting).  Returns the atom's position, the gains, a list of ``(model
    row, its new position)`` or None, and whether accepted."""
    k, j, r, Ms, ts = x.k, x.j, x.r, x.Ms, x.ts
    d = np.linalg.norm(r - r_c, axis=1)
    P = [x.views[0].P, x.views[1].P]
    # the fused one is among the nearest few (its neighbours are as near)
    near = [int(i) for i in np.argsort(d)[:3] if d[i] <= reach_A]
    for ns in [[n] for n in near] + ([near] if len(near) > 1 else []):
        rem = [list(removes[v]) + [(Ms[v] @ r[n] + ts[v]) / P[v] for n in ns] for v in (0, 1)]
        q, g = _refined_against_images(x.loc, Ms, ts, P, x.units, [r_c] + [r[n] for n in ns],
                                       rem, maxfev=400 * len(ns), restarts=len(ns) - 1)
        ok = (min(g) >= -VIEW_COST_MAX if seen_twice
              else g[j] >= x.min_gain and g[k] >= -VIEW_COST_MAX)
        if ok and np.linalg.norm(q[1:] - q[0], axis=1).min() > DISTINCT_A:
            return q[0], g, [(n, [float(v) for v in b]) for n, b in zip(ns, q[1:])], True
    return r_c, gain, None, False


def _with_misplaced_partner(c, r_c, pj, removes, x, gain):
    """A one-view atom the images rejected with a free atom of the other view
    just beyond the pairing radius: that view's 2D fit may have put the same
    atom off its place (with its neighbours, as above).  Refined as one atom
    seen twice (the other view's 2D atom replaced by its projection), alone
    and with its nearest model atoms; accepted when neither image objects.
    Returns the position, the gains, the partner (−1: none), the moved model
    atoms (or None) and whether accepted."""
    if x.tree_free_j is None:
        return r_c, gain, -1, None, False
    d, i = x.tree_free_j.query(pj)
    if d >= MISPLACED_RADIUS_A:
        return r_c, gain, -1, None, False
    partner = int(x.free_j[i])
    rem = [list(removes[0]), list(removes[1])]
    rem[x.j].append(x.mj.positions_px[partner])
    q, g = _refined_against_images(x.loc, x.Ms, x.ts, [x.views[0].P, x.views[1].P], x.units,
                                   r_c, rem, maxfev=300)
    if min(g) >= -VIEW_COST_MAX:
        return q, g, partner, None, True
    q, g, moved, ok = _with_neighbour_refined(c, r_c, rem, x, gain, seen_twice=True)
    return (q, g, partner, moved, True) if ok else (r_c, gain, -1, None, False)


def judge_fused_pairs(views, geom, th, r, models, moved, added2, reach_A=1.6, context=None):
    """Moved atoms that are a fused 2D fit in view 1: one view-1 atom between
    two atoms that view 2 shows (its moved partner and an atom flagged as
    added within ``reach_A``), tested as two 3D atoms against both images.

    Parameters
    ----------
    views, geom, th, r, models
        As for :func:`judge_moved_pairs`.
    moved : (M, 2) array_like of int
        The moved pairs ``(view-1 atom, view-2 atom)`` one 3D atom did not
        explain.
    added2 : array_like of int
        View 2's atoms flagged as added.
    reach_A : float, optional
        How far (Å, in view 2) the added atom may be from the moved partner.
    context : tuple, optional
        :func:`image_context` of this state (built if None).

    Returns
    -------
    list of dict
        Two per accepted case, in :func:`propose_atoms`' form: the moved pair
        as one atom and the added atom as a view-2-only atom.
    """
    Ms, ts, loc, units = image_context(views, geom, th, r) if context is None else context
    P = [views[0].P, views[1].P]
    p2 = np.asarray(models[1].positions)
    added2 = np.asarray(added2, int)
    out, used = [], set()
    for a, b in np.asarray(moved, int).reshape(-1, 2):
        if not len(added2):
            break
        d = np.linalg.norm(p2[added2] - p2[b], axis=1)
        d[added2 == b] = np.inf          # the partner itself may be flagged as added
        c = int(added2[np.argmin(d)])
        if d.min() > reach_A or c in used:
            continue
        r_ab = triangulate(geom, th, models, [[a, b]])[0]
        r_c = r_ab + np.r_[np.linalg.solve(Ms[1][:, :2], p2[c] - p2[b]), 0.0]
        removes = [[models[0].positions_px[a]], [models[1].positions_px[b],
                                                  models[1].positions_px[c]]]
        (qa, qc), g = _refined_against_images(loc, Ms, ts, P, units, [r_ab, r_c], removes,
                                              maxfev=400)
        dist = np.linalg.norm(r - qc, axis=1)
        if (min(g) >= -VIEW_COST_MAX and np.linalg.norm(qa - qc) > DISTINCT_A
                and dist.min() > MIN_SEPARATION_A):
            used.add(c)
            common = dict(gain_view1=float(g[0]), gain_view2=float(g[1]), accepted=True,
                          moved=True)
            out += [dict(view=1, index=int(a), partner=int(b),
                         position_A=[float(v) for v in qa], **common),
                    dict(view=2, index=c, partner=-1, position_A=[float(v) for v in qc],
                         **common)]
    return out


def judge_clusters(views, geom, th, r, models, taken, valid_views, edge_A, context=None,
                   reach_A=1.6, max_atoms=5):
    """Free atoms of both views that lie together: one view's 2D fit fused
    two atoms or put one between its places, so no pair or one-view atom
    passes alone.  Each such cluster is tested as the atoms of the view that
    found more of them (each view's, where they found as many), in 3D,
    refined together against both images in place of all the cluster's 2D
    atoms; kept when neither image objects (each view's loss within 3σ).

    Parameters
    ----------
    views, geom, th, r, models
        As for :func:`judge_moved_pairs`.
    taken : sequence of two (N_k,) bool
        2D atoms in the model, already added or excluded: not in a cluster.
    valid_views : sequence of two View
        Their shape, pixel size and valid pixels.
    edge_A : float
        Atoms closer than this to an edge or mask take no part.
    context : tuple, optional
        :func:`image_context` of this state (built if None).
    reach_A : float, optional
        Atoms whose starting 3D places are closer than this (in x, y) belong
        to one cluster.
    max_atoms : int, optional
        Larger clusters (per view) are not tested.

    Returns
    -------
    list of dict
        The kept atoms, in :func:`propose_atoms`' form (``view`` the view
        whose atom it is, ``partner`` the other view's atom or −1), each with
        ``cluster`` (its number).
    """
    Ms, ts, loc, units = image_context(views, geom, th, r) if context is None else context
    P = [views[0].P, views[1].P]
    nodes, starts = _free_atoms_in_3d(Ms, ts, r, models, taken, valid_views, edge_A)
    if not nodes:
        return []
    pairs = cKDTree(starts[:, :2]).query_pairs(reach_A, output_type="ndarray")
    n = len(nodes)
    _, label = connected_components(coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                                               shape=(n, n)), directed=False)
    out = []
    for lab in np.unique(label):
        members = np.nonzero(label == lab)[0]
        per = [[m for m in members if nodes[m][0] == k] for k in (0, 1)]
        if not per[0] or not per[1] or max(map(len, per)) > max_atoms:
            continue        # single atoms were proposed alone; one view's pairs are fused pairs
        removes = [[models[k].positions_px[nodes[m][1]] for m in per[k]] for k in (0, 1)]
        best = None
        for s in (0, 1):
            if len(per[s]) < len(per[1 - s]):
                continue
            q, g = _refined_against_images(loc, Ms, ts, P, units, starts[per[s]], removes,
                                           maxfev=400 * len(per[s]), restarts=len(per[s]) - 1)
            q = q.reshape(-1, 3)
            sep = np.linalg.norm(q[:, None] - q[None], axis=2)[np.triu_indices(len(q), 1)]
            if (min(g) >= -VIEW_COST_MAX and (not len(sep) or sep.min() > DISTINCT_A)
                    and np.linalg.norm(r[:, None] - q[None], axis=2).min() > MIN_SEPARATION_A
                    and (best is None or sum(g) > sum(best[2]))):
                best = (s, q, g)
        if best is None:
            continue
        s, q, g = best
        o = 1 - s
        partner = _nearest_partners(q @ Ms[o].T + ts[o],
                                    models[o].positions[[nodes[m][1] for m in per[o]]],
                                    [nodes[m][1] for m in per[o]])
        for m, x, b in zip(per[s], q, partner):
            out.append(dict(view=s + 1, index=nodes[m][1], partner=int(b),
                            position_A=[float(v) for v in x], gain_view1=float(g[0]),
                            gain_view2=float(g[1]), accepted=True, cluster=int(lab)))
    return out


def _free_atoms_in_3d(Ms, ts, r, models, taken, valid_views, edge_A):
    """Every free, eligible 2D atom of both views as ``(view, index)`` and a
    3D start, lifted to the heights of the model atoms within 3 Å in its view
    (:func:`lift_to_3d`); atoms with none are left out."""
    nodes, starts = [], [np.zeros((0, 3))]
    for k in (0, 1):
        vk = valid_views[k]
        free = np.nonzero(~np.asarray(taken[k], bool) & eligible_atoms(
            models[k].positions, vk.pixel_size, vk.shape, vk.valid, edge_A))[0]
        q = lift_to_3d(models[k].positions[free], Ms[k], ts[k], r @ Ms[k].T + ts[k], r[:, 2],
                       radius_A=3.0)
        ok = np.isfinite(q).all(axis=1)
        nodes += [(k, int(i)) for i in free[ok]]
        starts.append(q[ok])
    return nodes, np.vstack(starts)


def _nearest_partners(proj, other_xy, other_index):
    """For 3D atoms projected to ``proj`` in the other view: the other view's
    atom each takes (nearest first, each once, within MISPLACED_RADIUS_A),
    else −1."""
    partner = -np.ones(len(proj), int)
    order = np.argsort([np.min(np.linalg.norm(proj - xy, axis=1)) for xy in other_xy])
    for m in order:
        d = np.linalg.norm(proj - other_xy[m], axis=1)
        d[partner >= 0] = np.inf
        if d.min() < MISPLACED_RADIUS_A:
            partner[int(np.argmin(d))] = other_index[m]
    return partner


def _refined_against_images(loc, Ms, ts, P, units, starts, removes, maxfev=150, restarts=0):
    """3D atoms from ``starts`` ((m, 3) or (3,)) refined together against both
    images' local windows (they replace the 2D atoms ``removes[v]``, pixel
    positions per view, of each view's background): their positions (the
    shape of ``starts``) and each view's loss drop, in noise units
    (negative: the images prefer the 2D atoms)."""
    starts = np.asarray(starts, float)
    s0 = starts.reshape(-1, 3)
    wins = [loc[v].window(np.vstack([(s0 @ Ms[v].T + ts[v]) / P[v]] + list(removes[v])),
                          1.0 / P[v]) for v in (0, 1)]
    L0 = [loc[v].loss(wins[v]) / units[v] for v in (0, 1)]

    def loss(q):
        q = q.reshape(-1, 3)
        # the windows hold a footprint moved up to 1 Å in projection (a height
        # moves it little: two views see heights poorly, so they may move more)
        dq = q - s0
        if (np.any(np.abs(dq[:, 2]) > 3.0) or any(np.any(np.linalg.norm(
                dq @ Ms[v].T, axis=1) > 1.0) for v in (0, 1))):
            return [1e12, 1e12]
        return [loc[v].loss(wins[v], list((q @ Ms[v].T + ts[v]) / P[v]), removes[v]) / units[v]
                for v in (0, 1)]

    x = starts.ravel()
    for _ in range(restarts + 1):     # Nelder–Mead stalls in many dimensions: start anew
        res = minimize(lambda q: sum(loss(q)), x, method="Nelder-Mead",
                       options=dict(initial_simplex=x + np.vstack([np.zeros(len(x)),
                                                                   0.25 * np.eye(len(x))]),
                                    xatol=0.005, fatol=0.05, maxfev=maxfev))
        x = res.x
    L1 = loss(x)
    return x.reshape(starts.shape), [L0[v] - L1[v] for v in (0, 1)]


def triangulate(geom, th, models, pairs):
    """3D positions of paired 2D atoms, least squares through both views'
    projections (Å); (M, 3)."""
    Ms, ts = geom.matrices(th), geom.shifts(th)
    A = np.vstack([Ms[0], Ms[1]])
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    obs = np.c_[models[0].positions[pairs[:, 0]] - ts[0],
                models[1].positions[pairs[:, 1]] - ts[1]]
    return np.linalg.lstsq(A, obs.T, rcond=None)[0].T.reshape(-1, 3)


def judge_moved_pairs(views, geom, th, r, models, pairs, context=None):
    """Atoms flagged as moved between the exposures, judged by both images.

    Each pair ``(view-1 atom, view-2 atom)`` is taken as one 3D atom
    (triangulated from the two 2D positions, then refined against both
    images' local windows, the two 2D atoms removed from the backgrounds).
    Where neither image is worse by more than 3σ (``VIEW_COST_MAX``) than
    with its own 2D atom, and the atom sits at a bond's length (1.2–1.75 Å)
    from at least two model atoms in 3D, one atom explains both: a 2D fit
    misplaced it, it did not move.  A real move (a bond rotated by the beam)
    displaces the atom by ≈ 1 Å: along the tilt axis no height explains it,
    across it only a height that breaks its bonds.

    Parameters
    ----------
    views : list of _ImageView
        The two phase-2 image views.
    geom, th : _Geometry, ndarray
        The geometry and its parameters.
    r : (N, 3) ndarray
        The model atoms.
    models : list of Model2D
        The two 2D models.
    pairs : (M, 2) array_like of int
        The moved pairs.
    context : tuple, optional
        :func:`image_context` of this state (built if None).

    Returns
    -------
    list of dict
        Per pair: ``view`` (1), ``index``, ``partner``, ``position_A``,
        ``gain_view1``, ``gain_view2`` and ``accepted``.
    """
    Ms, ts, loc, units = image_context(views, geom, th, r) if context is None else context
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    out = []
    for (a, b), r_c in zip(pairs, triangulate(geom, th, models, pairs)):
        removes = [[models[0].positions_px[a]], [models[1].positions_px[b]]]
        x, gain = _refined_against_images(loc, Ms, ts, [views[0].P, views[1].P], units, r_c,
                                          removes)
        d = np.linalg.norm(r - x, axis=1)
        bonded = int(np.sum((d > 1.2) & (d < 1.75))) >= 2 and d.min() > MIN_SEPARATION_A
        out.append(dict(view=1, index=int(a), partner=int(b), position_A=[float(v) for v in x],
                        gain_view1=float(gain[0]), gain_view2=float(gain[1]),
                        accepted=bool(min(gain) >= -VIEW_COST_MAX and bonded), moved=True))
    return out


def _neighbours(net, n):
    nb = [[] for _ in range(n)]
    for a, b in np.asarray(net.bonds).reshape(-1, 2):
        nb[a].append(b)
        nb[b].append(a)
    return nb


def _resolve(props):
    """Accepted proposals closer than MIN_SEPARATION_A to each other are one
    atom: keep the one with the larger total gain."""
    acc = sorted((p for p in props if p["accepted"]),
                 key=lambda p: -(p["gain_view1"] + p["gain_view2"]))
    kept = []
    for p in acc:
        if any(np.linalg.norm(np.subtract(p["position_A"], q["position_A"])) < MIN_SEPARATION_A
               for q in kept):
            p["accepted"] = False
            p["duplicate"] = True
        else:
            kept.append(p)
    return props
