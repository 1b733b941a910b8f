"""Issue 3 acceptance: two-view 3D accuracy on synthetic pairs of known structures.

256×256 px at 0.156 Å/px (4 nm, the pixel size of the paper's 512 px / 8 nm
images), sample tilts 0° and 20° about an axis at 80°, view 2 re-found 3°
rotated, 1 % magnified and shifted.  The dose is set so that one view's
in-plane Cramér–Rao limit is ≈ 0.06 Å per coordinate; "3× worse" has a ninth
of the dose (peak and background), so the limits are three times larger.  Limits are computed at the truth (probe known) and printed
beside the results (run with ``-s``).
"""

import numpy as np
import pytest

from napari_grain3d.core.compare import deviation_3d, noise_limit_3d, truth_for_model
from napari_grain3d.core.fit2d import FitSettings, fit_atoms_2d
from napari_grain3d.core.geometry import flat_compression, in_plane, mean_slope
from napari_grain3d.core.identify import IdentificationError, identify_atoms
from napari_grain3d.core.pipeline import reconstruct_pair
from napari_grain3d.core.reconstruct import ReconstructionError, reconstruct_3d
from napari_grain3d.core.samples import SAMPLE_PROBE
from napari_grain3d.core.simulate import synthetic_view
from napari_grain3d.core.structures import (add_bump, add_kink, add_ripple_and_slope,
                                            add_stone_wales, grain_boundary, graphene)
from napari_grain3d.core.types import Aberrations, ProbeParams, ViewGeometry

N_PX, P = 256, 0.15625
AXIS, TILT2 = 80.0, 20.0
V2 = dict(shift_A=(1.5, -2.0), rotation_deg=3.0, scale=1.01)
PEAK = 10.0
START = FitSettings(probe=ProbeParams(aberrations=Aberrations(C30=1.0e4)), seed=1)
TRUE_GEOMETRY = (ViewGeometry(0.0, AXIS), ViewGeometry(TILT2, AXIS, V2["rotation_deg"],
                                                       V2["scale"], V2["shift_A"]))


def structure(kind):
    fov = N_PX * P
    m = 8.0
    if kind == "kink":
        st = add_kink(add_stone_wales(grain_boundary(21.8, size=(fov + 2 * m, fov + 2 * m)),
                                      centre=(m + 0.3 * fov, m + 0.6 * fov)), 10.0)
    else:
        c = (m + 0.5 * fov, m + 0.5 * fov)
        st = add_bump(add_stone_wales(graphene((fov + 2 * m, fov + 2 * m), 9.0), centre=c),
                      2.0, 6.0, centre=c)
    st.positions[:, :2] -= m
    st.positions[:, 2] -= st.positions[:, 2].mean()
    return st


def views(st, peak, seed=0, background=3.0):
    kw = dict(shape=(N_PX, N_PX), pixel_size=P, probe=SAMPLE_PROBE, axis_deg=AXIS,
              peak_counts=peak, background=background)
    return (synthetic_view(st, tilt_deg=0.0, seed=seed + 1, **kw),
            synthetic_view(st, tilt_deg=TILT2, seed=seed + 2, **V2, **kw))


@pytest.fixture(scope="module", params=["kink", "bump"])
def case(request):
    st = structure(request.param)
    sv = views(st, PEAK)
    rec = reconstruct_pair(sv[0].view, sv[1].view, tilt1_deg=0.0, tilt2_deg=TILT2,
                           axis_deg=AXIS, fit_settings=START, seed=1)
    return request.param, st, sv, rec


def test_dose_is_at_the_one_view_limit_of_0_06(case):
    kind, st, sv, rec = case
    # the fitted models' own Cramér–Rao σ per coordinate (one view)
    s1 = float(np.median(rec.model1.uncertainties))
    s2 = float(np.median(rec.model2.uncertainties))
    print(f"\n{kind}: one-view in-plane σ per coordinate {s1:.4f} / {s2:.4f} Å")
    assert 0.045 < s1 < 0.075 and 0.045 < s2 < 0.075


def test_accuracy_at_the_paper_noise_level(case):
    kind, st, sv, rec = case
    truth, ok = truth_for_model(rec.model, rec.model1.positions, st.positions, 0.0, AXIS)
    assert ok.mean() > 0.99
    dev = deviation_3d(rec.model.positions[ok], truth[ok])
    lim = noise_limit_3d(sv, truth[ok], TRUE_GEOMETRY)
    print(f"\n{kind}: {dev['n_atoms']} atoms, matched "
          f"{rec.model.params['identification']['matched_fraction']:.3f}; mean deviation "
          f"in-plane {dev['mean_in_plane_A']:.4f} Å (limit {lim['mean_in_plane_A']:.4f}), "
          f"out-of-plane {dev['mean_out_of_plane_A']:.4f} Å (limit "
          f"{lim['mean_out_of_plane_A']:.4f}); refined tilt {rec.model.geometry2.tilt_deg:.3f}°")
    assert dev["mean_in_plane_A"] <= 0.066
    assert dev["mean_out_of_plane_A"] <= 0.23
    rep = rec.report
    if kind == "kink":
        print(f"  θ {rep.theta_deg:.3f}° (truth 21.787), α {rep.kink_angle_deg:.3f}° (truth 10)")
        assert abs(rep.theta_deg - st.info["theta_deg"]) < 0.5
        assert abs(rep.kink_angle_deg - 10.0) < 1.0
    else:
        assert rep.theta_deg is None and rep.kink_angle_deg is None


def test_mirrored_tilt_fails_the_accuracy_test(case):
    kind, st, sv, rec = case
    try:
        wrong = reconstruct_3d(sv[0].view, rec.model1, sv[1].view, rec.model2,
                               tilt1_deg=0.0, tilt2_deg=-TILT2, axis_deg=AXIS, seed=1)
    except (ReconstructionError, IdentificationError):
        return
    truth, ok = truth_for_model(wrong, rec.model1.positions, st.positions, 0.0, AXIS)
    dev = deviation_3d(wrong.positions[ok], truth[ok])
    print(f"\n{kind}: mirrored tilt: out-of-plane {dev['mean_out_of_plane_A']:.3f} Å")
    assert dev["mean_out_of_plane_A"] > 0.23


def assert_within_1_3_of_the_limit(m3, models, st, sv, label, min_found):
    """Mean deviations after rigid alignment within 1.3× of the two-view limit."""
    # nearest true atom within half a bond: at this noise 0.5 Å would drop real ones
    truth, ok = truth_for_model(m3, models[0].positions, st.positions, 0.0, AXIS,
                                tolerance_A=0.71)
    assert ok.mean() > min_found
    dev = deviation_3d(m3.positions[ok], truth[ok])
    lim = noise_limit_3d(sv, truth[ok], TRUE_GEOMETRY)
    print(f"\n{label}: {dev['n_atoms']} atoms; in-plane {dev['mean_in_plane_A']:.4f} Å "
          f"(limit {lim['mean_in_plane_A']:.4f}, ratio "
          f"{dev['mean_in_plane_A'] / lim['mean_in_plane_A']:.2f}), out-of-plane "
          f"{dev['mean_out_of_plane_A']:.4f} Å (limit {lim['mean_out_of_plane_A']:.4f}, ratio "
          f"{dev['mean_out_of_plane_A'] / lim['mean_out_of_plane_A']:.2f})")
    assert dev["mean_in_plane_A"] <= 1.3 * lim["mean_in_plane_A"]
    assert dev["mean_out_of_plane_A"] <= 1.3 * lim["mean_out_of_plane_A"]


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["kink", "bump"])
def test_three_times_worse_noise_within_1_3_of_the_limit(kind):
    """A ninth of the dose (peak ≈ 1.1, background 0.33 counts), so every
    Cramér–Rao limit is three times larger (≈ 0.17 Å per coordinate), the whole
    pipeline from the images.  The 2D fits then miss or invent ~10 % of the
    atoms, and the two networks disagree on 30–43 % of the atoms under their
    best map: the marker atoms no longer tell the right map (for the kinked
    boundary, noise seeds 10–13, the best map was a wrong one for seeds 11
    and 12; issue 23).  The reconstruction must then refuse, for that reason,
    never return a wrong model; the kinked boundary with the map given must be
    within 1.3× of the limit."""
    st = structure(kind)
    sv = views(st, PEAK / 9.0, seed=10, background=3.0 / 9.0)
    models = [fit_atoms_2d(s.view, START) for s in sv]
    kw = dict(tilt1_deg=0.0, tilt2_deg=TILT2, axis_deg=AXIS, seed=1)
    try:
        m3 = reconstruct_3d(sv[0].view, models[0], sv[1].view, models[1], **kw)
    except (ReconstructionError, IdentificationError) as exc:
        print(f"\n3× noise, {kind}: refused: {exc}")
        if kind == "bump":      # its one Stone–Wales defect may not anchor at all
            return
        assert "cannot be registered reliably" in str(exc)
        # the map known (as a user may give it): p2 = S·C·p1 + t, as simulated
        M = in_plane(V2["rotation_deg"], V2["scale"]) @ flat_compression(0.0, TILT2, AXIS)
        sig = float(np.median(np.concatenate([m.uncertainties.ravel() for m in models])))
        idn = identify_atoms(models[0].positions, models[1].positions, 0.0, TILT2, AXIS,
                             guess=(M, np.array(V2["shift_A"])),
                             tol_A=float(np.clip(6 * sig, 0.45, 1.0)),
                             drift_A=max(1.0, 5 * np.sqrt(2) * sig))
        m3 = reconstruct_3d(sv[0].view, models[0], sv[1].view, models[1], identification=idn,
                            **kw)
    assert_within_1_3_of_the_limit(m3, models, st, sv, f"3× noise, {kind}", min_found=0.95)


@pytest.mark.slow
def test_three_times_worse_noise_bump_detection_given():
    """The bump at a ninth of the dose with its 2D fits started from the true
    atoms and the probe known and held (only positions refined): the two-view
    reconstruction itself against its limit, where detection is the weak link."""
    st = structure("bump")
    sv = views(st, PEAK / 9.0, seed=10, background=3.0 / 9.0)
    models = [fit_atoms_2d(s.view, FitSettings(probe=SAMPLE_PROBE, init=s.truth_A,
                                               max_rounds=0, fit_aberrations=False,
                                               fit_source_size=False, seed=1)) for s in sv]
    m3 = reconstruct_3d(sv[0].view, models[0], sv[1].view, models[1], tilt1_deg=0.0,
                        tilt2_deg=TILT2, axis_deg=AXIS, seed=1, fit_aberrations=False)
    assert_within_1_3_of_the_limit(m3, models, st, sv, "3× noise, detection given",
                                   min_found=0.97)


def sloped_rippled_kink(slope_deg=5.0, ripple_rms_A=0.35, seed=4):
    """The kinked boundary with grain planes rippled (four plane waves of 15–30 Å
    wavelength, ``ripple_rms_A`` rms) and the whole field of view sloped by
    ``slope_deg``, a rotation (bond lengths kept) about an in-plane axis 30° from
    the tilt axis, so the slope is mostly across it, where two views cannot tell
    it from a tilt error."""
    return add_ripple_and_slope(structure("kink"), slope_deg, ripple_rms_A,
                                AXIS + 30.0, seed)


@pytest.mark.slow
def test_sloped_rippled_boundary_within_1_15_of_the_limit_with_the_default_gauge():
    """A field of view sloped by 5° and rippled (0.35 Å rms): the default gauge
    ('prior': the goniometer's tilt within ±0.5°) measures the slope and stays
    within 1.15× of the two-view limit; the 'level' gauge, which assumes a level
    field, takes the slope for a tilt change and scales the heights (the control
    that this case tells the gauges apart).  2D detection and probe given, so the
    gauge alone is tested (≈ 30 s)."""
    st = sloped_rippled_kink()
    sv = views(st, PEAK)
    models = [fit_atoms_2d(s.view, FitSettings(probe=SAMPLE_PROBE, init=s.truth_A,
                                               max_rounds=0, fit_aberrations=False,
                                               fit_source_size=False, seed=1)) for s in sv]
    ratios = {}
    for gauge in ("prior", "level"):
        kw = {} if gauge == "prior" else dict(tilt_gauge=gauge)
        m3 = reconstruct_3d(sv[0].view, models[0], sv[1].view, models[1], tilt1_deg=0.0,
                            tilt2_deg=TILT2, axis_deg=AXIS, seed=1, fit_aberrations=False, **kw)
        truth, ok = truth_for_model(m3, models[0].positions, st.positions, 0.0, AXIS)
        assert ok.mean() > 0.99
        dev = deviation_3d(m3.positions[ok], truth[ok])
        lim = noise_limit_3d(sv, truth[ok], TRUE_GEOMETRY)
        ratios[gauge] = (dev["mean_in_plane_A"] / lim["mean_in_plane_A"],
                         dev["mean_out_of_plane_A"] / lim["mean_out_of_plane_A"])
        sl = m3.params["sample_slope"]
        print(f"\nsloped 5°, rippled: gauge {m3.params['tilt_gauge']}: ratios in-plane "
              f"{ratios[gauge][0]:.3f}, out-of-plane {ratios[gauge][1]:.3f}; tilt "
              f"{m3.geometry2.tilt_deg:.2f}°, measured slope {sl['steepest_deg']:.2f}°")
        if gauge == "prior":
            assert m3.params["tilt_gauge"] == "prior"     # the default
            true_slope = mean_slope(truth[ok], AXIS)["steepest_deg"]
            assert abs(sl["steepest_deg"] - true_slope) < 0.5
            assert max(ratios[gauge]) <= 1.15
    assert ratios["level"][0] > ratios["prior"][0] + 0.15


@pytest.fixture(scope="module")
def given_kink():
    """The kinked boundary at the paper's dose, 2D fits from the true atoms with
    the probe known (positions refined): what the 3D phase is given."""
    st = structure("kink")
    sv = views(st, PEAK)
    models = [fit_atoms_2d(s.view, FitSettings(probe=SAMPLE_PROBE, init=s.truth_A,
                                               max_rounds=0, fit_aberrations=False,
                                               fit_source_size=False, seed=1)) for s in sv]
    return st, sv, models


def _edit(m, keep=None, add=None):
    """A copy of a Model2D with atoms left out (``keep`` mask) or one added."""
    from dataclasses import replace

    if keep is not None:
        return replace(m, positions=m.positions[keep], intensities=m.intensities[keep],
                       uncertainties=m.uncertainties[keep], Z=m.Z[keep])
    return replace(m, positions=np.vstack([m.positions, add]),
                   intensities=np.r_[m.intensities, np.median(m.intensities)],
                   uncertainties=np.vstack([m.uncertainties, np.median(m.uncertainties, 0)]),
                   Z=np.r_[m.Z, 6])


@pytest.mark.parametrize("missed_in", [1, 2])
def test_an_interior_atom_one_view_missed_is_added_in_3d(given_kink, missed_in):
    st, sv, models = given_kink
    k = missed_in - 1
    i = int(np.argmin(np.linalg.norm(models[k].positions - [20.0, 20.0], axis=1)))
    true_xy = sv[k].truth_A[np.argmin(np.linalg.norm(sv[k].truth_A - models[k].positions[i],
                                                     axis=1))]
    g = TRUE_GEOMETRY[k]
    true_r = st.positions[np.argmin(np.linalg.norm(g.project(st.positions) - true_xy, axis=1))]
    keep = np.ones(models[k].n_atoms, bool)
    keep[i] = False
    ms = list(models)
    ms[k] = _edit(models[k], keep=keep)
    m3 = reconstruct_3d(sv[0].view, ms[0], sv[1].view, ms[1], tilt1_deg=0.0, tilt2_deg=TILT2,
                        axis_deg=AXIS, seed=1, fit_aberrations=False)
    add = m3.params["added_atoms"]
    # the model, rigidly aligned on the truth of all its atoms
    truth, ok = truth_for_model(m3, ms[0].positions, st.positions, 0.0, AXIS)
    assert ok.mean() > 0.99
    from napari_grain3d.core.compare import rigid_align
    aligned = np.full_like(m3.positions, np.nan)
    aligned[ok] = rigid_align(m3.positions[ok], truth[ok])
    d = np.linalg.norm(aligned - true_r, axis=1)
    j = int(np.nanargmin(d))
    print(f"\nmissed in view {missed_in}: {add['n_added']} added of {add['n_proposed']} "
          f"proposed; the missed atom's 3D error {d[j]:.3f} Å (σz {m3.uncertainties[j, 2]:.3f})")
    assert j in add["model_indices"]
    assert (m3.index1, m3.index2)[k][j] == -1
    assert d[j] < 3 * np.linalg.norm(m3.uncertainties[j])


@pytest.mark.parametrize("neighbour_off_A", [0.0, 0.3])
def test_two_atoms_one_fit_fused_are_both_in_the_model(given_kink, neighbour_off_A):
    # issue 21: a 2D fit may take two neighbours for one atom between them
    # (0.7 Å off each). The other view shows both; flagged as one atom moved
    # and one added, the two are tested as two 3D atoms against both images
    # and both go in (before, they and their neighbours were reported as
    # changed between the exposures). As on the 512² corrugated abTEM pair,
    # the fit may also pull a third neighbour 0.3 Å toward the fused atom, so
    # that no pair and no single atom of the three passes alone: they are
    # tested together, as the atoms of the view that found more of them
    from dataclasses import replace

    st, sv, models = given_kink
    m1 = models[0]
    i = int(np.argmin(np.linalg.norm(m1.positions - [20.0, 20.0], axis=1)))
    near = np.argsort(np.linalg.norm(m1.positions - m1.positions[i], axis=1))
    j = int(near[1])
    pos = m1.positions.copy()
    pos[i] = 0.5 * (m1.positions[i] + m1.positions[j])     # fused, halfway
    n = int(near[2])                                       # a neighbour of i, not j
    pos[n] += neighbour_off_A * (pos[i] - pos[n]) / np.linalg.norm(pos[i] - pos[n])
    keep = np.ones(m1.n_atoms, bool)
    keep[j] = False
    fused = _edit(replace(m1, positions=pos), keep=keep)
    m3 = reconstruct_3d(sv[0].view, fused, sv[1].view, models[1], tilt1_deg=0.0,
                        tilt2_deg=TILT2, axis_deg=AXIS, seed=1, fit_aberrations=False)
    add = m3.params["added_atoms"]
    assert add["n_added"] >= 1
    assert m3.params["changed_atoms"] == []
    for col in (m3.index1, m3.index2):                     # each 2D atom in one row
        assert len(set(col[col >= 0].tolist())) == int((col >= 0).sum())
    truth, ok = truth_for_model(m3, fused.positions, st.positions, 0.0, AXIS)
    assert ok.mean() > 0.99


def test_a_spurious_atom_in_one_view_is_not_added(given_kink):
    st, sv, models = given_kink
    # a noise "atom" at the emptiest point near the centre of view 1: a hexagon's centre
    from scipy.spatial import cKDTree
    g = np.stack(np.meshgrid(np.linspace(17, 23, 61), np.linspace(17, 23, 61)), -1)
    g = g.reshape(-1, 2)
    dist, _ = cKDTree(models[0].positions).query(g)
    fake = g[np.argmax(dist)]
    assert dist.max() > 1.2
    m1 = _edit(models[0], add=fake)
    m3 = reconstruct_3d(sv[0].view, m1, sv[1].view, models[1], tilt1_deg=0.0,
                        tilt2_deg=TILT2, axis_deg=AXIS, seed=1, fit_aberrations=False)
    add = m3.params["added_atoms"]
    props = [p for p in add["proposals"] if p["view"] == 1 and p["index"] == m1.n_atoms - 1]
    print(f"\nspurious atom: proposed {len(props)}, gains "
          f"{[(round(p['gain_view1'], 1), round(p['gain_view2'], 1)) for p in props]}")
    assert len(props) == 1 and not props[0]["accepted"]
    assert props[0]["gain_view2"] < 0                 # view 2's image has nothing there
    assert m1.n_atoms - 1 not in set(m3.index1)
    p1 = m3.geometry1.project(m3.positions)
    assert np.min(np.linalg.norm(p1 - fake, axis=1)) > 0.9
