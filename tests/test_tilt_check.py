"""Issue 27: a wrong tilt is not taken silently.

The views' lattices are foreshortened by cos β across the tilt axis; two
exposures at one tilt labelled 0° and 20° show one compression twice, and the
reconstruction reads them as a sheet sloped −10° seen at ±10°.  Known
structures (flat and sloped graphene, a kinked boundary) projected at known
tilts are the ground truth here.
"""

import numpy as np
import pytest

from napari_grain3d.core.geometry import project, rotation_about_axis
from napari_grain3d.core.network import bond_network
from napari_grain3d.core.reconstruct import reconstruct_3d
from napari_grain3d.core.structures import add_kink, grain_boundary, graphene
from napari_grain3d.core.tilt_check import check_tilts, lattice_compression
from napari_grain3d.core.types import Model2D, ProbeParams, View

AXIS = 30.0
P = 0.15625
SHAPE = (320, 320)


def sheet(slope_deg=0.0, kink_deg=0.0):
    """A 45 Å grain boundary (optionally kinked, then sloped about x across the
    tilt axis by ``slope_deg``), centred on the field."""
    st = grain_boundary(13.2, size=(45.0, 45.0))
    if kink_deg:
        st = add_kink(st, kink_deg)
    r = st.positions - st.positions.mean(axis=0)
    r = r @ rotation_about_axis(slope_deg, AXIS).T
    return r + [SHAPE[1] * P / 2, SHAPE[0] * P / 2, 0.0]


def view_of(r, tilt, noise=0.03, seed=0, shift=(0.0, 0.0), rot=0.0):
    rng = np.random.default_rng(seed)
    return project(r, tilt, AXIS, shift, rot) + rng.normal(0, noise, (len(r), 2))


def compression_of(xy, sigma=0.03):
    return lattice_compression(bond_network(xy), np.full((len(xy), 2), sigma))


@pytest.mark.parametrize("tilt", [0.0, 20.0, -15.0, 30.0])
def test_compression_is_cos_tilt_across_the_axis(tilt):
    r = graphene((45.0, 45.0), angle_deg=7.0).positions
    lc = compression_of(view_of(r, tilt, noise=0.02))
    assert lc.n_hexagons > 200
    assert lc.compression == pytest.approx(np.cos(np.radians(tilt)), abs=0.003)
    if abs(tilt) >= 15:        # the compressed direction is across the axis
        d = (lc.direction_deg - (AXIS + 90.0) + 90.0) % 180.0 - 90.0
        assert abs(d) < 2.0


def test_unsure_atoms_are_left_out():
    xy = view_of(sheet(), 0.0)
    net = bond_network(xy)
    sig = np.full((len(xy), 2), 0.03)
    edge = xy[:, 0] < xy[:, 0].min() + 10.0
    sig[edge] = 600.0                       # what a fit reports at a field's edge
    assert lattice_compression(net, sig).n_hexagons < lattice_compression(net).n_hexagons
    with pytest.raises(ValueError, match="uncertainties must have shape"):
        lattice_compression(net, sig[:10])


def test_same_tilt_labelled_0_and_20_contradicts_the_lattices():
    r = sheet()
    c = [compression_of(view_of(r, 0.0, seed=1)), compression_of(view_of(r, 0.0, seed=2))]
    tc = check_tilts(c, (0.0, 20.0), (AXIS,))
    assert tc.consistent is False
    # both readings: view 2 barely tilted from view 1, or a sheet sloped −10°
    assert abs(tc.lattice_tilts_deg[0]) < 8.0
    assert tc.lattice_slope_deg == pytest.approx(-10.0, abs=3.0)
    (w,) = tc.warnings
    assert "mislabelled" in w and "sloped" in w and "20°" in w


@pytest.mark.parametrize("kink", [0.0, 14.0])
def test_a_real_0_20_pair_passes(kink):
    r = sheet(kink_deg=kink)
    c = [compression_of(view_of(r, 0.0, seed=1)),
         compression_of(view_of(r, 20.0, seed=2, shift=(2.3, -1.7), rot=1.5))]
    tc = check_tilts(c, (0.0, 20.0), (AXIS,), slope_across_deg=0.3, slope_sd_deg=0.5)
    assert tc.consistent and tc.warnings == []
    assert tc.predicted_compression[0] == pytest.approx(c[1].compression, abs=0.01)


def test_a_sloped_sample_gives_both_readings():
    r = sheet(slope_deg=10.0)
    c = [compression_of(view_of(r, 0.0, seed=1)), compression_of(view_of(r, 20.0, seed=2))]
    tc = check_tilts(c, (0.0, 20.0), (AXIS,), slope_across_deg=10.0, slope_sd_deg=0.5)
    assert tc.consistent is False
    assert tc.lattice_slope_deg == pytest.approx(10.0, abs=2.5)
    assert len(tc.warnings) == 2 and all("mislabelled" in w for w in tc.warnings)
    assert "+10.0°" in tc.warnings[1]
    # the measured slope alone, within the goniometer's accuracy, is no warning
    quiet = check_tilts(c, (0.0, 20.0), (AXIS,), slope_across_deg=4.0, slope_sd_deg=0.5)
    assert len(quiet.warnings) == 1


def test_a_gently_sloped_sample_is_no_warning():
    """A sheet sloped 3° (the held-out 5° slope about another axis reads +3° to
    +4° across the tilt axis): the lattices miss the flat prediction by more
    than 2 %, but a gentle slope explains both views."""
    r = sheet(slope_deg=3.5)
    c = [compression_of(view_of(r, 0.0, seed=1)), compression_of(view_of(r, 20.0, seed=2))]
    tc = check_tilts(c, (0.0, 20.0), (AXIS,), slope_across_deg=3.5, slope_sd_deg=0.5)
    assert tc.consistent is False                  # the flat prediction is missed
    assert tc.lattice_slope_deg == pytest.approx(3.5, abs=1.5)
    assert tc.warnings == []


def as_model(xy, sigma=0.03):
    n = len(xy)
    return Model2D(positions=xy, intensities=np.ones(n), uncertainties=np.full((n, 2), sigma),
                   Z=np.full(n, 6), probe=ProbeParams(), background=0.0, scale=1.0,
                   pixel_size=P, image_shape=SHAPE)


def blank_view():
    return View(np.random.default_rng(0).random(SHAPE), P)


def test_reconstruction_warns_on_a_same_tilt_pair_and_not_on_a_real_one():
    r = sheet(kink_deg=8.0)
    m1 = as_model(view_of(r, 0.0, seed=1))
    same = as_model(view_of(r, 0.0, seed=2, shift=(2.0, -3.0), rot=3.0))
    real = as_model(view_of(r, 20.0, seed=2, shift=(2.0, -3.0), rot=3.0))
    kw = dict(tilt1_deg=0.0, tilt2_deg=20.0, axis_deg=AXIS, image_phase=False)
    wrong = reconstruct_3d(blank_view(), m1, blank_view(), same, **kw)
    slope = wrong.params["sample_slope"]["across_axis_deg"]
    assert slope == pytest.approx(-10.0, abs=1.5)
    tc = wrong.params["tilt_check"]
    assert tc["consistent"] is False and tc["slope_across_axis_deg"] == slope
    ws = [w for w in wrong.warnings if "mislabelled" in w]
    assert len(ws) == 2 and f"{slope:+.1f}°" in ws[1]
    right = reconstruct_3d(blank_view(), m1, blank_view(), real, **kw)
    assert right.params["tilt_check"]["consistent"] is True
    assert not [w for w in right.warnings if "mislabelled" in w], right.warnings
