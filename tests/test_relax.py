"""LCBOP relaxation through LAMMPS (skipped where the ``relax`` extra is missing)."""

import sys

import numpy as np
import pytest
from scipy.spatial import cKDTree

from napari_grain3d.core import relax
from napari_grain3d.core.network import bond_network
from napari_grain3d.core.structures import (CC_BOND, Structure, add_stone_wales, add_vacancy,
                                            graphene_cell, periodic_images)

needs_lammps = pytest.mark.skipif(not relax.lammps_available(),
                                  reason="LAMMPS with pair_style lcbop not installed "
                                         "(pip install 'napari-grain3d[relax]')")


def periodic_bonds(st, cutoff=1.8):
    L = np.asarray(st.info["cell_A"])
    o = np.asarray(st.info.get("cell_origin_A", [0.0, 0.0]))
    xy = np.mod(st.positions[:, :2] - o, L)
    # 3D minimum-image bond lengths: z is not periodic (a box far larger than the sheet)
    p = np.c_[xy, st.positions[:, 2] - st.positions[:, 2].min()]
    tree = cKDTree(p, boxsize=np.r_[L, 1e6])
    pairs = tree.query_pairs(cutoff, output_type="ndarray")
    d = p[pairs[:, 0]] - p[pairs[:, 1]]
    d[:, :2] -= L * np.round(d[:, :2] / L)
    return pairs, np.linalg.norm(d, axis=1)


def rings_in_cell(st):
    L = np.asarray(st.info["cell_A"])
    o = np.asarray(st.info.get("cell_origin_A", [0.0, 0.0]))
    net = bond_network(periodic_images(st, 8.0).positions[:, :2])
    c = net.ring_centres
    inside = np.all((c - o >= 0) & (c - o < L), axis=1)
    u, k = np.unique(net.ring_sizes[inside], return_counts=True)
    return dict(zip(u.tolist(), k.tolist()))


def test_missing_lammps_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "lammps", None)      # import lammps now fails
    with pytest.raises(ImportError, match=r"napari-grain3d\[relax\]"):
        relax.relax_lcbop(graphene_cell((10.0, 10.0)), cell=(9.84, 12.78))


def test_bad_arguments_are_refused_before_lammps():
    g = graphene_cell((10.0, 10.0))
    with pytest.raises(ValueError, match="relax_cell"):
        relax.relax_lcbop(g, relax_cell="xy")                 # no cell
    with pytest.raises(ValueError, match="carbon"):
        relax.relax_lcbop(Structure(g.positions, 14), cell=g.info["cell_A"])


@needs_lammps
def test_pristine_cell_relaxes_to_lcbop_graphene():
    # LCBOP's graphene: a = 2.46 Å (bond 1.42 Å), cohesive energy 7.35 eV/atom
    # (Los & Fasolino 2003).  Start strained by 2 % so the cell has to move.
    g = graphene_cell((20.0, 20.0))
    L0 = np.asarray(g.info["cell_A"])
    g.positions[:, :2] *= 1.02
    r = relax.relax_lcbop(g, cell=L0 * 1.02, relax_cell="xy")
    Lx = r.info["cell_A"][0]
    a = Lx / round(L0[0] / 2.46)
    assert a == pytest.approx(2.46, abs=0.005)
    assert r.info["relax"]["energy_eV"] / len(r) == pytest.approx(-7.35, abs=0.01)
    assert r.info["relax"]["fmax_eV_A"] <= 1e-3
    assert max(abs(s) for s in r.info["relax"]["stress_N_m"]) < 0.01
    _, d = periodic_bonds(r)
    assert np.allclose(d, a / np.sqrt(3), atol=2e-3)


@pytest.mark.slow
@needs_lammps
def test_stone_wales_keeps_its_rings_and_bond_lengths():
    g = graphene_cell((20.0, 20.0))
    L = g.info["cell_A"]
    sw = add_stone_wales(g, centre=(L[0] / 2, L[1] / 2))
    sw.positions[:, 2] += np.random.default_rng(0).normal(0, 0.01, len(sw))
    r = relax.relax_lcbop(sw, cell=L, relax_cell="xy", fmax_eV_A=1e-3)
    assert r.info["relax"]["fmax_eV_A"] <= 1e-3 and r.info["relax"]["converged"]
    rings = rings_in_cell(r)
    assert rings.get(5) == 2 and rings.get(7) == 2 and set(rings) == {5, 6, 7}
    _, d = periodic_bonds(r)
    assert len(d) == 3 * len(r) // 2                       # every atom 3-bonded
    # SW bonds span ≈ 1.32 Å (the rotated bond) to ≈ 1.50 Å
    assert d.min() > 1.28 and d.min() < 1.40 and d.max() < 1.56


@needs_lammps
def test_vacancy_relaxes_and_held_atoms_stay():
    g = graphene_cell((20.0, 20.0))
    L = g.info["cell_A"]
    v = add_vacancy(g, centre=(L[0] / 2, L[1] / 2), seed=3)
    far = np.linalg.norm(v.positions[:, :2] - v.info["defect_centre"], axis=1) > 8.5
    r = relax.relax_lcbop(v, cell=L, fixed=far)
    assert np.allclose(r.positions[far], v.positions[far], rtol=0, atol=1e-9)   # to rounding
    assert r.info["relax"]["fmax_eV_A"] <= 1e-3
    moved = np.linalg.norm(r.positions[~far] - v.positions[~far], axis=1)
    assert moved.max() > 0.05                                # the vacancy's neighbours relax
    _, d = periodic_bonds(r)
    assert 1.30 < d.min() and d.max() < 1.8


@needs_lammps
def test_flake_without_cell():
    g = graphene_cell((16.0, 16.0))
    g.info.pop("cell_A")
    r = relax.relax_lcbop(g)
    assert "cell_A" not in r.info
    assert r.info["relax"]["fmax_eV_A"] <= 1e-3
    # free edges: the flake stays one sheet, its bonds in the C–C range; the
    # edges reconstruct, the inside keeps graphene's 1.42 Å bond
    d, _ = cKDTree(r.positions).query(r.positions, 4)
    assert 1.2 < d[:, 1].min() and d[:, 1].max() < 1.6
    xy = r.positions[:, :2]
    inner = np.all((xy > xy.min(axis=0) + 4.5) & (xy < xy.max(axis=0) - 4.5), axis=1)
    assert inner.sum() >= 6
    assert np.allclose(d[inner, 1:], CC_BOND, atol=0.02)
