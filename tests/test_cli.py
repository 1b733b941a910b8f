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


def test_demo_runs_and_scores_itself(tmp_path):
    rc = main(["demo", "-o", str(tmp_path), "-q"])
    assert rc == 0
    info = json.loads((tmp_path / "fit.json").read_text())
    assert info["against_truth"]["recall"] >= 0.995
    assert info["against_truth"]["precision"] >= 0.995
    assert (tmp_path / "fit2d.png").stat().st_size > 10_000
    assert (tmp_path / "atoms.csv").exists()
