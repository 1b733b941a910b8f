"""3D reconstruction from 2D positions (phase 1) and the geometry conventions."""

import numpy as np
import pytest

from napari_grain3d.core.compare import deviation_3d
from napari_grain3d.core.geometry import mean_slope, project, rotation_about_axis
from napari_grain3d.core.identify import IdentificationError
from napari_grain3d.core.reconstruct import (ReconstructionError, ReconstructSettings,
                                             reconstruct_3d)
from napari_grain3d.core.structures import add_bump, add_kink, add_stone_wales, grain_boundary
from napari_grain3d.core.types import Model2D, ProbeParams, View

P = 0.15625
SHAPE = (420, 420)


def level(r):
    """Centre, and remove the least-squares plane of z over (x, y): the model's
    default gauge (two views cannot tell a mean slope from a tilt change)."""
    c = r - r.mean(axis=0)
    A = np.c_[np.ones(len(c)), c[:, :2]]
    c[:, 2] -= A @ np.linalg.lstsq(A, c[:, 2], rcond=None)[0]
    return c


def as_model(pos, sigma):
    n = len(pos)
    return Model2D(positions=pos, intensities=np.ones(n), uncertainties=np.full((n, 2), sigma),
                   Z=np.full(n, 6), probe=ProbeParams(), background=0.0, scale=1.0,
                   pixel_size=P, image_shape=SHAPE)


def blank_view():
    return View(np.random.default_rng(0).random(SHAPE), P)


def pair(st_r, tilt2=20.0, axis=30.0, rot=7.0, scale=1.02, shift=(3.0, -2.0), noise=0.0,
         seed=0):
    """Two 2D models (positions only) of the 3D points ``st_r``."""
    rng = np.random.default_rng(seed)
    c = np.array([SHAPE[1] * P / 2, SHAPE[0] * P / 2, 0.0])
    r = st_r + c
    p1 = project(r, 0.0, axis) + rng.normal(0, noise, (len(r), 2))
    p2 = project(r, tilt2, axis, shift, rot, scale) + rng.normal(0, noise, (len(r), 2))
    inside = np.all((p1 > 3) & (p1 < SHAPE[0] * P - 3) & (p2 > 3) & (p2 < SHAPE[0] * P - 3), 1)
    return r[inside], as_model(p1[inside], max(noise, 0.01)), as_model(p2[inside],
                                                                       max(noise, 0.01))


@pytest.fixture(scope="module")
def kinked():
    st = add_kink(add_stone_wales(grain_boundary(21.8, size=(58.0, 58.0)), centre=(15, 40)), 12)
    return level(st.positions)


def run(m1, m2, **kw):
    kw.setdefault("axis_deg", 30.0)
    return reconstruct_3d(blank_view(), m1, blank_view(), m2, image_phase=False, **kw)


def test_convention_positive_tilt_about_x_moves_raised_atoms_to_minus_y():
    # right-handed rotation about +x: (0, 0, z) -> (0, -z sin b, z cos b)
    assert np.allclose(project(np.array([[0.0, 0.0, 1.0]]), 20.0, 0.0),
                       [[0.0, -np.sin(np.radians(20))]])
    R = rotation_about_axis(20.0, 90.0)          # axis +y: z goes to +x
    assert np.allclose(R @ [0, 0, 1.0], [np.sin(np.radians(20)), 0, np.cos(np.radians(20))])


def test_exact_positions_give_the_exact_structure_nominal_gauge(kinked):
    truth, m1, m2 = pair(kinked)
    m3 = run(m1, m2, tilt2_deg=20.0, tilt_gauge="nominal")
    t = truth[m3.index1] - [0, 0, truth[m3.index1, 2].mean()]
    dev = deviation_3d(m3.positions, t, align=False)
    # with β1 = 0 the frame is view 1's: x, y where the atom sits in view 1
    assert dev["mean_in_plane_A"] < 1e-6 and dev["mean_out_of_plane_A"] < 1e-6
    g = m3.geometry2
    assert abs(g.rotation_deg - 7.0) < 1e-5 and abs(g.scale - 1.02) < 1e-7
    # the model's mean height is 0: view 2's shift takes up the truth's
    dz = truth[m3.index1, 2].mean()
    assert np.allclose(g.shift_A, np.array([3.0, -2.0]) + g.matrix() @ [0, 0, dz], atol=1e-5)


def test_level_gauge_refines_tilt_and_axis(kinked):
    truth, m1, m2 = pair(kinked)
    m3 = run(m1, m2, tilt2_deg=21.0, axis_deg=31.0,      # nominal values a degree off
             tilt_gauge="level")
    # the truth is level over all atoms, the gauge over the model's: close, not equal
    dev = deviation_3d(m3.positions, truth[m3.index1])
    assert dev["mean_in_plane_A"] < 2e-3 and dev["mean_out_of_plane_A"] < 0.05
    g = m3.geometry2
    assert abs(g.tilt_deg - 20.0) < 0.2 and abs(g.axis_deg - 30.0) < 0.3
    assert abs(g.rotation_deg - 7.0) < 0.05 and abs(g.scale - 1.02) < 1e-4
    # the gauge itself: least-squares plane of z is z = 0
    A = np.c_[np.ones(m3.n_atoms), m1.positions[m3.index1]]
    assert np.allclose(np.linalg.lstsq(A, m3.positions[:, 2], rcond=None)[0], 0, atol=1e-8)


def test_mirrored_tilt_gives_mirrored_heights(kinked):
    truth, m1, m2 = pair(kinked)
    right = run(m1, m2, tilt2_deg=20.0)
    wrong = run(m1, m2, tilt2_deg=-20.0)   # the other sign convention
    good = deviation_3d(right.positions, truth[right.index1])["mean_out_of_plane_A"]
    bad = deviation_3d(wrong.positions, truth[wrong.index1])["mean_out_of_plane_A"]
    assert good < 0.05
    assert bad > 0.3                      # z came out mirrored: the test would fail
    assert deviation_3d(wrong.positions * [1, 1, -1], truth[wrong.index1])["mean_out_of_plane_A"] < 0.05


def test_noise_gives_the_two_view_limit(kinked):
    sigma = 0.06
    truth, m1, m2 = pair(kinked, noise=sigma, seed=3)
    m3 = run(m1, m2, tilt2_deg=20.0)
    b = np.radians(20.0)
    # β1 = 0: view 1 gives x, y; view 2's across-axis coordinate gives z
    sz = sigma * np.sqrt(1 + np.cos(b) ** 2) / np.sin(b)
    assert np.allclose(m3.uncertainties[:, 2], sz, rtol=0.02)
    dev = deviation_3d(m3.positions, truth[m3.index1])
    assert dev["mean_out_of_plane_A"] == pytest.approx(np.sqrt(2 / np.pi) * sz, rel=0.1)
    assert m3.residuals["phase1_reduced_chi2"] == pytest.approx(1.0, abs=0.15)


def test_bump_heights_are_recovered():
    st = add_bump(add_stone_wales(grain_boundary(21.8, size=(58.0, 58.0)), centre=(15, 40)),
                  2.0, 6.0, centre=(15, 40))
    sigma = 0.03
    truth, m1, m2 = pair(level(st.positions), noise=sigma, seed=5)
    m3 = run(m1, m2, tilt2_deg=20.0, tilt_gauge="nominal")
    z_true = truth[m3.index1, 2] - truth[m3.index1, 2].mean()
    err = m3.positions[:, 2] - z_true
    b = np.radians(20.0)
    assert np.sqrt(np.mean(err**2)) == pytest.approx(
        sigma * np.sqrt(1 + np.cos(b) ** 2) / np.sin(b), rel=0.15)
    top = np.argmax(z_true)
    assert abs(m3.positions[top, 2] - z_true[top]) < 0.5


def test_no_parallax_is_refused():
    with pytest.raises(ValueError, match="parallax"):
        ReconstructSettings(tilt1_deg=10.0, tilt2_deg=10.0)


def test_views_of_different_structures_are_refused(kinked):
    _, m1, _ = pair(kinked)
    other = add_stone_wales(grain_boundary(13.2, size=(58.0, 58.0)), centre=(40, 10))
    _, _, m2 = pair(level(other.positions))
    with pytest.raises((ReconstructionError, IdentificationError)):
        run(m1, m2, tilt2_deg=20.0)


def test_model_and_view_must_belong_together(kinked):
    _, m1, m2 = pair(kinked)
    with pytest.raises(ReconstructionError, match="fitted to"):
        reconstruct_3d(View(np.random.default_rng(1).random((100, 100)), P), m1,
                       blank_view(), m2, tilt2_deg=20.0)


def test_nominal_gauge_measures_a_real_sample_slope(kinked):
    # the sample's mean plane tilted by 4° about x: the level gauge would read it
    # as a different tilt, the nominal gauge keeps the goniometer's and sees the slope
    tilted = kinked @ rotation_about_axis(4.0, 0.0).T
    truth, m1, m2 = pair(tilted - tilted.mean(axis=0))
    m3 = run(m1, m2, tilt2_deg=20.0, tilt_gauge="nominal")
    dev = deviation_3d(m3.positions, truth[m3.index1] - [0, 0, truth[m3.index1, 2].mean()],
                       align=False)
    assert dev["mean_out_of_plane_A"] < 1e-4 and dev["mean_in_plane_A"] < 1e-4
    assert m3.geometry2.tilt_deg == 20.0 and m3.geometry2.axis_deg == 30.0
    lev = run(m1, m2, tilt2_deg=20.0, tilt_gauge="level")
    assert abs(lev.geometry2.tilt_deg - 20.0) > 1.0     # absorbed the slope


def test_prior_gauge_measures_the_slope_and_keeps_the_goniometer_tilt(kinked):
    # the default gauge: a 5° slope (rotated, so bonds keep their length) about an
    # axis neither along nor across the tilt axis is measured, not levelled away
    tilted = kinked @ rotation_about_axis(5.0, 75.0).T
    truth, m1, m2 = pair(tilted - tilted.mean(axis=0))
    m3 = run(m1, m2, tilt2_deg=20.0)
    assert m3.params["tilt_gauge"] == "prior"
    t = truth[m3.index1] - [0, 0, truth[m3.index1, 2].mean()]
    dev = deviation_3d(m3.positions, t, align=False)
    assert dev["mean_out_of_plane_A"] < 1e-3 and dev["mean_in_plane_A"] < 1e-4
    assert abs(m3.geometry2.tilt_deg - 20.0) < 0.01
    sl = m3.params["sample_slope"]
    true_sl = mean_slope(t, 30.0)
    assert sl["measured"] and abs(sl["steepest_deg"] - true_sl["steepest_deg"]) < 0.01
    assert 4.0 < sl["steepest_deg"] < 6.0
    assert abs(sl["across_axis_deg"] - true_sl["across_axis_deg"]) < 0.01
    # the positions cannot tell a slope across the axis from a tilt error: the
    # tilt's uncertainty is the goniometer's, and the slope's too
    assert m3.params["tilt2_sd_deg"] == pytest.approx(0.5, rel=0.05)
    assert sl["across_axis_sd_deg"] == pytest.approx(0.5, rel=0.05)


def test_prior_gauge_pulls_a_wrong_nominal_tilt_no_further_than_the_data_allow(kinked):
    # nominal 1° off, stated accuracy 0.5°: the positions carry no information on
    # the gauge, so the tilt stays at the nominal (a limitation, stated here)
    truth, m1, m2 = pair(kinked)
    m3 = run(m1, m2, tilt2_deg=21.0, tilt_accuracy_deg=0.5)
    assert abs(m3.geometry2.tilt_deg - 21.0) < 0.05
    with pytest.raises(ValueError, match="tilt_accuracy_deg"):
        ReconstructSettings(tilt_accuracy_deg=0.0)


def test_atoms_the_bond_growth_missed_are_paired_where_their_heights_put_them():
    # issue 21: on a strongly corrugated field the pairs grown along bonds
    # through one affine map leave out atoms (a real fit breaks bonds; the
    # parallax of a kink leaves them beyond the map's tolerance). Here the
    # identification is handed over with the low side of a 14° kink and a
    # 3 Å bump cut out; pairing again at the places phase 1's heights predict
    # puts every atom back, each with its own partner
    from napari_grain3d.core.identify import identify_atoms

    st = add_bump(add_kink(grain_boundary(13.2, size=(60.0, 60.0)), 14.0), 3.0, 6.0,
                  centre=(18.0, 30.0))
    truth, m1, m2 = pair(level(st.positions), noise=0.02, axis=15.0, rot=1.5, seed=3)
    idn = identify_atoms(m1.positions, m2.positions, 0.0, 20.0, 15.0)
    assert (idn.pairs[:, 0] == idn.pairs[:, 1]).all()        # same order in both models
    low = truth[idn.pairs[:, 0], 2] < np.percentile(truth[:, 2], 35)
    idn.pairs = idn.pairs[~low]
    without = run(m1, m2, tilt2_deg=20.0, axis_deg=15.0, pair_by_heights=False,
                  identification=idn)
    model = run(m1, m2, tilt2_deg=20.0, axis_deg=15.0, identification=idn)
    assert len(without.positions) <= 0.7 * len(truth)
    assert (model.index1 == model.index2).all()               # every pair right
    assert len(model.positions) >= 0.99 * len(truth)
    assert model.params["pairing"]["matched_fraction"][0] >= 0.99
    assert model.params["changed_atoms"] == []
    dev = deviation_3d(model.positions, truth[model.index1])
    assert dev["mean_out_of_plane_A"] < 0.1


def test_a_large_corrugated_field_is_paired_whole_and_nothing_changes():
    # issue 21, tests/data/corrugated_512_fits.npz: the 2D fits (positions and
    # their σ) of an abTEM pair of an LCBOP-relaxed 13.2° boundary kinked by
    # 14° with a 2 Å bump, 512² px at 0.16 Å (82 Å), view 2 at 20° about 15°,
    # and the true atom of each fitted atom (−1: none within 0.5 Å). The
    # affine map's tolerance is beyond the parallax here (1 Å); before, 8 % of
    # the atoms both fits found stayed unpaired and 203 were flagged as changed
    import pathlib

    z = np.load(pathlib.Path(__file__).parent / "data" / "corrugated_512_fits.npz")
    shape, P_ = tuple(int(v) for v in z["shape"]), float(z["pixel_size"])
    models = [Model2D(positions=z[f"positions{k}"].astype(float),
                      intensities=np.ones(len(z[f"positions{k}"])),
                      uncertainties=z[f"sigma{k}"].astype(float),
                      Z=np.full(len(z[f"positions{k}"]), 6), probe=ProbeParams(),
                      background=0.0, scale=1.0, pixel_size=P_, image_shape=shape)
              for k in (1, 2)]
    views = [View(np.random.default_rng(k).random(shape), P_) for k in (1, 2)]
    m3 = reconstruct_3d(views[0], models[0], views[1], models[1], tilt1_deg=0.0,
                        tilt2_deg=20.0, axis_deg=15.0, image_phase=False)
    t1, t2 = z["true_index1"][m3.index1], z["true_index2"][m3.index2]
    known = (t1 >= 0) & (t2 >= 0)
    assert np.all(t1[known] == t2[known])                     # no pair wrong
    # view 1's fit fused two atoms into one 0.7 Å off either (no true atom):
    # paired with one of them, as it should be
    assert np.sum(~known) <= 1
    idn = m3.params["identification"]
    assert np.linalg.norm(np.subtract(idn["shift_A"], z["true_shift_A"])) < 0.5
    assert idn["matched_fraction"] >= 0.995 and not idn["ambiguous"]
    # the truth's atoms that both fits found, well inside both: all in the model
    from napari_grain3d.core.identify import eligible_atoms

    inside = [z[f"true_index{k}"][(z[f"true_index{k}"] >= 0) & eligible_atoms(
        models[k - 1].positions, P_, shape, edge_A=1.5)] for k in (1, 2)]
    both = np.intersect1d(*inside)
    assert len(np.setdiff1d(both, t1)) <= 0.01 * len(both)
    # nothing moved; without the images, at most the one atom view 1's fit
    # missed (and its neighbours) stays a candidate for the images to decide
    kinds = [c["kind"] for c in m3.params["changed_atoms"]]
    assert "moved" not in kinds and kinds.count("gone") + kinds.count("added") <= 1


@pytest.mark.parametrize("sigma, edge", [(0.01, 0.5), (0.09, 0.5), (0.15, 1.5)])
def test_the_field_edge_margin_grows_only_where_the_2d_fits_fail_there(kinked, sigma, edge):
    """Atoms this close to a field's edge are left out of the 3D model.  At the
    paper's dose and at a third of it (σ ≈ 0.09 Å, tolerance 0.54 Å) the 2D
    fits of the LCBOP held-out pairs find ≥ 99.45 % of the atoms 0.5 Å inside
    the field, so 0.5 Å (a wider margin there cost 3–5 % of the 3D recall on
    the held-out set); at a ninth (σ ≈ 0.15 Å) atoms 0.5–1.3 Å inside made
    phase 1 inconsistent: 1.5 Å."""
    from napari_grain3d.core.reconstruct import identify_views

    _, m1, m2 = pair(kinked, noise=sigma, seed=3)
    vi = identify_views([blank_view(), blank_view()], [m1, m2], ReconstructSettings(
        tilt1_deg=0.0, tilt2_deg=20.0, axis_deg=30.0))
    assert vi.edge_A == pytest.approx(edge)
