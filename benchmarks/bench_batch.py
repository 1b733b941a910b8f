"""Throughput of ``grain3d batch`` on dask against the same pairs one after another.

Six synthetic two-view pairs (the project's sample builder: kinked boundaries
of θ = 13.2°, 21.8° and 27.8°, two noise draws each, ``--size`` px over
``--fov`` Å, 0° and 20° about 80°) are written as .npy files with a batch
table, then reconstructed

1. one after another: ``grain3d reconstruct`` per pair, each in its own process
   (what a shell loop over the pairs does);
2. by ``grain3d batch TABLE -o OUT`` on a LocalCluster of ``--workers`` worker
   processes (default 2), in one process, everything included (starting the
   cluster, the workers' imports, writing every folder).

Printed: a row per pair (θ, α, wall time, from the serial runs' report.json and
the batch's summary.csv, so both did the same work), the totals, and the ratio
serial / batch (> 1: the batch is faster).  Each reconstruction's own 2D fits
already run the two views side by side on two threads, so on a 2-core machine
the gain comes from overlapping the single-threaded stages (identification,
the 3D phases, start-up) of one pair with the fits of another.

    python benchmarks/bench_batch.py [--size 256] [--fov 40] [--workers 2] [--keep DIR]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _units import load_average  # noqa: E402

PAIRS = [(13.2, 1), (13.2, 2), (21.8, 1), (21.8, 2), (27.8, 1), (27.8, 2)]


def make_pairs(folder: Path, size: int, fov: float) -> Path:
    from napari_grain3d.core.samples import sample_pair

    lines = ["name,view1,view2,pixel_size,tilt1,tilt2,tilt_axis"]
    for theta, draw in PAIRS:
        name = f"gb{theta:g}_d{draw}"
        pair = sample_pair(size_px=size, fov_A=fov, theta_deg=theta, seed=100 * draw + 7)
        np.save(folder / f"{name}_v1.npy", pair.view1.view.image)
        np.save(folder / f"{name}_v2.npy", pair.view2.view.image)
        lines.append(f"{name},{name}_v1.npy,{name}_v2.npy,{pair.view1.view.pixel_size},"
                     f"{pair.tilt1_deg:g},{pair.tilt2_deg:g},{pair.axis_deg:g}")
    table = folder / "pairs.csv"
    table.write_text("\n".join(lines) + "\n")
    return table


def grain3d(*args) -> float:
    exe = Path(sys.executable).with_name("grain3d")
    t0 = time.perf_counter()
    subprocess.run([str(exe), *args, "-q"], check=False, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--fov", type=float, default=40.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads-per-pair", type=int, default=None,
                    help="passed to grain3d batch (its default: the cores shared out "
                         "among the workers)")
    ap.add_argument("--reuse-serial", action="store_true",
                    help="take the serial runs from --keep DIR's serial/ folder (their "
                         "recorded wall times) instead of running them again")
    ap.add_argument("--keep", default=None, help="keep the pairs and outputs in this folder")
    args = ap.parse_args(argv)
    folder = Path(args.keep or tempfile.mkdtemp(prefix="grain3d-bench-batch-"))
    folder.mkdir(parents=True, exist_ok=True)
    table = make_pairs(folder, args.size, args.fov)
    rows = list(csv.DictReader(open(table)))
    print(f"{len(rows)} pairs, {args.size}² px over {args.fov:g} Å; {os.cpu_count()} cores; "
          f"load average before: {load_average()}")

    serial = {}
    t_serial = 0.0
    for r in rows:
        out = folder / "serial" / r["name"]
        if args.reuse_serial and (out / "wall_s.txt").exists():
            wall = float((out / "wall_s.txt").read_text())
            rep = json.loads((out / "report.json").read_text())
            serial[r["name"]] = (wall, rep.get("theta_deg"), rep.get("kink_angle_deg"))
            t_serial += wall
            continue
        wall = grain3d("reconstruct", str(folder / r["view1"]), str(folder / r["view2"]),
                       "--pixel-size", r["pixel_size"], "--tilt1", r["tilt1"], "--tilt2",
                       r["tilt2"], "--tilt-axis", r["tilt_axis"], "-o", str(out))
        t_serial += wall
        if out.exists():
            (out / "wall_s.txt").write_text(f"{wall:.3f}")
        rep = json.loads((out / "report.json").read_text()) if (out / "report.json").exists() \
            else {}
        serial[r["name"]] = (wall, rep.get("theta_deg"), rep.get("kink_angle_deg"))
        print(f"  serial {r['name']}: {wall:.1f} s", flush=True)
    import shutil

    shutil.rmtree(folder / "batch", ignore_errors=True)      # nothing reused
    extra = [] if args.threads_per_pair is None else ["--threads-per-pair",
                                                      str(args.threads_per_pair)]
    t_batch = grain3d("batch", str(table), "-o", str(folder / "batch"), "--workers",
                      str(args.workers), *extra)
    summary = {r["name"]: r for r in csv.DictReader(open(folder / "batch" / "summary.csv"))}

    def num(v):
        return f"{float(v):7.2f}" if v not in (None, "") else "      —"

    print(f"\n{'pair':<12} {'serial s':>9} {'θ':>7} {'α':>7} | {'batch task s':>12} "
          f"{'θ':>7} {'α':>7} status")
    for r in rows:
        w, th, al = serial[r["name"]]
        b = summary.get(r["name"], {})
        print(f"{r['name']:<12} {w:9.1f} {num(th)} {num(al)} | {num(b.get('runtime_s')):>12} "
              f"{num(b.get('theta_deg'))} {num(b.get('kink_angle_deg'))} {b.get('status')}")
    print(f"\none after another (grain3d reconstruct per pair): {t_serial:7.1f} s")
    print(f"grain3d batch, LocalCluster of {args.workers} workers"
          f"{'' if args.threads_per_pair is None else f', {args.threads_per_pair} threads per pair'}:"
          f"  {t_batch:7.1f} s")
    print(f"throughput ratio (serial / batch): {t_serial / t_batch:.2f}×; load average after: "
          f"{load_average()}")
    print(f"files in {folder}")


if __name__ == "__main__":
    main()
