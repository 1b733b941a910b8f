"""The dock widgets, headless under Xvfb: the whole pipeline through the GUI."""

import csv
import json

import numpy as np
import pytest
from conftest import assert_bonds_physical

napari = pytest.importorskip("napari")

from napari_grain3d._widgets import (  # noqa: E402
    AnalyzeWidget,
    FitWidget,
    NetworkWidget,
    ReconstructWidget,
    ViewsWidget,
)
from napari_grain3d._widgets._state import ATOMS_3D, BONDS_3D, atoms_name, session  # noqa: E402
from napari_grain3d.core.samples import sample_pair  # noqa: E402

WIDGETS = {"1. Views": ViewsWidget, "2. Fit atoms": FitWidget, "3. Network": NetworkWidget,
           "4. Reconstruct 3D": ReconstructWidget, "5. Analyze": AnalyzeWidget}


@pytest.fixture(autouse=True)
def _settings_in_tmp(tmp_path, monkeypatch):
    monkeypatch.setenv("NAPARI_GRAIN3D_CONFIG", str(tmp_path / "config"))


@pytest.fixture(scope="module")
def small_pair():
    return sample_pair(size_px=192, fov_A=30.0)


def dock_all(viewer):
    out = {}
    for name, cls in WIDGETS.items():
        _, w = viewer.window.add_plugin_dock_widget("napari-grain3d", name)
        assert isinstance(w, cls)
        out[cls] = w
    return out


def wait(qtbot, w, timeout=240_000):
    qtbot.waitUntil(lambda: w.worker is None, timeout=timeout)


def set_views(viewer, w, pair):
    for k, sv in ((1, pair.view1), (2, pair.view2)):
        P = sv.view.pixel_size
        viewer.add_image(sv.view.image, name=f"img{k}", scale=(P, P),
                         metadata={"tilt_deg": sv.view.tilt_deg, "axis_deg": pair.axis_deg})
    vw = w[ViewsWidget]
    vw.image[1].value, vw.image[2].value = "img1", "img2"
    vw.apply()
    return vw


def run_fit(qtbot, w):
    fw = w[FitWidget]
    fw.confirm = lambda q: True
    fw.run()
    wait(qtbot, fw)
    return fw


def test_every_widget_docks_from_the_manifest(make_napari_viewer):
    viewer = make_napari_viewer()
    dock_all(viewer)


def test_sample_pair_opens_with_pixel_size_and_tilts(make_napari_viewer):
    viewer = make_napari_viewer()
    viewer.open_sample("napari-grain3d", "grain_boundary_pair")
    w = dock_all(viewer)
    vw = w[ViewsWidget]
    assert {vw.image[1].value, vw.image[2].value} == {ly.name for ly in viewer.layers}
    P = 80.0 / 512
    assert vw.pixel[1].value == pytest.approx(P) and vw.pixel[2].value == pytest.approx(P)
    tilts = sorted([vw.tilt[1].value, vw.tilt[2].value])
    assert tilts == [0.0, 20.0] and vw.axis.value == 80.0


@pytest.mark.slow
def test_pipeline_through_the_widgets(make_napari_viewer, qtbot, small_pair, tmp_path):
    viewer = make_napari_viewer()
    w = dock_all(viewer)
    set_views(viewer, w, small_pair)
    assert "mask view 1" in viewer.layers and "mask view 2" in viewer.layers
    assert viewer.layers["mask view 1"].scale[0] == pytest.approx(small_pair.view1.view.pixel_size)
    fw = run_fit(qtbot, w)
    s = session(viewer)
    for k in (1, 2):
        pts = viewer.layers[atoms_name(k)]
        assert len(pts.data) == s.models[k].n_atoms > 200
        assert {"intensity", "sigma_x_A", "sigma_y_A"} <= set(pts.features.columns)
        assert f"simulated view {k}" in viewer.layers and f"residual view {k}" in viewer.layers
    assert fw.plot.figure.axes[0].lines            # the convergence plot was drawn
    n_layers = len(viewer.layers)
    fw.run()                                      # a rerun updates in place
    wait(qtbot, fw)
    assert len(viewer.layers) == n_layers
    w[NetworkWidget].run()
    assert s.identification.matched_fraction > 0.9
    assert "coordination" in viewer.layers[atoms_name(1)].features
    rw = w[ReconstructWidget]
    rw.run()
    wait(qtbot, rw)
    m = s.model3d
    pts3 = viewer.layers[ATOMS_3D]
    assert np.allclose(pts3.features["z"], m.positions[:, 2])
    assert np.allclose(pts3.data[:, 0], m.positions[:, 2])
    assert len(viewer.layers[BONDS_3D].data) == len(m.bonds)
    assert viewer.dims.ndisplay == 3
    aw = w[AnalyzeWidget]
    aw.run()
    vals = {q: v for q, v, _ in aw.rows()}
    assert [r[1] for r in aw.table.value["data"]] == list(vals.values())   # what the table shows
    sds = {q: sd for q, _, sd in aw.rows()}
    assert float(sds["misorientation θ (°)"]) == pytest.approx(s.report.theta_sd_deg, abs=1e-3)
    assert float(vals["misorientation θ (°)"]) == pytest.approx(21.79, abs=1.0)
    csv_path = aw.export(tmp_path / "table.csv")
    assert "kink angle" in csv_path.read_text()
    # the collection exported as grain3d batch writes it
    aw.collect()
    coll = aw.export_collection(tmp_path / "collection")
    rows = list(csv.DictReader(open(coll / "summary.csv")))
    assert len(rows) == 1 and rows[0]["status"] == "ok"
    assert float(rows[0]["theta_deg"]) == pytest.approx(s.report.theta_deg, abs=1e-4)
    assert (coll / "fig7.png").stat().st_size > 5000 and (coll / "fig7.svg").exists()
    out = aw.save(tmp_path / "analysis")
    info = json.loads((out / "analysis.json").read_text())
    assert set(info["views"]) == {"1", "2"} and (out / "model.extxyz").exists()
    # the saved folder opens again: images, masks, atoms, 3D model
    viewer2 = make_napari_viewer()
    viewer2.open(str(out), plugin="napari-grain3d")
    names = {ly.name for ly in viewer2.layers}
    assert {"img1", "img2", atoms_name(1), atoms_name(2), ATOMS_3D} <= names
    assert len(viewer2.layers[atoms_name(1)].data) == len(viewer.layers[atoms_name(1)].data)
    # ... and the 3D stage runs on it without refitting
    w2 = dock_all(viewer2)
    assert w2[ViewsWidget].tilt[2].value == pytest.approx(small_pair.tilt2_deg)
    w2[ViewsWidget].image[1].value, w2[ViewsWidget].image[2].value = "img1", "img2"
    w2[ViewsWidget].apply()
    w2[ReconstructWidget].run()
    wait(qtbot, w2[ReconstructWidget])
    m2 = session(viewer2).model3d
    assert m2 is not None and abs(m2.n_atoms - m.n_atoms) <= 0.02 * m.n_atoms


def test_edits_survive_refine_and_cancel_keeps_the_last_state(make_napari_viewer, qtbot,
                                                              small_pair):
    viewer = make_napari_viewer()
    w = dock_all(viewer)
    set_views(viewer, w, small_pair)
    fw = run_fit(qtbot, w)
    pts = viewer.layers[atoms_name(1)]
    P = small_pair.view1.view.pixel_size
    n = len(pts.data)
    # delete two atoms, move one, add one at an empty spot (in pixels, row/col)
    data = np.delete(np.asarray(pts.data), [10, 20], axis=0)
    data[5] += [1.0, -1.0]
    new = np.array([3.0, 3.0])
    data = np.vstack([data, new])
    pts.data = data
    fw.which.value = "view 1"
    fw.run(refine=True)
    wait(qtbot, fw)
    after = np.asarray(viewer.layers[atoms_name(1)].data)
    assert len(after) == n - 1
    assert np.min(np.linalg.norm(after - new, axis=1)) * P < 1.0   # the added atom stayed
    # a fresh fit asks before replacing edits; saying no changes nothing
    viewer.layers[atoms_name(1)].data = after[:-1]
    fw.confirm = lambda q: False
    fw.run()
    assert fw.worker is None and len(viewer.layers[atoms_name(1)].data) == n - 2
    # cancel mid-fit: the layers stay as they were
    before = np.asarray(viewer.layers[atoms_name(2)].data).copy()
    fw.confirm = lambda q: True
    fw.which.value = "view 2"
    fw.run()
    qtbot.waitUntil(lambda: fw._live.get(2) and len(fw._live[2][0]) > 0, timeout=60_000)
    fw.cancel()
    wait(qtbot, fw)
    assert np.array_equal(np.asarray(viewer.layers[atoms_name(2)].data), before)


def test_bad_input_is_a_notification_and_changes_nothing(make_napari_viewer, monkeypatch):
    import napari_grain3d._widgets.fit as fit_mod

    shown = []
    monkeypatch.setattr(fit_mod, "show_error", lambda msg: shown.append(msg))
    viewer = make_napari_viewer()
    w = dock_all(viewer)
    n_layers = len(viewer.layers)
    w[FitWidget].run()
    assert shown and "views" in shown[0]
    assert len(viewer.layers) == n_layers


def test_3d_view_is_rendered(make_napari_viewer, small_pair, qtbot):
    """Under Xvfb with the viewer shown: the 3D points are really drawn."""
    from napari_grain3d.core.reconstruct import ReconstructSettings  # noqa: F401
    from napari_grain3d.core.structures import add_kink, grain_boundary
    from napari_grain3d.core.types import Model3D, ViewGeometry

    viewer = make_napari_viewer(show=True)
    st = add_kink(grain_boundary(21.8, size=(30.0, 30.0)), 15.0)
    n = len(st)
    m = Model3D(positions=st.positions, uncertainties=np.full((n, 3), 0.1), Z=st.Z,
                indices=np.c_[np.arange(n), np.arange(n)], bonds=np.zeros((0, 2), int),
                geometries=[ViewGeometry(0, 0), ViewGeometry(20, 0)])
    w = ReconstructWidget(viewer)
    w.show_model(m)
    qtbot.wait(200)
    img = viewer.screenshot(canvas_only=True, flash=False)
    rgb = img[..., :3].reshape(-1, 3)
    lit = np.mean(rgb.max(axis=1) > 40)
    colours = len(np.unique(rgb[rgb.max(axis=1) > 40] // 16, axis=0))
    assert lit > 0.02 and colours > 5, (lit, colours)
    assert viewer.layers[ATOMS_3D].features["z"].std() > 0.5


def test_writers_give_angstrom_csv_and_extxyz(tmp_path):
    import pandas as pd
    from ase.io import read

    from napari_grain3d._writer import write_points_csv, write_points_extxyz

    P = 0.2
    rc = np.array([[10.0, 20.0], [30.0, 5.0]])          # (row, col) pixels
    write_points_csv(str(tmp_path / "a.csv"), rc,
                     {"scale": (P, P), "features": pd.DataFrame({"intensity": [1.0, 2.0]})})
    f = pd.read_csv(tmp_path / "a.csv")
    assert np.allclose(f[["x_A", "y_A"]], [[4.0, 2.0], [1.0, 6.0]])
    assert list(f["intensity"]) == [1.0, 2.0]
    zyx = np.array([[0.5, 1.0, 2.0], [-0.5, 3.0, 4.0]])
    write_points_extxyz(str(tmp_path / "m.extxyz"), zyx, {"scale": (1, 1, 1)})
    atoms = read(tmp_path / "m.extxyz")
    assert np.allclose(atoms.get_positions(), zyx[:, ::-1])
    with pytest.raises(ValueError, match="3D"):
        write_points_extxyz(str(tmp_path / "x.extxyz"), rc, {"scale": (P, P)})


def test_relax_button_adds_the_relaxed_layer_on_the_model_colour_scale(
        make_napari_viewer, qtbot, monkeypatch):
    """The dock's plumbing (the LCBOP run itself is tested in test_relax_model):
    the relaxed atoms land in their own 3D layer, on the model's colour scale,
    with the deviations as features; the model's layer is untouched."""
    from types import SimpleNamespace

    from napari_grain3d.core import relax as relax_mod
    from napari_grain3d.core import relax_model
    from napari_grain3d.core.analysis import analyze_boundary
    from napari_grain3d.core.progress import Progress
    from napari_grain3d.core.structures import graphene
    from napari_grain3d._widgets._state import RELAXED_3D

    viewer = make_napari_viewer()
    _, aw = viewer.window.add_plugin_dock_widget("napari-grain3d", "5. Analyze")
    pos = graphene((20.0, 20.0)).positions
    pos[:, 2] = 0.3 * np.sin(pos[:, 0] / 4)
    s = session(viewer)
    s.model3d = SimpleNamespace(positions=pos, uncertainties=np.full(pos.shape, 0.05))
    viewer.add_points(pos[:, ::-1], name=ATOMS_3D, features={"z": pos[:, 2]}, face_color="z",
                      face_colormap="viridis", face_contrast_limits=(-0.25, 0.25))
    shift = np.array([0.0, 0.0, 0.02])

    def fake_relax(positions, uncertainties, **kw):
        yield Progress("relax", 1, float("nan"), len(positions), 0.5, "step 100: max force 1e-2")
        rel = positions - shift
        rep = analyze_boundary(positions)
        return relax_model.RelaxedModel(positions, rel, positions - rel, uncertainties, rep,
                                        analyze_boundary(rel),
                                        summary={"mean_abs_dz_A": 0.02, "mean_in_plane_A": 0.0,
                                                 "max_abs_dz_A": 0.02})

    monkeypatch.setattr(relax_model, "iter_relax_model", fake_relax)
    monkeypatch.setattr(relax_mod, "lammps_available", lambda: True)
    aw.supercell.value = "10x10"
    aw.relax()
    qtbot.waitUntil(lambda: aw.relax_worker is None, timeout=60_000)
    layer = viewer.layers[RELAXED_3D]
    assert np.allclose(layer.data[:, 0], pos[:, 2] - 0.02)
    assert np.allclose(layer.features["dz_A"], 0.02)
    assert tuple(layer.face_contrast_limits) == (-0.25, 0.25)
    assert "mean |Δz| 0.020" in aw.status.value
    assert len(viewer.layers[ATOMS_3D].data) == len(pos)
    aw.supercell.value = "72"
    aw.relax()
    assert "WIDTHxHEIGHT" in aw.status.value


def _model_at_truth(sv, rng, sigma_A=0.05):
    """A Model2D of a synthetic view's imaged atoms, placed at the truth ± σ."""
    from napari_grain3d.core.types import Model2D

    P = sv.view.pixel_size
    inside = ((sv.truth_px >= 0) & (sv.truth_px <= np.array(sv.view.shape[::-1]) - 1)).all(1)
    xy = sv.truth_A[inside] + rng.normal(0, sigma_A, (int(inside.sum()), 2))
    n = len(xy)
    return Model2D(positions=xy, intensities=np.asarray(sv.amplitudes)[inside],
                   uncertainties=np.full((n, 2), sigma_A), Z=np.full(n, 6), probe=sv.probe,
                   background=sv.background, scale=float(np.median(sv.amplitudes)) / 6 ** 1.6,
                   pixel_size=P, image_shape=tuple(sv.view.shape),
                   params={"noise_model": "poisson", "gamma": 1.6})


def test_three_views_through_the_widgets(make_napari_viewer, qtbot):
    """The Views dock with three views: identified and reconstructed into one
    model that every view feeds.  (The Fit dock's loop over the views is the
    two-view one, tested above; to save time each view's 2D model is its true
    atoms with 0.05 Å of noise, shown the way the dock shows a fit.)"""
    from napari_grain3d.core.samples import sample_views

    viewer = make_napari_viewer()
    w = dock_all(viewer)
    svs = sample_views((0.0, 20.0, -15.0), (80.0, 60.0), size_px=96, fov_A=15.0, seed=5)
    vw = w[ViewsWidget]
    vw.n_views.value = 3
    assert not vw.image[3].native.isHidden() and not vw.axis_k[3].native.isHidden()
    assert vw.image[4].native.isHidden()                  # only as many rows as views
    for k, sv in enumerate(svs, 1):
        P = sv.view.pixel_size
        viewer.add_image(sv.view.image, name=f"img{k}", scale=(P, P),
                         metadata={"tilt_deg": sv.view.tilt_deg})
    for k in (1, 2, 3):
        vw.image[k].value = f"img{k}"
    vw.axis.value, vw.axis_k[3].value = 80.0, 60.0
    vw.apply()
    s = session(viewer)
    assert s.view_numbers() == [1, 2, 3] and s.axes() == [80.0, 60.0]
    assert "mask view 3" in viewer.layers
    fw = w[FitWidget]
    assert fw._views().keys() == {1, 2, 3}                # "all views": the three
    rng = np.random.default_rng(0)
    for k, v in fw._views().items():
        fw.show_model(k, _model_at_truth(svs[k - 1], rng), v)
    nw = w[NetworkWidget]
    nw.run()
    assert "view 3:" in nw.status.value and "no atom changed" in nw.status.value
    assert isinstance(s.identification, list) and len(s.identification) == 2
    # the dock identifies as the reconstruction does (its noise-scaled tolerance)
    from napari_grain3d import ReconstructSettings, identify_views

    views = fw._views()
    ref = identify_views([views[k] for k in (1, 2, 3)], [s.models[k] for k in (1, 2, 3)],
                         ReconstructSettings(tilt1_deg=views[1].tilt_deg,
                                             tilt2_deg=views[2].tilt_deg, axis_deg=80.0,
                                             tilts_deg=tuple(views[k].tilt_deg for k in (1, 2, 3)),
                                             axes_deg=(80.0, 60.0)))
    assert f"tolerance {ref.tolerance_A:.2f} Å" in nw.status.value
    for mine, theirs in zip(s.identification, ref.identifications):
        assert np.array_equal(mine.pairs, theirs.pairs)
    rw = w[ReconstructWidget]
    rw.run()
    wait(qtbot, rw)
    m = s.model3d
    assert m is not None and m.n_views == 3, rw.status.value
    assert "from 3 views" in rw.status.value
    assert "index_view3" in viewer.layers[ATOMS_3D].features.columns
    # issue 27: no bond across the model, in the model or in the layer
    assert_bonds_physical(m)
    drawn = np.linalg.norm(viewer.layers[BONDS_3D].data[:, 1], axis=1)
    assert len(drawn) == len(m.bonds) and drawn.max() < 2.0
    # back to two views: view 3 is no longer used
    vw.n_views.value = 2
    vw.apply()
    assert s.view_numbers() == [1, 2] and 3 not in s.views


def test_changed_atoms_get_their_own_layers(make_napari_viewer):
    """A Stone–Wales rotation between the exposures: the Network dock rings the
    four atoms in each view and says so."""
    from napari_grain3d.core.geometry import project
    from napari_grain3d.core.structures import (Structure, add_kink, add_stone_wales,
                                                grain_boundary)

    viewer = make_napari_viewer()
    w = dock_all(viewer)
    st = add_kink(grain_boundary(21.8, size=(46.0, 46.0)), 10.0)
    st.positions[:, :2] -= 3.0
    # a vacancy in both views registers them (the built boundary repeats along its line)
    common = np.argmin(np.linalg.norm(st.positions[:, :2] - [30.0, 10.0], axis=1))
    st = Structure(np.delete(st.positions, common, axis=0), 6)
    st2 = add_stone_wales(st, centre=(12.0, 28.0))
    n_px, P = 256, 40.0 / 256
    rng = np.random.default_rng(3)
    for k, (s_k, tilt, shift) in enumerate(((st, 0.0, (0, 0)), (st2, 20.0, (1.5, -2.0))), 1):
        viewer.add_image(rng.poisson(5.0, (n_px, n_px)).astype(float), name=f"img{k}",
                         scale=(P, P),
                         metadata={"tilt_deg": tilt, "axis_deg": 80.0})
    vw = w[ViewsWidget]
    vw.image[1].value, vw.image[2].value = "img1", "img2"
    vw.apply()
    for k, (s_k, tilt, shift) in enumerate(((st, 0.0, (0, 0)), (st2, 20.0, (1.5, -2.0))), 1):
        xy = project(s_k.positions, tilt, 80.0, shift) + rng.normal(0, 0.03, (len(s_k), 2))
        xy = xy[(xy > 0.5).all(axis=1) & (xy < 39.5).all(axis=1)]
        viewer.add_points(xy[:, ::-1] / P, name=atoms_name(k), scale=(P, P))
    nw = w[NetworkWidget]
    nw.run()
    assert "changed between the exposures" in nw.status.value, nw.status.value
    assert "view 1 ↔ 2: 4 atoms" in nw.status.value
    # points with no fit behind them: the tolerance's floor
    assert "tolerance 0.45 Å" in nw.status.value, nw.status.value
    for k in (1, 2):
        layer = viewer.layers[f"changed atoms view {k}"]
        assert len(layer.data) == 4
        assert viewer.layers[atoms_name(k)].features["changed"].sum() == 4


def test_reconstruct_dock_names_a_mislabelled_tilt(make_napari_viewer, qtbot):
    """Issue 27: two exposures at one tilt, labelled 0° and 20°, reconstruct as a
    sheet sloped −10°; the dock says that a tilt may be mislabelled.  (Each
    view's 2D model is its true atoms ± 0.05 Å, as in the three-view test.)"""
    from napari_grain3d.core.samples import sample_views

    viewer = make_napari_viewer()
    w = dock_all(viewer)
    svs = sample_views((0.0, 0.0), (80.0,), size_px=128, fov_A=20.0, seed=5)
    for k, (sv, said) in enumerate(zip(svs, (0.0, 20.0)), 1):
        P = sv.view.pixel_size
        viewer.add_image(sv.view.image, name=f"img{k}", scale=(P, P),
                         metadata={"tilt_deg": said, "axis_deg": 80.0})
    vw = w[ViewsWidget]
    vw.image[1].value, vw.image[2].value = "img1", "img2"
    vw.apply()
    fw = w[FitWidget]
    rng = np.random.default_rng(0)
    for k, v in fw._views().items():
        fw.show_model(k, _model_at_truth(svs[k - 1], rng), v)
    rw = w[ReconstructWidget]
    rw.run()
    wait(qtbot, rw)
    m = session(viewer).model3d
    assert m is not None, rw.status.value
    assert m.params["sample_slope"]["across_axis_deg"] < -5.0
    assert "mislabelled" in rw.status.value and "sloped" in rw.status.value


def _image_on_canvas(viewer, layer):
    """The layer's extent on the canvas, in canvas pixels: (top, left, bottom,
    right), and the canvas (height, width)."""
    H, W = viewer.window._qt_viewer.canvas.size
    z, c = viewer.camera.zoom, np.asarray(viewer.camera.center[-2:], float)
    ext = np.asarray(layer.extent.world, float)[:, -2:]      # [[row0, col0], [row1, col1]]
    (r0, c0), (r1, c1) = (ext - c) * z + [H / 2, W / 2]
    return (r0, c0, r1, c1), (H, W)


def test_use_these_views_fits_the_camera_to_the_rescaled_images(make_napari_viewer, qtbot):
    # issue 22: typed pixel sizes rescale the layers to Å; the camera used to
    # stay where it was (the 32 Å images a patch in the top-left corner)
    viewer = make_napari_viewer(show=True)
    rng = np.random.default_rng(0)
    for name in ("a", "b"):
        viewer.add_image(100 + rng.random((200, 200)), name=name)
    qtbot.wait(50)
    w = ViewsWidget(viewer)
    w.image[1].value, w.image[2].value = "a", "b"
    for P in (0.16, 0.3):                         # and again at a new pixel size
        w.pixel[1].value = w.pixel[2].value = P
        w.apply()
        qtbot.wait(100)
        np.testing.assert_allclose(viewer.layers["a"].scale, [P, P])
        (r0, c0, r1, c1), (H, W) = _image_on_canvas(viewer, viewer.layers["a"])
        assert r0 >= -1 and c0 >= -1 and r1 <= H + 1 and c1 <= W + 1       # inside
        assert max((r1 - r0) / H, (c1 - c0) / W) >= 0.5                    # fills it
        shot = viewer.screenshot(canvas_only=True, flash=False)[..., :3].max(axis=2)
        lit = np.mean(shot > 40)
        assert lit >= 0.5 * (r1 - r0) * (c1 - c0) / (H * W), lit
    # the user's own camera is left alone when nothing is rescaled
    viewer.camera.zoom *= 3
    zoom = viewer.camera.zoom
    w.apply()
    assert viewer.camera.zoom == pytest.approx(zoom)


def test_an_opened_sample_and_the_way_back_from_3d_fit_the_camera(make_napari_viewer, qtbot,
                                                                  small_pair):
    # issue 22: napari fits the camera to the first layer of an empty viewer
    # only; a sample opened beside other layers, and the 2D stages after the
    # 3D display, are fitted too
    from napari_grain3d.core.types import Model3D, ViewGeometry

    viewer = make_napari_viewer(show=True)
    viewer.add_image(np.ones((20, 20)), name="small")
    ViewsWidget(viewer)
    viewer.open_sample("napari-grain3d", "grain_boundary_pair")
    qtbot.wait(100)
    sample = [ly for ly in viewer.layers if ly.name.startswith("sample view 1")][0]
    (r0, c0, r1, c1), (H, W) = _image_on_canvas(viewer, sample)
    assert r0 >= -1 and c0 >= -1 and r1 <= H + 1 and c1 <= W + 1
    assert max((r1 - r0) / H, (c1 - c0) / W) >= 0.5
    # to 3D and back: the Fit stage shows its layers in 2D, fitted
    pos = np.c_[np.random.default_rng(0).random((50, 2)) * 30, np.zeros(50)]   # the field, Å
    m = Model3D(positions=pos, uncertainties=np.full((50, 3), 0.1), Z=np.full(50, 6),
                indices=np.c_[np.arange(50), np.arange(50)], bonds=np.zeros((0, 2), int),
                geometries=[ViewGeometry(0, 0), ViewGeometry(20, 0)])
    ReconstructWidget(viewer).show_model(m)
    assert viewer.dims.ndisplay == 3 and not sample.visible
    fit = FitWidget(viewer)
    sv = small_pair.view1
    from napari_grain3d.core.fit2d import FitSettings, fit_atoms_2d

    m2 = fit_atoms_2d(sv.view, FitSettings(probe=sv.probe, init=sv.truth_A, max_rounds=0,
                                           fit_aberrations=False, fit_source_size=False))
    fit.show_model(1, m2, sv.view)
    qtbot.wait(100)
    assert viewer.dims.ndisplay == 2 and sample.visible
    (r0, c0, r1, c1), (H, W) = _image_on_canvas(viewer, sample)
    assert max((r1 - r0) / H, (c1 - c0) / W) >= 0.5
