"""2D fitting on small synthetic images of known structure."""

import numpy as np
import pytest

from conftest import P_SMALL, small_view
from napari_grain3d.core.compare import detection_score, in_field
from napari_grain3d.core.fit2d import FitSettings, fit_atoms_2d, fit_atoms_2d_paper
from napari_grain3d.core.types import Aberrations, ProbeParams, View

START = ProbeParams(aberrations=Aberrations(C30=1.0e4))


def score(sv, model):
    return detection_score(sv.truth_A, model.positions, sv.view.pixel_size, sv.view.shape)


def crb_ratio(sv, model):
    """RMS position error per coordinate over its Cramér–Rao bound, in the field."""
    ds = score(sv, model)
    pairs = ds.match.pairs
    sel = in_field(sv.truth_A[pairs[:, 0]], sv.view.pixel_size, sv.view.shape, 0.5)
    err = ds.match.errors[sel]
    crb = model.uncertainties[pairs[sel, 1]]
    return np.sqrt(np.mean(err**2)) / np.sqrt(np.mean(crb**2))


def test_finds_every_atom_at_the_noise_limit(small_gb, small_gb_fit):
    ds = score(small_gb, small_gb_fit)
    assert ds.recall >= 0.99 and ds.precision >= 0.99
    # errors consistent with the reported uncertainty; part of the bound is
    # common to all atoms (the probe's uncertainty: coma looks like a shift),
    # and one small image draws that part once, so the ratio may fall lower
    assert 0.5 < crb_ratio(small_gb, small_gb_fit) < 1.3


def test_reports_uncertainties_trace_and_parameters(small_gb_fit):
    m = small_gb_fit
    inside = in_field(m.positions, P_SMALL, m.image_shape, 0.5)
    assert np.all(np.isfinite(m.uncertainties[inside])) and np.all(m.uncertainties[inside] > 0)
    assert {"C10", "C12a", "C21a", "C23b", "source_sigma_A"} <= set(m.aberration_uncertainty)
    assert {"init", "structure", "aberration", "refine"} <= set(m.trace.phase)
    assert m.params["seed"] == 1 and m.params["noise_model"] == "poisson"
    assert m.params["pixel_size_A"] == P_SMALL


def test_common_offset_of_the_atoms_is_as_uncertain_as_reported(small_gb, small_gb_fit):
    # the probe's odd aberrations move every atom's image alike: the fit reports
    # how well the whole set's position is known, a part of each atom's σ
    m = small_gb_fit
    C = np.asarray(m.params["position_common_cov_A2"])
    sd = np.asarray(m.params["position_common_sd_A"])
    assert C.shape == (2, 2) and np.allclose(np.sqrt(np.diag(C)), sd)
    assert np.all(sd > 0) and np.all(sd < np.median(m.uncertainties, axis=0))
    ds = score(small_gb, m)
    sel = in_field(small_gb.truth_A[ds.match.pairs[:, 0]], P_SMALL, m.image_shape, 0.5)
    offset = ds.match.errors[sel].mean(axis=0)
    # the set's mean error against the truth: one draw of N(0, C) plus the atoms'
    # own noise averaged over N (small); χ²(2) beyond 13.8 has probability 0.1 %
    own = np.mean(m.uncertainties[ds.match.pairs[sel, 1]] ** 2, axis=0) / sel.sum()
    assert offset @ np.linalg.solve(C + np.diag(own), offset) < 13.8


def test_same_seed_same_result():
    sv = small_view(n_px=96, seed=5)
    a = fit_atoms_2d(sv.view, FitSettings(probe=START, seed=7, max_rounds=1))
    b = fit_atoms_2d(sv.view, FitSettings(probe=START, seed=7, max_rounds=1))
    assert np.array_equal(a.positions, b.positions)


@pytest.mark.slow
def test_masked_pixels_never_count():
    sv = small_view(n_px=96, seed=6)
    mask = np.zeros(sv.view.shape, bool)
    mask[10:80, 15:85] = True
    clean = View(sv.view.image, P_SMALL, mask=mask)
    spoiled_img = sv.view.image.copy()
    spoiled_img[mask] = 1000.0
    spoiled = View(spoiled_img, P_SMALL, mask=mask)
    a = fit_atoms_2d(clean, FitSettings(probe=START, seed=2, max_rounds=2))
    b = fit_atoms_2d(spoiled, FitSettings(probe=START, seed=2, max_rounds=2))
    assert np.allclose(a.positions, b.positions) and a.sigma == pytest.approx(b.sigma)
    # atoms are kept only where their footprint reaches valid pixels: none
    # deeper inside the masked area than the footprint radius (2.5 Å = 16 px)
    px = a.positions_px
    deep = (px[:, 0] > 15 + 17) & (px[:, 0] < 85 - 17) & (px[:, 1] > 10 + 17) & (px[:, 1] < 80 - 17)
    assert not deep.any()


@pytest.mark.slow
def test_works_from_an_empty_model_as_in_the_paper():
    sv = small_view(n_px=80, seed=8)
    m = fit_atoms_2d(sv.view, FitSettings(probe=START, init="empty", seed=3,
                                          uniform_trials=6000))
    ds = score(sv, m)
    assert ds.recall >= 0.97 and ds.precision >= 0.97


def test_refine_from_given_points_keeps_them_and_fixes_errors():
    sv = small_view(n_px=80, seed=9)
    truth = sv.truth_A
    inside = in_field(truth, P_SMALL, sv.view.shape, 2.0)
    given = truth[inside][1:]                          # one atom missing
    given = np.vstack([given, [[6.0, 6.0]]]) + 0.1     # a spurious one, all shifted
    m = fit_atoms_2d(sv.view, FitSettings(probe=START, init=given, seed=0))
    ds = score(sv, m)
    assert ds.recall >= 0.99 and ds.precision >= 0.99


def test_paper_style_loop_only_ever_lowers_sigma():
    sv = small_view(n_px=64, seed=4)
    m = fit_atoms_2d_paper(sv.view, FitSettings(probe=START, seed=0), max_steps=3000,
                           record_every=50)
    s = np.array(m.trace.sigma)
    assert np.all(np.diff(s) <= 1e-9 * s[0])
    assert s[-1] < 0.5 * s[0]
    assert m.n_atoms > 20
    assert {"structure", "aberration"} <= set(m.trace.phase)
    assert m.params["mode"] == "paper"


# --------------------------------------------------------------------------
# atoms close in projection (issue 8): at an out-of-plane bump (an integrated
# ad-dimer) an atom sits ~1.05 Å and ~1.27 Å from two neighbours in the
# untilted view, closer than the probe resolves and near the paper's merge
# radius; the fit must keep both where the image needs both


def close_pair_view(seed, d_near=1.05, d_far=1.27, extra=True, n_px=96):
    """Flat graphene with one extra atom ``d_near`` from an atom A and
    ``d_far`` from its bonded neighbour B, at the sample's dose (peak 15
    counts over 3).  Returns (SyntheticView, E, A, B) with E, A, B in Å."""
    from scipy.spatial import cKDTree

    from napari_grain3d.core.simulate import synthetic_view
    from napari_grain3d.core.structures import Structure, graphene

    from conftest import PROBE
    margin = 3.0
    fov = n_px * P_SMALL
    st = graphene((fov + 2 * margin,) * 2, angle_deg=7.0)
    st.positions[:, :2] -= margin
    xy = st.positions[:, :2]
    tree = cKDTree(xy)
    a = tree.query([fov / 2, fov / 2])[1]
    b = tree.query(xy[a], 2)[1][1]
    A, B = xy[a], xy[b]
    L = np.linalg.norm(B - A)
    u = (B - A) / L
    v = np.array([-u[1], u[0]])
    x = (d_near**2 - d_far**2 + L**2) / (2 * L)
    E = A + x * u + np.sqrt(d_near**2 - x**2) * v
    pos = np.vstack([st.positions, [[E[0], E[1], 0.0]]]) if extra else st.positions
    sv = synthetic_view(Structure(pos, 6), shape=(n_px, n_px), pixel_size=P_SMALL, probe=PROBE,
                        peak_counts=15.0, background=3.0, seed=seed)
    return sv, E, A, B


def test_close_pair_geometry_is_as_asked():
    sv, E, A, B = close_pair_view(0)
    d = np.sort(np.hypot(*(sv.truth_A - E).T))
    assert d[0] == 0 and d[1:3] == pytest.approx([1.05, 1.27], abs=1e-9)
    assert d[3] > 1.25          # no third neighbour closer than the second (1.28 Å here)


@pytest.mark.parametrize("d_near,d_far,seed", [(1.05, 1.27, 21), (0.8, 1.1, 11)])
def test_fit_keeps_both_atoms_of_a_close_pair(d_near, d_far, seed):
    sv, E, A, B = close_pair_view(seed, d_near, d_far)
    m = fit_atoms_2d(sv.view, FitSettings(probe=START, seed=1))
    from napari_grain3d.core.compare import match_points
    mp = match_points(np.array([E, A, B]), m.positions, 0.5)
    err = dict(zip(mp.pairs[:, 0].tolist(), np.hypot(*mp.errors.T)))
    assert set(err) == {0, 1, 2}, f"close pair not resolved: matched {sorted(err)}"
    assert max(err.values()) <= 0.15, err
    ds = score(sv, m)
    assert ds.recall >= 0.99 and ds.precision >= 0.99
    assert m.params["close_pairs"] == "evidence" and "structure_moves" in m.params


def _structure_at_truth(sv, drop=None, **kw):
    """A structure-phase state at the true atoms (optionally one left out)."""
    from napari_grain3d.core.image_model import ImageModel
    from napari_grain3d.core.fit2d.structure import _Structure

    prob = ImageModel(sv.view, FitSettings(probe=sv.probe, **kw))
    table = prob.table(prob.probe_vector(sv.probe))
    keep = np.ones(len(sv.truth_px), bool)
    if drop is not None:
        keep[drop] = False
    st = _Structure(prob, table, sv.truth_px[keep], sv.amplitudes[keep], sv.background,
                    np.random.default_rng(0))
    return st, prob


def test_pair_move_adds_the_missing_close_atom_only_on_significant_evidence():
    sv, E, A, B = close_pair_view(21)
    iE = int(np.argmin(np.hypot(*(sv.truth_A - E).T)))
    a0 = float(sv.amplitudes[iE])
    # the close atom missing: an atom next to A at E is needed by the image
    st, prob = _structure_at_truth(sv, drop=iE)
    gain0 = st.sigma
    assert st.try_pair(tuple(E / P_SMALL), a0, st._tree())
    gain = gain0 - st.sigma
    assert gain > st.pair_gain
    new = np.array(st.pos[-1]) * P_SMALL
    assert np.hypot(*(new - E)) < 0.15
    # the same move with a threshold above that gain is turned down
    strict = gain / 3 / st.unit * 1.01
    st2, _ = _structure_at_truth(sv, drop=iE, pair_significance=strict)
    assert not st2.try_pair(tuple(E / P_SMALL), a0, st2._tree())
    # and the paper's rule alone never makes the pair
    st3, _ = _structure_at_truth(sv, drop=iE, close_pairs="merge")
    assert not st3.try_pair(tuple(E / P_SMALL), a0, st3._tree())


def test_single_atoms_in_noise_are_not_split_or_paired():
    from napari_grain3d.core.fit2d.structure import SPLIT_HALF_SEPS_A

    sv, E, A, B = close_pair_view(5, extra=False)
    st, prob = _structure_at_truth(sv)
    a0 = float(np.median(sv.amplitudes))
    n = len(st.pos)
    inside = np.flatnonzero(in_field(sv.truth_A, P_SMALL, sv.view.shape, 0.5))
    half = [h / P_SMALL for h in SPLIT_HALF_SEPS_A]
    tree = st._tree()
    split = [j for j in inside if st.try_split(int(j), a0, half, tree=tree)]
    rng = np.random.default_rng(1)
    paired = 0
    for j in inside:       # a trial atom 0.5–1.2 Å from each atom, in a random direction
        r, ang = rng.uniform(0.5, 1.2) / P_SMALL, rng.uniform(0, 2 * np.pi)
        xy = (st.pos[j][0] + r * np.cos(ang), st.pos[j][1] + r * np.sin(ang))
        paired += st.try_pair(xy, a0, tree)
    assert split == [] and paired == 0 and len(st.pos) == n


def test_a_fused_pair_whose_neighbours_moved_in_is_split():
    """Two atoms 1.05 Å apart fitted as one at their midpoint, the neighbours
    pulled 0.25 Å toward it (as a fit leaves them): the unexplained intensity
    around the atom flags it (the most of any atom), and the polished split puts
    both atoms back.  (On the held-out kink8 draw 2, where no unpolished split
    gained and the pair was lost, the same trigger finds it: validation.)"""
    from scipy.spatial import cKDTree

    from napari_grain3d.core.fit2d.structure import (SPLIT_EXCESS, SPLIT_HALF_SEPS_A,
                                                      _Structure)

    sv, E, A, B = close_pair_view(21)
    t = sv.truth_A
    iE, iA = (int(np.argmin(np.hypot(*(t - q).T))) for q in (E, A))
    st, prob = _structure_at_truth(sv)
    mid = (sv.truth_px[iE] + sv.truth_px[iA]) / 2
    pos = [tuple(p) for k, p in enumerate(sv.truth_px) if k not in (iE, iA)]
    amp = [a for k, a in enumerate(sv.amplitudes) if k not in (iE, iA)]
    near = cKDTree(np.array(pos)).query_ball_point(mid, 1.8 / P_SMALL)
    for k in near:
        d = mid - np.array(pos[k])
        pos[k] = tuple(np.array(pos[k]) + 0.25 / P_SMALL * d / np.linalg.norm(d))
    def fused():
        return _Structure(prob, st.table, np.array(pos + [tuple(mid)]),
                          np.array(amp + [float(np.median(amp))]), sv.background,
                          np.random.default_rng(0))
    j = len(pos)
    a0 = float(np.median(sv.amplitudes))
    half = [h / P_SMALL for h in SPLIT_HALF_SEPS_A]
    excess, sd = fused().residual_excess(a0)
    assert excess[j] > SPLIT_EXCESS and excess[j] == excess.max() and excess[j] > 4 * sd[j]
    fused = fused()
    assert fused.try_split(j, a0, half, tree=fused._tree(), polish_always=True)
    new = np.array(fused.pos) * P_SMALL
    for q in (E, A):
        assert np.min(np.hypot(*(new - q).T)) < 0.15


def _tilted_low_dose_view(seed):
    """Graphene at 20° tilt (bonds across the axis 1.33 Å in projection) at a
    third of the sample's dose (peak 5 counts over 1)."""
    from conftest import PROBE
    from napari_grain3d.core.simulate import synthetic_view
    from napari_grain3d.core.structures import graphene

    n_px, margin = 96, 3.0
    fov = n_px * P_SMALL
    st = graphene((fov + 2 * margin,) * 2, angle_deg=0.0)   # armchair across the axis
    st.positions[:, :2] -= margin
    return synthetic_view(st, shape=(n_px, n_px), pixel_size=P_SMALL, probe=PROBE,
                          tilt_deg=20.0, axis_deg=0.0, peak_counts=5.0, background=1.0,
                          seed=seed)


def test_two_atoms_a_projected_bond_apart_fitted_as_one_are_split():
    """Issue 23: at a third of the dose a tilted view's pair of atoms 1.33 Å
    apart is often fitted as one atom between them, its neighbours pulled in,
    and no unpolished split gains (held-out 13.2° builder pair, view 2: 3 % of
    the atoms).  The fused atom is flagged by its cheap unpolished bond split and
    the polished bond split puts both atoms back; on the true atoms nothing is
    split."""
    from scipy.spatial import cKDTree

    from napari_grain3d.core.fit2d.structure import _fused_bond_trials, _Structure

    sv = _tilted_low_dose_view(7)
    t = sv.truth_A
    centre = np.array(sv.view.shape[::-1]) * P_SMALL / 2
    tree = cKDTree(t)
    d, nb = tree.query(t, 4)
    # the pair nearest the centre whose projected bond is the shortest (across the axis)
    short = np.nonzero(np.abs(d[:, 1] - 1.42 * np.cos(np.radians(20.0))) < 0.03)[0]
    iA = short[np.argmin(np.hypot(*(t[short] - centre).T))]
    iB = int(nb[iA, 1])
    A, B = t[iA], t[iB]
    st, prob = _structure_at_truth(sv)
    a0 = float(np.median(sv.amplitudes))
    # on the true atoms: no atom is split
    n = len(st.pos)
    _fused_bond_trials(st, prob, st.table, a0)
    assert len(st.pos) == n and st.accepted.get("bond split", 0) == 0
    # the pair fused at its midpoint, the atoms within 1.8 Å pulled 0.2 Å toward it
    mid = (sv.truth_px[iA] + sv.truth_px[iB]) / 2
    pos = [np.array(p) for k, p in enumerate(sv.truth_px) if k not in (iA, iB)]
    for k in cKDTree(np.array(pos)).query_ball_point(mid, 1.8 / P_SMALL):
        u = mid - pos[k]
        pos[k] = pos[k] + 0.2 / P_SMALL * u / np.linalg.norm(u)
    fused = _Structure(prob, st.table, np.array(pos + [mid]), np.full(len(pos) + 1, a0),
                       sv.background, np.random.default_rng(0))
    loss = fused.sigma
    _fused_bond_trials(fused, prob, fused.table, a0)
    assert fused.accepted.get("bond split", 0) == 1 and fused.sigma < loss
    new = np.array(fused.pos) * P_SMALL
    for q in (A, B):
        assert np.min(np.hypot(*(new - q).T)) < 0.2


def test_a_pair_dimmed_by_noise_is_split_where_it_completes_the_lattice():
    """Issue 23: at a third of the dose noise dims a pair of atoms now and then
    (the held-out ad-dimer, view 1: 3σ under the median bond's counts) until
    the two gain only a few units of deviance over one atom between them; the
    split completes three-fold bonding, and that prior lets the little evidence
    do.  Here an untilted view's pair is dimmed by 29.5 % of its own image: its
    polished split gains less than the former threshold (10) and is kept; on
    the true atoms nothing is split."""
    from scipy.spatial import cKDTree

    from conftest import PROBE
    from napari_grain3d.core.fit2d.structure import (BOND_SPLIT_GAIN, _fused_bond_trials,
                                                     _Structure)
    from napari_grain3d.core.simulate import render, synthetic_view
    from napari_grain3d.core.structures import graphene

    n_px, margin = 96, 3.0
    st = graphene((n_px * P_SMALL + 2 * margin,) * 2)
    st.positions[:, :2] -= margin
    sv = synthetic_view(st, shape=(n_px, n_px), pixel_size=P_SMALL, probe=PROBE,
                        peak_counts=5.0, background=1.0, seed=3)
    t, centre = sv.truth_A, np.array([n_px, n_px]) * P_SMALL / 2
    iA = int(np.argmin(np.hypot(*(t - centre).T)))
    iB = int(cKDTree(t).query(t[iA], 2)[1][1])
    truth_state, prob = _structure_at_truth(sv)
    table, a0 = truth_state.table, float(np.median(sv.amplitudes))
    pair = sv.truth_px[[iA, iB]]
    prob.data = np.maximum(prob.data - 0.295 * render(prob.data.shape, pair, sv.amplitudes[[iA, iB]],
                                                      table, 0.0), 0.0)
    # on the true atoms (the dimmed image): nothing is split
    on_truth = _Structure(prob, table, sv.truth_px, sv.amplitudes, sv.background,
                          np.random.default_rng(0))
    _fused_bond_trials(on_truth, prob, table, a0)
    assert on_truth.accepted.get("bond split", 0) == 0
    # the pair fused at its midpoint
    mid = pair.mean(axis=0)
    pos = np.r_[np.delete(sv.truth_px, [iA, iB], axis=0), mid[None]]
    fused = _Structure(prob, table, pos, np.full(len(pos), a0), sv.background,
                       np.random.default_rng(0))
    j = len(pos) - 1
    removed = [j] + fused._neighbours(list(map(tuple, pair)), {j}, fused._tree())
    placed = ([(tuple(pair[0]), a0)] + [(fused.pos[i], fused.amp[i]) for i in removed[1:]]
              + [(tuple(pair[1]), a0)])
    gain = -fused._polished(removed, placed)[0]
    print(f"\nthe dimmed pair's polished split gains {gain:.1f}")
    assert BOND_SPLIT_GAIN < gain < 10.0      # little evidence: the prior's case
    _fused_bond_trials(fused, prob, table, a0)
    assert fused.accepted.get("bond split", 0) == 1
    new = np.array(fused.pos) * P_SMALL
    for q in t[[iA, iB]]:
        assert np.min(np.hypot(*(new - q).T)) < 0.25


def test_excess_split_trigger_leaves_single_atoms_alone():
    from napari_grain3d.core.fit2d.structure import SPLIT_EXCESS, SPLIT_HALF_SEPS_A

    sv, E, A, B = close_pair_view(5, extra=False)
    st, prob = _structure_at_truth(sv)
    a0 = float(np.median(sv.amplitudes))
    excess, sd = st.residual_excess(a0)
    inside = np.flatnonzero(in_field(sv.truth_A, P_SMALL, sv.view.shape, 0.5))
    assert excess[inside].max() < SPLIT_EXCESS
    # the noise of the excess is what it says: its scatter over the true atoms
    assert 0.7 < np.std(excess[inside]) / np.median(sd[inside]) < 1.4
    half = [h / P_SMALL for h in SPLIT_HALF_SEPS_A]
    n = len(st.pos)
    worst = inside[np.argsort(-excess[inside])[:10]]     # the likeliest false alarms
    tree = st._tree()
    assert not any(st.try_split(int(j), a0, half, tree=tree, polish_always=True) for j in worst)
    assert len(st.pos) == n


def test_close_pair_settings_are_checked():
    with pytest.raises(ValueError, match="close_pairs"):
        FitSettings(close_pairs="keep")
    with pytest.raises(ValueError, match="pair_significance"):
        FitSettings(pair_significance=-1)


def test_even_aberration_branch_needs_decisive_evidence(small_gb_fit):
    from napari_grain3d.core.fit2d.settings import BRANCH_DECISIVE_DEVIANCE
    from napari_grain3d.core.probe import PROBE_PARAM_KEYS

    m = small_gb_fit
    p = m.params
    delta = p["even_aberration_sign_delta_deviance"]
    # a binary choice: determined only at posterior odds exp(Δ/2) of ~150:1
    assert BRANCH_DECISIVE_DEVIANCE >= 10.0
    assert p["even_aberration_sign_determined"] == (delta > BRANCH_DECISIVE_DEVIANCE)
    other = p["even_aberration_other_branch_probe"]
    assert set(other) == set(PROBE_PARAM_KEYS)
    if not p["even_aberration_sign_determined"]:
        # every probe parameter's uncertainty spans both branches
        within = p["even_aberration_sd_within_branch_A"]
        fitted = np.r_[m.probe.aberrations.to_vector(), m.probe.source_sigma_A]
        for i, k in enumerate(PROBE_PARAM_KEYS):
            half = 0.5 * abs(fitted[i] - other[k])
            assert m.aberration_uncertainty[k] == pytest.approx(np.hypot(within[k], half))
            assert m.aberration_uncertainty[k] >= half


def test_the_dose_and_the_limit_it_gives_are_reported():
    """Issue 23: fit.json says at which dose, and at which Cramér–Rao limit, a
    view was measured; nine times the dose (signal and background) is an atom
    peak nine times higher and a limit three times smaller (1/√dose).  The
    probe is given: with it free, a 96² field leaves coma undetermined (sd
    ~300 Å), and the part of each position's sd it passes on scatters the
    ratio by ±0.4 from one fit seed to the next (2.2-3.1 over three seeds)."""
    from conftest import P_SMALL, PROBE
    from napari_grain3d.core.simulate import synthetic_view
    from napari_grain3d.core.structures import graphene

    st = graphene((96 * P_SMALL + 6.0,) * 2, angle_deg=7.0)
    st.positions[:, :2] -= 3.0
    doses = []
    for k in (1, 9):
        sv = synthetic_view(st, shape=(96, 96), pixel_size=P_SMALL, probe=PROBE,
                            peak_counts=20.0 * k, background=3.0 * k, seed=2)
        doses.append(fit_atoms_2d(sv.view, seed=1, probe=PROBE, fit_aberrations=False,
                                  fit_source_size=False).params["dose"])
    lo, hi = doses
    assert lo["noise_model"] == "poisson"
    assert lo["atom_peak_over_background"] == pytest.approx(20.0, rel=0.05)
    assert hi["atom_peak_over_background"] == pytest.approx(180.0, rel=0.05)
    assert hi["counts_per_A2"] / lo["counts_per_A2"] == pytest.approx(9.0, rel=0.02)
    assert lo["median_position_sd_A"] / hi["median_position_sd_A"] == pytest.approx(3.0, rel=0.1)
    # counting noise where an atom peaks: √(background + peak)
    assert lo["atom_peak_snr"] == pytest.approx(20.0 / np.sqrt(23.0), rel=0.05)
    assert hi["atom_peak_snr"] == pytest.approx(3.0 * lo["atom_peak_snr"], rel=0.05)
