"""``grain3d relax``: a model embedded in a pristine supercell, relaxed with LCBOP
and compared (issue 11, part 1).  The LAMMPS runs are skipped where the
``relax`` extra is missing; the embedding's geometry is tested everywhere."""

import json
from pathlib import Path

import numpy as np
import pytest
from ase.io import read
from scipy.spatial import cKDTree

from napari_grain3d.cli import main
from napari_grain3d.core import relax
from napari_grain3d.core.embedding import embed_model
from napari_grain3d.core.network import bond_network
from napari_grain3d.core.relax_model import parse_supercell_nm

DATA = Path(__file__).parent / "data"
needs_lammps = pytest.mark.skipif(not relax.lammps_available(),
                                  reason="LAMMPS with pair_style lcbop not installed "
                                         "(pip install 'napari-grain3d[relax]')")


def addimer(rot_deg=17.0, shift=(5.0, -3.0, 2.0)):
    """The LCBOP-relaxed ad-dimer crop, turned and moved as a model might be."""
    p = read(DATA / "addimer_crop.extxyz").get_positions()
    t = np.radians(rot_deg)
    R = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
    return (p - p.mean(axis=0)) @ R.T + shift


def test_embedding_puts_the_model_on_the_sheet_and_back_exactly():
    q = addimer()
    e = embed_model(q, (9.0, 9.0))
    # the lattice found is the one the model was turned to (60°-periodic)
    assert ((e.info["lattice_angle_deg"] - 17.0 + 30) % 60 - 30) == pytest.approx(0, abs=0.3)
    assert e.info["n_grains"] == 1 and "warning" not in e.info
    assert e.info["site_misfit_median_A"] < 0.1           # the grain sits on the sheet's sites
    back = e.to_model(e.structure.positions[:e.n_model])
    assert np.allclose(back, q, atol=1e-9)
    p = e.structure.positions
    d, _ = cKDTree(p).query(p, 2)
    assert d[:, 1].min() > 1.25                           # nothing crowded at the seam
    # no gap at the seam: away from the cell's border every atom has 3 bonds
    cn = bond_network(p).coordination
    L = np.asarray(e.cell_A)
    inner = np.all((p[:, :2] > 3) & (p[:, :2] < L - 3), axis=1)
    assert np.all(cn[inner] == 3)


def test_embedding_refuses_what_it_cannot_do():
    q = addimer()
    with pytest.raises(ValueError, match="larger supercell"):
        embed_model(q, (5.0, 5.0))
    bad = q.copy()
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        embed_model(bad, (9.0, 9.0))
    with pytest.raises(ValueError, match="hexagons"):
        embed_model(np.random.default_rng(0).uniform(0, 30, (200, 3)), (9.0, 9.0))
    assert parse_supercell_nm("72x62") == (72.0, 62.0)
    assert parse_supercell_nm("20 × 18.5") == (20.0, 18.5)
    with pytest.raises(ValueError, match="WIDTHxHEIGHT"):
        parse_supercell_nm("72")


def test_relax_without_lammps_names_the_extra(tmp_path, monkeypatch, capsys):
    from ase import Atoms

    Atoms(numbers=[6] * len(addimer()), positions=addimer()).write(tmp_path / "m.extxyz")
    monkeypatch.setattr(relax, "lammps_available", lambda: False)
    rc = main(["relax", str(tmp_path / "m.extxyz"), "-o", str(tmp_path / "out")])
    assert rc == 2
    assert "napari-grain3d[relax]" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@needs_lammps
def test_lcbop_lattice_constant_is_the_one_the_sheet_is_built_at():
    from napari_grain3d.core.structures import graphene_cell

    g = graphene_cell((20.0, 20.0), lattice_A=relax.LCBOP_LATTICE_A)
    r = relax.relax_lcbop(g, cell=g.info["cell_A"], relax_cell="xy", stress_tol_N_m=1e-3)
    L0, L = np.asarray(g.info["cell_A"]), np.asarray(r.info["cell_A"])
    assert np.allclose(L / L0, 1.0, atol=2e-5)


@pytest.mark.slow
@needs_lammps
def test_relax_recovers_the_relaxed_ad_dimer_from_a_noisy_model(tmp_path):
    """A noisy copy of an LCBOP-relaxed ad-dimer (σ known), relaxed in a
    pristine supercell: around the defect the deviations are the noise (mean
    |Δz| as σz √(2/π) says), and the two ad-atoms are the atoms furthest from
    the plane.  Farther out the sheet relaxes to other gentle ripples than in
    the cell it was made in, whatever the noise: the relaxed noisy copy is the
    relaxed truth."""
    from ase import Atoms

    truth = addimer(rot_deg=0.0, shift=(0.0, 0.0, 0.0))
    rng = np.random.default_rng(3)
    sig = np.tile([0.03, 0.03, 0.10], (len(truth), 1))
    model = truth + rng.normal(0, 1, truth.shape) * sig
    a = Atoms(numbers=[6] * len(model), positions=model)
    a.new_array("sigma_xyz", sig)
    a.write(tmp_path / "model.extxyz")
    out = tmp_path / "out"
    rc = main(["relax", str(tmp_path / "model.extxyz"), "-o", str(out), "--supercell-nm", "8x8",
               "--np", "2", "-q"])
    assert rc == 0
    rep = json.loads((out / "relax.json").read_text())
    s = rep["summary"]
    assert rep["relax"]["converged"] and rep["relax"]["fmax_eV_A"] <= 1e-3
    assert rep["relax"]["n_ranks"] == 2
    # the relaxed model is the truth again, to within what a different far field moves
    rel = read(out / "relaxed.extxyz").get_positions()
    assert len(rel) == len(model)
    near = s["defect_region"]
    assert near["n_atoms"] > 30
    assert 0.7 < near["mean_abs_dz_over_expected"] < 1.3
    top_truth = set(np.argsort(-np.abs(truth[:, 2] - np.median(truth[:, 2])))[:2].tolist())
    assert top_truth == set(s["furthest_from_plane_relaxed"][:2])
    dev = np.genfromtxt(out / "deviations.csv", delimiter=",", names=True)
    assert np.allclose(dev["dz_A"], dev["z_A"] - dev["z_relaxed_A"], atol=2e-4)
    assert (out / "relax.png").stat().st_size > 20_000
