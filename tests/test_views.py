"""Issue 12: more than two views in one 3D model, and atoms that changed
between the exposures.

Synthetic views of the bundled sample's structure (LCBOP-relaxed, kinked
θ = 21.8° boundary with a Stone–Wales defect), 128² px at 0.156 Å/px, at 0°,
+20° and −15° about axes at 80° and 60°, each re-found rotated, magnified and
shifted.  Accuracy is judged against the Cramér–Rao limit of the same views at
the truth (``compare.noise_limit_3d``), as in ``tests/test_acceptance_3d.py``.
"""

import json

import numpy as np
import pytest

from conftest import assert_bonds_physical
from napari_grain3d.cli import main
from napari_grain3d.core.compare import deviation_3d, noise_limit_3d, truth_for_model
from napari_grain3d.core.fit2d import FitSettings, fit_atoms_2d
from napari_grain3d.core.pipeline import reconstruct_views
from napari_grain3d.core.reconstruct import (ReconstructSettings, identify_views,
                                             reconstruct_3d, reconstruct_3d_views)
from napari_grain3d.core.samples import sample_views
from napari_grain3d.core.simulate import synthetic_view
from napari_grain3d.core.structures import add_stone_wales
from napari_grain3d.core.types import Aberrations, ProbeParams, ViewGeometry

TILTS = (0.0, 20.0, -15.0)
AXES = (80.0, 60.0)
N_PX, FOV = 128, 20.0
START = FitSettings(probe=ProbeParams(aberrations=Aberrations(C30=1.0e4)), seed=1)


def true_geometry(sv):
    p = sv.params
    return ViewGeometry(p["tilt_deg"], p["axis_deg"], p["rotation_deg"], p["scale"],
                        tuple(p["shift_A"]))


@pytest.fixture(scope="module")
def three():
    svs = sample_views(TILTS, AXES, size_px=N_PX, fov_A=FOV)
    return svs, [fit_atoms_2d(sv.view, START) for sv in svs]


OFF_A = 0.3


def test_an_atom_one_of_three_views_put_off_stays_in_the_model(three):
    # issue 21: seen in three views, an atom view 2's fit put 0.3 Å off along
    # its tilt axis (where no height can explain it; within the pairing
    # tolerance), its σ 0.02 Å as a full-dose fit's: 15σ. That view's position
    # goes, the atom stays, placed by the other two (before, the whole atom was
    # left out as an outlier)
    from dataclasses import replace

    svs, models = three
    m2 = models[1]
    i = int(np.argmin(np.linalg.norm(m2.positions - m2.positions.mean(axis=0), axis=1)))
    pos, sig = m2.positions.copy(), m2.uncertainties.copy()
    pos[i] += OFF_A * np.array([np.cos(np.radians(AXES[0])), np.sin(np.radians(AXES[0]))])
    sig[i] = 0.02                  # as sure of it as a full-dose fit: far beyond 5σ
    views = [sv.view for sv in svs]
    models_off = [models[0], replace(m2, positions=pos, uncertainties=sig), models[2]]
    m3 = reconstruct_3d_views(views, models_off, tilts_deg=TILTS, axes_deg=AXES,
                              image_phase=False)
    assert i not in m3.indices[:, 1]                     # view 2's misplaced position: out
    base = reconstruct_3d_views(views, models, tilts_deg=TILTS, axes_deg=AXES,
                                image_phase=False)
    [row] = np.flatnonzero(base.indices[:, 1] == i)
    a1 = base.indices[row, 0]
    [kept] = np.flatnonzero(m3.indices[:, 0] == a1)      # the atom: still in, from 1 and 3
    assert m3.indices[kept, 2] == base.indices[row, 2] >= 0
    assert np.linalg.norm(m3.positions[kept] - base.positions[row]) < 0.3
    assert any("off in one of them: kept" in w for w in m3.warnings)


def scored(m3, svs, models):
    st = svs[0].structure
    truth, ok = truth_for_model(m3, models[0].positions, st.positions, TILTS[0], AXES[0])
    dev = deviation_3d(m3.positions[ok], truth[ok])
    lim = noise_limit_3d(svs, truth[ok], [true_geometry(sv) for sv in svs])
    return dev, lim, ok


@pytest.mark.slow
def test_three_views_are_as_accurate_as_their_limit_and_beat_two(three):
    svs, models = three
    n = 3
    m2 = reconstruct_3d_views([sv.view for sv in svs[:2]], models[:2],
                              tilts_deg=TILTS[:2], axes_deg=AXES[:1])
    m3 = reconstruct_3d_views([sv.view for sv in svs], models, tilts_deg=TILTS, axes_deg=AXES)
    assert m3.indices.shape == (m3.n_atoms, n) and m3.n_views == n
    assert (m3.indices[:, 0] >= 0).all() and ((m3.indices[:, 1:] >= 0).sum(axis=1) >= 1).all()
    for m in (m2, m3):
        assert_bonds_physical(m)
    dev2, lim2, _ = scored(m2, svs[:2], models[:2])
    dev3, lim3, ok3 = scored(m3, svs, models)
    assert ok3.mean() > 0.97
    for dev, lim in ((dev2, lim2), (dev3, lim3)):
        assert dev["mean_out_of_plane_A"] <= 1.15 * lim["mean_out_of_plane_A"]
        assert dev["mean_in_plane_A"] <= 1.15 * lim["mean_in_plane_A"]
    # a third view at −15° (the other side) shrinks the height limit and the model's σz
    assert lim3["mean_out_of_plane_A"] < 0.8 * lim2["mean_out_of_plane_A"]
    assert np.median(m3.uncertainties[:, 2]) < 0.8 * np.median(m2.uncertainties[:, 2])
    # every view's geometry is refined: view 3's rotation, scale and shift
    g3, t3 = m3.geometries[2], true_geometry(svs[2])
    assert abs(g3.rotation_deg - t3.rotation_deg) < 0.3
    assert abs(g3.scale - t3.scale) < 0.005
    assert abs(g3.tilt_deg - TILTS[2]) < 1.0 and abs(g3.axis_deg - AXES[1]) < 2.0
    for k in (1, 2, 3):
        assert m3.residuals[f"view{k}"]["position_chi2_per_coord"] < 2.0
    assert m3.params["changed_atoms"] == []
    # two views through the many-view call are today's two-view reconstruction
    m2_pair = reconstruct_3d(svs[0].view, models[0], svs[1].view, models[1], tilt1_deg=0,
                             tilt2_deg=20, axis_deg=80)
    assert np.array_equal(m2_pair.positions, m2.positions)
    assert np.array_equal(m2_pair.indices, np.c_[m2.index1, m2.index2])


def test_identify_views_pairs_the_same_atoms(three):
    """The reconstruction's first step, public: view 1 with each other view,
    every pair the same true atom, at the tolerance the 2D noise sets."""
    from scipy.spatial import cKDTree

    svs, models = three
    ident = identify_views([sv.view for sv in svs], models,
                           ReconstructSettings(tilts_deg=TILTS, axes_deg=AXES))
    assert len(ident.identifications) == 2 and len(ident.networks) == 3
    assert 0.45 <= ident.tolerance_A <= 1.0
    st = svs[0].structure
    ids = [cKDTree(true_geometry(sv).project(st.positions)).query(m.positions)[1]
           for sv, m in zip(svs, models)]
    for k, idn in enumerate(ident.identifications, 2):
        assert len(ident.eligible[k - 1]) == models[k - 1].n_atoms
        assert (ids[0][idn.pairs[:, 0]] == ids[k - 1][idn.pairs[:, 1]]).all()
        assert idn.matched_fraction >= 0.95


def test_atoms_view1_lacks_are_in_the_model_from_two_other_views(three):
    """View 1 masked over a strip (its 2D atoms there dropped): the atoms there,
    seen by views 2 and 3, are still in the model, where they belong, as
    accurate as those two views allow."""
    from dataclasses import replace

    from napari_grain3d.core.types import View

    svs, models = three
    v1 = svs[0].view
    strip = np.zeros(v1.shape, bool)
    strip[:, : int(7.0 / v1.pixel_size)] = True            # x < 7 Å
    keep = models[0].positions[:, 0] > 7.5
    m1 = replace(models[0], positions=models[0].positions[keep],
                 intensities=models[0].intensities[keep],
                 uncertainties=models[0].uncertainties[keep], Z=models[0].Z[keep])
    v1m = View(v1.image, v1.pixel_size, mask=strip, tilt_deg=0.0)
    m3 = reconstruct_3d_views([v1m, svs[1].view, svs[2].view], [m1, *models[1:]],
                              tilts_deg=TILTS, axes_deg=AXES)
    assert_bonds_physical(m3)
    without = m3.indices[:, 0] < 0
    assert without.sum() >= 20
    assert (m3.indices[without][:, 1:] >= 0).all()        # seen in views 2 and 3
    assert m3.params["identification"]["n_model_atoms_without_view1"] == without.sum()
    st = svs[0].structure
    truth, ok = truth_for_model(m3, m1.positions, st.positions, TILTS[0], AXES[0])
    assert ok[without].mean() > 0.95
    assert np.all(truth[without & ok][:, 0] < 8.5)          # they are the strip's
    # each part against the limit of the views that see it (one rigid alignment)
    from napari_grain3d.core.compare import rigid_align

    e = rigid_align(m3.positions[ok], truth[ok]) - truth[ok]
    geoms = [true_geometry(sv) for sv in svs]
    # the strip's atoms against the limit of the two views that see them.
    # (Not the rest against the limit: view 1 was masked after its fit, so its
    # atoms by the strip carry σ of the unmasked image.)
    part = without[ok]
    lim2 = noise_limit_3d(svs[1:], truth[ok][part], geoms[1:])
    expect = np.sqrt(2 / np.pi) * np.mean(m3.uncertainties[ok][part, 2])
    print(f"\n{part.sum()} atoms without view 1: mean |Δz| {np.mean(np.abs(e[part, 2])):.3f} Å, "
          f"own σz predicts {expect:.3f}, two-view limit {lim2['mean_out_of_plane_A']:.3f}")
    assert np.mean(np.abs(e[part, 2])) <= 1.15 * lim2["mean_out_of_plane_A"]
    # in-plane 1.3×: the strip lies 0–7 Å from view 3's edge (shifted −1.5 Å), where
    # the 2D fits place atoms worse than the limit at the truth (measured 1.26×)
    assert np.mean(np.hypot(*e[part, :2].T)) <= 1.3 * lim2["mean_in_plane_A"]
    assert expect >= np.mean(np.abs(e[part, 2])) / 1.15     # σz does not promise more


def test_pipeline_writes_every_view(three, tmp_path):
    from ase.io import read

    from napari_grain3d.core.io import write_reconstruction

    svs, models = three
    rec = reconstruct_views([sv.view for sv in svs], tilts_deg=TILTS, axes_deg=AXES,
                            models=models)
    assert len(rec.views) == len(rec.models) == 3
    assert_bonds_physical(rec.model)
    paths = write_reconstruction(rec, tmp_path)
    for k in (1, 2, 3):
        assert (tmp_path / f"atoms_view{k}.csv").exists()
        assert (tmp_path / f"mask_view{k}.npy").exists()
    rep = json.loads(paths["report"].read_text())
    assert [v["view"] for v in rep["views"]] == [1, 2, 3]
    for v in rep["views"]:
        assert v["residuals"]["position_rms_A"] < 0.2
        assert v["geometry"]["tilt_deg"] == pytest.approx(TILTS[v["view"] - 1], abs=1.0)
    atoms = read(tmp_path / "model.extxyz")
    assert "index_view3" in atoms.arrays and atoms.info["tilt3_deg"] == pytest.approx(-15, abs=1)


def test_bonds_join_each_view_s_own_atoms():
    """Issue 27: view 1 lacks a strip on the left and view 2 one on the right,
    so some model atoms have no view-1 and some no view-2 index (−1).  Bonds
    come from each view's own network through that view's own indices: none
    joins the far ends of the model (a −1 once addressed view 2's last atom)."""
    from napari_grain3d.core.geometry import project
    from napari_grain3d.core.structures import grain_boundary
    from napari_grain3d.core.types import Model2D, ProbeParams, View

    P, shape = 0.15625, (200, 200)
    W = shape[0] * P
    st = grain_boundary(13.2, size=(W + 6, W + 6))
    r = st.positions - [3.0, 3.0, 0.0]
    r[:, 2] = 0.5 * np.sin(r[:, 0] / 5.0)
    rng = np.random.default_rng(0)
    shifts = [(0, 0), (2.3, -1.7), (-1.5, 1.0)]
    models = []
    for k, (t, a, sh) in enumerate(zip(TILTS, (AXES[0], *AXES), shifts)):
        xy = project(r, t, a, sh) + rng.normal(0, 0.02, (len(r), 2))
        keep = np.all((xy > 1.0) & (xy < W - 1.0), axis=1)
        keep &= {0: xy[:, 0] > 7.0, 1: xy[:, 0] < W - 7.0, 2: True}[k]
        n = int(keep.sum())
        models.append(Model2D(positions=xy[keep], intensities=np.ones(n),
                              uncertainties=np.full((n, 2), 0.02), Z=np.full(n, 6),
                              probe=ProbeParams(), background=0.0, scale=1.0, pixel_size=P,
                              image_shape=shape))
    views = [View(np.random.default_rng(k).random(shape), P) for k in range(3)]
    m3 = reconstruct_3d_views(views, models, tilts_deg=TILTS, axes_deg=AXES, image_phase=False)
    idx = m3.indices
    assert (idx[:, 0] < 0).sum() > 20 and (idx[:, 1] < 0).sum() > 20
    assert_bonds_physical(m3)
    # the unrelaxed seam has a bond or two near 2 Å: in 3D just over, not a bond
    assert m3.params["n_bonds_dropped_over_max_A"] <= 2
    # the atoms view 1 lacks are bonded (view 2's and view 3's networks)
    lacks1 = np.flatnonzero(idx[:, 0] < 0)
    assert np.isin(lacks1, m3.bonds).mean() > 0.95


def test_many_view_arguments_must_agree(tmp_path, capsys):
    for k in (1, 2, 3):
        np.save(tmp_path / f"v{k}.npy", np.ones((64, 64)))
    base = ["reconstruct", *(str(tmp_path / f"v{k}.npy") for k in (1, 2, 3)),
            "--pixel-size", "0.156", "-o", str(tmp_path / "out"), "-q"]
    for extra, msg in ((["--tilt-axis", "80"], "--tilts"),
                       (["--tilts", "0,20", "--tilt-axis", "80"], "one tilt per image"),
                       (["--tilts", "0,20,x", "--tilt-axis", "80"], "numbers"),
                       (["--tilts", "0,20,-15", "--tilt-axes", "80,60,50"], "one axis per"),
                       (["--tilts", "0,20,-15"], "tilt axis is missing"),
                       (["--tilts", "0,20,-15", "--tilt-axis", "80", "--masks", "auto"],
                        "--masks")):
        assert main(base + extra) == 2
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    with pytest.raises(ValueError, match="3 views but 2 tilts"):
        ReconstructSettings(tilts_deg=(0, 20)).view_tilts(3)
    with pytest.raises(ValueError, match="parallax"):
        ReconstructSettings(tilts_deg=(0, 20, 0.5), axes_deg=(80,))


def test_cli_three_views(tmp_path):
    svs = sample_views(TILTS, AXES, size_px=96, fov_A=15.0, seed=5)
    for k, sv in enumerate(svs, 1):
        np.save(tmp_path / f"v{k}.npy", sv.view.image)
    out = tmp_path / "out"
    rc = main(["reconstruct", *(str(tmp_path / f"v{k}.npy") for k in (1, 2, 3)),
               "--pixel-size", str(svs[0].view.pixel_size), "--tilts", "0,20,-15",
               "--tilt-axes", "80,60", "-o", str(out), "-q",
               # the probe's symmetric part given and held: a small fit's time is
               # mostly the probe's refinement, and this test is about the files
               "--no-fit-aberrations", "--C10", "-10", "--source-sigma", "0.35"])
    assert rc == 0
    rep = json.loads((out / "report.json").read_text())
    assert len(rep["views"]) == 3 and rep["n_atoms"] > 60
    assert rep["params"]["reconstruct"]["tilts_deg"] == [0.0, 20.0, -15.0]
    assert {"fit2d_view1", "fit2d_view2", "fit2d_view3"} <= set(rep["params"])
    assert rep["params"]["reconstruct"]["n_bonds_dropped_over_max_A"] == 0


# --------------------------------------------------------------------------
# a Stone–Wales rotation between the two exposures


@pytest.fixture(scope="module")
def sw_change(three):
    """Views 1 and 2 of ``three`` (unchanged), and view 2 again of the structure
    with a Stone–Wales rotation made between the exposures (same geometry and
    noise seed)."""
    svs, models = three
    v1, v2s = svs[:2]
    st = v1.structure
    # a bond in the right-hand grain, 3.5 Å from the boundary, well inside both fields
    # (view 2 is shifted by (2, −3) Å) and away from the shipped defect
    centre = (st.info["boundary_x"] + 3.5, FOV / 2 + 1.5)
    st2 = add_stone_wales(st, centre=centre)
    rotated = np.nonzero(np.linalg.norm(st2.positions - st.positions, axis=1) > 0.1)[0]
    p = v2s.params
    v2c = synthetic_view(st2, shape=tuple(p["shape"]), pixel_size=p["pixel_size"],
                         probe=v2s.probe, tilt_deg=p["tilt_deg"], axis_deg=p["axis_deg"],
                         shift_A=tuple(p["shift_A"]), rotation_deg=p["rotation_deg"],
                         scale=p["scale"], peak_counts=p["peak_counts"],
                         background=p["background"], seed=p["seed"])
    return st, rotated, (v1, v2s, v2c), (models[0], models[1], fit_atoms_2d(v2c.view, START))


@pytest.mark.slow
def test_stone_wales_between_exposures_flags_its_four_atoms(sw_change):
    from scipy.spatial import cKDTree

    st, rotated, (v1, v2s, v2c), (f1, f2s, f2c) = sw_change
    same = reconstruct_3d(v1.view, f1, v2s.view, f2s, tilt1_deg=0, tilt2_deg=20, axis_deg=80)
    changed = reconstruct_3d(v1.view, f1, v2c.view, f2c, tilt1_deg=0, tilt2_deg=20,
                             axis_deg=80)
    assert same.params["changed_atoms"] == []
    flags = changed.params["changed_atoms"]
    assert len(flags) == 4, flags
    assert all(r["views_differ"] == [1, 2] for r in flags)
    assert any("differ between the views" in w for w in changed.warnings)
    # the structure's atom of each flagged view-1 atom (B1 = 0: x, y as in view 1)
    xy = st.positions[:, :2]
    tree = cKDTree(xy)
    flagged = sorted(int(tree.query(f1.positions[r["index_view1"]])[1]) for r in flags)
    assert set(rotated) <= set(flagged)
    # the other two: a neighbour of each rotated atom (the two that swap partners)
    others = set(flagged) - set(rotated)
    assert len(others) == 2
    for a in rotated:
        assert len(others & (set(tree.query_ball_point(xy[a], 1.6)) - {a})) == 1
    # the flagged atoms are not in the model; the rest is as accurate as without the change
    in_model = {int(tree.query(f1.positions[i])[1]) for i in changed.index1 if i >= 0}
    assert not (set(flagged) & in_model)
    geometry = [true_geometry(v1), true_geometry(v2s)]
    ratios = []
    for m3 in (same, changed):
        truth, ok = truth_for_model(m3, f1.positions, st.positions, 0.0, 80.0)
        ok &= cKDTree(xy[flagged]).query(truth[:, :2])[0] > 3.0     # the rest
        dev = deviation_3d(m3.positions[ok], truth[ok])
        lim = noise_limit_3d([v1, v2s], truth[ok], geometry)
        assert dev["mean_out_of_plane_A"] <= 1.15 * lim["mean_out_of_plane_A"]
        assert dev["mean_in_plane_A"] <= 1.15 * lim["mean_in_plane_A"]
        ratios.append(dev["mean_out_of_plane_A"] / lim["mean_out_of_plane_A"])
    assert ratios[1] <= ratios[0] + 0.1


@pytest.mark.parametrize("change, n_flagged, kinds", [
    ("none", 0, set()),
    ("stone-wales", 4, {"moved", "bonds changed"}),
    ("vacancy made", 4, {"gone", "bonds changed"}),
    ("vacancy filled", 4, {"added", "bonds changed"}),
])
def test_changed_atoms_on_known_positions(change, n_flagged, kinds):
    """The detector alone, on the true projected positions (σ 0.05 Å) of a kinked
    boundary with a vacancy, view 2 tilted 20° about 80° and shifted, with one
    change between the views."""
    from napari_grain3d.core.changes import changed_atoms
    from napari_grain3d.core.geometry import project
    from napari_grain3d.core.identify import identify_atoms
    from napari_grain3d.core.network import bond_network
    from napari_grain3d.core.structures import Structure, add_kink, grain_boundary

    fov = 40.0
    st = add_kink(grain_boundary(21.8, size=(fov + 16, fov + 16)), 10.0)
    st.positions[:, :2] -= 8.0
    # a vacancy in both views: the built boundary alone repeats along its line,
    # and the change must not be what registers the views
    common = np.argmin(np.linalg.norm(st.positions[:, :2] - [30.0, 10.0], axis=1))
    st = Structure(np.delete(st.positions, common, axis=0), 6)
    site = np.argmin(np.linalg.norm(st.positions[:, :2] - [12.0, 28.0], axis=1))
    others = np.delete(st.positions, site, axis=0)
    before, after = {"none": (st, st),
                     "stone-wales": (st, add_stone_wales(st, centre=(12.0, 28.0))),
                     "vacancy made": (st, Structure(others, 6)),
                     "vacancy filled": (Structure(others, 6), st)}[change]
    rng = np.random.default_rng(0)

    def seen(s, tilt, shift):
        p = project(s.positions, tilt, 80.0, shift) + rng.normal(0, 0.05, (len(s), 2))
        return p[(p > 0).all(axis=1) & (p < fov).all(axis=1)]

    p1, p2 = seen(before, 0.0, (0.0, 0.0)), seen(after, 20.0, (1.5, -2.0))
    n1, n2 = bond_network(p1), bond_network(p2)
    fields = [((256, 256), fov / 256)] * 2
    idn = identify_atoms(p1, p2, 0.0, 20.0, 80.0, n1, n2, fields=fields)
    ch = changed_atoms(p1, p2, n1, n2, idn.pairs, idn.matrix, idn.shift_A, fields)
    assert ch.n_flagged == n_flagged, ch.records
    assert {r["kind"] for r in ch.records} == kinds
    assert ch.flagged1.sum() + ch.flagged_k.sum() >= n_flagged
    if n_flagged:     # all within two bonds of the change
        where = st.positions[site, :2]
        xy = [p1[r["view1_index"]] for r in ch.records if r["view1_index"] is not None]
        assert max(np.linalg.norm(q - where) for q in xy) < 3.0
