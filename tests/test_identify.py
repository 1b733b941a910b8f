import numpy as np
import pytest

from napari_grain3d.core.geometry import flat_compression, in_plane, project
from napari_grain3d.core.identify import (IdentificationError, _check_topology, identify_atoms,
                                          max_registration_mismatch)
from napari_grain3d.core.network import bond_network
from napari_grain3d.core.reconstruct import ReconstructSettings
from napari_grain3d.core.structures import (add_kink, add_stone_wales, grain_boundary,
                                            graphene)


def two_views(st, axis=30.0, tilt2=20.0, rot=7.0, scale=1.02, shift=(3.0, -2.0), noise=0.05,
              seed=1):
    rng = np.random.default_rng(seed)
    r = st.positions
    p1 = project(r, 0.0, axis) + rng.normal(0, noise, (len(r), 2))
    p2 = project(r, tilt2, axis, shift, rot, scale) + rng.normal(0, noise, (len(r), 2))
    # different fields of view: each view misses atoms the other has
    i1 = np.nonzero(p1[:, 0] < 52.0)[0]
    i2 = np.nonzero(p2[:, 1] > 6.0)[0]
    return p1[i1], p2[i2], i1, i2


@pytest.fixture(scope="module")
def kinked():
    st = grain_boundary(21.8, size=(60.0, 60.0))
    return add_kink(add_stone_wales(st, centre=(15.0, 40.0)), 10.0)


def test_identifies_every_common_atom_correctly(kinked):
    p1, p2, i1, i2 = two_views(kinked)
    idn = identify_atoms(p1, p2, 0.0, 20.0, 30.0)
    common = len(np.intersect1d(i1, i2))
    truth_ok = i1[idn.pairs[:, 0]] == i2[idn.pairs[:, 1]]
    assert truth_ok.all()
    assert idn.n_pairs >= 0.97 * common
    assert idn.matched_fraction > 0.95
    # the similarity part of the map is what the views were given
    assert abs(idn.rotation_deg - 7.0) < 0.3 and abs(idn.scale - 1.02) < 0.005
    assert not idn.ambiguous and idn.mismatch_fraction < 0.05 and not idn.warnings


def test_large_unknown_rotation_and_shift(kinked):
    # a view turned on purpose: searched when the user says so
    p1, p2, i1, i2 = two_views(kinked, rot=-65.0, shift=(25.0, 40.0), scale=0.97)
    idn = identify_atoms(p1, p2, 0.0, 20.0, 30.0, max_rotation_deg=90.0)
    assert (i1[idn.pairs[:, 0]] == i2[idn.pairs[:, 1]]).all()
    assert abs(idn.rotation_deg + 65.0) < 0.3
    # by default only what a goniometer does (a few degrees): no 65° map, and
    # the message says how to allow one
    try:
        idn = identify_atoms(p1, p2, 0.0, 20.0, 30.0)
    except IdentificationError as exc:
        assert "max_rotation_deg" in str(exc)
    else:
        assert idn.matched_fraction < 0.8 or idn.mismatch_fraction > 0.05
        assert any("max_rotation_deg" in w for w in idn.warnings)


def test_networks_broken_by_noise_refuse_rather_than_register_wrongly(kinked):
    # positions σ 0.15 Å and 5 % of each view's atoms missed, as a 2D fit at a
    # tenth of the paper's dose: noise-made marker atoms outnumber the
    # defects', and the best map (2 of 3 seeds a lattice vector off) gets over
    # a third of its atoms wrong; refused, saying why and what to do
    p1, p2, i1, i2 = two_views(kinked, noise=0.15, seed=0)
    rng = np.random.default_rng(100)
    p1, p2 = p1[rng.random(len(p1)) > 0.05], p2[rng.random(len(p2)) > 0.05]
    kw = dict(tol_A=0.9, drift_A=1.06)
    assert max_registration_mismatch(0.9) < 0.15 < max_registration_mismatch(0.45)
    with pytest.raises(IdentificationError, match="cannot be registered reliably.*dose"):
        identify_atoms(p1, p2, 0.0, 20.0, 30.0, **kw)
    # the limit lifted, the same map comes back with its mismatch (at the user's risk)
    idn = identify_atoms(p1, p2, 0.0, 20.0, 30.0, max_mismatch=1.0, **kw)
    assert idn.mismatch_fraction > max_registration_mismatch(0.9)
    assert idn.params["max_mismatch"] == 1.0
    with pytest.raises(ValueError, match="max_mismatch"):
        ReconstructSettings(max_mismatch=1.5)


def test_pristine_lattice_needs_a_guess():
    st = graphene((40.0, 40.0))
    p1, p2, i1, i2 = two_views(st)
    with pytest.raises(IdentificationError, match="guess"):
        identify_atoms(p1, p2, 0.0, 20.0, 30.0)
    M = in_plane(7.0, 1.02) @ flat_compression(0.0, 20.0, 30.0)
    idn = identify_atoms(p1, p2, 0.0, 20.0, 30.0, guess=(M, np.array([3.0, -2.0])))
    assert (i1[idn.pairs[:, 0]] == i2[idn.pairs[:, 1]]).all() and idn.matched_fraction > 0.95


def test_views_that_do_not_overlap_are_flagged(kinked):
    # two different boundaries: a chance map may line up a grain's lattice, but
    # it cannot anchor the defects of both or look like a clean identification
    # (the reconstruction then refuses it, see test_reconstruct)
    other = add_stone_wales(grain_boundary(13.2, size=(60.0, 60.0)), centre=(40.0, 10.0))
    p1, *_ = two_views(kinked)
    _, p2, *_ = two_views(other)
    try:
        idn = identify_atoms(p1, p2, 0.0, 20.0, 30.0)
    except IdentificationError:
        return
    assert idn.ambiguous or idn.matched_fraction < 0.8 or idn.mismatch_fraction > 0.05
    assert idn.warnings


def test_topology_catches_a_wrong_partner(kinked):
    p1, p2, i1, i2 = two_views(kinked)
    n1, n2 = bond_network(p1), bond_network(p2)
    idn = identify_atoms(p1, p2, 0.0, 20.0, 30.0, n1, n2)
    pairs = idn.pairs.copy()
    # give two atoms far apart each other's partner
    a, b = 100, len(pairs) - 100
    pairs[[a, b], 1] = pairs[[b, a], 1]
    kept, n_rej = _check_topology(pairs, n1, n2)
    assert n_rej >= 2
    assert not np.isin(pairs[[a, b], 0], kept[:, 0]).any()


def _vacancy(size=60.0):
    g = graphene((size, size))
    xy = g.positions[:, :2]
    k = np.argmin(np.sum((xy - size / 2) ** 2, axis=1))
    return g.__class__(np.delete(g.positions, k, axis=0), 6, {})


def test_a_single_vacancy_registers_the_views():
    # nothing but three 2-bonded atoms and a 12-ring tell the lattice shifts apart
    p1, p2, i1, i2 = two_views(_vacancy(), rot=-2.0, shift=(1.5, 2.0))
    idn = identify_atoms(p1, p2, 0.0, 20.0, 30.0)
    assert (i1[idn.pairs[:, 0]] == i2[idn.pairs[:, 1]]).all()
    assert idn.matched_fraction >= 0.99 and not idn.ambiguous
    assert idn.method == "marker atoms" and idn.anchor_margin > 3


@pytest.mark.parametrize("theta", [5.1, 13.2, 27.8])
def test_boundaries_of_any_angle_register(theta):
    # low-angle boundaries are isolated dislocation cores; periodic along the
    # line, where the larger overlap decides
    st = add_kink(grain_boundary(theta, size=(60.0, 60.0)), 10.0)
    p1, p2, i1, i2 = two_views(st)
    idn = identify_atoms(p1, p2, 0.0, 20.0, 30.0)
    assert (i1[idn.pairs[:, 0]] == i2[idn.pairs[:, 1]]).all()
    assert idn.n_pairs >= 0.99 * len(np.intersect1d(i1, i2))
    assert idn.matched_fraction >= 0.99


def test_symmetric_defect_takes_the_small_rotation():
    # a Stone–Wales defect looks the same turned by 180°: where the search
    # allows that turn both maps fit equally (a true tie, reported), and the
    # microscope's small rotation is taken; by default 180° is not searched,
    # so nothing is ambiguous
    st = add_stone_wales(graphene((60.0, 60.0)), centre=(30.0, 30.0))
    p1, p2, i1, i2 = two_views(st, rot=2.0)
    idn = identify_atoms(p1, p2, 0.0, 20.0, 30.0, max_rotation_deg=180.0)
    assert (i1[idn.pairs[:, 0]] == i2[idn.pairs[:, 1]]).all()
    assert abs(idn.rotation_deg - 2.0) < 0.3
    assert idn.ambiguous and "pairs as many atoms" in idn.warnings[0]
    idn = identify_atoms(p1, p2, 0.0, 20.0, 30.0)
    assert (i1[idn.pairs[:, 0]] == i2[idn.pairs[:, 1]]).all()
    assert not idn.ambiguous and not idn.warnings


def test_periodic_message_names_the_problem():
    p1, p2, *_ = two_views(graphene((40.0, 40.0)))
    with pytest.raises(IdentificationError, match="periodic|non-periodic"):
        identify_atoms(p1, p2, 0.0, 20.0, 30.0)


def test_contamination_edge_registers_a_pristine_lattice():
    # amorphous contamination sits on the sample: the lattice ends at its edge in
    # both views, and that edge (not the field's) pins the shift
    from napari_grain3d.core.geometry import project
    g = graphene((60.0, 60.0))
    p1, p2, i1, i2 = two_views(g, rot=-2.0, shift=(1.5, 2.0))
    blob = np.linalg.norm(g.positions[:, :2] - [22.0, 35.0], axis=1) < 5.0
    k1, k2 = ~blob[i1], ~blob[i2]
    p1, i1, p2, i2 = p1[k1], i1[k1], p2[k2], i2[k2]
    c2 = project(np.array([[22.0, 35.0, 0.0]]), 20.0, 30.0, (1.5, 2.0), -2.0, 1.02)[0]
    # atoms next to the masked blob are not eligible for the model
    el1 = np.linalg.norm(p1 - [22.0, 35.0], axis=1) > 6.5
    el2 = np.linalg.norm(p2 - c2, axis=1) > 6.5
    idn = identify_atoms(p1, p2, 0.0, 20.0, 30.0, eligible1=el1, eligible2=el2)
    assert (i1[idn.pairs[:, 0]] == i2[idn.pairs[:, 1]]).all()
    assert el1[idn.pairs[:, 0]].all() and el2[idn.pairs[:, 1]].all()
    assert idn.matched_fraction >= 0.99


DATA = __import__("pathlib").Path(__file__).parent / "data"


@pytest.mark.parametrize("name", sorted(p.name for p in DATA.glob("*.extxyz")))
def test_relaxed_structures_register(name):
    # LCBOP-relaxed crops (tests/data): real boundary cores, buckled defects;
    # view 2 at 20° about 15°, re-found 1.5° rotated and shifted, each view
    # missing a different strip of the other's field
    import ase.io

    r = ase.io.read(DATA / name).get_positions()
    rng = np.random.default_rng(3)
    p1 = project(r, 0.0, 15.0) + rng.normal(0, 0.05, (len(r), 2))
    p2 = project(r, 20.0, 15.0, (2.5, -1.5), 1.5, 1.005) + rng.normal(0, 0.05, (len(r), 2))
    w = r[:, 0].max()
    i1 = np.nonzero(p1[:, 0] < w - 4.0)[0]
    i2 = np.nonzero(p2[:, 1] > r[:, 1].min() + 4.0)[0]
    idn = identify_atoms(p1[i1], p2[i2], 0.0, 20.0, 15.0)
    assert (i1[idn.pairs[:, 0]] == i2[idn.pairs[:, 1]]).all()
    assert idn.n_pairs >= 0.99 * len(np.intersect1d(i1, i2))
    assert abs(idn.rotation_deg - 1.5) < 0.5


def _masked_boundary_views(seed, shift=(2.3, -1.6), P=0.16, side_A=34.0,
                           patch_A=(4.0, 14.0, 20.0, 32.0)):
    """The sharp 13.2° boundary (period ≈ 10 Å along it) seen in two 34 Å
    fields, view 2 at 20° about 15° with a patch masked (its pixels invalid,
    its atoms unfitted): view-1 positions, view-2 positions, their true atom
    indices, the field shape and view 2's valid pixels."""
    import ase.io

    r = ase.io.read(DATA / "gb_13.2_sharp_crop.extxyz").get_positions()
    rng = np.random.default_rng(seed)
    q1 = project(r, 0.0, 15.0) + rng.normal(0, 0.04, (len(r), 2)) - 3.0
    q2 = project(r, 20.0, 15.0, shift, 1.5, 1.006) + rng.normal(0, 0.04, (len(r), 2)) - 3.0
    shape = (int(side_A / P), int(side_A / P))
    valid2 = np.ones(shape, bool)
    x0, x1, y0, y1 = patch_A
    valid2[int(y0 / P):int(y1 / P), int(x0 / P):int(x1 / P)] = False

    def inside(p):
        return np.all((p > 0.3) & (p < side_A - 0.3), axis=1)

    px = np.clip(np.rint(q2 / P).astype(int), 0, shape[0] - 1)
    i1 = np.nonzero(inside(q1))[0]
    i2 = np.nonzero(inside(q2) & valid2[px[:, 1], px[:, 0]])[0]
    # a 2D fit leaves atoms under a mask (the contamination's texture): no
    # true partner, never to be expected to have one
    junk = rng.uniform([x0, y0], [x1, y1], (60, 2))
    junk = junk[np.linalg.norm(junk[:, None] - junk[None], axis=-1).min(
        axis=1, initial=9.0, where=~np.eye(60, dtype=bool)) > 1.2]
    p2 = np.vstack([q2[i2], junk])
    return q1[i1], p2, i1, np.r_[i2, -np.ones(len(junk), int)], shape, valid2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_masked_patch_does_not_shift_a_periodic_boundary_by_a_period(seed):
    # issue 21: the patch's edge in view 2 is no feature of the sample; taken
    # for one it chose the map a boundary period (≈ 10 Å) off, 75 % of the
    # overlap paired and no word of doubt. The right map pairs more atoms
    P = 0.16
    from napari_grain3d.core.identify import eligible_atoms

    p1, p2, i1, i2, shape, valid2 = _masked_boundary_views(seed)
    # as the reconstruction calls it: atoms at or under the mask not eligible
    el2 = eligible_atoms(p2, P, shape, valid2)
    idn = identify_atoms(p1, p2, 0.0, 20.0, 15.0, eligible2=el2,
                         fields=[(shape, P, None), (shape, P, valid2)])
    assert (i1[idn.pairs[:, 0]] == i2[idn.pairs[:, 1]]).all()
    assert idn.n_pairs >= 0.98 * len(np.intersect1d(i1, i2[el2 & (i2 >= 0)]))
    assert np.linalg.norm(idn.shift_A - [2.3, -1.6]) < 0.5
    assert not idn.ambiguous
