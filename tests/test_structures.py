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
