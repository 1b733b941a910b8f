import numpy as np
import pytest

from napari_grain3d.core.network import bond_network
from napari_grain3d.core.structures import (CC_BOND, add_stone_wales, grain_boundary,
                                            graphene)


def interior(pos, margin=4.0):
    x, y = pos[:, 0], pos[:, 1]
    return (x > x.min() + margin) & (x < x.max() - margin) & (y > y.min() + margin) & (
        y < y.max() - margin)


def test_pristine_graphene_is_threefold_and_all_hexagons():
    g = graphene((30.0, 30.0), angle_deg=11.0)
    net = bond_network(g.positions)
    inner = interior(g.positions)
    assert np.all(net.coordination[inner] == 3)
    assert set(net.ring_size_counts()) == {6}
    # every interior atom sits in three hexagons
    sizes = net.atom_ring_sizes()
    assert all(sizes[i] == (6, 6, 6) for i in np.nonzero(inner)[0])
    lengths = np.linalg.norm(np.diff(net.bond_vectors(), axis=1)[:, 0], axis=1)
    assert np.allclose(lengths, CC_BOND, atol=1e-9)


def test_stone_wales_gives_two_pentagons_and_two_heptagons():
    net = bond_network(add_stone_wales(graphene((30.0, 30.0))).positions)
    counts = net.ring_size_counts()
    assert counts.get(5) == 2 and counts.get(7) == 2
    assert set(counts) == {5, 6, 7}
    bad = net.non_hexagonal()
    assert bad.sum() == 16      # the 55-77 core: 2×5 + 2×7 ring atoms, 16 distinct


def test_grain_boundary_rings_line_up_along_the_boundary():
    st = grain_boundary(21.8, size=(40.0, 40.0))
    net = bond_network(st.positions)
    c = net.ring_centres[net.ring_sizes != 6]
    assert len(c) > 5
    assert np.all(np.abs(c[:, 0] - st.info["boundary_x"]) < 3.0)


def test_rules_three_neighbours_no_three_rings_shorter_bonds_win():
    # an atom at a bond centre would make a 3-ring with the bond's atoms
    a, b = np.array([0.0, 0.0]), np.array([1.42, 0.0])
    c = np.array([0.71, 0.3])
    net = bond_network(np.array([a, b, c]))
    assert len(net.bonds) == 2 and net.rings == []
    # five atoms around a centre: only the three closest bond to it
    centre = np.zeros(2)
    ring = np.array([[1.3 + 0.1 * k, 0] for k in range(5)])
    ang = np.radians([0, 72, 144, 216, 288])
    pts = np.r_[[centre], np.c_[ring[:, 0] * np.cos(ang), ring[:, 0] * np.sin(ang)]]
    net = bond_network(pts, max_bond_A=2.0)
    nb0 = sorted(int(j) for i, j in net.bonds if i == 0)
    assert net.coordination[0] == 3 and nb0 == [1, 2, 3]


def test_networkx_graph_has_positions_and_ring_sizes():
    g = graphene((15.0, 15.0))
    net = bond_network(g.positions)
    G = net.to_networkx()
    assert G.number_of_nodes() == len(g) and G.number_of_edges() == len(net.bonds)
    n = next(iter(G.nodes))
    assert len(G.nodes[n]["pos"]) == 3 and "ring_sizes" in G.nodes[n]
    assert all(abs(d["length"] - CC_BOND) < 1e-9 for *_, d in G.edges(data=True))


@pytest.mark.parametrize("bad, msg", [
    (np.zeros((4, 4)), "shape"),
    (np.array([[0.0, 0.0], [np.nan, 1.0]]), "NaN"),
])
def test_bad_positions_are_clear_errors(bad, msg):
    with pytest.raises(ValueError, match=msg):
        bond_network(bad)
