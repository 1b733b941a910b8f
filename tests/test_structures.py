"""Known structures: the truths the other tests stand on."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from napari_grain3d.core.structures import (CC_BOND, add_bump, add_kink, grain_boundary,
                                            graphene, misorientation_of)


def nn_distances(pos):
    d, _ = cKDTree(pos).query(pos, 2)
    return d[:, 1]


def test_pristine_graphene_bonds_and_density():
    st = graphene((40.0, 40.0))
    d = nn_distances(st.positions)
    assert np.allclose(np.median(d), CC_BOND, atol=1e-9)
    density = len(st) / 1600.0
    assert density == pytest.approx(4 / (np.sqrt(3) * 2.46**2), rel=0.05)   # 0.38 atoms/Å²


@pytest.mark.parametrize("nm,theta", [((2, 1), 21.787), ((1, 1), 0.0), ((3, 1), 32.204 - 0.0)])
def test_misorientation_from_lattice_vectors(nm, theta):
    expect = theta if theta <= 30 else 60 - theta
    assert misorientation_of(*nm) == pytest.approx(expect, abs=1e-3)


def test_grain_boundary_merges_the_seam_and_rotates_the_grains():
    st = grain_boundary(lattice_vector=(2, 1), size=(60.0, 60.0))
    assert st.info["theta_deg"] == pytest.approx(21.787, abs=1e-3)
    assert nn_distances(st.positions[:, :2]).min() >= 1.2
    # each grain is a rotated lattice: bond directions differ by θ across the seam
    left = st.positions[st.positions[:, 0] < 20, :2]
    right = st.positions[st.positions[:, 0] > 40, :2]

    def orientation(p):
        tree = cKDTree(p)
        d, j = tree.query(p, 2)
        v = p[j[:, 1]] - p
        ang = np.degrees(np.arctan2(v[:, 1], v[:, 0])) % 60
        return np.median(ang)

    diff = abs(orientation(left) - orientation(right)) % 60
    assert min(diff, 60 - diff) == pytest.approx(21.787, abs=0.5)


def test_kink_is_isometric_with_the_requested_angle():
    st = graphene((40.0, 30.0))
    k = add_kink(st, 20.0, line_x=20.0)
    assert np.allclose(np.sort(nn_distances(k.positions)), np.sort(nn_distances(st.positions)),
                       atol=1e-9)
    left = k.positions[k.positions[:, 0] < 15]
    slope = np.polyfit(left[:, 0], left[:, 2], 1)[0]
    assert 2 * np.degrees(np.arctan(abs(slope))) == pytest.approx(20.0, abs=1e-6)


def test_bump_height():
    st = add_bump(graphene((40.0, 40.0)), 3.0, 5.0, centre=(20.0, 20.0))
    assert st.positions[:, 2].max() == pytest.approx(3.0, abs=0.1)
    assert st.info["bump_height_A"] == 3.0


# --- periodic starting geometries for relaxation -------------------------------------------

from napari_grain3d.core.network import bond_network  # noqa: E402
from napari_grain3d.core.structures import (add_dimer, add_flower, add_vacancy,  # noqa: E402
                                            fold_periodic, graphene_cell, periodic_images,
                                            tilt_bicrystal)


def periodic_nn(st, k=3):
    L = np.asarray(st.info["cell_A"])
    xy = np.mod(st.positions[:, :2] - st.info.get("cell_origin_A", [0, 0]), L)
    d, _ = cKDTree(xy, boxsize=L).query(xy, k + 1)
    return xy, d[:, 1:]


def rings_in_cell(st, region=None):
    L = np.asarray(st.info["cell_A"])
    o = np.asarray(st.info.get("cell_origin_A", [0.0, 0.0]))
    net = bond_network(periodic_images(st, 8.0).positions[:, :2])
    c = net.ring_centres
    keep = np.all((c - o >= 0) & (c - o < L), axis=1)
    if region is not None:
        keep &= region(c)
    u, n = np.unique(net.ring_sizes[keep], return_counts=True)
    return dict(zip(u.tolist(), n.tolist()))


def test_graphene_cell_is_periodic():
    g = graphene_cell((30.0, 30.0))
    _, d = periodic_nn(g)
    assert np.allclose(d, CC_BOND, atol=1e-9)              # every atom 3 bonds, across faces too
    assert rings_in_cell(g) == {6: len(g) // 2}            # one hexagon per two atoms


@pytest.mark.parametrize("nm,theta", [((2, 1), 21.787), ((3, 2), 13.174), ((3, 1), 27.796),
                                      ((7, 6), 5.086)])
def test_tilt_bicrystal_periodic_grains_and_theta(nm, theta):
    st = tilt_bicrystal(nm, width_A=60.0, min_length_A=40.0)
    W, Ly = st.info["cell_A"]
    assert st.info["theta_deg"] == pytest.approx(theta, abs=1e-3)
    period = 2.46 * np.sqrt(nm[0] ** 2 + nm[0] * nm[1] + nm[1] ** 2)
    assert Ly / period == pytest.approx(round(Ly / period), abs=1e-9) and Ly >= 40.0
    xy, d = periodic_nn(st)
    # away from both seams each grain is perfect graphene, also across the y faces
    interior = (np.abs(xy[:, 0] - W / 4) < 8) | (np.abs(xy[:, 0] - 3 * W / 4) < 8)
    assert np.allclose(d[interior], CC_BOND, atol=1e-6)
    assert d[:, 0].min() >= 1.1                            # overlapping atoms removed
    # grain orientations differ by θ (bond directions mod 60°)
    tree = cKDTree(xy, boxsize=[W, Ly])

    def orientation(sel):
        _, j = tree.query(xy[sel], 2)
        v = xy[j[:, 1]] - xy[sel]
        v -= np.array([W, Ly]) * np.round(v / [W, Ly])
        return np.median(np.degrees(np.arctan2(v[:, 1], v[:, 0])) % 60)

    diff = abs(orientation(np.abs(xy[:, 0] - W / 4) < 8)
               - orientation(np.abs(xy[:, 0] - 3 * W / 4) < 8)) % 60
    assert min(diff, 60 - diff) == pytest.approx(theta, abs=0.5)
    # density: the atom count of two perfect grains, less the few removed at the seams
    assert len(st) == pytest.approx(W * Ly * 4 / (np.sqrt(3) * 2.46**2), rel=0.03)


def test_tilt_bicrystal_refuses_no_boundary():
    with pytest.raises(ValueError, match="no boundary"):
        tilt_bicrystal((2, 2))


def test_fold_periodic_is_isometric_with_the_kink():
    st = tilt_bicrystal((2, 1), width_A=60.0, min_length_A=20.0)
    f = fold_periodic(st, 10.0)
    W = st.info["cell_A"][0]
    assert f.info["cell_A"][0] == pytest.approx(W * np.cos(np.radians(5.0)))
    # bonds keep their 3D lengths (in-grain) and the grains meet at 10°
    xb = f.info["boundary_x"]
    left = (f.positions[:, 0] < xb - 3) & (f.positions[:, 0] > xb - 12)
    right = (f.positions[:, 0] > xb + 3) & (f.positions[:, 0] < xb + 12)
    sl = np.polyfit(f.positions[left, 0], f.positions[left, 2], 1)[0]
    sr = np.polyfit(f.positions[right, 0], f.positions[right, 2], 1)[0]
    assert np.degrees(np.arctan(sl) - np.arctan(sr)) == pytest.approx(10.0, abs=1e-6)
    d, _ = cKDTree(f.positions[left | right]).query(f.positions[left | right], 2)
    assert np.median(d[:, 1]) == pytest.approx(CC_BOND, abs=1e-9)


def test_addimer_vacancy_flower_topology():
    g = graphene_cell((30.0, 30.0))
    n = len(g)
    ad = add_dimer(g)
    assert len(ad) == n + 2
    assert rings_in_cell(ad) == {5: 2, 6: n // 2 - 3, 7: 2}      # I2(7557): 3 hexagons → 4 rings
    vac = add_vacancy(g)
    assert len(vac) == n - 1
    assert rings_in_cell(vac) == {6: n // 2 - 3, 12: 1}          # unrelaxed: three hexagons open
    fl = add_flower(g)
    assert len(fl) == n
    assert rings_in_cell(fl) == {5: 6, 6: n // 2 - 12, 7: 6}     # six 5–7 pairs around a hexagon


# --- the relaxed structures kept for the tests (tests/data, see its README) ------------------

DATA = __import__("pathlib").Path(__file__).resolve().parent / "data"


def read_data(name):
    path = DATA / f"{name}.extxyz"
    if not path.exists():
        pytest.skip(f"{path.name} not in tests/data (make it with "
                    "validation/make_relaxed_structures.py testdata)")
    from ase.io import read

    return read(path)


def inner_rings(a, margin=5.0):
    xy = a.positions[:, :2]
    lo, hi = xy.min(axis=0) + margin, xy.max(axis=0) - margin
    net = bond_network(xy)
    c = net.ring_centres
    keep = np.all((c > lo) & (c < hi), axis=1)
    return net, dict(zip(*[v.tolist() for v in np.unique(net.ring_sizes[keep],
                                                           return_counts=True)]))


@pytest.mark.parametrize("name", ["gb_21.8_sharp_crop", "gb_21.8_annealed_crop",
                                  "gb_13.2_annealed_crop", "addimer_crop", "vacancy_crop",
                                  "flower_crop"])
def test_relaxed_test_data_is_relaxed_graphene(name):
    a = read_data(name)
    assert (DATA / f"{name}.extxyz").stat().st_size < 60_000
    assert a.info["relax_fmax_eV_A"] <= 1e-3
    xy = a.positions[:, :2]
    assert np.all(np.ptp(xy, axis=0) > 38.0)                  # ≈ 40×40 Å
    d, _ = cKDTree(a.positions).query(a.positions, 2)
    assert 1.30 < d[:, 1].min() and d[:, 1].max() < 1.75      # C–C bonds, no overlaps
    _, rings = inner_rings(a)
    assert set(rings) - {6}, f"{name}: no defect ring inside the crop ({rings})"


def test_relaxed_flower_is_flat_and_vacancy_buckles():
    fl = read_data("flower_crop")
    _, rings = inner_rings(fl)
    assert rings.get(5) == 6 and rings.get(7) == 6
    assert np.ptp(fl.positions[:, 2]) < 0.1          # flat, as in the paper's minimisation
    vac = read_data("vacancy_crop")
    assert 0.3 < np.ptp(vac.positions[:, 2]) < 2.0


def test_relaxed_addimer_buckles():
    a = read_data("addimer_crop")
    _, rings = inner_rings(a)
    assert rings.get(5, 0) >= 2 and rings.get(7, 0) >= 2
    assert np.ptp(a.positions[:, 2]) > 1.5          # the inserted dimer rises out of the plane


@pytest.mark.parametrize("name", ["gb_21.8_sharp_crop", "gb_21.8_annealed_crop"])
def test_relaxed_boundary_crop_has_its_boundary_in_the_middle(name):
    a = read_data(name)
    net, _ = inner_rings(a)
    bad = [r for r in net.rings if len(r) != 6]
    x = np.array([a.positions[r, 0].mean() for r in bad])
    assert len(bad) >= 4
    assert np.all(np.abs(x - a.info["boundary_x"]) < 4.0)
