"""Grain-boundary analysis against the known structures of ``structures.py``."""

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.special import erf

from napari_grain3d.core.analysis import BoundaryReport, analyze_boundary
from napari_grain3d.core.network import bond_network
from napari_grain3d.core.structures import (
    add_bump,
    add_kink,
    add_stone_wales,
    grain_boundary,
    graphene,
    misorientation_of,
)

THETAS = [5.0, misorientation_of(7, 1), misorientation_of(2, 1), 27.8]   # 13.17°, 21.79°


@pytest.mark.parametrize("theta", THETAS)
def test_flat_boundary_misorientation_and_line(theta):
    st = grain_boundary(theta)
    r = analyze_boundary(st.positions)
    assert r.theta_deg == pytest.approx(theta, abs=0.3)
    assert r.kink_angle_deg < 0.5
    assert r.sigma_z_A == 0.0 and r.delta_z_A == 0.0
    # the line is x = boundary_x, along +y; grain 0 is the left one (+θ/2)
    assert r.boundary_point_A[0] == pytest.approx(st.info["boundary_x"], abs=1.0)
    assert abs(r.boundary_direction[0]) < 0.05 and r.boundary_direction[1] > 0
    assert r.grain_orientation_deg == pytest.approx([theta / 2, -theta / 2], abs=0.3)
    x = st.positions[:, 0] - st.info["boundary_x"]
    lab = r.grain_labels      # −1 also marks edge atoms that are in no hexagon
    assert np.all(lab[x < -3] != 1) and np.all(lab[x > 3] != 0)
    assert np.mean(lab[x < -3] == 0) > 0.9 and np.mean(lab[x > 3] == 1) > 0.9


def test_rotated_and_tilted_boundary():
    """Rotating the sample in-plane turns the line; tilting it rigidly changes
    neither θ nor α (the grains are unfolded into their own plane)."""
    st = grain_boundary(lattice_vector=(2, 1))
    theta = st.info["theta_deg"]
    rot = Rotation.from_euler("z", 30, degrees=True)
    r = analyze_boundary(rot.apply(st.positions))
    assert r.theta_deg == pytest.approx(theta, abs=0.3)
    assert np.allclose(np.abs(r.boundary_direction), [0.5, math.sqrt(3) / 2], atol=0.02)
    tilt = Rotation.from_rotvec(math.radians(30) * np.array([1.0, 0, 0]))
    r = analyze_boundary(tilt.apply(st.positions - [40, 40, 0]))
    assert r.theta_deg == pytest.approx(theta, abs=0.01)
    assert r.kink_angle_deg < 0.01


@pytest.mark.parametrize("kink", [5.0, 10.0, 20.0])
def test_kink_angle_and_unfolded_misorientation(kink):
    theta = misorientation_of(7, 1)
    st = add_kink(grain_boundary(theta), kink)
    r = analyze_boundary(st.positions)
    assert r.kink_angle_deg == pytest.approx(kink, abs=0.3)
    assert r.theta_deg == pytest.approx(theta, abs=0.3)
    noisy = st.positions.copy()
    noisy[:, 2] += np.random.default_rng(0).normal(0.0, 0.2, len(noisy))
    r = analyze_boundary(noisy)
    assert r.kink_angle_deg == pytest.approx(kink, abs=1.0)
    assert r.theta_deg == pytest.approx(theta, abs=0.3)


def test_xy_noise_keeps_the_boundary_and_finds_none_in_pristine_graphene():
    rng = np.random.default_rng(1)
    st = grain_boundary(misorientation_of(7, 1))
    st.positions[:, :2] += rng.normal(0.0, 0.05, (len(st), 2))
    assert analyze_boundary(st.positions).theta_deg == pytest.approx(
        st.info["theta_deg"], abs=0.3)
    g = graphene((80.0, 80.0))
    g.positions[:, :2] += rng.normal(0.0, 0.1, (len(g), 2))
    assert analyze_boundary(g.positions).theta_deg is None


def _band_mean_bump(h, w, centre, xb, band, y):
    """The bump's mean height over |x − xb| ≤ band at each y (exact integral)."""
    s = math.sqrt(2) * w
    fx = (erf((xb + band - centre[0]) / s) - erf((xb - band - centre[0]) / s)) \
        * math.sqrt(math.pi) * s / 2 / (2 * band)
    return h * fx * np.exp(-(y - centre[1]) ** 2 / (2 * w**2))


@pytest.mark.parametrize("centre_y", [40.0, 25.0])
def test_bump_corrugation_along_the_boundary(centre_y):
    gb = grain_boundary(misorientation_of(2, 1))
    xb, h, w, band = gb.info["boundary_x"], 2.0, 10.0, 10.0
    st = add_bump(gb, h, w, centre=(xb, centre_y))
    r = analyze_boundary(st.positions, band_A=band)
    y = np.linspace(gb.positions[:, 1].min(), gb.positions[:, 1].max(), 2001)
    truth = np.ptp(_band_mean_bump(h, w, (xb, centre_y), xb, band, y))
    assert r.delta_z_A == pytest.approx(truth, abs=0.05 * h)
    assert r.delta_z_raw_A == pytest.approx(h, abs=0.05 * h)   # the band holds the top
    assert r.theta_deg == pytest.approx(gb.info["theta_deg"], abs=0.3)


def test_pristine_bump_has_no_boundary():
    g = graphene((80.0, 80.0))
    h, w, c = 2.0, 10.0, np.array([40.0, 40.0])
    st = add_bump(g, h, w, centre=c)
    r = analyze_boundary(st.positions)
    assert r.theta_deg is None and r.kink_angle_deg is None and not r.has_boundary
    truth_z = h * np.exp(-np.sum((g.positions[:, :2] - c) ** 2, axis=1) / (2 * w**2))
    assert r.sigma_z_A == pytest.approx(np.std(truth_z), rel=1e-9)
    assert r.delta_z_A is None and r.boundary_point_A is None
    assert len(r.plane_normals) == 1 and set(np.unique(r.grain_labels)) == {-1, 0}


def test_stone_wales_is_not_a_boundary():
    st = add_stone_wales(graphene((80.0, 80.0), angle_deg=7.0))
    net = bond_network(st.positions)
    r = analyze_boundary(st.positions, net)
    assert r.theta_deg is None and r.kink_angle_deg is None
    assert r.sigma_z_A == 0.0
    assert net.ring_size_counts()[5] == 2 and net.ring_size_counts()[7] == 2
    assert np.all(r.grain_labels[net.non_hexagonal()] == -1)
    assert r.grain_orientation_deg == pytest.approx([7.0], abs=0.01)


def test_report_to_dict_is_json():
    r = analyze_boundary(add_kink(grain_boundary(13.2), 10.0).positions)
    assert isinstance(r, BoundaryReport)
    d = json.loads(json.dumps(r.to_dict()))
    assert d["theta_deg"] == pytest.approx(r.theta_deg)
    assert len(d["grain_labels"]) == r.n_atoms and len(d["plane_normals"]) == 2
    assert set(d["profile_along"]) >= {"coord_A", "z_A", "bin_centre_A", "bin_mean_z_A"}
    d = json.loads(json.dumps(analyze_boundary(graphene((30.0, 30.0)).positions).to_dict()))
    assert d["theta_deg"] is None and d["boundary_direction"] is None


@pytest.mark.parametrize("bad, match", [
    (np.zeros((10, 2)), r"\(N, 3\)"),
    (np.zeros(9), r"\(N, 3\)"),
    (np.zeros((0, 3)), "empty"),
    (np.array([[0.0, 0, 0], [1.4, 0, np.nan]]), "NaN.*drop"),
])
def test_bad_input_says_what_to_do(bad, match):
    with pytest.raises(ValueError, match=match):
        analyze_boundary(bad)


def test_mismatched_network_and_parameters():
    st = graphene((20.0, 20.0))
    with pytest.raises(ValueError, match="bond_network"):
        analyze_boundary(st.positions, bond_network(st.positions[:-1]))
    with pytest.raises(ValueError, match="band_A"):
        analyze_boundary(st.positions, band_A=0)


def test_kink_angle_uncertainty_matches_its_scatter():
    """α of a 6° kink under 0.12 Å height noise: its reported standard deviation
    is the scatter over noise draws, and weighting by σz beats equal weights
    when some atoms are far noisier than the rest."""
    st = add_kink(grain_boundary(misorientation_of(7, 1), size=(40.0, 40.0)), 6.0)
    rng = np.random.default_rng(5)
    n = len(st.positions)
    sz = np.full(n, 0.12)
    sz[rng.random(n) < 0.2] = 0.6            # a fifth of the atoms seen badly
    al_w, al_u, sd_w = [], [], []
    for _ in range(25):
        p = st.positions + np.c_[rng.normal(0, 0.04, (n, 2)), rng.normal(0, sz)]
        rw = analyze_boundary(p, sigma_z_A=sz)
        al_w.append(rw.kink_angle_deg)
        sd_w.append(rw.kink_angle_sd_deg)
        al_u.append(analyze_boundary(p).kink_angle_deg)
    al_w, al_u = np.array(al_w), np.array(al_u)
    emp = np.std(al_w)
    assert 0.6 * emp <= np.mean(sd_w) <= 1.6 * emp
    assert abs(al_w.mean() - 6.0) < 3 * emp / np.sqrt(len(al_w)) + 0.2
    assert np.sqrt(np.mean((al_w - 6.0) ** 2)) < np.sqrt(np.mean((al_u - 6.0) ** 2))
    assert rw.params["plane_weights"] == "1/sigma_z^2"
    # without σz: the scatter about each plane stands in (0 for exact positions)
    assert analyze_boundary(st.positions).kink_angle_sd_deg < 0.05


def test_theta_and_corrugation_uncertainties_match_their_scatter():
    """θ, Δz and σz of a rippled, kinked boundary under position noise: the
    standard deviations analyze_model draws from the atoms' σ are the scatter
    of the measured values over noise draws."""
    from types import SimpleNamespace

    from napari_grain3d.core.analysis import analyze_model

    st = add_kink(grain_boundary(misorientation_of(7, 1), size=(40.0, 40.0)), 6.0)
    pos0 = st.positions.copy()
    pos0[:, 2] += 0.4 * np.sin(2 * np.pi * pos0[:, 1] / 17.0)     # ripples along the line
    n = len(pos0)
    sig = np.c_[np.full((n, 2), 0.04), np.full(n, 0.15)]
    rng = np.random.default_rng(11)
    got = {k: [] for k in ("theta_deg", "delta_z_A", "sigma_z_A")}
    sds = {k: [] for k in got}
    for i in range(25):
        m = SimpleNamespace(positions=pos0 + rng.normal(size=pos0.shape) * sig, uncertainties=sig)
        r = analyze_model(m, draws=30, seed=i)
        for k in got:
            got[k].append(getattr(r, k))
            sds[k].append(getattr(r, k.replace("_deg", "_sd_deg").replace("_A", "_sd_A")))
    for k in got:
        emp = np.std(got[k], ddof=1)
        assert 0.6 * emp <= np.mean(sds[k]) <= 1.6 * emp, (k, emp, np.mean(sds[k]))
    assert r.params["uncertainty"]["draws"] == 30
    # noise inflates σz by its own variance; the corrected σz takes it out
    true_sz = analyze_boundary(pos0).sigma_z_A
    corr = []
    for i in range(10):
        m = SimpleNamespace(positions=pos0 + rng.normal(size=pos0.shape) * sig, uncertainties=sig)
        corr.append(analyze_model(m, draws=0).sigma_z_corrected_A)
    assert np.mean(got["sigma_z_A"]) - true_sz > 3 * np.std(got["sigma_z_A"]) / np.sqrt(25)
    assert abs(np.mean(corr) - true_sz) < 3 * np.std(corr, ddof=1) / np.sqrt(10) + 0.003
    assert abs(r.params["uncertainty"]["rms_sigma_z_A"] - 0.15) < 1e-9
    # without uncertainties there is nothing to draw from
    bare = analyze_model(SimpleNamespace(positions=pos0, uncertainties=None))
    assert bare.theta_sd_deg is None and bare.delta_z_sd_A is None and bare.sigma_z_sd_A is None
    with pytest.raises(ValueError, match="draws must be a whole number"):
        analyze_model(m, draws=-1)


def test_kink_uncertainty_needs_one_sigma_per_atom():
    st = grain_boundary(21.8, size=(30.0, 30.0))
    with pytest.raises(ValueError, match="one finite positive height uncertainty"):
        analyze_boundary(st.positions, sigma_z_A=np.ones(3))


def test_without_a_boundary_the_report_says_what_was_looked_for_and_missing():
    """Issue 23: no θ is never silent: the report names what was looked for
    (two lattice orientations) and what was missing."""
    rng = np.random.default_rng(4)
    g = graphene((60.0, 60.0), angle_deg=5.0)
    g.positions[:, :2] += rng.normal(0.0, 0.05, (len(g), 2))
    why = analyze_boundary(g.positions).params["no_boundary_because"]
    assert "two lattice orientations" in why and "connected patch" in why
    # too few atoms in hexagons for any lattice
    why = analyze_boundary(g.positions[:5]).params["no_boundary_because"]
    assert "only" in why and "of 5 atoms" in why
    # a boundary: θ, and no such entry
    st = grain_boundary(misorientation_of(7, 1))
    r = analyze_boundary(st.positions)
    assert r.theta_deg is not None and "no_boundary_because" not in r.params
    # the model's report carries it to report.json
    assert "no_boundary_because" in json.dumps(analyze_boundary(g.positions).to_dict())
