"""``grain3d batch``: many pairs as dask.distributed tasks (issue 11, part 2)."""

import csv
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from napari_grain3d.cli import main
from napari_grain3d.core import batch
from napari_grain3d.core.batch import (PairResult, PairSpec, read_pair_table, summary_csv_text,
                                       summary_row, write_pair_folder)

HEADER = "name,view1,view2,pixel_size,tilt1,tilt2,tilt_axis"


def write_table(path, lines, header=HEADER):
    path.write_text("\n".join([header, *lines]) + "\n")
    return path


def test_table_paths_are_relative_to_the_table_and_bad_rows_fail_alone(tmp_path):
    sub = tmp_path / "pairs"
    sub.mkdir()
    t = write_table(sub / "t.csv", ["a,img/a1.npy,img/a2.npy,0.16,0,20,15",
                                    "b,/abs/b1.tif,b2.tif,,0,-20,15",
                                    "c,c1.npy,c2.npy,0.16,0,twenty,15"],
                    header=HEADER + ",mask1")
    a, b, c = read_pair_table(t)
    assert a.view1 == str(sub / "img" / "a1.npy") and a.problem is None
    assert (a.tilt1, a.tilt2, a.tilt_axis, a.pixel_size) == (0, 20, 15, 0.16)
    assert a.mask1 == "auto" and a.mask2 == "auto"          # empty / absent column: auto
    assert b.view1 == "/abs/b1.tif" and b.pixel_size is None and b.tilt2 == -20
    assert "tilt2" in c.problem and "twenty" in c.problem


@pytest.mark.parametrize("lines, header, msg", [
    (["a,1.npy,2.npy,0.16,0,20"], "name,view1,view2,pixel_size,tilt1,tilt2", "tilt_axis"),
    (["a,1.npy,2.npy,0.16,0,20,15", "a,3.npy,4.npy,0.16,0,20,15"], HEADER, "own name"),
    (["../up,1.npy,2.npy,0.16,0,20,15"], HEADER, "folder name"),
    ([], HEADER, "no rows"),
])
def test_table_level_problems_are_clear_errors(tmp_path, lines, header, msg):
    t = write_table(tmp_path / "t.csv", lines, header)
    with pytest.raises(ValueError, match=msg):
        read_pair_table(t)


def test_summary_keeps_the_fixed_columns_first_and_the_best_seed():
    def res(seed, score, theta, ok=True):
        return PairResult("p", seed, ok, {"theta_deg": theta, "kink_angle_deg": 5.0,
                                          "delta_z_A": 0.5, "sigma_z_A": 0.2, "n_atoms": 100},
                          score, error="" if ok else "boom")
    row = summary_row("p", [res(0, 10.0, 21.0), res(1, 9.0, 22.0), res(2, 11.0, 23.0),
                            res(3, 0.0, 99.0, ok=False)])
    assert row["status"] == "ok" and row["best_seed"] == 1 and row["theta_deg"] == 22.0
    assert row["theta_deg_sd"] == pytest.approx(1.0)          # sd of 21, 22, 23
    assert "1 of 4 seeds failed" in row["error"]
    failed = summary_row("q", [res(0, 1.0, 1.0, ok=False)])
    text = summary_csv_text([row, failed])
    head = next(csv.reader([text.splitlines()[0]]))
    assert head[:8] == ["name", "status", "theta_deg", "kink_angle_deg", "delta_z_A",
                        "sigma_z_A", "n_atoms", "error"]
    rows = list(csv.DictReader(text.splitlines()))
    assert rows[1]["status"] == "failed" and rows[1]["error"] == "boom"
    assert rows[1]["theta_deg"] == ""


def test_an_interrupted_write_leaves_no_folder_that_looks_complete(tmp_path):
    files = {"a": ("a.txt", b"x"), "b": ("b.txt", None)}     # the second write fails
    with pytest.raises(TypeError):
        write_pair_folder(tmp_path, "p", files, {"summary": {}})
    assert not (tmp_path / "p").exists()
    assert not list(tmp_path.glob(".p.*"))                   # no temporary left behind
    spec = PairSpec("p", "1.npy", "2.npy", 0.16, 0.0, 20.0, 15.0)
    # a folder without its completion record is not complete, nor one from another row
    (tmp_path / "p").mkdir()
    assert batch.pair_folder_complete(tmp_path, spec, [0], {}) is None
    final = write_pair_folder(tmp_path, "p", {"a": ("a.txt", b"x")},
                              dict(batch._record(spec, [0], {}), summary={}))
    assert (final / "a.txt").read_bytes() == b"x"
    assert batch.pair_folder_complete(tmp_path, spec, [0], {}) is not None
    assert batch.pair_folder_complete(tmp_path, spec, [0, 1], {}) is None
    other = PairSpec("p", "1.npy", "2.npy", 0.16, 0.0, 21.0, 15.0)
    assert batch.pair_folder_complete(tmp_path, other, [0], {}) is None


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def loopback_scheduler():
    """A separately started ``dask scheduler`` and one ``dask worker`` on loopback."""
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    dask = str(Path(sys.executable).with_name("dask"))     # the console script of dask
    sched = subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                              "--no-dashboard"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = subprocess.Popen([dask, "worker", addr, "--nworkers", "1", "--nthreads", "1",
                               "--no-dashboard"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    from distributed import Client

    try:
        with Client(addr, timeout="60s") as c:
            c.wait_for_workers(1, timeout=120)
        yield addr
    finally:
        for p in (worker, sched):
            p.terminate()
        for p in (worker, sched):
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()


@pytest.mark.slow
def test_batch_on_a_separate_scheduler_writes_folders_summary_and_figure(
        loopback_scheduler, tmp_path, capsys):
    from napari_grain3d.core.samples import sample_pair

    pair = sample_pair(size_px=160, fov_A=25.0, theta_deg=21.8, seed=1)
    np.save(tmp_path / "v1.npy", pair.view1.view.image)
    np.save(tmp_path / "v2.npy", pair.view2.view.image)
    P = pair.view1.view.pixel_size
    t = write_table(tmp_path / "pairs.csv", [
        f"gb,v1.npy,v2.npy,{P},0,{pair.tilt2_deg},{pair.axis_deg}",
        f"lost,missing.npy,v2.npy,{P},0,{pair.tilt2_deg},{pair.axis_deg}",
        f"bad,v1.npy,v2.npy,{P},0,x,{pair.axis_deg}"])
    out = tmp_path / "out"
    rc = main(["batch", str(t), "-o", str(out), "--scheduler", loopback_scheduler, "-q",
               "--seeds", "2"])
    assert rc == 1                                     # not every pair reconstructed
    rows = {r["name"]: r for r in csv.DictReader(open(out / "summary.csv"))}
    assert list(rows) == ["gb", "lost", "bad"]         # the table's order
    gb = rows["gb"]
    assert gb["status"] == "ok" and gb["error"] == ""
    # the physics: the boundary's misorientation, and the model's atoms, are there
    assert abs(float(gb["theta_deg"]) - pair.structure.info["theta_deg"]) < 1.0
    rep = json.loads((out / "gb" / "report.json").read_text())
    assert int(gb["n_atoms"]) == rep["n_atoms"] > 100
    for f in ("model.extxyz", "atoms_view1.csv", "atoms_view2.csv", "mask_view1.npy",
              "batch.json"):
        assert (out / "gb" / f).is_file()
    # two seeds: the better fit to both images is kept, the spread reported
    seeds = list(csv.DictReader(open(out / "gb" / "seeds.csv")))
    assert [int(r["seed"]) for r in seeds] == [0, 1]
    best = min(seeds, key=lambda r: float(r["score"]))
    assert int(gb["best_seed"]) == int(best["seed"]) and best["best"] == "True"
    assert float(gb["theta_deg"]) == pytest.approx(float(best["theta_deg"]), abs=1e-4)
    assert gb["n_seeds"] == "2" and gb["theta_deg_sd"] != ""
    assert rows["lost"]["status"] == "failed" and "missing.npy" in rows["lost"]["error"]
    assert rows["bad"]["status"] == "failed" and "tilt2" in rows["bad"]["error"]
    assert not (out / "lost").exists() and not (out / "bad").exists()
    assert (out / "errors" / "lost.txt").is_file()     # the traceback, for the record
    assert (out / "fig7.png").stat().st_size > 5000 and (out / "fig7.svg").is_file()
    # a rerun reuses the complete folder and retries only the failed pairs
    mtime = (out / "gb" / "report.json").stat().st_mtime_ns
    t0 = time.perf_counter()
    assert main(["batch", str(t), "-o", str(out), "--scheduler", loopback_scheduler, "-q",
                 "--seeds", "2"]) == 1
    assert time.perf_counter() - t0 < 30
    rows2 = {r["name"]: r for r in csv.DictReader(open(out / "summary.csv"))}
    assert rows2["gb"]["reused"] == "True" and rows2["gb"]["theta_deg"] == gb["theta_deg"]
    assert (out / "gb" / "report.json").stat().st_mtime_ns == mtime


def test_batch_on_a_local_cluster_by_default(tmp_path):
    """The default engine (a LocalCluster) runs the tasks and reports each pair's
    own error; nothing is written for a pair that failed."""
    t = write_table(tmp_path / "t.csv", ["one,a.npy,b.npy,0.16,0,20,15",
                                         "two,c.npy,d.npy,0.16,0,20,15"])
    rows = batch.run_batch(t, tmp_path / "out", n_workers=2)
    assert [r["status"] for r in rows] == ["failed", "failed"]
    assert "a.npy" in rows[0]["error"] and "c.npy" in rows[1]["error"]
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "errors", "fig7.png", "fig7.svg", "summary.csv"]
