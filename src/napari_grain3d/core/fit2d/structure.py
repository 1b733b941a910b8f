"""The stochastic structure phase: the paper's move/add/merge rule, priced locally,
plus removal, split, push and close-pair moves.

The paper merges any two atoms closer than ``r_nbr``.  With
``close_pairs="evidence"`` that rule stays the default move, but a pair
closer than it (two atoms overlapping in projection, as at an out-of-plane
bump) is kept where the image needs both: a split of one atom into two, or
a neighbour added next to an atom, with the pair's positions polished over
the pixels they touch, is accepted only if the loss drops by more than
``pair_significance`` × the expected χ² change of 3 extra parameters.

Two atoms a projected bond apart (1.2–1.45 Å) that a low-dose fit took for
one atom between them are split by a polished bond split where that completes
graphene's three-fold bonding around it and gains :data:`BOND_SPLIT_GAIN`:
the lattice is the prior that lets a little evidence do
(:func:`_fused_bond_trials`).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage as ndi
from scipy.spatial import cKDTree

from .. import kernels
from ..simulate import render
from ..image_model import ImageModel
from .problem import _find_peaks
from .settings import BOND_A

SPLIT_ABOVE = 0.9        # atoms brighter than this × median are tried as two
PAIR_REACH_A = 0.85 * BOND_A   # a neighbour this close is tried as a pair (the push radius)
POLISH_A, N_POLISH = 1.6, 3   # neighbours polished with a pair move
POLISH_STEPS = 12        # Gauss–Newton steps of that polish at most
MIN_PAIR_A = 0.5         # closer than this two atoms are one atom of twice the intensity
SPLIT_HALF_SEPS_A = (0.35, 0.5, 0.5 * BOND_A)   # split pairs 0.7, 1.0 and 1.42 Å apart
# once a round's other moves have settled, an atom with this much of an atom's
# intensity unexplained within 1 Å of it is tried as a pair even where no
# unpolished split gains: two atoms ~1.1 Å apart fitted as one pull their
# neighbours in, and only a polish that moves those back shows the pair
# (held-out kink8 draw 2: 0.23, against a 99th percentile of 0.13 over the
# other atoms; the pair then gained 84 > 33)
SPLIT_EXCESS = 0.18
EXCESS_SIGMAS = 4.0       # and that many standard deviations of its noise
EXCESS_RADIUS_A = 1.0
SPLIT_DIRECTIONS = 6     # directions tried per split (every 30°)
# two atoms a projected bond apart (1.33 Å across the axis at 20° tilt) fitted as
# one at their midpoint, its neighbours pulled in: no unpolished split gains, and
# at a third of the paper's dose 3 % of a tilted view's atoms end so (held-out
# 13.2° builder pair, view 2: polished, the true pair gains 11–36 in deviance,
# a split of a correctly fitted atom at most 8).  Unpolished, a bond split of a
# fused atom costs less than half what it costs at a typical atom (there 3.9–23
# against a median of 56, 1 % of the others below 22): those are polished
BOND_SPLIT_SEPS_A = (1.25, BOND_A)
BOND_SPLIT_DIRECTIONS = 12
BOND_SPLIT_POLISHED = 2        # best unpolished trials that are polished
# The polished split must lower the loss (χ² units) by BOND_SPLIT_GAIN, and it
# must complete three-fold bonding: the lattice as the prior.  At a third of the
# dose a pair's image is, once or twice per view, dimmed by noise (the held-out
# ad-dimer, view 1: 3σ under the median bond's counts) until the true pair gains
# only 3–6 over one atom between them, and its polish pulls the two to 1.19 Å;
# the former 10 and 1.21 Å (PAIR_REACH_A) refused it.  With 2 and 1.1 Å the
# LCBOP pairs' 2D recall at a third went 99.45–99.74 → 99.74–100 % (ad-dimer,
# 5.1°), the 13.2° builder's view 2 96.6–98.2 → 99.2–99.5 %, precision with it;
# 0 gave the same within a draw's scatter, the full dose the same (11 of 12 runs
# to the digit)
BOND_SPLIT_GAIN = 2.0
FUSED_SPLIT_FRACTION = 0.5     # of the median atom's unpolished bond-split cost
# ... and only this far inside the field: at its edge half a footprint is unseen,
# and a split with one atom beyond it gains on noise (≈ 10–18 at a third of the dose)
BOND_SPLIT_EDGE_A = 1.0
# ... and only where it completes graphene's bonding: more atoms within
# LATTICE_REACH_A of it with three neighbours at a bond's length in projection
# (BONDED_RANGE_A, at any tilt and corrugation the method handles) and none
# closer.  Without it the splits at a ninth of the dose cost the fits recall and
# precision (the 3D acceptance test's bump, view 2: 87.1 → 86.4 %, 93.9 → 93.4 %)
BONDED_RANGE_A = (1.1, 1.75)
BOND_SPLIT_MIN_A = BONDED_RANGE_A[0]   # the polished pair at least a bond's shortest apart
LATTICE_REACH_A = 3.0


class _Structure:
    """Mutable atom list with the current model image, for stochastic trials."""

    def __init__(self, prob: ImageModel, table, pos, amp, bg, rng):
        self.prob, self.table, self.rng = prob, table, rng
        self.pos = [tuple(p) for p in np.asarray(pos, float).reshape(-1, 2)]
        self.amp = list(np.asarray(amp, float))
        self.model = prob.model(np.asarray(pos, float).reshape(-1, 2),
                                np.asarray(amp, float), bg, table)
        self.sigma = prob.loss(self.model)
        self.r_cut = prob.s.r_cut_A / prob.P
        self.r_nbr = prob.s.r_nbr_A / prob.P
        self.accepted = {"add": 0, "move": 0, "merge": 0, "remove": 0}
        self.changed_in_field = 0      # adds, merges and removals inside the image
        self.evidence = prob.s.close_pairs == "evidence"
        # one degree of freedom's expected χ² change, in loss units: deviance
        # for counts, the residual variance for least squares
        self.unit = 1.0 if prob.poisson else self.sigma / max(prob.n_valid, 1)
        self.pair_gain = 3.0 * prob.s.pair_significance * self.unit

    def _in_field(self, xy):
        H, W = self.prob.data.shape
        return -0.5 <= xy[0] <= W - 0.5 and -0.5 <= xy[1] <= H - 0.5

    def _delta(self, pos, amp, apply):
        t, p = self.table, self.prob
        return kernels.local_delta(
            self.model, p.data, p.valid, np.asarray(pos, float).reshape(-1, 2),
            np.asarray(amp, float), t.T, t.oversample, t.radius, p.poisson, apply)

    def _tree(self):
        return cKDTree(np.asarray(self.pos)) if self.pos else None

    def typical_amp(self):
        return float(np.median(self.amp)) if self.amp else None

    def trial_at(self, xy, amp_new, tree=None, push_to=None):
        """The paper's rule at position ``xy``; returns True if accepted.  With
        ``push_to`` (pixels), an add that the merge rule turns down is tried
        once more with the neighbour pushed out to that distance."""
        tree = tree if tree is not None else self._tree()
        xy = (float(xy[0]), float(xy[1]))
        j = None
        if tree is not None:
            d, j = tree.query(xy)
            if not np.isfinite(d) or d > self.r_cut or j >= len(self.pos):
                j = None
        changes_pos, changes_amp = [], []
        if j is not None:                       # move atom j to xy
            kind = "move"
            changes_pos += [self.pos[j], xy]
            changes_amp += [-self.amp[j], self.amp[j]]
            a_here = self.amp[j]
            exclude = {j}
        else:
            kind = "add"
            changes_pos.append(xy)
            changes_amp.append(amp_new)
            a_here = amp_new
            exclude = set()
        # merge with a neighbour closer than r_nbr: the pair becomes one atom
        k = None
        if tree is not None:
            for kk in tree.query_ball_point(xy, self.r_nbr):
                if kk not in exclude and kk < len(self.pos):
                    k = kk
                    break
        if k is not None:
            kind = "merge"
            mid = ((xy[0] + self.pos[k][0]) / 2, (xy[1] + self.pos[k][1]) / 2)
            a_mid = max(a_here, self.amp[k])
            changes_pos = changes_pos[:-1] + [self.pos[k], mid]
            changes_amp = changes_amp[:-1] + [-self.amp[k], a_mid]
        dL = self._delta(changes_pos, changes_amp, False)
        if dL < 0:
            self._delta(changes_pos, changes_amp, True)
            self.sigma += dL
            if kind == "move":
                self.pos[j] = xy
            elif kind == "add":
                self.pos.append(xy)
                self.amp.append(amp_new)
            else:
                if j is not None:
                    drop = sorted({j, k}, reverse=True)
                else:
                    drop = [k]
                for d_ in drop:
                    del self.pos[d_]
                    del self.amp[d_]
                self.pos.append(mid)
                self.amp.append(a_mid)
            self.accepted[kind] += 1
            if kind != "move" and self._in_field(xy):
                self.changed_in_field += 1
            return True
        if push_to is not None and kind == "merge" and j is None:
            return self._add_and_push(xy, amp_new, push_to, tree)
        return False

    def _add_and_push(self, xy, amp_new, dist, tree):
        """Add an atom at ``xy`` and push every atom closer than 0.85·``dist``
        out to ``dist`` from it: where neighbours have drifted into the hole
        of a missing atom, the merge rule alone would never let it back in."""
        near = [k for k in tree.query_ball_point(xy, 0.85 * dist) if k < len(self.pos)]
        change, amps, moved = [xy], [amp_new], []
        for k in near:
            pk = self.pos[k]
            v = np.array([pk[0] - xy[0], pk[1] - xy[1]])
            n = np.hypot(*v)
            if n == 0:
                return False
            new_k = (xy[0] + v[0] / n * dist, xy[1] + v[1] / n * dist)
            # the neighbours had taken the missing atom's intensity: reset it
            change += [pk, new_k]
            amps += [-self.amp[k], amp_new]
            moved.append((k, new_k))
        dL = self._delta(change, amps, False)
        if dL >= 0:
            return False
        self._delta(change, amps, True)
        self.sigma += dL
        for k, new_k in moved:
            self.pos[k] = new_k
            self.amp[k] = amp_new
        self.pos.append(xy)
        self.amp.append(amp_new)
        self.accepted["add"] += 1
        self.changed_in_field += self._in_field(xy)
        return True

    def try_remove(self, j):
        dL = self._delta([self.pos[j]], [-self.amp[j]], False)
        if dL < 0:
            self._delta([self.pos[j]], [-self.amp[j]], True)
            self.sigma += dL
            self.changed_in_field += self._in_field(self.pos[j])
            del self.pos[j]
            del self.amp[j]
            self.accepted["remove"] += 1
            return True
        return False

    def _polished(self, removed, placed):
        """Loss change of taking out the atoms ``removed`` (indices) and putting
        in ``placed`` [(pos, amp)], the placed positions polished (damped
        Gauss–Newton over the pixels they touch; none moved by more than 1 Å).
        Returns (ΔL, positions of ``placed``)."""
        t, p = self.table, self.prob
        rpos = np.array([self.pos[i] for i in removed], float).reshape(-1, 2)
        ramp = np.array([self.amp[i] for i in removed], float)
        ppos = np.array([q for q, _ in placed], float).reshape(-1, 2)
        pamp = np.array([a for _, a in placed], float)
        dL, q = kernels.polish_positions(self.model, p.data, p.valid, rpos, ramp, ppos, pamp,
                                          t.T, t.Tx, t.Ty, t.oversample, t.radius, p.poisson,
                                          1.0 / p.P, POLISH_STEPS)
        return float(dL), [(float(a), float(b)) for a, b in q]

    def _neighbours(self, points, exclude, tree):
        """Up to :data:`N_POLISH` atoms within :data:`POLISH_A` of ``points``
        (they drift into the place of an atom the model lacks), nearest first."""
        d, i = tree.query(np.asarray(points, float), N_POLISH + len(exclude) + 1,
                          distance_upper_bound=POLISH_A / self.prob.P)
        best = {}
        for dd, ii in zip(d.ravel(), i.ravel()):
            if np.isfinite(dd) and ii < len(self.pos) and ii not in exclude:
                best[int(ii)] = min(dd, best.get(int(ii), np.inf))
        return sorted(best, key=best.get)[:N_POLISH]

    def _significant(self, dL, p1, p2):
        """Does the image need both atoms of a pair (``close_pairs="evidence"``)?"""
        sep = math.hypot(p1[0] - p2[0], p1[1] - p2[1]) * self.prob.P
        return dL < -self.pair_gain and sep >= MIN_PAIR_A

    def _replace(self, removed, placed, new_pos, dL):
        """Commit :meth:`_polished`'s move: ``placed[i]`` takes the slot of
        ``removed[i]`` and the rest are appended, so no index shifts."""
        self._delta([self.pos[i] for i in removed] + new_pos,
                    [-self.amp[i] for i in removed] + [a for _, a in placed], True)
        self.sigma += dL
        for n, i in enumerate(removed):
            self.pos[i], self.amp[i] = new_pos[n], placed[n][1]
        self.pos += new_pos[len(removed):]
        self.amp += [a for _, a in placed[len(removed):]]

    def try_pair(self, xy, a_new, tree):
        """Add an atom at ``xy`` next to its nearest atom (closer than
        :data:`PAIR_REACH_A`, where the merge and push rules would not let it
        in), it and its neighbours polished; kept if the image needs both
        (:meth:`_significant`).  Only with ``close_pairs="evidence"``."""
        if not self.evidence or tree is None:
            return False
        xy = (float(xy[0]), float(xy[1]))
        d, k = tree.query(xy)
        if k >= len(self.pos) or not MIN_PAIR_A <= d * self.prob.P < PAIR_REACH_A:
            return False
        removed = [int(k)] + self._neighbours([xy, self.pos[k]], {int(k)}, tree)
        placed = [(self.pos[i], self.amp[i]) for i in removed] + [(xy, a_new)]
        dL, new_pos = self._polished(removed, placed)
        if not self._significant(dL, new_pos[0], new_pos[-1]):
            return False
        self._replace(removed, placed, new_pos, dL)
        self.accepted["pair"] = self.accepted.get("pair", 0) + 1
        self.changed_in_field += self._in_field(new_pos[-1])
        return True

    def residual_excess(self, a_new):
        """The data's excess over the model within ``EXCESS_RADIUS_A`` of each
        atom, in units of one atom of intensity ``a_new`` there, and its noise
        standard deviation in the same units: two (N,) arrays."""
        p, t = self.prob, self.table
        pos, _ = self.arrays()
        if not len(pos):
            return np.zeros(0), np.zeros(0)
        r = EXCESS_RADIUS_A / p.P
        n = int(np.ceil(r))
        yy, xx = np.mgrid[-n:n + 1, -n:n + 1]
        disk = (xx**2 + yy**2 <= r * r).astype(float)
        res = np.where(p.valid, p.data - self.model, 0.0)
        excess = ndi.correlate(res, disk, mode="constant")
        # its noise: the disk's summed pixel variance, from the fit's noise model
        iv = p.inv_var(self.model, pos)
        var = ndi.correlate(np.divide(1.0, iv, out=np.zeros_like(iv), where=iv > 0), disk,
                            mode="constant")
        # one atom's intensity inside the same disk (an atom placed at its centre)
        img = render((2 * n + 1, 2 * n + 1), np.array([[float(n), float(n)]]),
                     np.array([float(a_new)]), t, 0.0)
        one = float(np.sum(img * disk))
        H, W = p.data.shape
        ij = np.round(pos).astype(int)
        inside = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < W) & (ij[:, 1] < H)
        out, sd = np.zeros(len(pos)), np.full(len(pos), np.inf)
        out[inside] = excess[ij[inside, 1], ij[inside, 0]] / max(one, 1e-300)
        sd[inside] = np.sqrt(var[ij[inside, 1], ij[inside, 0]]) / max(one, 1e-300)
        return out, sd

    def try_split(self, j, a_new, half_seps, n_dir=SPLIT_DIRECTIONS, tree=None,
                  polish_always=False):
        """Replace atom j by two atoms ``2·half_sep`` apart through its place,
        in the best of ``n_dir`` directions and the given ``half_seps``
        (pixels), if that lowers the error.  The paper's merge rule can never
        undo a pair that the start fused into one atom; this move can.  A
        pair a bond apart (the last of ``half_seps``) is kept on any gain, as
        before; with ``close_pairs="evidence"`` a closer one is polished with
        its neighbours and kept only if the image needs both (and it beats
        the bond-length split).  ``polish_always``: polish the best closer pair
        even if, unpolished, it gains nothing (its neighbours moved into it)."""
        c = self.pos[j]
        best = [(0.0, None), (0.0, None)]        # (bond-length split, closer pair)
        close_any = (np.inf, None)
        for n, half_sep in enumerate(half_seps):
            close = n < len(half_seps) - 1
            for k in range(n_dir):
                ang = np.pi * k / n_dir
                u = (half_sep * math.cos(ang), half_sep * math.sin(ang))
                p1 = (c[0] + u[0], c[1] + u[1])
                p2 = (c[0] - u[0], c[1] - u[1])
                dL = self._delta([c, p1, p2], [-self.amp[j], a_new, a_new], False)
                if dL < best[close][0]:
                    best[close] = (dL, (p1, p2))
                if close and dL < close_any[0]:
                    close_any = (dL, (p1, p2))
        if polish_always and best[1][1] is None:
            best[1] = close_any
        if self.evidence and best[1][1] is not None:
            p1, p2 = best[1][1]
            tree = tree if tree is not None else self._tree()
            removed = [j] + self._neighbours([p1, p2], {j}, tree)
            placed = ([(p1, a_new)] + [(self.pos[i], self.amp[i]) for i in removed[1:]]
                      + [(p2, a_new)])
            dL, new_pos = self._polished(removed, placed)
            if self._significant(dL, new_pos[0], new_pos[-1]) and dL < best[0][0]:
                self._replace(removed, placed, new_pos, dL)
                self.accepted["split"] = self.accepted.get("split", 0) + 1
                self.changed_in_field += self._in_field(c)
                return True
        if best[0][1] is None:
            return False
        dL, (p1, p2) = best[0]
        self._delta([c, p1, p2], [-self.amp[j], a_new, a_new], True)
        self.sigma += dL
        del self.pos[j]
        del self.amp[j]
        self.pos += [p1, p2]
        self.amp += [a_new, a_new]
        self.accepted["split"] = self.accepted.get("split", 0) + 1
        self.changed_in_field += self._in_field(c)
        return True

    def try_bond_split(self, j, a_new, tree):
        """Replace atom j by two atoms a projected bond apart through its place,
        they and their neighbours polished, if the loss drops by more than
        :data:`BOND_SPLIT_GAIN` and completes three-fold bonding (see the
        module's constants)."""
        c = self.pos[j]
        trials = []
        for sep in BOND_SPLIT_SEPS_A:
            h = 0.5 * sep / self.prob.P
            for k in range(BOND_SPLIT_DIRECTIONS):
                ang = np.pi * k / BOND_SPLIT_DIRECTIONS
                p1 = (c[0] + h * math.cos(ang), c[1] + h * math.sin(ang))
                p2 = (c[0] - h * math.cos(ang), c[1] - h * math.sin(ang))
                trials.append((self._delta([c, p1, p2], [-self.amp[j], a_new, a_new], False),
                               p1, p2))
        trials.sort(key=lambda tr: tr[0])
        best = (-BOND_SPLIT_GAIN * self.unit, None)
        for _, p1, p2 in trials[:BOND_SPLIT_POLISHED]:
            removed = [j] + self._neighbours([p1, p2], {j}, tree)
            placed = ([(p1, a_new)] + [(self.pos[i], self.amp[i]) for i in removed[1:]]
                      + [(p2, a_new)])
            dL, new_pos = self._polished(removed, placed)
            sep = math.hypot(new_pos[0][0] - new_pos[-1][0],
                             new_pos[0][1] - new_pos[-1][1]) * self.prob.P
            if (dL < best[0] and sep >= BOND_SPLIT_MIN_A
                    and self.prob.in_field(np.array([new_pos[0], new_pos[-1]]),
                                           BOND_SPLIT_EDGE_A).all()):
                best = (dL, (removed, placed, new_pos))
        if best[1] is None or not self._completes_lattice(best[1][0], best[1][2], tree):
            return False
        self._replace(*best[1], best[0])
        self.accepted["bond split"] = self.accepted.get("bond split", 0) + 1
        self.changed_in_field += self._in_field(c)
        return True

    def _completes_lattice(self, removed, new_pos, tree):
        """After replacing the atoms ``removed`` by ``new_pos`` (pixels), do more
        atoms within :data:`LATTICE_REACH_A` of the move have exactly three
        neighbours at a bond's length and none closer?"""
        P = self.prob.P
        centre = np.mean(np.asarray(new_pos, float), axis=0)
        near = [i for i in tree.query_ball_point(centre, (LATTICE_REACH_A + 2.0) / P)
                if i < len(self.pos)]
        gone = set(removed)
        before = np.array([self.pos[i] for i in near], float).reshape(-1, 2)
        after = np.r_[np.array([self.pos[i] for i in near if i not in gone],
                               float).reshape(-1, 2), np.asarray(new_pos, float).reshape(-1, 2)]
        return _three_bonded(after * P, centre * P) > _three_bonded(before * P, centre * P)

    def arrays(self):
        return np.asarray(self.pos, float).reshape(-1, 2), np.asarray(self.amp, float)


def _structure_round(prob, table, pos, amp, bg, rng, n_uniform, default_amp):
    """One stochastic structure round; yields progress; returns new (pos, amp, changed)."""
    st = _Structure(prob, table, pos, amp, bg, rng)
    a0 = st.typical_amp() or default_amp
    half_seps = [h / prob.P for h in (SPLIT_HALF_SEPS_A if st.evidence else (0.5 * BOND_A,))]
    # 1. atoms the data do not support (from the end, so indices stay valid)
    for j in range(len(st.pos) - 1, -1, -1):
        st.try_remove(j)
    yield st
    _split_bright(st, prob, table, a0, half_seps)
    _residual_trials(st, prob, table, a0)
    yield st
    _triangle_trials(st, prob, a0)
    if st.evidence:
        _fused_bond_trials(st, prob, table, a0)
    yield st
    _uniform_trials(st, prob, table, rng, n_uniform, a0)
    yield st
    # 4. weighing the evidence, once the other moves have settled (earlier, an
    # unexplained atom's worth of intensity marks atoms still missing): atoms
    # with that around them are tried as a pair fused into one, its neighbours
    # pulled in, which no unpolished split shows
    if st.evidence and len(st.pos) and st.changed_in_field <= max(2, 0.002 * len(st.pos)):
        excess, sd = st.residual_excess(a0)
        # clearly above the noise, too (at a low dose the excess of every atom
        # scatters past SPLIT_EXCESS, and a split there cannot be significant)
        hidden = np.nonzero((excess > SPLIT_EXCESS) & (excess > EXCESS_SIGMAS * sd))[0]
        tree = st._tree()
        for j in sorted(hidden, reverse=True):
            if st.try_split(int(j), a0, half_seps, tree=tree, polish_always=True):
                tree = st._tree()
        yield st
    return st


def _split_bright(st, prob, table, a0, half_seps):
    """1b. Atoms brighter than one: two atoms a bond apart tried in their
    place, where a split of that atom alone would lower the loss at all
    (priced for all atoms at once; a split that gains nothing is never kept)."""
    amps = np.asarray(st.amp)
    bright = []
    if len(amps):
        pos_now, _ = st.arrays()
        gains = kernels.split_deltas(st.model, prob.data, prob.valid, pos_now, amps, a0,
                                     np.asarray(half_seps), SPLIT_DIRECTIONS, table.T,
                                     table.oversample, table.radius, prob.poisson)
        bright = np.nonzero((amps > SPLIT_ABOVE * np.median(amps))
                            & (gains.min(axis=1) < 0))[0]
    tree = st._tree()
    for j in sorted(bright, reverse=True):
        if st.try_split(int(j), a0, half_seps, tree=tree):
            tree = st._tree()


def _residual_trials(st, prob, table, a0):
    """2. Residual-guided trials where the data exceed the model by an atom;
    next to an atom already there, first as a pair the image may need."""
    rows, cols, vals = _find_peaks(prob, prob.data - st.model, min_sep_A=0.7)
    tree = st._tree()
    bond_px = BOND_A / prob.P
    for rr, cc in zip(rows[vals > 0.3 * a0 * table.peak], cols[vals > 0.3 * a0 * table.peak]):
        if st.try_pair((cc, rr), a0, tree) or st.trial_at((cc, rr), a0, tree, push_to=bond_px):
            tree = st._tree()


def _triangle_trials(st, prob, a0):
    """2b. Three atoms closer than 1.9 Å to each other (a three-membered ring,
    which sp² carbon does not form) usually surround a missing atom whose
    neighbours drifted into its hole: an atom tried at their centroid."""
    pos_now, _ = st.arrays()
    if len(pos_now) < 3:
        return
    pairs = cKDTree(pos_now).query_pairs(1.9 / prob.P)
    nb = {}
    for a_, b_ in pairs:
        nb.setdefault(a_, set()).add(b_)
        nb.setdefault(b_, set()).add(a_)
    triangles = {tuple(sorted((a_, b_, c_))) for a_, b_ in pairs for c_ in nb[a_] & nb[b_]}
    cents = [pos_now[list(t)].mean(axis=0) for t in triangles]
    tree = st._tree()
    bond_px = BOND_A / prob.P
    for c in cents:
        if st.trial_at(tuple(c), a0, tree, push_to=bond_px):
            tree = st._tree()


def _fused_bond_trials(st, prob, table, a0):
    """2c. Atoms in the field that may be two atoms a projected bond apart fused
    into one (an unpolished bond split costs them less than
    :data:`FUSED_SPLIT_FRACTION` of what it costs the median atom): polished
    bond splits tried there."""
    pos_now, amps = st.arrays()
    if len(pos_now) < 5:
        return
    inside = prob.in_field(pos_now, BOND_SPLIT_EDGE_A)
    if not inside.any():
        return
    cost = kernels.split_deltas(st.model, prob.data, prob.valid, pos_now, amps, a0,
                                np.asarray(BOND_SPLIT_SEPS_A) / (2 * prob.P),
                                BOND_SPLIT_DIRECTIONS, table.T, table.oversample, table.radius,
                                prob.poisson).min(axis=1)
    cand = inside & (cost < FUSED_SPLIT_FRACTION * np.median(cost[inside]))
    tree = st._tree()
    # a split keeps every index (its second atom is appended)
    for j in np.nonzero(cand)[0]:
        if st.try_bond_split(int(j), a0, tree):
            tree = st._tree()


def _three_bonded(xy_A, centre_A):
    """How many atoms within :data:`LATTICE_REACH_A` of ``centre_A`` have exactly
    three neighbours at a bond's length (:data:`BONDED_RANGE_A`) and none closer
    (positions in Å)."""
    if len(xy_A) < 4:
        return 0
    d = np.linalg.norm(xy_A[:, None] - xy_A[None], axis=2)
    np.fill_diagonal(d, np.inf)
    lo, hi = BONDED_RANGE_A
    ok = (np.sum((d >= lo) & (d <= hi), axis=1) == 3) & (d.min(axis=1) >= lo)
    return int(np.sum(ok & (np.linalg.norm(xy_A - centre_A, axis=1) <= LATTICE_REACH_A)))


def _uniform_trials(st, prob, table, rng, n_uniform, a0):
    """3. The paper's uniform trials over the field and, with a density that
    finds the atoms just outside it (they image into the edge pixels), over a
    band one footprint radius wide around it."""
    H, W = prob.data.shape
    R = table.radius
    band_area = 2 * R * (H + W + 2 * R)
    n_band = int(n_uniform * band_area / (H * W)) * 20
    xs = np.r_[rng.uniform(-0.5, W - 0.5, n_uniform), rng.uniform(-R, W - 1 + R, n_band)]
    ys = np.r_[rng.uniform(-0.5, H - 0.5, n_uniform), rng.uniform(-R, H - 1 + R, n_band)]
    in_band = np.r_[np.zeros(n_uniform, bool), np.ones(n_band, bool)]
    outside = (xs < -0.5) | (xs > W - 0.5) | (ys < -0.5) | (ys > H - 0.5)
    keep = ~in_band | outside
    tree = st._tree()
    bond_px = BOND_A / prob.P
    for x_, y_, band in zip(xs[keep], ys[keep], in_band[keep]):
        if st.trial_at((x_, y_), a0, tree, push_to=None if band else bond_px):
            tree = st._tree()


def _drop_outside(prob, pos, amp):
    """Drop atoms the data cannot see: centres more than a footprint radius
    outside the field or from any valid pixel, or with no intensity left.
    Edge atoms stay: they image into the field (the paper keeps them as
    background)."""
    H, W = prob.data.shape
    if not len(pos):
        return pos, amp
    m = prob.s.radius_A / prob.P
    inside = ((pos[:, 0] >= -m) & (pos[:, 0] <= W - 1 + m)
              & (pos[:, 1] >= -m) & (pos[:, 1] <= H - 1 + m))
    near = ndi.maximum_filter(prob.valid, size=2 * int(round(m)) + 1)
    ri = np.clip(np.round(pos[:, 1]).astype(int), 0, H - 1)
    ci = np.clip(np.round(pos[:, 0]).astype(int), 0, W - 1)
    keep = inside & near[ri, ci] & (amp > 1e-3 * max(np.median(amp), 1e-12))
    return pos[keep], amp[keep]
