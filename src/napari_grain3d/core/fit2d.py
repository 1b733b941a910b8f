"""2D atom fitting: the paper's stochastic loop, made fast, plus joint refinement.

Default fit (:func:`fit_atoms_2d`):

1. start from matched-filter peaks (``init="peaks"``), from nothing
   (``init="empty"``, as in the paper) or from given positions;
2. stochastic structure phase, the paper's rule (a position; move the nearest
   atom within ``r_cut`` there or add one; merge pairs closer than ``r_nbr``;
   accept only if the error decreases), with positions drawn from the residual
   as well as uniformly, and each trial priced over the pixels it touches;
3. stochastic aberration phase (random moves of one probe parameter,
   accept-if-better), which also picks the branch of the even aberrations;
4. joint gradient refinement of all positions, intensities, background,
   aberrations and source size (L-BFGS-B, analytic gradients);
5. repeat 2–4 until the structure stops changing; then Cramér–Rao
   uncertainties from the Fisher information of the noise model.

:func:`fit_atoms_2d_paper` is the faithful paper-style loop (full
re-simulation at every trial, sum of squared differences), kept for
side-by-side benchmarks.

Both are generators underneath (``iter_*``) that yield :class:`Progress` and
return the :class:`~napari_grain3d.core.types.Model2D`, so a GUI can show
progress and stop at the next yield.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
from scipy import ndimage as ndi
from scipy.spatial import cKDTree

from . import _kernels
from .prepare import check_resolvable, estimate_noise_model, high_pass
from .probe import PROBE_PARAM_KEYS, FootprintTable, footprint_table, wavelength_A
from .simulate import render
from .types import ABERRATION_KEYS, Aberrations, FitTrace, Model2D, ProbeParams, View

__all__ = ["FitSettings", "Progress", "fit_atoms_2d", "iter_fit_atoms_2d",
           "fit_atoms_2d_paper", "iter_fit_atoms_2d_paper"]

N_PROBE = len(PROBE_PARAM_KEYS)
_N_CHUNKS = 2      # scatter buffers for the parallel image kernels (one per core)
UNCERTAINTY_RTOL = 3e-3   # CG tolerance of the Schur solves (their error enters squared)
BOND_A = 1.42             # C–C bond: the spacing split and push moves assume
SPLIT_ABOVE = 0.9        # atoms brighter than this × median are tried as two


@dataclass
class FitSettings:
    """Parameters of the 2D fit (lengths in Å).

    Attributes
    ----------
    probe : starting :class:`ProbeParams` (voltage, aperture, aberrations,
        source size).  ``C30`` stays fixed.
    init : ``"peaks"`` (matched-filter peaks), ``"empty"`` (no atoms, as in
        the paper) or an (N, 2) array of ``(x, y)`` positions in Å.
    noise : ``"auto"``, ``"poisson"`` (raw counts) or ``"gaussian"``.
    r_cut_A, r_nbr_A : the paper's move radius and merge radius.
    fit_aberrations, fit_source_size : refine the probe.
    per_atom_intensity : refine one intensity per atom; by default one scale
        times ``Z**gamma`` (for an all-carbon sheet the extra freedom only lets
        an atom swallow a neighbour at low dose).
    gamma : exponent of the ``Z**gamma`` contrast.
    radius_A, oversample : footprint radius and table oversampling.
    max_rounds : structure/refinement rounds at most.
    uniform_trials : uniformly placed trials per round (the paper's proposals).
    aberration_trials : stochastic aberration trials per round.
    refine_maxiter : Gauss–Newton iterations per refinement.
    seed : random seed; the same seed gives the same result.
    high_pass_A : if set, fit the high-pass filtered image (Gaussian of this
        width in Å subtracted, as the paper does for experimental images with
        long-range intensity variations); the noise model is then Gaussian.
        Leave unset for raw counts, whose statistics the filter would destroy.
    """

    probe: ProbeParams = field(default_factory=ProbeParams)
    init: object = "peaks"
    noise: str = "auto"
    r_cut_A: float = 0.5
    r_nbr_A: float = 1.0
    fit_aberrations: bool = True
    fit_source_size: bool = True
    per_atom_intensity: bool = False
    gamma: float = 1.6
    radius_A: float = 2.5
    oversample: int = 8
    max_rounds: int = 4
    uniform_trials: int = 2000
    aberration_trials: int = 30
    refine_maxiter: int = 6
    seed: int = 0
    high_pass_A: float | None = None

    def __post_init__(self):
        if isinstance(self.probe, dict):
            self.probe = ProbeParams(**self.probe)
        if self.noise not in ("auto", "poisson", "gaussian"):
            raise ValueError(f"noise must be 'auto', 'poisson' or 'gaussian', got {self.noise!r}")
        if not 0 < self.r_cut_A <= 0.5:
            raise ValueError(f"r_cut_A must be in (0, 0.5] Å (paper), got {self.r_cut_A}")
        if not 0 < self.r_nbr_A <= 1.0:
            raise ValueError(f"r_nbr_A must be in (0, 1] Å (paper), got {self.r_nbr_A}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["probe"] = self.probe.to_dict()
        if not isinstance(self.init, str):
            d["init"] = f"given positions ({len(np.asarray(self.init))} atoms)"
        return d


@dataclass
class Progress:
    """What a running fit reports at each yield."""

    phase: str
    step: int
    sigma: float
    n_atoms: int
    fraction: float = float("nan")   # rough fraction of the work done
    message: str = ""


# --------------------------------------------------------------------------
# the objective


class _Problem:
    """Data, noise model and the image model for one view, in pixel units."""

    def __init__(self, view: View, settings: FitSettings):
        self.view = view
        self.s = settings
        self.P = view.pixel_size
        valid = view.valid
        self.valid = valid
        image = view.image
        noise = settings.noise
        if settings.high_pass_A:
            image = high_pass(image, view.pixel_size, settings.high_pass_A, mask=view.mask)
            if noise == "poisson":
                raise ValueError("a high-pass filtered image has no counting statistics: "
                                 "use noise='gaussian' (or 'auto') with high_pass_A")
            noise = "gaussian"
        self.data = np.where(valid, image, 0.0)
        if noise == "auto":
            noise = estimate_noise_model(view.image, valid)
        self.noise = noise
        self.poisson = noise == "poisson"
        if self.poisson and view.image[valid].min() < 0:
            raise ValueError("noise='poisson' needs non-negative counts; use noise='gaussian' "
                             "for background-subtracted or filtered images.")
        self.n_valid = int(valid.sum())
        self.C30 = settings.probe.aberrations.C30
        self._cache = None

    # probe parameter vector ↔ ProbeParams
    def probe_vector(self, probe: ProbeParams) -> np.ndarray:
        return np.r_[probe.aberrations.to_vector(), probe.source_sigma_A]

    def probe_from(self, v) -> ProbeParams:
        return replace(self.s.probe, aberrations=Aberrations.from_vector(v[:7], self.C30),
                       source_sigma_A=float(max(v[7], 0.0)))

    def table(self, v, derivatives=False) -> FootprintTable:
        key = (tuple(np.round(v, 12)), derivatives)
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        if self._cache is not None and derivatives is False and self._cache[0][0] == key[0]:
            return self._cache[1]
        t = footprint_table(self.probe_from(v), self.P, self.s.radius_A, self.s.oversample,
                            derivatives=derivatives)
        self._cache = (key, t)
        return t

    def model(self, pos, amp, bg, table):
        return render(self.data.shape, pos, amp, table, bg)

    def loss(self, model, grad=False):
        d, v = self.data, self.valid
        if self.poisson:
            m = np.maximum(model, 1e-9)
            with np.errstate(divide="ignore", invalid="ignore"):
                term = np.where(d > 0, d * np.log(d / m), 0.0) - (d - m)
            L = 2.0 * float(np.sum(term[v]))
            if grad:
                g = np.where(v, 2.0 * (1.0 - d / m), 0.0)
                # below the floor the deviance is flat; push the model up again
                g = np.where(model < 1e-9, -2.0 * d / 1e-9, g) * v
                return L, g
            return L
        r = np.where(v, model - d, 0.0)
        L = float(np.sum(r * r))
        return (L, 2.0 * r) if grad else L

    def inv_var(self, model, pos=None, amp=None):
        """Inverse noise variance per pixel (0 where masked)."""
        if self.poisson:
            return np.where(self.valid, 1.0 / np.maximum(model, 1e-6), 0.0)
        r = np.where(self.valid, model - self.data, 0.0)
        n_par = 3 * (0 if pos is None else len(pos)) + 1
        var = float(np.sum(r * r)) / max(self.n_valid - n_par, 1)
        return np.where(self.valid, 1.0 / max(var, 1e-30), 0.0)


# --------------------------------------------------------------------------
# initialisation


def _background_guess(prob: _Problem) -> float:
    sm = ndi.uniform_filter(np.where(prob.valid, prob.data, np.nan), 3, mode="nearest")
    vals = sm[prob.valid & np.isfinite(sm)]
    return float(np.percentile(vals, 2)) if vals.size else 0.0


def _find_peaks(prob: _Problem, image, min_sep_A=1.0, smooth_A=0.3):
    """Local maxima of a lightly smoothed image, at least ``min_sep_A`` apart
    (the higher one kept), on valid pixels; returns (rows, cols, values)."""
    from skimage.feature import peak_local_max

    sm = ndi.gaussian_filter(np.where(prob.valid, image, 0.0), smooth_A / prob.P)
    norm = ndi.gaussian_filter(prob.valid.astype(float), smooth_A / prob.P)
    with np.errstate(invalid="ignore", divide="ignore"):
        sm = np.where(norm > 0.5, sm / norm, 0.0)
    pk = peak_local_max(sm, min_distance=max(1, int(round(0.4 / prob.P))),
                        threshold_abs=0.0, exclude_border=False)
    pk = pk[prob.valid[pk[:, 0], pk[:, 1]]]
    vals = sm[pk[:, 0], pk[:, 1]]
    order = np.argsort(-vals)
    pk, vals = pk[order], vals[order]
    keep = np.ones(len(pk), bool)
    if len(pk):
        tree = cKDTree(pk)
        for i in range(len(pk)):
            if keep[i]:
                for j in tree.query_ball_point(pk[i], min_sep_A / prob.P):
                    if j > i:
                        keep[j] = False
    return pk[keep, 0], pk[keep, 1], vals[keep]


def _peak_start(prob: _Problem, table):
    bg = _background_guess(prob)
    rows, cols, vals = _find_peaks(prob, prob.data - bg)
    if len(vals) == 0:
        return np.zeros((0, 2)), np.zeros(0), bg
    typical = np.median(vals[vals >= np.median(vals)])
    keep = vals > 0.35 * typical
    pos = np.c_[cols[keep], rows[keep]].astype(float)
    # peak height / footprint peak overestimates (neighbours overlap): scale down
    amp = np.full(len(pos), 0.7 * typical / table.peak)
    return pos, amp, bg


# --------------------------------------------------------------------------
# stochastic structure phase (local pricing)


class _Structure:
    """Mutable atom list with the current model image, for stochastic trials."""

    def __init__(self, prob: _Problem, table, pos, amp, bg, rng):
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

    def _in_field(self, xy):
        H, W = self.prob.data.shape
        return -0.5 <= xy[0] <= W - 0.5 and -0.5 <= xy[1] <= H - 0.5

    def _delta(self, pos, amp, apply):
        t, p = self.table, self.prob
        return _kernels.local_delta(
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

    def try_split(self, j, a_new, half_sep, n_dir=6):
        """Replace atom j by two atoms ``2·half_sep`` apart through its place,
        in the best of ``n_dir`` directions, if that lowers the error.  The
        paper's merge rule can never undo a pair that the start fused into
        one atom; this move can."""
        c = self.pos[j]
        best = (0.0, None)
        for k in range(n_dir):
            ang = np.pi * k / n_dir
            u = (half_sep * math.cos(ang), half_sep * math.sin(ang))
            p1 = (c[0] + u[0], c[1] + u[1])
            p2 = (c[0] - u[0], c[1] - u[1])
            dL = self._delta([c, p1, p2], [-self.amp[j], a_new, a_new], False)
            if dL < best[0]:
                best = (dL, (p1, p2))
        if best[1] is None:
            return False
        p1, p2 = best[1]
        self._delta([c, p1, p2], [-self.amp[j], a_new, a_new], True)
        self.sigma += best[0]
        del self.pos[j]
        del self.amp[j]
        self.pos += [p1, p2]
        self.amp += [a_new, a_new]
        self.accepted["split"] = self.accepted.get("split", 0) + 1
        self.changed_in_field += self._in_field(c)
        return True

    def arrays(self):
        return np.asarray(self.pos, float).reshape(-1, 2), np.asarray(self.amp, float)


def _structure_round(prob, table, pos, amp, bg, rng, n_uniform, default_amp):
    """One stochastic structure round; yields progress; returns new (pos, amp, changed)."""
    st = _Structure(prob, table, pos, amp, bg, rng)
    H, W = prob.data.shape
    a0 = st.typical_amp() or default_amp
    # 1. atoms the data do not support (from the end, so indices stay valid)
    for j in range(len(st.pos) - 1, -1, -1):
        st.try_remove(j)
    yield st
    # 1b. atoms brighter than one: try two atoms a bond apart in their place
    amps = np.asarray(st.amp)
    bright = np.nonzero(amps > SPLIT_ABOVE * np.median(amps))[0] if len(amps) else []
    for j in sorted(bright, reverse=True):
        st.try_split(int(j), a0, 0.5 * BOND_A / prob.P)
    # 2. residual-guided trials: where the data exceed the model by an atom
    rows, cols, vals = _find_peaks(prob, prob.data - st.model, min_sep_A=0.7)
    tree = st._tree()
    bond_px = BOND_A / prob.P
    for rr, cc in zip(rows[vals > 0.3 * a0 * table.peak], cols[vals > 0.3 * a0 * table.peak]):
        if st.trial_at((cc, rr), a0, tree, push_to=bond_px):
            tree = st._tree()
    yield st
    # 2b. three atoms closer than 1.9 Å to each other (a three-membered ring,
    # which sp² carbon does not form) usually surround a missing atom whose
    # neighbours drifted into its hole: try it at their centroid
    pos_now, _ = st.arrays()
    if len(pos_now) >= 3:
        tri_tree = cKDTree(pos_now)
        pairs = tri_tree.query_pairs(1.9 / prob.P)
        nb = {}
        for a_, b_ in pairs:
            nb.setdefault(a_, set()).add(b_)
            nb.setdefault(b_, set()).add(a_)
        triangles = {tuple(sorted((a_, b_, c_))) for a_, b_ in pairs
                     for c_ in nb[a_] & nb[b_]}
        cents = [pos_now[list(t)].mean(axis=0) for t in triangles]
        tree = st._tree()
        for c in cents:
            if st.trial_at(tuple(c), a0, tree, push_to=bond_px):
                tree = st._tree()
    yield st
    # 3. the paper's uniform trials over the field and, with a density that
    # finds the atoms just outside it (they image into the edge pixels), over
    # a band one footprint radius wide around it
    R = table.radius
    band_area = 2 * R * (H + W + 2 * R)
    n_band = int(n_uniform * band_area / (H * W)) * 20
    xs = np.r_[rng.uniform(-0.5, W - 0.5, n_uniform), rng.uniform(-R, W - 1 + R, n_band)]
    ys = np.r_[rng.uniform(-0.5, H - 0.5, n_uniform), rng.uniform(-R, H - 1 + R, n_band)]
    in_band = np.r_[np.zeros(n_uniform, bool), np.ones(n_band, bool)]
    outside = (xs < -0.5) | (xs > W - 0.5) | (ys < -0.5) | (ys > H - 0.5)
    keep = ~in_band | outside
    tree = st._tree()
    for x_, y_, band in zip(xs[keep], ys[keep], in_band[keep]):
        if st.trial_at((x_, y_), a0, tree, push_to=None if band else bond_px):
            tree = st._tree()
    yield st
    return st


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


# --------------------------------------------------------------------------
# stochastic aberration phase


def _probe_steps(probe: ProbeParams) -> np.ndarray:
    """Typical trial steps of the probe parameters (Å): an even aberration
    changes the phase at the aperture edge by ~0.1 rad per ``λ/(20 α²)``, an
    odd one by ~0.1 rad per ``λ/(2 α³)``."""
    lam = wavelength_A(probe.voltage_kv)
    a = probe.semiangle_mrad * 1e-3
    even, odd = lam / a**2 / 20, lam / a**3 / 2 * 0.1
    return np.array([even, even, even, odd, odd, odd, odd, 0.05])


def _mirror_branch(pvec, probe: ProbeParams) -> np.ndarray:
    """The other branch of the even aberrations.  The probe intensity is
    unchanged by χ(k) → −χ(−k), i.e. (C10, C12, C30) → −(C10, C12, C30).  With
    C30 held, −C30 α⁴/4 is best matched over the aperture by C30 α⁴/4 plus a
    defocus −0.75 C30 α_max² (least squares of α⁴ by α² on the disc), so
    C10 → −C10 − 0.75 C30 α_max²."""
    a = probe.semiangle_mrad * 1e-3
    out = np.array(pvec, float).copy()
    out[0] = -out[0] - 0.75 * probe.aberrations.C30 * a**2
    out[1:3] *= -1
    return out


def _scaled_loss(prob, atoms_img, bg, iters=4):
    """Loss of ``b + s · atoms_img`` with ``s`` and ``b`` re-fitted (Gauss–Newton):
    a probe trial is judged after the intensity scale follows it."""
    v = prob.valid
    A = atoms_img[v]
    d = prob.data[v]
    s_, b_ = 1.0, bg
    for _ in range(iters):
        m = np.maximum(b_ + s_ * A, 1e-9)
        if prob.poisson:
            g = 1.0 - d / m
            w = 1.0 / m
        else:
            g = m - d
            w = np.ones_like(m)
        J = np.array([[np.sum(w * A * A), np.sum(w * A)], [np.sum(w * A), np.sum(w)]])
        step = np.linalg.solve(J + 1e-12 * np.trace(J) * np.eye(2), [np.sum(g * A), np.sum(g)])
        s_, b_ = s_ - step[0], b_ - step[1]
    img = np.full(prob.data.shape, b_)
    img[v] += s_ * A
    return prob.loss(img), s_, b_


def _aberration_round(prob, pos, amp, bg, pvec, rng, n_trials, fit_source, fit_aberrations=True):
    """Random single-parameter moves of the probe, accept if the error (with
    the intensity scale and background following) decreases; yields σ every
    ten trials and returns (pvec, amp, bg, σ, n_accepted)."""
    def trial_loss(pv):
        atoms = prob.model(pos, amp, 0.0, prob.table(pv))
        return _scaled_loss(prob, atoms, bg)

    best, s_best, b_best = trial_loss(pvec)
    steps = _probe_steps(prob.s.probe)
    free = (list(range(7)) if fit_aberrations else []) + ([7] if fit_source else [])
    if not free:
        return pvec, amp, bg, prob.loss(prob.model(pos, amp, bg, prob.table(pvec))), 0
    # The intensity barely sees the sign of the even aberrations (exactly
    # blind to it when C30 = 0), and at zero their gradient vanishes: try the
    # mirrored branch and a few symmetry-breaking starts explicitly.
    starts = [_mirror_branch(pvec, prob.s.probe)] if fit_aberrations else []
    for c10 in ((-3, 3) if fit_aberrations else ()):
        for phi in (0, 1, 2, 3):
            p = pvec.copy()
            p[0] += c10 * steps[0]
            p[1] += 3 * steps[1] * np.cos(phi * np.pi / 4)
            p[2] += 3 * steps[2] * np.sin(phi * np.pi / 4)
            starts.append(p)
    accepted = 0
    for t in range(len(starts) + n_trials):
        if t < len(starts):
            trial = starts[t]
        else:
            i = free[rng.integers(len(free))]
            trial = pvec.copy()
            trial[i] += steps[i] * rng.normal() * (3 if t < n_trials // 2 else 1)
        if trial[7] < 0:
            continue
        L, s_, b_ = trial_loss(trial)
        if L < best:
            best, pvec, s_best, b_best = L, trial, s_, b_
            accepted += 1
        if t % 10 == 9:
            yield best
    return pvec, amp * s_best, b_best, best, accepted


# --------------------------------------------------------------------------
# joint refinement


def _global_images(prob, pos, amp, table, free_probe, per_atom, Zg):
    """Image derivatives w.r.t. the global parameters: background, the free
    probe parameters and (without per-atom intensities) the scale."""
    G = [prob.valid.astype(float)]
    if free_probe is not None and free_probe.any():
        dT = table.probe_derivative_tables()
        G += [render(prob.data.shape, pos, amp, table, T=dT[k]) for k in np.nonzero(free_probe)[0]]
    if not per_atom:
        G.append(render(prob.data.shape, pos, Zg, table))
    return np.ascontiguousarray(np.array(G))


def _gn_weights(prob, model):
    """Gauss–Newton (Fisher-scoring) curvature of the per-pixel loss."""
    if prob.poisson:
        return np.where(prob.valid, 2.0 / np.maximum(model, 1e-6), 0.0)
    return 2.0 * prob.valid


class _GNSystem:
    """The Gauss–Newton normal equations ``(JᵀWJ + λD) δ = −∇L`` at one point,
    applied matrix-free (render the perturbation, weight it, gather it back),
    so atoms are coupled to each other and to the globals exactly."""

    def __init__(self, prob, pos, amp, table, G, w, g, per_atom, floor_scale=1.0):
        self.prob, self.pos, self.amp, self.table, self.G, self.w = prob, pos, amp, table, G, w
        self.k = 3 if per_atom else 2
        N, ng = len(pos), len(G)
        self.N, self.ng = N, ng
        grad_a = np.zeros((N, 3))
        H_aa = np.zeros((N, 3, 3))
        H_ga = np.zeros((N, ng, 3))
        if N:
            _kernels.gauss_newton_terms(g, w, pos, amp, table.T, table.Tx, table.Ty,
                                        table.oversample, table.radius, G, grad_a, H_aa, H_ga)
        self.Gf = G.reshape(ng, -1)
        self.grad = np.concatenate([grad_a[:, :self.k].ravel(), self.Gf @ g.ravel()])
        self.H_aa = H_aa[:, :self.k, :self.k]
        self.H_ga = H_ga[:, :, :self.k]
        self.H_gg = (self.Gf * w.ravel()) @ self.Gf.T
        self.diag = np.concatenate([np.einsum("nii->ni", self.H_aa).ravel(), np.diag(self.H_gg)])
        # Parameters the data barely see (atoms at the very edge) get a floor of
        # curvature, a step prior of ~0.5 px and ~50 % intensity; the rest a
        # negligible one (~5 px).  In loss units: deviance, or squared counts
        # scaled by the noise variance.
        # (the Fisher system passes g = 0 and weights 1/variance: unit scale)
        v = (1.0 if prob.poisson or not np.any(g)
             else max(float(np.sum((g / 2) ** 2)) / max(prob.n_valid, 1), 1e-30))
        a_typ = float(np.median(amp)) if N else 1.0
        fl_atom = np.array([8.0, 8.0, 8.0 / (0.5 * a_typ) ** 2])[:self.k] * v * floor_scale
        d_atoms = self.diag[:N * self.k].reshape(N, self.k)
        med = np.median(d_atoms, axis=0) if N else np.ones(self.k)
        weak = d_atoms < 0.2 * med
        # weak atoms are held in the joint step and moved by _weak_sweep
        fl = np.where(weak, fl_atom * 1e6, 0.01 * fl_atom)
        self.weak = np.nonzero(weak.any(axis=1))[0]
        fl_g = 1e-9 * np.maximum(np.diag(self.H_gg), 1e-300)
        self.floor = np.concatenate([fl.ravel(), fl_g])
        self.diag = np.maximum(self.diag, self.floor)

    def matvec(self, v, lam):
        """``(JᵀWJ + λD + floor) v`` for one vector (n,) or several (m, n)."""
        V = np.atleast_2d(v)
        m = len(V)
        N, k, t = self.N, self.k, self.table
        va = V[:, :N * k].reshape(m, N, k)
        dpos = np.ascontiguousarray(va[:, :, :2])
        damp = np.ascontiguousarray(va[:, :, 2]) if k == 3 else np.zeros((m, N))
        shape = self.prob.data.shape
        img = (V[:, N * k:] @ self.Gf).T.reshape(shape + (m,))
        if N:
            img += _kernels.jvp(self.pos, self.amp, t.T, t.Tx, t.Ty, t.oversample, t.radius,
                                dpos, damp, shape, _N_CHUNKS)
        r = np.ascontiguousarray(img * self.w[:, :, None])
        oa = (_kernels.vjp(r, self.pos, self.amp, t.T, t.Tx, t.Ty, t.oversample, t.radius)
              [:, :, :k] if N else np.zeros((m, 0, k)))
        r = r.reshape(-1, m).T
        out = (np.concatenate([oa.reshape(m, -1), r.reshape(m, -1) @ self.Gf.T], axis=1)
               + (lam * self.diag + self.floor) * V)
        return out if np.ndim(v) == 2 else out[0]

    def preconditioner(self, lam):
        """Exact inverse of the system with the atom–atom coupling dropped."""
        N, k = self.N, self.k
        dg = self.diag[:N * k].reshape(N, k)
        fa = self.floor[:N * k].reshape(N, k)
        Haa = self.H_aa + (lam * dg + fa)[:, :, None] * np.eye(k)
        Hgg = self.H_gg + np.diag(lam * self.diag[N * k:] + self.floor[N * k:])
        return schur_preconditioner(Haa, self.H_ga, Hgg)

    def solve(self, lam, maxiter=30, rtol=1e-2):
        """The damped GN step by preconditioned conjugate gradients."""
        return _pcg(lambda v: self.matvec(v, lam), self.preconditioner(lam), -self.grad,
                    maxiter, rtol)

    def atom_matvec(self, va):
        """``H_aa · v`` (atoms only, no damping) for (m, N·k) vectors."""
        v = np.concatenate([va, np.zeros((len(va), self.ng))], axis=1)
        return self.matvec(v, 0.0)[:, :self.N * self.k]

    def atom_preconditioner(self):
        k, N = self.k, self.N
        fa = self.floor[:N * k].reshape(N, k)
        eps = 1e-12 * float(self.diag.max()) + 1e-300
        inv_aa = np.linalg.inv(self.H_aa + (fa + eps)[:, :, None] * np.eye(k))
        return lambda r: np.einsum("nij,mnj->mni", inv_aa, r.reshape(len(r), N, k)).reshape(len(r), -1)


def schur_preconditioner(H_aa, H_ga, H_gg):
    """Inverse of a block system with per-atom blocks ``H_aa`` (N, k, k), dense
    globals ``H_gg`` (g, g) and their coupling ``H_ga`` (N, g, k), the
    atom–atom coupling dropped: joined exactly by the globals' Schur
    complement.  Returns ``apply(r)`` for (n,) or (m, n) vectors ordered
    (atoms, globals)."""
    N, k = H_aa.shape[0], H_aa.shape[-1]
    inv_aa = np.linalg.inv(H_aa) if N else np.zeros((0, k, k))
    Y = np.einsum("nij,ngj->nig", inv_aa, H_ga)            # H_aa⁻¹ H_ag, (N, k, g)
    inv_s = np.linalg.inv(H_gg - np.einsum("ngi,nih->gh", H_ga, Y))

    def apply(r):
        R2 = np.atleast_2d(r)
        ra = R2[:, :N * k].reshape(len(R2), N, k)
        xa = np.einsum("nij,mnj->mni", inv_aa, ra)
        xg = (R2[:, N * k:] - np.einsum("ngi,mni->mg", H_ga, xa)) @ inv_s.T
        xa = xa - np.einsum("nig,mg->mni", Y, xg)
        out = np.concatenate([xa.reshape(len(R2), -1), xg], axis=1)
        return out if np.ndim(r) == 2 else out[0]
    return apply


def _pcg(matvec, M, b, maxiter, rtol):
    """Preconditioned conjugate gradients for ``A x = b`` (A symmetric
    positive definite); ``b`` may hold several right-hand sides (m, n),
    solved in lockstep so each operator application serves all of them."""
    B = np.atleast_2d(b)
    X = M(B)
    Rr = B - matvec(X)
    Z = M(Rr)
    Pp = Z.copy()
    rz = np.einsum("mi,mi->m", Rr, Z)
    b_norm = np.sqrt(np.maximum(np.einsum("mi,mi->m", B, M(B)), 0.0))
    for _ in range(maxiter):
        active = np.sqrt(np.abs(rz)) > rtol * b_norm
        if not active.any():
            break
        Ap = matvec(Pp)
        pAp = np.einsum("mi,mi->m", Pp, Ap)
        alpha = np.where(active, rz / np.where(pAp != 0, pAp, 1.0), 0.0)
        X += alpha[:, None] * Pp
        Rr -= alpha[:, None] * Ap
        Z = M(Rr)
        rz_new = np.einsum("mi,mi->m", Rr, Z)
        beta = np.where(active, rz_new / np.where(rz != 0, rz, 1.0), 0.0)
        Pp = Z + beta[:, None] * Pp
        rz = rz_new
    return X if np.ndim(b) == 2 else X[0]


def _weak_sweep(prob, pos, amp, table, model, idx, floor, sweeps=2):
    """Move the atoms the data barely see one at a time (their loss is far from
    quadratic): a damped Newton step each (``floor`` (n, 3) its damping),
    priced exactly over the pixels it touches, kept only if the loss
    decreases.  Updates pos, amp, model in place; returns the loss gained."""
    if len(idx) == 0:
        return 0.0
    t = table
    gain = 0.0
    for _ in range(sweeps):
        _, g = prob.loss(model, grad=True)
        w = _gn_weights(prob, model)
        sub_pos = np.ascontiguousarray(pos[idx])
        sub_amp = np.ascontiguousarray(amp[idx])
        grad_a = np.zeros((len(idx), 3))
        H_aa = np.zeros((len(idx), 3, 3))
        H_ga = np.zeros((len(idx), 0, 3))
        _kernels.gauss_newton_terms(g, w, sub_pos, sub_amp, t.T, t.Tx, t.Ty, t.oversample,
                                    t.radius, np.zeros((0,) + model.shape), grad_a, H_aa, H_ga)
        H_aa[:, np.arange(3), np.arange(3)] += floor
        steps = -np.linalg.solve(H_aa, grad_a[..., None])[..., 0]
        steps[:, :2] = np.clip(steps[:, :2], -0.5, 0.5)
        for n, j in enumerate(idx):
            new_p = pos[j] + steps[n, :2]
            new_a = max(amp[j] + steps[n, 2], 1e-6)
            pair = np.array([pos[j], new_p])
            dL = _kernels.local_delta(model, prob.data, prob.valid, pair,
                                      np.array([-amp[j], new_a]), t.T, t.oversample,
                                      t.radius, prob.poisson, False)
            if dL < 0:
                _kernels.local_delta(model, prob.data, prob.valid, pair,
                                     np.array([-amp[j], new_a]), t.T, t.oversample,
                                     t.radius, prob.poisson, True)
                pos[j] = new_p
                amp[j] = new_a
                gain -= dL
    return gain


def _refine(*args, **kwargs):
    """Run :func:`_iter_refine` to the end; returns (pos, amp, bg, pvec, loss, n_iter)."""
    return _drive(_iter_refine(*args, **kwargs))


def _iter_refine(prob: _Problem, pos, amp, bg, pvec, *, with_probe, per_atom, Zg, maxiter,
                 free_probe=None):
    """Joint Gauss–Newton / Levenberg–Marquardt refinement of every atom's
    position and intensity, the background, the probe and (without per-atom
    intensities) the scale, with analytic Jacobians; each step is solved by
    preconditioned conjugate gradients over all parameters together.
    Yields the loss after each iteration; returns (pos, amp, bg, pvec, loss, n_iter)."""
    pos = np.ascontiguousarray(pos, float)
    amp = np.ascontiguousarray(amp, float)
    if not with_probe:
        free_probe = None
    elif free_probe is None:
        free_probe = np.ones(N_PROBE, bool)
    derivs = free_probe is not None
    scale = float(np.median(amp / Zg)) if len(amp) else 1.0
    if not per_atom and len(amp):
        amp = np.ascontiguousarray(scale * Zg)
    k = 3 if per_atom else 2
    lam = 1e-2
    table = prob.table(pvec, derivatives=derivs)
    model = prob.model(pos, amp, bg, table)
    L, g = prob.loss(model, grad=True)
    # converged when the joint step gains less than one unit of deviance
    # (statistically nothing) or moves no well-seen atom by more than 0.005 px
    tol = 1.0 if prob.poisson else L / max(prob.n_valid, 1)
    n_iter = 0
    N = len(pos)
    for it in range(maxiter):
        n_iter += 1
        G = _global_images(prob, pos, amp, table, free_probe, per_atom, Zg)
        system = _GNSystem(prob, pos, amp, table, G, _gn_weights(prob, model), g, per_atom)
        improved = False
        for _ in range(6):
            delta = system.solve(lam)
            if not np.all(np.isfinite(delta)):      # a singular system at very low dose
                lam *= 8
                continue
            da = delta[:N * k].reshape(N, k)
            dg = delta[N * k:]
            # a GN step of more than a pixel is not to be trusted: clip it
            p_new = np.ascontiguousarray(pos + np.clip(da[:, :2], -1.0, 1.0))
            # intensities change by at most a factor of two per step: a
            # Gauss–Newton step from a poor start can overshoot to zero, where
            # the positions lose their gradient for good
            a_new = np.ascontiguousarray(np.clip(amp + da[:, 2], 0.5 * amp, 2.0 * amp)
                                         if per_atom else amp)
            b_new = bg + dg[0]
            i = 1
            pv_new = pvec
            if derivs:
                pv_new = pvec.copy()
                nf = int(free_probe.sum())
                pv_new[free_probe] += dg[i:i + nf]
                pv_new[7] = max(pv_new[7], 0.0)
                i += nf
            if not per_atom:
                s_new = float(np.clip(scale + dg[i], 0.5 * scale, 2.0 * scale))
                a_new = np.ascontiguousarray(s_new * Zg)
            t_new = prob.table(pv_new, derivatives=derivs)
            m_new = prob.model(p_new, a_new, b_new, t_new)
            L_new = prob.loss(m_new)
            if L_new < L:
                improved = True
                dL = L - L_new
                strong = np.ones(N, bool)
                strong[system.weak] = False
                max_step = float(np.abs(p_new - pos)[strong].max()) if strong.any() else 0.0
                pos, amp, bg, pvec, table, model = p_new, a_new, b_new, pv_new, t_new, m_new
                if not per_atom:
                    scale = s_new
                if len(system.weak):
                    pos, amp = pos.copy(), amp.copy()
                    # the weak atoms' own step prior (the joint step held them)
                    fl = system.floor[:N * k].reshape(N, k)[system.weak] * 1e-6
                    if k < 3:      # one shared scale: intensities stay put
                        fl = np.c_[fl, np.full(len(fl), 1e30)]
                    _weak_sweep(prob, pos, amp, table, model, system.weak, fl)
                L, g = prob.loss(model, grad=True)
                lam = max(lam / 4, 1e-5)
                break
            lam *= 8
        if not improved:
            break
        yield L
        if dL < tol or max_step < 0.005:
            break
    return pos, amp, bg, np.array(pvec, float), float(L), n_iter


# --------------------------------------------------------------------------
# uncertainties


def _uncertainties(prob, pos, amp, bg, pvec, with_probe, r_local_A=3.0):
    """Cramér–Rao standard deviations: per atom (col, row) and of the probe params."""
    table = prob.table(pvec, derivatives=True)
    pos = np.ascontiguousarray(pos, float)
    amp = np.ascontiguousarray(amp, float)
    model = prob.model(pos, amp, bg, table)
    iv = prob.inv_var(model, pos, amp)
    N = len(pos)
    S, R = table.oversample, table.radius
    tree = cKDTree(pos)
    nbrs = tree.query_ball_point(pos, r_local_A / prob.P)
    ptr = np.zeros(N + 1, np.int64)
    ptr[1:] = np.cumsum([len(n) for n in nbrs])
    idx = np.fromiter((k for n in nbrs for k in sorted(n)), np.int64, count=ptr[-1])
    blocks = np.zeros((ptr[-1], 3, 3))
    _kernels.fisher_blocks(pos, amp, table.T, table.Tx, table.Ty, S, R, iv, ptr, idx, blocks)
    lookup = {}
    for i in range(N):
        for p in range(ptr[i], ptr[i + 1]):
            lookup[(i, int(idx[p]))] = p
    sig = np.full((N, 2), np.nan)
    for i in range(N):
        local = idx[ptr[i]:ptr[i + 1]]
        m = len(local)
        F = np.zeros((3 * m, 3 * m))
        for a, ia in enumerate(local):
            for b, ib in enumerate(local):
                p = lookup.get((int(ia), int(ib)))
                if p is not None:
                    F[3 * a:3 * a + 3, 3 * b:3 * b + 3] = blocks[p]
        a = int(np.nonzero(local == i)[0][0])
        F[np.diag_indices_from(F)] += 1e-12 * (np.trace(F) / len(F) + 1e-300)
        try:
            C = np.linalg.inv(F)
            sig[i] = np.sqrt(np.abs(np.diag(C)[3 * a:3 * a + 2]))
        except np.linalg.LinAlgError:
            pass
    probe_sig = {}
    if with_probe:
        # Exact Schur complement of the atoms (coupled to each other through
        # overlapping footprints): the probe's uncertainty includes every
        # collective atom motion that mimics it (coma looks like a shift).
        G = _global_images(prob, pos, amp, table, np.ones(N_PROBE, bool), True, None)
        fisher = _GNSystem(prob, pos, amp, table, G, iv, np.zeros_like(model), True,
                           floor_scale=1e-6)
        M = fisher.atom_preconditioner()
        rhs = fisher.H_ga.reshape(N, len(G), 3).transpose(1, 0, 2).reshape(len(G), -1)
        X = _pcg(fisher.atom_matvec, M, rhs, 60, UNCERTAINTY_RTOL)          # (ng, 3N)
        Sg = fisher.H_gg - rhs @ X.T
        try:
            cov = np.linalg.inv(0.5 * (Sg + Sg.T))
            keys = ("background",) + PROBE_PARAM_KEYS
            probe_sig = {k_: float(np.sqrt(abs(v))) for k_, v in zip(keys, np.diag(cov))}
            # positions inherit the globals' uncertainty through their coupling
            Xa = X.T.reshape(N, 3, len(G))[:, :2, :]
            extra = np.einsum("nag,gh,nah->na", Xa, cov, Xa)
            sig = np.sqrt(sig**2 + extra)
        except np.linalg.LinAlgError:
            probe_sig = {}
    return sig * prob.P, probe_sig


# --------------------------------------------------------------------------
# the default fit


def _settings(settings, kwargs):
    s = settings or FitSettings()
    return replace(s, **kwargs) if kwargs else s


def iter_fit_atoms_2d(view: View, settings: FitSettings | None = None, **kwargs):
    """Generator form of :func:`fit_atoms_2d`: yields :class:`Progress`, returns the model."""
    s = _settings(settings, kwargs)
    if not isinstance(view, View):
        raise TypeError("view must be a napari_grain3d View (image, pixel size, mask)")
    check_resolvable(view.shape, view.pixel_size)
    t0 = time.perf_counter()
    rng = np.random.default_rng(s.seed)
    prob = _Problem(view, s)
    trace = FitTrace()
    step = 0
    pvec = prob.probe_vector(s.probe)
    table = prob.table(pvec)
    Zval = 6.0

    def zg(n):
        return np.full(n, Zval ** s.gamma)

    # 1. start
    if isinstance(s.init, str) and s.init == "peaks":
        pos, amp, bg = _peak_start(prob, table)
    elif isinstance(s.init, str) and s.init == "empty":
        pos, amp, bg = np.zeros((0, 2)), np.zeros(0), _background_guess(prob)
    elif isinstance(s.init, str):
        raise ValueError(f"init must be 'peaks', 'empty' or an (N, 2) array, got {s.init!r}")
    else:
        pos = np.asarray(s.init, float).reshape(-1, 2) / prob.P
        bg = _background_guess(prob)
        sm = ndi.gaussian_filter(prob.data - bg, 0.3 / prob.P)
        H, W = prob.data.shape
        ri = np.clip(np.round(pos[:, 1]).astype(int), 0, H - 1)
        ci = np.clip(np.round(pos[:, 0]).astype(int), 0, W - 1)
        amp = np.maximum(0.7 * sm[ri, ci] / table.peak, 1e-3)
    default_amp = (np.percentile(prob.data[prob.valid], 99.5) - bg) / table.peak * 0.7
    sigma = prob.loss(prob.model(pos, amp, bg, table))
    trace.record(step, sigma, "init", len(pos), time.perf_counter() - t0)
    yield Progress("init", step, sigma, len(pos), 0.0, f"{len(pos)} starting atoms")

    with_probe = s.fit_aberrations or s.fit_source_size
    free = np.r_[np.full(7, s.fit_aberrations), s.fit_source_size].astype(bool)

    def refine(probe_too, maxiter, fraction):
        nonlocal pos, amp, bg, pvec, step
        gen = _iter_refine(prob, pos, amp, bg, pvec, with_probe=probe_too,
                           per_atom=s.per_atom_intensity, Zg=zg(len(pos)), maxiter=maxiter,
                           free_probe=free)
        while True:
            try:
                L = next(gen)
            except StopIteration as stop:
                pos, amp, bg, pvec, L, _ = stop.value
                return L
            step += 1
            trace.record(step, L, "refine", len(pos), time.perf_counter() - t0)
            yield Progress("refine", step, L, len(pos), fraction)

    if len(pos):
        yield from refine(False, 4, 0.05)

    for rnd in range(s.max_rounds):
        # 2. stochastic structure
        table = prob.table(pvec)
        gen = _structure_round(prob, table, pos, amp, bg, rng, s.uniform_trials, default_amp)
        while True:
            try:
                st = next(gen)
            except StopIteration as stop:
                st = stop.value
                break
            step += 1
            trace.record(step, st.sigma, "structure", len(st.pos), time.perf_counter() - t0)
            yield Progress("structure", step, st.sigma, len(st.pos), (rnd + 0.3) / s.max_rounds)
        n_changed = st.changed_in_field
        pos, amp = st.arrays()
        pos, amp = _drop_outside(prob, pos, amp)
        if len(pos) == 0:
            break
        # 3. stochastic aberrations, once, on a structure refined for the current probe
        if with_probe and rnd == 0 and s.aberration_trials:
            yield from refine(False, 3, 0.3 / s.max_rounds)
            gen = _aberration_round(prob, pos, amp, bg, pvec, rng, s.aberration_trials,
                                    s.fit_source_size, s.fit_aberrations)
            while True:
                try:
                    sig_ab = next(gen)
                except StopIteration as stop:
                    pvec, amp, bg, sigma, _ = stop.value
                    break
                step += 10
                trace.record(step, sig_ab, "aberration", len(pos), time.perf_counter() - t0)
                yield Progress("aberration", step, sig_ab, len(pos), (rnd + 0.5) / s.max_rounds)
        # 4. joint refinement
        sigma = yield from refine(with_probe, s.refine_maxiter, (rnd + 0.8) / s.max_rounds)
        pos, amp = _drop_outside(prob, pos, amp)
        yield Progress("refine", step, sigma, len(pos), (rnd + 1) / s.max_rounds,
                       f"round {rnd + 1}: {n_changed} atoms added/removed/merged in the field")
        if rnd >= 1 and n_changed <= max(2, 0.002 * len(pos)):
            break

    # 5. the mirrored branch of the even aberrations (C10, C12 → −C10, −C12)
    # images almost alike; refine it too and say how well the data decide
    branch = {}
    if with_probe and s.fit_aberrations and len(pos):
        # both branches get the same refinement, so only the branch differs
        kw = dict(with_probe=True, per_atom=s.per_atom_intensity, Zg=zg(len(pos)),
                  maxiter=6, free_probe=free)
        here = _refine(prob, pos, amp, bg, pvec, **kw)
        alt = _refine(prob, pos, amp, bg, _mirror_branch(pvec, s.probe), **kw)
        step += here[5] + alt[5]
        L_here = here[4]
        best, other = (alt, here) if alt[4] < here[4] else (here, alt)
        pos, amp, bg, pvec = best[:4]
        delta = abs(alt[4] - L_here)
        # Δdeviance < 4 (2σ for one degree of freedom): the images cannot
        # tell the branches apart; both are reported
        branch = {"even_aberration_sign_delta_deviance": float(delta),
                  "even_aberration_sign_determined": bool(delta > 4.0),
                  "even_aberration_other_branch_A": dict(zip(("C10", "C12a", "C12b"),
                                                             map(float, other[3][:3])))}
        trace.record(step, min(alt[4], L_here), "refine", len(pos), time.perf_counter() - t0)
        yield Progress("refine", step, min(alt[4], L_here), len(pos), 0.98,
                       f"mirrored even-aberration branch: Δdeviance {delta:.1f}")
    model = _finish(prob, s, pos, amp, bg, pvec, with_probe, trace, t0, mode="default")
    model.params.update(branch)
    if branch and not branch["even_aberration_sign_determined"] and model.aberration_uncertainty:
        # two modes the data cannot tell apart: the uncertainty of C10 and C12
        # spans both (within-branch sd and half the distance, in quadrature)
        unc = model.aberration_uncertainty
        model.params["even_aberration_sd_within_branch_A"] = {
            k: unc[k] for k in ("C10", "C12a", "C12b")}
        for k, other in branch["even_aberration_other_branch_A"].items():
            i = ABERRATION_KEYS.index(k)
            half = 0.5 * abs(float(pvec[i]) - other)
            unc[k] = float(np.hypot(unc[k], half))
    yield Progress("done", step, model.sigma, model.n_atoms, 1.0)
    return model


def _finish(prob, s, pos, amp, bg, pvec, with_probe, trace, t0, mode):
    table = prob.table(pvec)
    sigma = prob.loss(prob.model(pos, amp, bg, table))
    if len(pos):
        sig, probe_sig = _uncertainties(prob, pos, amp, bg, pvec, with_probe)
    else:
        sig, probe_sig = np.zeros((0, 2)), {}
    Zs = np.full(len(pos), 6)
    scale = float(np.median(amp / 6.0 ** s.gamma)) if len(amp) else float("nan")
    params = s.to_dict()
    params.update(mode=mode, noise_model=prob.noise, pixel_size_A=prob.P,
                  image_shape=list(prob.data.shape), n_valid_pixels=prob.n_valid)
    # graphene's 1.42 Å bond checks the pixel size the user gave; the longest of
    # an atom's three bonds, as a tilt shortens only those across its axis
    if len(pos) > 10:
        d, _ = cKDTree(pos).query(pos, 4)
        nn = float(np.median(d[:, 3]) * prob.P)
        params["median_nearest_neighbour_A"] = nn
        if abs(nn / BOND_A - 1) > 0.03:
            params["warning"] = (f"nearest neighbours measure {nn:.3f} Å, not graphene's "
                                 f"{BOND_A} Å: is the pixel size {prob.P:.4g} Å right? "
                                 f"({prob.P * BOND_A / nn:.4g} Å would match)")
    return Model2D(
        positions=pos * prob.P, intensities=amp, uncertainties=sig, Z=Zs,
        probe=prob.probe_from(pvec), background=float(bg), scale=scale,
        pixel_size=prob.P, image_shape=tuple(prob.data.shape),
        aberration_uncertainty=probe_sig, sigma=float(sigma), trace=trace, params=params,
        runtime_s=time.perf_counter() - t0)


def relay(gen, report):
    """Run the generator ``gen`` inside another: yield ``report(v)`` for each of
    its values and return its return value (``x = yield from relay(g, f)``)."""
    while True:
        try:
            v = next(gen)
        except StopIteration as stop:
            return stop.value
        yield report(v)


def _drive(gen, progress=None):
    while True:
        try:
            p = next(gen)
        except StopIteration as stop:
            return stop.value
        if progress is not None:
            progress(p)


def fit_atoms_2d(view: View, settings: FitSettings | None = None, progress=None, **kwargs):
    """Fit atoms (and the probe) to one view.

    Parameters
    ----------
    view : :class:`View` (image, pixel size in Å, optional mask).
    settings : :class:`FitSettings`; keyword arguments override its fields.
    progress : optional callable receiving each :class:`Progress`.

    Returns
    -------
    Model2D
        Positions in Å with Cramér–Rao uncertainties, intensities, fitted
        probe with its uncertainties, the σ trace and every parameter used.

    Examples
    --------
    >>> from napari_grain3d import View, fit_atoms_2d
    >>> model = fit_atoms_2d(View(image, pixel_size=0.156), seed=1)  # doctest: +SKIP
    """
    return _drive(iter_fit_atoms_2d(view, settings, **kwargs), progress)


# --------------------------------------------------------------------------
# the paper-style loop


def iter_fit_atoms_2d_paper(view: View, settings: FitSettings | None = None,
                            max_steps: int = 100_000, max_time_s: float = 600.0,
                            target_sigma: float | None = None, aberration_every: int = 50,
                            record_every: int = 100, **kwargs):
    """The paper's loop, faithfully: empty start, one random trial per step,
    full re-simulation of the image and the squared error σ at every trial,
    accept only if σ decreases; every ``aberration_every`` steps one
    stochastic trial of the imaging parameters (aberrations, source size,
    intensity scale, background).  Stops at ``max_steps``, ``max_time_s`` or
    when σ reaches ``target_sigma``."""
    s = _settings(settings, kwargs)
    s = replace(s, noise="gaussian")             # the paper's σ = Σ (I_exp − I_sim)²
    check_resolvable(view.shape, view.pixel_size)
    t0 = time.perf_counter()
    rng = np.random.default_rng(s.seed)
    prob = _Problem(view, s)
    trace = FitTrace()
    pvec = prob.probe_vector(s.probe)
    table = prob.table(pvec)
    bg = _background_guess(prob)
    scale = (np.percentile(prob.data[prob.valid], 99.5) - bg) / table.peak * 0.7
    pos = np.zeros((0, 2))
    H, W = prob.data.shape
    r_cut, r_nbr = s.r_cut_A / prob.P, s.r_nbr_A / prob.P

    def sim(p, sc, b, pv):
        return prob.loss(prob.model(p, np.full(len(p), sc), b, prob.table(pv)))

    sigma = sim(pos, scale, bg, pvec)
    trace.record(0, sigma, "init", 0, 0.0)
    yield Progress("init", 0, sigma, 0, 0.0)
    steps = _probe_steps(s.probe)
    step = 0
    for step in range(1, max_steps + 1):
        if step % aberration_every == 0:
            phase = "aberration"
            i = rng.integers(N_PROBE + 2)
            pv, sc, b = pvec.copy(), scale, bg
            if i < N_PROBE:
                pv[i] += steps[i] * rng.normal()
                pv[7] = max(pv[7], 0.0)
            elif i == N_PROBE:
                sc *= math.exp(0.05 * rng.normal())
            else:
                b += 0.05 * max(abs(bg), 1.0) * rng.normal()
            new = sim(pos, sc, b, pv)
            if new < sigma:
                sigma, pvec, scale, bg = new, pv, sc, b
        else:
            phase = "structure"
            xy = np.array([rng.uniform(-0.5, W - 0.5), rng.uniform(-0.5, H - 0.5)])
            trial = pos.copy()
            if len(pos):
                d = np.hypot(*(pos - xy).T)
                j = int(np.argmin(d))
                if d[j] <= r_cut:
                    trial[j] = xy
                    moved = j
                else:
                    trial = np.vstack([trial, xy])
                    moved = len(trial) - 1
                dn = np.hypot(*(trial - trial[moved]).T)
                dn[moved] = np.inf
                k = int(np.argmin(dn))
                if dn[k] < r_nbr:
                    mid = (trial[k] + trial[moved]) / 2
                    trial = np.vstack([np.delete(trial, [k, moved], axis=0), mid])
            else:
                trial = xy[None]
            new = sim(trial, scale, bg, pvec)
            if new < sigma:
                sigma, pos = new, trial
        if step % record_every == 0:
            trace.record(step, sigma, phase, len(pos), time.perf_counter() - t0)
            yield Progress(phase, step, sigma, len(pos), step / max_steps)
        if time.perf_counter() - t0 > max_time_s or (target_sigma is not None and sigma <= target_sigma):
            break
    trace.record(step, sigma, "structure", len(pos), time.perf_counter() - t0)
    amp = np.full(len(pos), scale)
    model = _finish(prob, s, pos, amp, bg, pvec, False, trace, t0, mode="paper")
    model.params.update(max_steps=max_steps, max_time_s=max_time_s, steps_done=step,
                        target_sigma=target_sigma, aberration_every=aberration_every)
    yield Progress("done", step, model.sigma, model.n_atoms, 1.0)
    return model


def fit_atoms_2d_paper(view: View, settings: FitSettings | None = None, progress=None, **kw):
    """Run :func:`iter_fit_atoms_2d_paper` to the end and return its Model2D."""
    return _drive(iter_fit_atoms_2d_paper(view, settings, **kw), progress)
