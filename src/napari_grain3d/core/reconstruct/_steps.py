"""The reconstruction's steps, each over one :class:`Run` state: identify the
atoms, start the geometry, phase 1 (positions), phase 2 (images), atoms one
view missed, uncertainties and residuals, checks and parameters, the Model3D.

The driver (:mod:`._driver`) calls them in that order; each step reads what
the ones before left in the state and adds its own.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ..changes import changed_atoms
from ..constants import MAX_BOND_A
from ..geometry import mean_slope
from ..identify import IdentificationError, identify_atoms
from ..progress import Progress, relay
from ..results import Residuals, Timings, ViewResiduals
from ..tilt_check import check_tilts, lattice_compression
from ..types import FitTrace, Model3D
from ._add_atoms import (image_context, judge_clusters, judge_fused_pairs,
                         judge_moved_pairs, propose_atoms, triangulate)
from ._identify import ViewsIdentified, identify_views
from ._parallax import pair_by_heights
from ._phase1 import (GaugeTerms, _Geometry, _gauge_rows, _iter_phase1, _phase1_residual,
                      _solve_atoms, bond_check, geometry_covariance)
from ._phase2 import _ImageView, _iter_phase2, _laplacian
from ._settings import ReconstructionError, ReconstructSettings


# The fast image model's own accuracy of a 2D position: at high doses the
# Cramér–Rao σ falls below it (0.002 Å at 10⁴ counts per atom), and abTEM
# images of relaxed structures then put the views' positions 0.01 Å apart
# beyond their σ; phase 1 would refuse every such pair as inconsistent.
POSITION_FLOOR_A = 0.015


@dataclass
class Run:
    """What the steps of one reconstruction share.

    Set at the start: the views, their 2D models and the settings; then, step
    by step, the identification (``ident``, ``index``: (N, K) 2D indices per
    model atom, −1 where a view lacks it), the observations and the geometry
    (``geom``, ``th``), the positions ``r``, the image views ``ivs`` of
    phase 2, the bonds, and what goes into the model's ``params``.
    """

    views: list
    models: list
    s: ReconstructSettings
    t0: float = field(default_factory=time.perf_counter)
    timings: Timings = field(default_factory=Timings)
    warnings: list = field(default_factory=list)
    ident: ViewsIdentified | None = None
    changes: list = field(default_factory=list)
    excluded: list = field(default_factory=list)
    index: np.ndarray | None = None
    n_without_view1: int = 0
    obs: list | None = None
    w: list | None = None
    F: np.ndarray | None = None
    geom: _Geometry | None = None
    th: np.ndarray | None = None
    free: np.ndarray | None = None
    terms: GaugeTerms | None = None
    trace1: FitTrace = field(default_factory=FitTrace)
    trace2: FitTrace = field(default_factory=FitTrace)
    r: np.ndarray | None = None
    n_outliers: int = 0
    n_outlier_views: int = 0        # atoms kept without the one view that disagreed
    rejected_rows: list = field(default_factory=list)
    n_pairing_rounds: int = 0
    pairing: dict | None = None
    unmoved1: set = field(default_factory=set)
    chi2_1: float = float("nan")
    reduced_chi2: float = float("nan")
    cov_geom: np.ndarray | None = None
    bonds: np.ndarray | None = None
    Lz: object = None
    var: list | None = None
    free2: np.ndarray | None = None
    ivs: list | None = None
    n_pairs: int = 0
    added: dict | None = None
    obs_all: list | None = None
    w_all: list | None = None
    cov: np.ndarray | None = None
    residuals: Residuals | None = None
    tilt_check: object = None
    params: dict = field(default_factory=dict)

    @property
    def K(self) -> int:
        return len(self.views)

    @property
    def tilts(self) -> list:
        return self.s.view_tilts(self.K)

    @property
    def axes(self) -> list:
        return self.s.view_axes(self.K)


def identify(run: Run, identifications=None) -> None:
    """View 1 identified with every view; pairs of atoms that changed between
    the exposures left out; the model's rows (``run.index``)."""
    s, K, views, models = run.s, run.K, run.views, run.models
    ident = run.ident = identify_views(views, models, s, identifications)
    idns, els, nets = ident.identifications, ident.eligible, ident.networks
    run.warnings += ident.warnings
    for k, idn in enumerate(idns, 2):
        if idn.matched_fraction < s.min_matched_fraction:
            which = "the two views" if K == 2 else f"views 1 and {k}"
            raise ReconstructionError(
                f"identification failed: only {idn.matched_fraction:.0%} of the atoms in the "
                f"overlap of {which} were identified (at least "
                f"{s.min_matched_fraction:.0%} needed). Check the tilts and axis, the masks, "
                f"and that the 2D models are clean (spurious atoms break the bond network).")
    pairs_k = [idn.pairs[els[0][idn.pairs[:, 0]] & els[k - 1][idn.pairs[:, 1]]]
               for k, idn in enumerate(idns, 2)]
    run.excluded = [np.zeros(m.n_atoms, bool) for m in models]
    if s.detect_changes:
        pairs_k = _without_changed_atoms(run, pairs_k)
    index = _combine(pairs_k, K)
    if K > 2:       # atoms that view 1 lacks (outside its field) but two others show
        index, run.n_without_view1, more_warnings = _beyond_view1(
            index, idns, models, nets, [e & ~x for e, x in zip(els, run.excluded)], views,
            run.tilts, run.axes, ident.tolerance_A, s.seed)
        run.warnings += more_warnings
    if len(index) < s.min_pairs:
        raise ReconstructionError(
            f"only {len(index)} atoms are identified in both views (at least {s.min_pairs} "
            f"needed): do the views show the same area, and are the nominal tilts and axis "
            f"right?")
    run.index = index
    run.timings.identify = time.perf_counter() - run.t0


def _without_changed_atoms(run, pairs_k, places=None):
    """Flag the atoms whose neighbourhood differs between view 1 and each view
    (``run.changes``, ``run.excluded``) and drop their pairs; ``places`` are
    the atoms' predicted places per view (:func:`pair_by_heights`), else
    the identifications' affine maps."""
    views, models = run.views, run.models
    nets = run.ident.networks
    for k, idn in enumerate(run.ident.identifications, 2):
        ch = changed_atoms(models[0].positions, models[k - 1].positions, nets[0],
                           nets[k - 1], idn.pairs if places is None else pairs_k[k - 2],
                           idn.matrix, idn.shift_A,
                           [(v.shape, v.pixel_size) for v in (views[0], views[k - 1])],
                           (views[0].valid, views[k - 1].valid), view=k,
                           places=None if places is None else places[k - 2])
        run.changes.append(ch)
        run.excluded[0] |= ch.exclude1
        run.excluded[k - 1] |= ch.exclude_k
    ex = run.excluded
    return [p[~ex[0][p[:, 0]] & ~ex[k][p[:, 1]]] for k, p in enumerate(pairs_k, 1)]


def start_geometry(run: Run) -> None:
    """Observations, the gauge rows and the start: nominal tilts and axes,
    each view's rotation, scale and shift from its identification."""
    s, K, idns = run.s, run.K, run.ident.identifications
    tilts, axes = run.tilts, run.axes
    run.obs, run.w = _observations(run.models, run.index, idns)
    run.F = _gauge_rows(run.obs[0], s.tilt_gauge == "level")
    run.geom = _Geometry(tilts[0], K)
    run.th = np.concatenate([[tilts[k - 1], axes[k - 2], idns[k - 2].rotation_deg,
                              np.log(idns[k - 2].scale), *idns[k - 2].shift_A]
                             for k in range(2, K + 1)])
    run.free = np.full(run.geom.n, s.refine_geometry)
    if s.tilt_gauge == "nominal":
        run.free[run.geom.gauge_index()] = False
    if s.tilt_gauge == "prior" and s.refine_geometry:
        run.terms = GaugeTerms(tilts[1:], axes, s.tilt_accuracy_deg, s.axis_accuracy_deg)


def iter_positions(run: Run, new_rows=None):
    """Phase 1 against the 2D positions; atoms whose views disagree (a wrong
    partner) go to the background and phase 1 runs again without them (with
    ``new_rows``, a boolean per row, only those may go: a refit after pairing
    again must not whittle a model down to whatever is consistent).  Then
    the geometry's covariance and the consistency test."""
    s, K = run.s, run.K
    t1 = time.perf_counter()
    th0 = run.th
    for attempt in range(2):
        th, r = yield from relay(
            _iter_phase1(run.geom, th0, run.obs, run.w, run.F, run.free,
                         s.max_iter_positions, run.trace1, run.t0, run.terms),
            lambda chi2: Progress("positions", len(run.trace1.step), chi2, len(run.index), 0.1,
                                  f"phase 1: χ² {chi2:.4g} over "
                                  f"{2 * int((run.index >= 0).sum())} coordinates"))
        per_atom = _phase1_residual(run.geom, th, run.obs, run.w, run.F)[0].reshape(K, -1, 2)
        bad = np.sum(per_atom**2, axis=(0, 2)) > s.outlier_chi2
        if new_rows is not None:
            bad &= new_rows
        if attempt or not bad.any() or bad.mean() > 0.2:
            break
        # seen in three views or more, one of them (not view 1, the model's
        # frame) off: that view's position goes, the atom stays
        off_view = _one_view_off(run, th, np.flatnonzero(
            bad & (np.sum(run.index >= 0, axis=1) >= 3)))
        for i, k in off_view.items():
            row = -np.ones(K, int)
            row[[0, k]] = run.index[i, [0, k]]
            run.rejected_rows.append(tuple(row.tolist()))     # that pair, not the atom
            run.index[i, k] = -1
            bad[i] = False
        run.n_outlier_views += len(off_view)
        run.n_outliers += int(bad.sum())
        run.rejected_rows += [tuple(row) for row in run.index[bad].tolist()]
        run.index = run.index[~bad]
        new_rows = None if new_rows is None else new_rows[~bad]
        run.obs, run.w = _observations(run.models, run.index, run.ident.identifications)
        run.F = _gauge_rows(run.obs[0], s.tilt_gauge == "level")
        th0 = th
    run.th, run.r = th, r
    run.timings.phase1_positions = (run.timings.phase1_positions or 0.0) + (
        time.perf_counter() - t1)
    _consistency(run)


def _one_view_off(run, th, rows) -> dict:
    """Of the atoms ``rows`` (seen in three views or more, inconsistent), those
    that the other views place consistently without one view k ≥ 2: row →
    that view (the one whose absence leaves the least χ², within the
    outlier limit), each atom triangulated alone at the current geometry."""
    Ms, ts = run.geom.matrices(th), run.geom.shifts(th)
    out = {}
    for i in rows:
        seen = [k for k in range(run.K) if run.index[i, k] >= 0]
        best = None
        for drop in seen[1:] if seen[0] == 0 else ():
            keep = [k for k in seen if k != drop]
            sw = [np.sqrt(run.w[k][i]) for k in keep]
            A = np.vstack([s_[:, None] * Ms[k] for s_, k in zip(sw, keep)])
            b = np.concatenate([s_ * (run.obs[k][i] - ts[k]) for s_, k in zip(sw, keep)])
            r, *_ = np.linalg.lstsq(A, b, rcond=None)
            chi2 = float(np.sum((A @ r - b) ** 2))
            if best is None or chi2 < best[1]:
                best = (drop, chi2)
        if best is not None and best[1] <= run.s.outlier_chi2:
            out[int(i)] = best[0]
    return out


def _consistency(run):
    """χ² of phase 1 and the geometry's covariance; refuse two models that are
    not one structure seen twice."""
    s, K = run.s, run.K
    res1 = _phase1_residual(run.geom, run.th, run.obs, run.w, run.F)[0]
    run.chi2_1 = float(res1 @ res1)
    run.cov_geom = geometry_covariance(run.geom, run.th, run.obs, run.w, run.F, run.free,
                                       run.terms)
    # 2 coordinates per view and atom fix 3 numbers: with two views one redundant
    # number per atom (its position along the tilt axis, the same in both views)
    # measures the consistency
    dof = 2 * int((run.index >= 0).sum()) - 3 * len(run.index) - run.geom.n
    red = run.reduced_chi2 = run.chi2_1 / max(dof, 1)
    if red > s.max_reduced_chi2:
        what = "the two 2D models are" if K == 2 else f"the {K} 2D models are"
        raise ReconstructionError(
            f"{what} not views of one 3D structure: the reduced χ² of "
            f"phase 1 is {red:.3g} (≈ 1 or less expected; the along-axis positions disagree "
            f"by {np.sqrt(red):.2g}× their noise). The identification is probably wrong (views "
            f"that do not overlap, a periodic boundary, inconsistent pixel sizes) or the tilt "
            f"axis is off; check --tilt-axis, --pixel-size2 and the identified pairs.")


def iter_pair_by_heights(run: Run, max_rounds: int = 3):
    """Pair again where the current heights put each atom in every view
    (:mod:`._parallax`), judge the changes between the views there, and
    refit phase 1 until the pairs stop changing."""
    s = run.s
    if not s.pair_by_heights:
        return
    t0 = time.perf_counter()
    ident, models, views = run.ident, run.models, run.views
    els = ident.eligible
    kept = [idn.pairs[els[0][idn.pairs[:, 0]] & els[k][idn.pairs[:, 1]]]
            for k, idn in enumerate(ident.identifications, 1)]
    n_before = len(run.index)
    places = None
    for _ in range(max_rounds):
        rejected = [{(row[0], row[k]) for row in run.rejected_rows}
                    for k in range(1, run.K)]
        pairs_k, places = pair_by_heights(run.geom, run.th, run.r, run.index, models, els,
                                          kept, ident.tolerance_A, rejected)
        pairs_k = [p[[(a, b) not in rj for a, b in p.tolist()]] for p, rj in
                   zip(pairs_k, rejected)]
        if s.detect_changes:
            run.changes, run.excluded = [], [np.zeros(m.n_atoms, bool) for m in models]
            pairs_k = _without_changed_atoms(run, pairs_k, places)
        index = _with_rows_beyond_view1(_combine(pairs_k, run.K), run.index)
        run.n_pairing_rounds += 1
        if set(map(tuple, index.tolist())) == set(map(tuple, run.index.tolist())):
            break
        before = set(map(tuple, run.index.tolist()))
        run.index = index
        run.obs, run.w = _observations(models, index, ident.identifications)
        run.F = _gauge_rows(run.obs[0], s.tilt_gauge == "level")
        yield Progress("positions", len(run.trace1.step), run.chi2_1, len(index), 0.15,
                       f"{len(index)} atoms paired where their heights put them; phase 1 again")
        yield from iter_positions(run, np.array([tuple(r) not in before
                                                 for r in index.tolist()], bool))
    run.timings.pairing = time.perf_counter() - t0
    run.pairing = dict(rounds=run.n_pairing_rounds, n_model_atoms_before=n_before,
                       n_model_atoms_after=len(run.index), tolerance_A=ident.tolerance_A,
                       matched_fraction=[_paired_fraction(run.index, k, places[k - 1][0],
                                                         models, els, ident.identifications)
                                         for k in range(1, run.K)])


def _paired_fraction(index, k, q1, models, els, idns, found_A=0.7):
    """Of the atoms both 2D fits found (view 1's eligible atoms with an
    eligible view-k atom within ``found_A`` of where the heights, else the
    affine map, put them), the fraction in the model with view k."""
    idn = idns[k - 1]
    affine = np.asarray(models[0].positions) @ idn.matrix.T + idn.shift_A
    q1 = np.where(np.isfinite(q1), q1, affine)
    pk = np.asarray(models[k].positions)[els[k]]
    d = cKDTree(pk).query(q1)[0] if len(pk) else np.full(len(q1), np.inf)
    expected = els[0] & (d < found_A)
    paired = np.zeros(len(q1), bool)
    has = (index[:, 0] >= 0) & (index[:, k] >= 0)
    paired[index[has, 0]] = True
    return float(np.sum(paired & expected) / max(int(expected.sum()), 1))


def _with_rows_beyond_view1(index, old):
    """``index`` plus the rows of ``old`` without view 1 (atoms two later
    views pair) whose atoms ``index`` does not use."""
    extra = old[old[:, 0] < 0]
    if not len(extra):
        return index
    used = [set(index[:, k][index[:, k] >= 0].tolist()) for k in range(index.shape[1])]
    keep = [all(c < 0 or c not in used[k] for k, c in enumerate(row)) for row in extra.tolist()]
    return np.vstack([index, extra[keep]]).astype(int)


def iter_images(run: Run):
    """Phase 2 against every image (skipped without ``image_phase``): the
    bonds and the optional bending prior first."""
    s = run.s
    run.bonds = _model_bonds(run.ident.networks, run.index)
    if s.prior == "bending":
        # in the loss's units: deviance, or squared counts for Gaussian noise
        run.var = [1.0 if m.params.get("noise_model") == "poisson" else
                   m.sigma / max(m.params.get("n_valid_pixels", 1), 1) for m in run.models]
        run.Lz = _laplacian(len(run.r), run.bonds, s.prior_sigma_A / np.sqrt(np.mean(run.var)))
    # the images carry no information on the gauge either: in the 'prior' gauge
    # the tilts and axes stay where phase 1 (positions, goniometer) put them
    run.free2 = run.free.copy()
    if run.terms is not None:
        run.free2[run.geom.gauge_index()] = False
    run.n_pairs = len(run.r)
    run.obs_all, run.w_all = run.obs, run.w
    if not s.image_phase:
        return
    t2 = time.perf_counter()
    run.ivs = _image_views(run.views, run.models, run.index, s.fit_aberrations)
    run.th, run.r = yield from relay(
        _iter_phase2(run.ivs, run.geom, run.th, run.r, run.free2, run.Lz, run.F,
                     s.max_iter_images, run.trace2, run.t0),
        lambda L: Progress("images", len(run.trace2.step), L, len(run.index), 0.5,
                           f"phase 2: image error {L:.6g}"))
    run.timings.phase2_images = time.perf_counter() - t2


def iter_add_atoms(run: Run):
    """Atoms one view's 2D model has and the 3D model lacks, proposed in 3D and
    kept where both images need them, then phase 2 again (two views only: with
    more, an atom need not be in every field)."""
    s = run.s
    if run.ivs is None or not s.add_atoms or run.K != 2:
        return
    t3 = time.perf_counter()
    index, n_pairs = run.index, run.n_pairs
    context = image_context(run.ivs, run.geom, run.th, run.r)   # rendered once for all tests
    props = propose_atoms(run.ivs, run.geom, run.th, run.r, run.models,
                          (index[:, 0], index[:, 1]), run.ident.networks, run.views,
                          run.ident.edge_A, s.add_atoms_min_gain, exclude=run.excluded,
                          context=context)
    unmoved = _unmoved_atoms(run, props, context)
    # each view's 2D atoms in the model, excluded, or taken by a row to add
    taken = [np.zeros(m.n_atoms, bool) for m in run.models[:2]]
    for k in (0, 1):
        taken[k][index[:, k][index[:, k] >= 0]] = True
        if run.excluded is not None:
            taken[k] |= np.asarray(run.excluded[k], bool)

    def take(rows):
        for p in rows:
            taken[p["view"] - 1][p["index"]] = True
            if p["partner"] >= 0:
                taken[2 - p["view"]][p["partner"]] = True

    take(unmoved)       # the proposals give way to them
    acc = unmoved + [p for p in props if p["accepted"] and not taken[p["view"] - 1][p["index"]]
                     and (p["partner"] < 0 or not taken[2 - p["view"]][p["partner"]])]
    take(acc[len(unmoved):])
    clusters = judge_clusters(run.ivs, run.geom, run.th, run.r, run.models, taken, run.views,
                              run.ident.edge_A, context=context)
    acc += clusters
    for p in acc:       # model atoms a 2D fit had fused with or spread into the one added
        for row, pos in p.get("neighbour_moved") or ():
            run.r[row] = pos
    if acc:
        run.r = np.vstack([run.r, [p["position_A"] for p in acc]])
        a1 = [p["index"] if p["view"] == 1 else p["partner"] for p in acc]
        a2 = [p["index"] if p["view"] == 2 else p["partner"] for p in acc]
        index = run.index = np.vstack([index, np.c_[a1, a2].astype(int)])
        states = [(v.pvec, v.bg, v.scale) for v in run.ivs]
        run.ivs = _image_views(run.views, run.models, index, s.fit_aberrations, all_rows=True)
        for v, st in zip(run.ivs, states):
            v.pvec, v.bg, v.scale = st
        Ms_ = run.geom.matrices(run.th)
        run.F = _gauge_rows(run.r @ Ms_[0].T + run.geom.shifts(run.th)[0],
                            s.tilt_gauge == "level")
        run.bonds = _bonds_with_added(run.bonds, run.r, n_pairs)
        if run.Lz is not None:
            run.Lz = _laplacian(len(run.r), run.bonds,
                                s.prior_sigma_A / np.sqrt(np.mean(run.var)))
        run.th, run.r = yield from relay(
            _iter_phase2(run.ivs, run.geom, run.th, run.r, run.free2, run.Lz, run.F,
                         min(6, s.max_iter_images), run.trace2, run.t0,
                         label="images, atoms added"),
            lambda L: Progress("images", len(run.trace2.step), L, len(run.r), 0.9,
                               f"phase 2 with {len(acc)} atoms added: image error {L:.6g}"))
        run.obs_all, run.w_all = _pseudo_observations(
            run.geom, run.th, run.r, run.obs, run.w, run.models, (index[:, 0], index[:, 1]),
            n_pairs)
    run.added = dict(n_added=len(acc), model_indices=list(range(n_pairs, len(run.r))),
                     n_unmoved=len(unmoved),
                     n_added_from_view1=sum(p["view"] == 1 and p["partner"] < 0 for p in acc),
                     n_added_from_view2=sum(p["view"] == 2 for p in acc),
                     n_added_seen_in_both=sum(p["partner"] >= 0 for p in acc),
                     n_added_in_clusters=len(clusters), n_proposed=len(props),
                     min_gain=s.add_atoms_min_gain, proposals=props, clusters=clusters)
    run.timings.add_atoms = time.perf_counter() - t3


def _unmoved_atoms(run: Run, props=(), context=None) -> list:
    """The atoms flagged as moved that one 3D atom explains in both images
    (:func:`judge_moved_pairs`), or two (:func:`judge_fused_pairs`, also for
    pairs seen in both views that ``props`` rejected beside a view-2 atom
    seen once; a pair that ``props`` accepted gives way to two atoms), with
    the pairs whose bonds were judged changed because of them: rows to add to
    the model, as dicts of :func:`propose_atoms`' form;
    ``run.unmoved1`` their view-1 atoms."""
    recs = [r for ch in run.changes for r in ch.records]
    moved = [(r["view1_index"], r["view_index"]) for r in recs if r["kind"] == "moved"]
    judged = (judge_moved_pairs(run.ivs, run.geom, run.th, run.r, run.models, moved,
                                context=context) if moved else [])
    out = [p for p in judged if p["accepted"]]
    rejected = [p for p in props if not p["accepted"]]
    # pairs seen in both views, rejected or not: one may be a view-1 fit that
    # fused two atoms, the second of them a view-2 atom the images rejected alone
    rest = [(p["index"], p["partner"]) for p in judged if not p["accepted"]] + [
        (p["index"], p["partner"]) for p in props if p["view"] == 1 and p["partner"] >= 0]
    added2 = [r["view_index"] for r in recs if r["kind"] == "added"] + [
        p["index"] for p in rejected if p["view"] == 2 and p["partner"] < 0]
    if not rest:
        return out
    out += judge_fused_pairs(run.ivs, run.geom, run.th, run.r, run.models, rest, added2,
                             context=context)
    run.unmoved1 = {p["index"] for p in out if p["view"] == 1}
    around = np.array([(r["view1_index"], r["view_index"]) for r in recs
                       if r["kind"] == "bonds changed" and r.get("moved_atom") in run.unmoved1
                       and r["view_index"] is not None], int).reshape(-1, 2)
    for (a, b), x in zip(around, triangulate(run.geom, run.th, run.models, around)):
        out.append(dict(view=1, index=int(a), partner=int(b), position_A=[float(v) for v in x],
                        gain_view1=float("nan"), gain_view2=float("nan"), accepted=True,
                        moved=False))
    return out


def settle_changes(run: Run) -> None:
    """Gone or added atoms that both images needed after all were fit misses,
    and moved atoms that one 3D atom explains were misplaced by a 2D fit."""
    index = run.index
    run.changes = [ch.confirmed(index[:, 0][index[:, 0] >= 0], index[:, ch.view - 1][
        index[:, ch.view - 1] >= 0], run.unmoved1) for ch in run.changes]


def uncertainties_and_residuals(run: Run) -> None:
    """The Cramér–Rao limit from every view's 2D fit (an added atom's missing
    view counts as that view's median atom), and each view's residuals."""
    _, H = _solve_atoms(run.geom, run.th, run.obs_all, run.w_all, run.F)
    run.cov = np.linalg.inv(H)
    index, r, n_pairs, K = run.index, run.r, run.n_pairs, run.K
    views = []
    for k, (g, o, wk, m) in enumerate(zip(run.geom.views(run.th), run.obs, run.w,
                                          run.models), 1):
        has = index[:n_pairs, k - 1] >= 0
        d = g.project(r[:n_pairs][has]) - o[has]
        res = ViewResiduals(position_rms_A=float(np.sqrt(np.mean(d**2))),
                            position_chi2_per_coord=float(np.mean(d**2 * wk[has])),
                            n_atoms=int(has.sum()) if K > 2 else None)
        if run.ivs is not None:
            v = run.ivs[k - 1]
            res.image_sigma = float(v.loss(g.matrix(), np.asarray(g.shift_A), r))
            res.image_sigma_2d_fit = float(m.sigma)
            res.n_valid_pixels = int(v.prob.n_valid)
            res.noise_model = v.prob.noise
        views.append(res)
    run.residuals = Residuals(views, run.chi2_1, run.reduced_chi2, run.n_outliers)


def check_geometry(run: Run) -> dict:
    """Warnings on the outliers, the refined geometry, the sample's slope and
    the stated tilts (against the views' lattices); returns the measured slope."""
    s, K, tilts, axes = run.s, run.K, run.tilts, run.axes
    if run.n_outliers:
        run.warnings.append(f"{run.n_outliers} identified atoms disagreed between the views "
                            f"by more than {np.sqrt(s.outlier_chi2):.0f}σ and were left out "
                            f"of the model")
    if run.n_outlier_views:
        run.warnings.append(f"{run.n_outlier_views} atoms seen in three or more views were "
                            f"more than {np.sqrt(s.outlier_chi2):.0f}σ off in one of them: "
                            f"kept, from the others")
    gs = run.geom.views(run.th)
    for k in range(2, K + 1):
        run.warnings += _geometry_checks(gs[k - 1], k, s, tilts[k - 1], axes[k - 2], run.views)
    sd = np.sqrt(np.diag(run.cov_geom)[:2])
    g2 = gs[1]
    slope = mean_slope(run.r, g2.axis_deg)
    prior = run.terms is not None
    slope.update(measured=s.tilt_gauge != "level",
                 across_axis_sd_deg=float(sd[0]) if prior else None,
                 along_axis_sd_deg=(float(sd[1] * abs(np.tan(np.radians(g2.tilt_deg))))
                                    if prior else None))
    run.tilt_check = check_tilts(
        [lattice_compression(n, m.uncertainties)
         for n, m in zip(run.ident.networks, run.models)], tilts, axes,
        slope["across_axis_deg"] if slope["measured"] else None, slope["across_axis_sd_deg"])
    run.warnings += run.tilt_check.warnings
    if prior:
        for k in range(2, K + 1):
            d_tilt = gs[k - 1].tilt_deg - tilts[k - 1]
            if abs(d_tilt) > 2 * s.tilt_accuracy_deg:
                which = "the tilt" if K == 2 else f"view {k}'s tilt"
                run.warnings.append(
                    f"the positions moved {which} to {gs[k - 1].tilt_deg:.2f}°, "
                    f"{abs(d_tilt) / s.tilt_accuracy_deg:.1f}× the stated accuracy "
                    f"(±{s.tilt_accuracy_deg:g}°) from the nominal {tilts[k - 1]:g}°: "
                    f"check the nominal tilt, or state its accuracy (--tilt-accuracy)")
    return slope


def _gauge_text(s, K):
    what = "tilt2 and axis" if K == 2 else "the tilts and axes"
    return {"level": f"least-squares plane of z over view 1's (x, y) is z = 0; {what} "
                     "refined; the sample's mean slope is assumed zero",
            "nominal": f"mean z = 0; {what} held at nominal, mean slope measured",
            "prior": f"mean z = 0; {what} refined within the goniometer's accuracy "
                     f"(±{s.tilt_accuracy_deg:g}°, ±{s.axis_accuracy_deg:g}°)"
                     + "; mean slope measured"}[s.tilt_gauge]


def collect_params(run: Run, slope: dict) -> None:
    """Every parameter used and what the steps measured, for ``Model3D.params``."""
    s, K, index, r, n_pairs = run.s, run.K, run.index, run.r, run.n_pairs
    idns = run.ident.identifications
    sd = np.sqrt(np.diag(run.cov_geom)[:2])
    params = s.to_dict()
    match_min = min(idn.matched_fraction for idn in idns)
    idn_summary = idns[0].summary() if K == 2 else dict(
        matched_fraction=match_min, n_model_atoms_identified=int(n_pairs),
        views=[dict(view=k, **idn.summary()) for k, idn in enumerate(idns, 2)])
    if run.pairing is not None:     # the model's pairs, not the affine map's
        fr = run.pairing["matched_fraction"]
        idn_summary["matched_fraction_by_map"] = idn_summary["matched_fraction"]
        idn_summary["matched_fraction"] = min(fr)
        for v, f in zip(idn_summary.get("views", []), fr):
            v["matched_fraction_by_map"], v["matched_fraction"] = v["matched_fraction"], f
    if K > 2:
        idn_summary["n_model_atoms_without_view1"] = run.n_without_view1
    params.update(identification=idn_summary, n_model_atoms=int(len(r)),
                  edge_used_A=run.ident.edge_A,
                  **{f"n_background_view{k}": int(m.n_atoms - np.sum(index[:, k - 1] >= 0))
                     for k, m in enumerate(run.models, 1)},
                  gauge=_gauge_text(s, K), sample_slope=slope,
                  tilt_check=run.tilt_check.to_dict(),
                  tilt2_sd_deg=float(sd[0]) if np.isfinite(sd[0]) else None,
                  axis_sd_deg=float(sd[1]) if np.isfinite(sd[1]) else None,
                  bonds_3d=bond_check(r[:n_pairs], run.cov[:n_pairs],
                                      run.bonds[(run.bonds < n_pairs).all(1)], run.obs[0]),
                  added_atoms=run.added, pairing=run.pairing,
                  changed_atoms=_changed_records(run.changes, index),
                  **{f"pixel_size{k}_A": v.pixel_size for k, v in enumerate(run.views, 1)})
    if K > 2:
        cg = np.sqrt(np.diag(run.cov_geom))
        params["view_geometry_sd"] = [
            dict(view=k, **{name: (float(cg[run.geom.block(k)][j]) if np.isfinite(
                cg[run.geom.block(k)][j]) else None) for j, name in enumerate(
                ("tilt_deg", "axis_deg", "rotation_deg", "log_scale", "shift_x_A",
                 "shift_y_A"))}) for k in range(2, K + 1)]
        if s.add_atoms:
            params["added_atoms_note"] = ("atoms one view missed are added in 3D for two "
                                          "views only")
    if run.changes and any(ch.n_flagged for ch in run.changes):
        n = len(params["changed_atoms"])
        n_out = sum(c["excluded_from_fit"] for c in params["changed_atoms"])
        run.warnings.append(f"{n} atoms differ between the views (a bond rotated or an atom "
                            f"gone or added between the exposures, or an atom that one 2D fit "
                            f"invented and the other image does not show); {n_out} were left "
                            f"out of the 3D model; see changed_atoms in report.json")
    run.params = params


def model_3d(run: Run) -> Model3D:
    """The Model3D: only bonds shorter than the bond rule in 3D are kept."""
    run.timings.total = time.perf_counter() - run.t0
    index, K, models = run.index, run.K, run.models
    bonds, n_long = _bonds_in_3d(run.bonds, run.r)
    run.params["n_bonds_dropped_over_max_A"] = n_long
    Zs = np.full(len(index), 6)
    for k in range(K - 1, -1, -1):          # view 1's Z where it has the atom
        has = index[:, k] >= 0
        Zs[has] = np.asarray(models[k].Z)[index[has, k]]
    gs = run.geom.views(run.th)
    ivs = run.ivs
    probes = [v.prob.probe_from(v.pvec) for v in ivs] if ivs else [m.probe for m in models]
    return Model3D(
        positions=run.r, uncertainties=np.sqrt(np.einsum("nii->ni", run.cov)),
        indices=index, Z=Zs, bonds=bonds, geometries=gs, probes=probes,
        backgrounds=[v.bg for v in ivs] if ivs else [m.background for m in models],
        scales=[v.scale for v in ivs] if ivs else [m.scale for m in models],
        trace1=run.trace1, trace2=run.trace2, residuals=run.residuals,
        timings_s=run.timings, params=run.params, warnings=run.warnings,
        runtime_s=run.timings.total)


# --------------------------------------------------------------------------
# helpers of the steps


def _combine(pairs_per_view, n_views):
    """Rows of model atoms from view 1's pairs with every other view: (N, K)
    2D indices, −1 where a view does not have the atom.  Row order: view 2's
    pairs as identified, then atoms that only later views pair."""
    rows, where = [], {}
    for k, pairs in enumerate(pairs_per_view, 1):
        for a, b in pairs:
            if a not in where:
                where[a] = len(rows)
                rows.append([a] + [-1] * (n_views - 1))
            rows[where[a]][k] = b
    return np.array(rows, int).reshape(-1, n_views)


def _position_weights(sig):
    """1/σ² of 2D positions, σ floored at POSITION_FLOOR_A (an unknown σ
    counts as 1 Å)."""
    sig = np.where(np.isfinite(sig), np.maximum(sig, POSITION_FLOOR_A), 1.0)
    return 1.0 / sig**2


def _observations(models, index, identifications=None):
    """Each view's 2D positions and weights (1/σ²) of the model atoms; a view
    without the atom has weight 0 there.  View 1's positions of atoms it lacks
    are those of another view mapped back by its identification (weight 0:
    only for the gauge's and the flat start's view-1 frame)."""
    obs, w = [], []
    for k, m in enumerate(models):
        i = index[:, k]
        has = i >= 0
        o = np.zeros((len(i), 2))
        o[has] = m.positions[i[has]]
        if k == 0 and not has.all():
            for j in range(1, len(models)):
                fill = ~has & (index[:, j] >= 0)
                M, t = identifications[j - 1].matrix, identifications[j - 1].shift_A
                o[fill] = (models[j].positions[index[fill, j]] - t) @ np.linalg.inv(M).T
                has = has | fill
        sig = np.ones((len(i), 2))
        sig[has] = np.asarray(m.uncertainties, float)[i[has]]
        obs.append(o)
        w.append(np.where(has[:, None], _position_weights(sig), 0.0))
    return obs, w


def _beyond_view1(index, idns, models, nets, eligible, views, tilts, axes, tol, seed):
    """More views than two: view 2 identified with each later view k, on the
    map that view 1's identifications imply (``M_2k = M_1k M_12⁻¹``).  An atom
    that view 2 and view k both have joins the row of its view-2 atom (which
    view 1's identification with view k may have missed), or, where view 1 lacks
    it, becomes a row of its own: every atom seen in two views is in the model.
    Returns the new index, the number of atoms without view 1, and warnings."""
    index = index.copy()
    M12, t12 = idns[0].matrix, idns[0].shift_A
    n_new, out = 0, []
    for k in range(3, len(models) + 1):
        M1k, t1k = idns[k - 2].matrix, idns[k - 2].shift_A
        M2k = M1k @ np.linalg.inv(M12)
        try:
            idn = identify_atoms(models[1].positions, models[k - 1].positions, tilts[1],
                                 tilts[k - 1], axes[k - 2], nets[1], nets[k - 1],
                                 eligible[1], eligible[k - 1], guess=(M2k, t1k - M2k @ t12),
                                 tol_A=tol, seed=seed, drift_A=3.0,
                                 fields=[(v.shape, v.pixel_size) for v in (views[1],
                                                                           views[k - 1])])
        except IdentificationError as exc:
            out.append(f"views 2 and {k} could not be identified with each other ({exc}); "
                       f"atoms view 1 lacks are not in the model")
            continue
        row_of2 = {int(b): r for r, b in enumerate(index[:, 1]) if b >= 0}
        used_k = set(int(c) for c in index[:, k - 1] if c >= 0)
        rows = [list(r) for r in index]
        for b, c in idn.pairs:
            if int(c) in used_k:
                continue
            if int(b) in row_of2:
                r = row_of2[int(b)]
                if rows[r][k - 1] < 0:
                    rows[r][k - 1] = int(c)
                    used_k.add(int(c))
            else:
                new = [-1] * len(models)
                new[1], new[k - 1] = int(b), int(c)
                row_of2[int(b)] = len(rows)
                rows.append(new)
                used_k.add(int(c))
                n_new += 1
        index = np.array(rows, int).reshape(-1, len(models))
    return index, n_new, out


def _image_views(views, models, index, fit_aberrations, all_rows=False):
    """Phase 2's image model of each view: the model atoms it has (all of them
    with ``all_rows``: atoms added in 3D are drawn where a view lacked them)."""
    out = []
    for k, (v, m) in enumerate(zip(views, models)):
        rows = None if all_rows else np.nonzero(index[:, k] >= 0)[0]
        if rows is not None and len(rows) == len(index):
            rows = None
        idx = index[:, k] if rows is None else index[rows, k]
        out.append(_ImageView(v, m, idx, fit_aberrations, rows=rows))
    return out


def _geometry_checks(g, k, s, tilt_nominal, axis_nominal, views):
    """Warnings (and errors) on view k's refined geometry."""
    out = []
    name = "view 2" if k == 2 else f"view {k}"
    v1, vk = views[0], views[k - 1]
    if abs(g.scale - 1) > 0.05:
        out.append(f"{name} appears magnified {g.scale:.3f}× relative to view 1: the "
                   f"pixel sizes given ({v1.pixel_size:.4g}, {vk.pixel_size:.4g} Å) "
                   f"are inconsistent; {name}'s is about {vk.pixel_size * g.scale:.4g} Å")
    d_axis = (g.axis_deg - axis_nominal + 180.0) % 360.0 - 180.0
    if abs(d_axis) > 15:
        raise ReconstructionError(
            f"the refined tilt axis{'' if k == 2 else f' of view {k}'} ({g.axis_deg:.1f}°) is "
            f"{abs(d_axis):.0f}° from the nominal {axis_nominal}°: the identification is "
            f"almost surely wrong (a lattice symmetry), or the axis given is. Check "
            f"--tilt-axis; with tilt_gauge='nominal' the axis is held.")
    if abs(d_axis) > 5:
        out.append(f"refined tilt axis {g.axis_deg:.2f}° is {abs(d_axis):.1f}° from the "
                   f"nominal {axis_nominal}° (a mean slope of the sample along the axis "
                   f"does this in the 'level' gauge; see docs/conventions.md)")
    if abs(g.tilt_deg - tilt_nominal) > 3:
        out.append(f"refined tilt {g.tilt_deg:.2f}° is far from the nominal "
                   f"{tilt_nominal}°: check the tilt values and their signs")
    return out


def _changed_records(changes, index):
    """``changed_atoms`` of report.json: one entry per flagged atom, merged over
    the views, with each view's 2D index (None where absent)."""
    K = index.shape[1] if index.ndim == 2 else 2
    merged = {}
    for ch in changes:
        for rec in ch.records:
            key = (("v1", rec["view1_index"]) if rec["view1_index"] is not None
                   else (f"v{ch.view}", rec["view_index"]))
            e = merged.setdefault(key, dict(kind=rec["kind"], indices=[None] * K,
                                            views_differ=[], excluded=False))
            e["excluded"] |= bool(rec["excluded_from_fit"])
            if rec["view1_index"] is not None:
                e["indices"][0] = int(rec["view1_index"])
            if rec["view_index"] is not None:
                e["indices"][ch.view - 1] = int(rec["view_index"])
            e["views_differ"] = sorted(set(e["views_differ"]) | set(rec["views"]))
    out = []
    for e in merged.values():
        d = dict(kind=e["kind"], views_differ=e["views_differ"],
                 excluded_from_fit=e["excluded"])
        d.update({f"index_view{k}": e["indices"][k - 1] for k in range(1, K + 1)})
        out.append(d)
    return out


def _bonds_with_added(bonds, r, n_old, max_A=1.8):
    """The model's bonds plus, for each added atom, up to three to its nearest
    atoms within ``max_A`` in 3D."""
    new = []
    tree = cKDTree(r)
    for a in range(n_old, len(r)):
        d, j = tree.query(r[a], k=4, distance_upper_bound=max_A)
        new += [(min(a, b), max(a, b)) for dd, b in zip(d[1:], j[1:]) if np.isfinite(dd)]
    if not new:
        return bonds
    b = np.unique(np.vstack([np.sort(bonds, axis=1).reshape(-1, 2), new]), axis=0)
    return b.astype(int)


def _pseudo_observations(geom, th, r, obs, w, models, indices, n_old):
    """obs and weights extended to added atoms for the covariance only: a view
    that has the atom gives its 2D σ, a view that lacks it its median atom's."""
    o_new, w_new = [], []
    for k, (M, t, m, idx) in enumerate(zip(geom.matrices(th), geom.shifts(th), models,
                                           indices)):
        sig_all = np.asarray(m.uncertainties, float)
        med = np.nanmedian(sig_all, axis=0)
        ii = idx[n_old:]
        sig = np.where((ii >= 0)[:, None], sig_all[np.maximum(ii, 0)], med)
        o_new.append(np.vstack([obs[k], r[n_old:] @ M.T + t]))
        w_new.append(np.vstack([w[k], _position_weights(sig)]))
    return tuple(o_new), w_new


def _model_bonds(nets, index):
    """Bonds between model atoms, in model indices: view 1's network between
    the atoms it has and, at an atom view 1 lacks, the network of every other
    view that has both atoms.  Each view's network is addressed only through
    that view's own index (a −1, "not in this view", never addresses an atom)."""
    out = [np.zeros((0, 2), int)]
    for k, net in enumerate(nets):
        col = index[:, k]
        has = col >= 0
        if not has.any() or len(net.bonds) == 0:
            continue
        where = np.full(net.n_atoms, -1)
        where[col[has]] = np.flatnonzero(has)
        b = where[np.asarray(net.bonds, int)]
        b = b[(b >= 0).all(axis=1)]
        if k > 0:
            b = b[(index[b, 0] < 0).any(axis=1)]
        out.append(b)
    return np.unique(np.sort(np.vstack(out), axis=1), axis=0).astype(int)


def _bonds_in_3d(bonds, r, max_A=MAX_BOND_A):
    """The model's bonds that are bonds in 3D (shorter than ``max_A``), and
    how many were not: a bond is the network's rule applied to the model
    itself, whatever a view's projection or an identification suggested."""
    b = np.asarray(bonds, int).reshape(-1, 2)
    keep = np.linalg.norm(r[b[:, 0]] - r[b[:, 1]], axis=1) < max_A
    return b[keep], int((~keep).sum())


