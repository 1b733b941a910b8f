"""The ``grain3d`` command line: fixed contract, outputs, errors."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest
import tifffile

from conftest import P_SMALL, small_view
from napari_grain3d.cli import main


@pytest.fixture(scope="module")
def image_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    sv = small_view(n_px=80, seed=11)
    np.save(d / "img.npy", sv.view.image)
    tifffile.imwrite(d / "img.tif", sv.view.image.astype(np.float32))
    mask = np.zeros(sv.view.shape, bool)
    mask[:10] = True
    np.save(d / "mask.npy", mask)
    return d, sv


def read_atoms(path):
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    return rows


def test_fit2d_writes_atoms_and_fit_json(image_files, capsys):
    d, sv = image_files
    out = d / "out"
    rc = main(["fit2d", str(d / "img.npy"), "--pixel-size", str(P_SMALL), "--seed", "4",
               "-o", str(out), "-q"])
    assert rc == 0
    rows = read_atoms(out / "atoms.csv")
    assert {"x_A", "y_A", "intensity", "sigma_x_A", "sigma_y_A"} <= set(rows[0])
    xy = np.array([[float(r["x_A"]), float(r["y_A"])] for r in rows])
    # x = column × P, y = row × P: fitted atoms sit on true atoms
    inside = np.array([r["in_field"] == "1" for r in rows])
    d_min = np.min(np.hypot(*(xy[inside, None, :] - sv.truth_A[None]).transpose(2, 0, 1)), axis=1)
    assert np.median(d_min) < 0.1
    info = json.loads((out / "fit.json").read_text())
    for key in ("aberrations_A_deg", "residual", "n_atoms", "runtime_s", "parameters"):
        assert key in info
    assert info["n_atoms"] == len(rows)
    assert info["parameters"]["seed"] == 4 and info["pixel_size_A"] == P_SMALL
    assert not list(out.glob(".*.tmp"))
    # the dose it was taken at and the limit that gives, in fit.json and on the line
    dose = info["parameters"]["dose"]
    line = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("dose:")][0]
    assert f"{dose['median_position_sd_A']:.3f} Å" in line and "SNR" in line


def test_fit2d_tiff_and_mask(image_files):
    d, sv = image_files
    out = d / "out_tif"
    rc = main(["fit2d", str(d / "img.tif"), "--pixel-size", str(P_SMALL), "--mask",
               str(d / "mask.npy"), "-o", str(out), "-q"])
    assert rc == 0
    info = json.loads((out / "fit.json").read_text())
    assert info["parameters"]["n_valid_pixels"] == 80 * 70


@pytest.mark.parametrize("args,msg", [
    (["--pixel-size", "0"], "pixel size"),
    (["--pixel-size", "2.0"], "too coarse"),
    (["--pixel-size", "0.15", "--mask", "MISSING.npy"], "no such image file"),
])
def test_bad_input_is_a_clear_error_and_writes_nothing(image_files, capsys, args, msg):
    d, _ = image_files
    out = d / "never"
    rc = main(["fit2d", str(d / "img.npy"), *args, "-o", str(out)])
    assert rc == 2
    assert msg in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())


def test_console_script_is_installed():
    r = subprocess.run([sys.executable, "-m", "napari_grain3d.cli", "--help"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "fit2d" in r.stdout


@pytest.mark.slow
def test_demo_runs_the_whole_pipeline_and_scores_itself(tmp_path):
    rc = main(["demo", "-o", str(tmp_path), "-q"])
    assert rc == 0
    truth = json.loads((tmp_path / "against_truth.json").read_text())
    assert truth["fit2d_view1"]["recall"] >= 0.995 and truth["fit2d_view2"]["recall"] >= 0.99
    assert truth["deviation_3d"]["mean_in_plane_A"] < 0.066
    assert truth["deviation_3d"]["mean_out_of_plane_A"] < 0.23
    rep = json.loads((tmp_path / "report.json").read_text())
    assert abs(rep["theta_deg"] - truth["sample"]["theta_deg"]) < 0.5
    assert abs(rep["kink_angle_deg"] - truth["sample"]["kink_deg"]) < 1.0
    # against the model's own atoms at their true positions the report's ± hold
    ref = truth["true_atoms_of_the_model"]
    assert abs(rep["theta_deg"] - ref["theta_deg"]) < 4 * rep["theta_sd_deg"] + 0.02
    assert abs(rep["kink_angle_deg"] - ref["kink_angle_deg"]) < 4 * rep["kink_angle_sd_deg"] + 0.05
    assert abs(rep["delta_z_A"] - ref["delta_z_A"]) < 4 * rep["delta_z_sd_A"] + 0.02
    for f in ("fit2d.png", "reconstruction.png"):
        assert (tmp_path / f).stat().st_size > 10_000
    for f in ("model.extxyz", "atoms_view1.csv", "atoms_view2.csv"):
        assert (tmp_path / f).exists()


@pytest.fixture(scope="module")
def pair_files(tmp_path_factory):
    from napari_grain3d.core.samples import sample_pair

    d = tmp_path_factory.mktemp("pair")
    pair = sample_pair(size_px=192, fov_A=30.0)
    img2 = pair.view2.view.image.copy()
    img2[:6] = np.nan                              # NaN rows count as masked
    np.save(d / "v1.npy", pair.view1.view.image)
    np.save(d / "v2.npy", img2)
    return d, pair


def test_reconstruct_writes_model_csvs_and_report(pair_files, tmp_path):
    from ase.io import read

    d, pair = pair_files
    P = pair.view1.view.pixel_size
    rc = main(["reconstruct", str(d / "v1.npy"), str(d / "v2.npy"), "--pixel-size", str(P),
               "--tilt1", "0", "--tilt2", "20", "--tilt-axis", str(pair.axis_deg),
               "--seed", "1", "-o", str(tmp_path), "-q"])
    assert rc == 0
    rep = json.loads((tmp_path / "report.json").read_text())
    for k in ("theta_deg", "kink_angle_deg", "delta_z_A", "sigma_z_A", "n_atoms",
              "matched_fraction", "tilt2_deg", "tilt_axis_deg", "residuals", "runtime_s",
              "params"):
        assert k in rep
    atoms = read(tmp_path / "model.extxyz")
    assert len(atoms) == rep["n_atoms"] > 100
    assert atoms.arrays["sigma_xyz"].shape == (len(atoms), 3)
    # B1 = 0: an atom's x, y are where it sits in view 1
    v1 = np.genfromtxt(tmp_path / "atoms_view1.csv", delimiter=",", names=True)
    k = v1["model_index"].astype(int)
    inm = k >= 0
    assert inm.sum() == len(atoms)
    xy = atoms.get_positions()[k[inm], :2]
    assert np.allclose(xy, np.c_[v1["x_A"][inm], v1["y_A"][inm]], atol=0.2)
    assert abs(rep["theta_deg"] - pair.structure.info["theta_deg"]) < 1.0
    assert rep["views"][1]["n_masked_pixels"] >= 6 * 192
    # a real 0°/20° pair: the lattices and the slope agree with the stated tilts
    assert rep["params"]["reconstruct"]["tilt_check"]["consistent"] is True
    assert not [w for w in rep["warnings"] if "mislabelled" in w], rep["warnings"]


def test_reconstruct_warns_when_both_views_have_one_tilt(tmp_path, capsys):
    """Issue 27: two exposures at 0° given as 0° and 20° are not taken silently."""
    from napari_grain3d.core.samples import sample_pair

    pair = sample_pair(size_px=128, fov_A=20.0, tilt2_deg=0.0)
    for k, sv in ((1, pair.view1), (2, pair.view2)):
        np.save(tmp_path / f"v{k}.npy", sv.view.image)
    out = tmp_path / "out"
    rc = main(["reconstruct", str(tmp_path / "v1.npy"), str(tmp_path / "v2.npy"),
               "--pixel-size", str(pair.view1.view.pixel_size), "--tilt1", "0", "--tilt2",
               "20", "--tilt-axis", str(pair.axis_deg), "-o", str(out), "-q",
               "--no-fit-aberrations", "--C10", "-10", "--source-sigma", "0.35"])
    assert rc == 0
    err = capsys.readouterr().err
    rep = json.loads((out / "report.json").read_text())
    tc = rep["params"]["reconstruct"]["tilt_check"]
    assert tc["consistent"] is False and tc["slope_across_axis_deg"] < -5.0
    said = [w for w in rep["warnings"] if "mislabelled" in w]
    assert len(said) == 2 and all(f"warning: {w}" in err for w in said)
    assert "20°" in said[0] and "sloped" in said[0]


@pytest.mark.parametrize("extra, msg", [
    (["--tilt2", "0"], "parallax"),
    (["--tilt2", "20", "--pixel-size", "0"], "pixel"),
])
def test_reconstruct_bad_input_is_a_clear_error(pair_files, tmp_path, capsys, extra, msg):
    d, pair = pair_files
    args = ["reconstruct", str(d / "v1.npy"), str(d / "v2.npy"), "--pixel-size", "0.15625",
            "--tilt1", "0", "--tilt-axis", "80", "-o", str(tmp_path / "out"), "-q"]
    rc = main(args + extra)
    assert rc == 2
    assert msg in capsys.readouterr().err.lower()
    assert not (tmp_path / "out" / "report.json").exists()


def test_fit2d_prepares_by_itself_and_says_so(image_files, capsys):
    """A 5 % wrong nominal pixel size is measured on the lattice, used, printed and
    recorded with the given one; the (empty) auto mask is written next to the atoms."""
    d, sv = image_files
    out = d / "out_prep"
    rc = main(["fit2d", str(d / "img.npy"), "--pixel-size", str(1.05 * P_SMALL), "-o",
               str(out), "-q"])
    assert rc == 0
    err = capsys.readouterr().err
    assert "pixel size" in err and "mask auto" in err and "noise model poisson" in err
    info = json.loads((out / "fit.json").read_text())
    prep = info["preparation"]
    assert prep["pixel_size"]["given_A"] == 1.05 * P_SMALL
    assert prep["pixel_size"]["from"] == "lattice"
    assert abs(info["pixel_size_A"] / P_SMALL - 1) < 0.005
    assert f"{info['pixel_size_A']:.5f}" in err and f"{1.05 * P_SMALL:.5f}" in err
    assert prep["mask"]["source"] == "auto" and prep["mask"]["masked_fraction"] == 0.0
    assert prep["background"]["high_pass_A"] is None and info["noise_model"] == "poisson"
    mask = np.load(out / "mask.npy")
    assert mask.shape == sv.view.shape and not mask.any()


@pytest.mark.slow
def test_api_and_cli_defaults_give_the_same_model(tmp_path):
    """Issue 25: ``reconstruct_pair`` with its defaults is ``grain3d reconstruct``
    with its defaults (the defaults live in the settings' dataclasses)."""
    from ase.io import read

    from napari_grain3d.cli import build_parser
    from napari_grain3d.core.fit2d import FitSettings
    from napari_grain3d.core.pipeline import reconstruct_pair
    from napari_grain3d.core.reconstruct import ReconstructSettings
    from napari_grain3d.core.samples import sample_pair

    args = build_parser().parse_args(["reconstruct", "a", "b", "-o", "x"])
    fit, rec = FitSettings(), ReconstructSettings()
    assert args.C30 == fit.probe.aberrations.C30 == 1.0e4          # the sign of defocus
    assert (args.voltage, args.semiangle, args.C10, args.source_sigma) == (
        fit.probe.voltage_kv, fit.probe.semiangle_mrad, fit.probe.aberrations.C10,
        fit.probe.source_sigma_A)
    assert (args.init, args.noise, args.seed) == (fit.init, fit.noise, fit.seed)
    assert (args.tilt_gauge, args.tilt_accuracy, args.prior) == (
        rec.tilt_gauge, rec.tilt_accuracy_deg, rec.prior)
    pair = sample_pair(size_px=128, fov_A=20.0)
    for k, sv in ((1, pair.view1), (2, pair.view2)):
        np.save(tmp_path / f"v{k}.npy", sv.view.image)
    P = pair.view1.view.pixel_size
    out = tmp_path / "out"
    assert main(["reconstruct", str(tmp_path / "v1.npy"), str(tmp_path / "v2.npy"),
                 "--pixel-size", str(P), "--tilt1", "0", "--tilt2", str(pair.tilt2_deg),
                 "--tilt-axis", str(pair.axis_deg), "-o", str(out), "-q"]) == 0
    api = reconstruct_pair(pair.view1.view.image, pair.view2.view.image, P, 0.0,
                           pair.tilt2_deg, pair.axis_deg)
    atoms = read(out / "model.extxyz")
    rep = json.loads((out / "report.json").read_text())
    assert len(atoms) == api.model.n_atoms
    assert np.abs(atoms.get_positions() - api.model.positions).max() < 1e-3
    assert abs(rep["theta_deg"] - api.report.theta_deg) < 1e-3


@pytest.mark.slow
def test_compile_fills_the_kernel_cache_once(tmp_path):
    # issue 22: the kernels are compiled ahead (`grain3d compile`, run by the
    # install scripts), and a fit that would compile them says so first
    import os

    exe = [sys.executable, "-m", "napari_grain3d.cli"]
    cached = [sys.executable, "-c", "from napari_grain3d.core.precompile import "
              "kernels_cached; print(kernels_cached())"]

    def run(cmd, env=None):
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
        assert p.returncode == 0, p.stderr
        return p.stdout + p.stderr

    # an empty cache (a fresh install): not cached, and said before anything
    # else (here the image is missing: nothing compiles)
    empty = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    assert run(cached, empty).strip() == "False"
    p = subprocess.run(exe + ["fit2d", str(tmp_path / "missing.npy"), "--pixel-size", "0.16",
                              "-o", str(tmp_path / "no")], env=empty, capture_output=True,
                       text=True, timeout=900)
    assert p.returncode == 2 and "compiling the image kernels" in p.stderr.splitlines()[0]
    # the install's cache (scripts/test.sh compiled it; a minute here if not)
    out = run(exe + ["compile"])
    assert "could not be written" not in out
    assert run(cached).strip() == "True"
    assert "compiled already" in run(exe + ["compile"])
