"""Issue 25: every documented option of ``grain3d batch`` reaches the run, and
``--no-image-phase`` reconstructs (it once failed every pair with a KeyError).

The options are checked where the CLI hands them over (``run_batch``'s
arguments, captured), so that a new option without a test fails the coverage
test below; the pair runner is run for real without the image phase."""

import math

import numpy as np
import pytest

from napari_grain3d import cli
from napari_grain3d.core import batch
from napari_grain3d.core.batch import PairResult, PairSpec


def fit(kw):
    return kw["fit_settings"]


def rec(kw):
    return kw["settings"]


# option → (its arguments, what run_batch must then receive)
OPTIONS = {
    "--scheduler": (["--scheduler", "tcp://127.0.0.1:1"], lambda kw: kw["scheduler"] == "tcp://127.0.0.1:1"
                    and kw["threads_per_task"] == 1),
    "--workers": (["--workers", "3"], lambda kw: kw["n_workers"] == 3),
    "--threads-per-pair": (["--threads-per-pair", "2"], lambda kw: kw["threads_per_task"] == 2),
    "--seeds": (["--seeds", "3"], lambda kw: kw["seeds"] == 3),
    "--seed": (["--seed", "5"], lambda kw: kw["seed"] == 5 and fit(kw).seed == 5),
    "--init": (["--init", "empty"], lambda kw: fit(kw).init == "empty"),
    "--noise": (["--noise", "gaussian"], lambda kw: fit(kw).noise == "gaussian"),
    "--prior": (["--prior", "bending"], lambda kw: rec(kw).prior == "bending"),
    "--no-image-phase": (["--no-image-phase"], lambda kw: rec(kw).image_phase is False),
    "--tilt-gauge": (["--tilt-gauge", "level"], lambda kw: rec(kw).tilt_gauge == "level"),
    "--tilt-accuracy": (["--tilt-accuracy", "0.2"], lambda kw: rec(kw).tilt_accuracy_deg == 0.2),
    "--no-add-atoms": (["--no-add-atoms"], lambda kw: rec(kw).add_atoms is False),
    "--max-rotation": (["--max-rotation", "90"], lambda kw: rec(kw).max_rotation_deg == 90.0),
    "--max-mismatch": (["--max-mismatch", "0.4"], lambda kw: rec(kw).max_mismatch == 0.4),
    "--pixel-size-from": (["--pixel-size-from", "given"],
                          lambda kw: kw["pixel_size_from"] == "given"),
    "--high-pass": (["--high-pass", "1.5"], lambda kw: kw["background"] == 1.5),
    "--voltage": (["--voltage", "80"], lambda kw: fit(kw).probe.voltage_kv == 80.0),
    "--semiangle": (["--semiangle", "25"], lambda kw: fit(kw).probe.semiangle_mrad == 25.0),
    "--C30": (["--C30", "2e4"], lambda kw: fit(kw).probe.aberrations.C30 == 2e4),
    "--C10": (["--C10", "-20"], lambda kw: fit(kw).probe.aberrations.C10 == -20.0),
    "--source-sigma": (["--source-sigma", "0.4"], lambda kw: fit(kw).probe.source_sigma_A == 0.4),
    "--no-fit-aberrations": (["--no-fit-aberrations"],
                             lambda kw: fit(kw).fit_aberrations is False),
}
# options with no effect on the run itself (checked on what they print)
OUTPUT_ONLY = {"--quiet", "--verbose", "--output", "--help"}


def batch_options():
    sub = next(a for a in cli.build_parser()._actions if a.dest == "command")
    parser = sub.choices["batch"]
    return {max(a.option_strings, key=len) for a in parser._actions if a.option_strings}


def test_every_batch_option_is_tested_here():
    assert batch_options() == set(OPTIONS) | OUTPUT_ONLY


@pytest.fixture
def captured(tmp_path, monkeypatch):
    """Run ``grain3d batch`` with extra arguments; returns run_batch's keyword
    arguments (the run itself replaced: one 'task' event, no pair run)."""
    table = tmp_path / "t.csv"
    table.write_text("name,view1,view2,pixel_size,tilt1,tilt2,tilt_axis\n"
                     "one,a.npy,b.npy,0.16,0,20,15\n")
    calls = []

    def fake_run_batch(specs, out, **kw):
        calls.append(kw)
        kw["progress"]("task", PairResult("one", 0, True, runtime_s=1.0))
        return []

    monkeypatch.setattr(batch, "run_batch", fake_run_batch)

    def run(*extra):
        calls.clear()
        assert cli.main(["batch", str(table), "-o", str(tmp_path / "out"), *extra]) == 0
        return calls[-1]
    return run


@pytest.mark.parametrize("option", sorted(OPTIONS))
def test_batch_option_reaches_the_run(captured, option):
    args, check = OPTIONS[option]
    default = captured("-q")
    given = captured("-q", *args)
    assert check(given), given
    assert not check(default) or option == "--scheduler" and default["scheduler"] is None
    # a folder made with other options is not reused: the option is in the record
    if option not in ("--scheduler", "--workers", "--threads-per-pair"):
        assert given["options"] != default["options"]


def test_batch_quiet_and_verbose(captured, capsys):
    captured("-q")
    assert "task one" not in capsys.readouterr().err
    captured("-v")
    err = capsys.readouterr().err
    assert "task one seed 0: ok (1.0 s)" in err


def test_a_pair_without_the_image_phase_reconstructs(tmp_path):
    """The runner itself, for real: scored by the 2D fits' image error."""
    from napari_grain3d.core.fit2d import FitSettings
    from napari_grain3d.core.reconstruct import ReconstructSettings
    from napari_grain3d.core.samples import sample_pair
    from napari_grain3d.core.types import Aberrations, ProbeParams

    pair = sample_pair(size_px=192, fov_A=30.0)
    for k, sv in ((1, pair.view1), (2, pair.view2)):
        np.save(tmp_path / f"v{k}.npy", sv.view.image)
    spec = PairSpec("gb", str(tmp_path / "v1.npy"), str(tmp_path / "v2.npy"),
                    pair.view1.view.pixel_size, 0.0, pair.tilt2_deg, pair.axis_deg)
    probe = ProbeParams(source_sigma_A=0.35, aberrations=Aberrations(C10=-10.0, C30=1e4))
    res = batch.run_pair(spec, 0, FitSettings(probe=probe, fit_aberrations=False),
                         ReconstructSettings(image_phase=False), n_threads=1)
    assert res.ok, res.error
    assert res.numbers["n_atoms"] > 100 and math.isfinite(res.score)
    assert abs(res.numbers["theta_deg"] - pair.structure.info["theta_deg"]) < 1.0
