"""`grain3d fit2d` and `grain3d reconstruct` of a 512² pair at two doses, in
rfft-pair units (issue 22's limits: the fit ≤ 2,500, the pair ≤ 7,500).

* **sample**: the bundled two-view sample (``sample_pair()``: 512² px over
  80 Å, 15 counts per atom over 3 of background);
* **high dose**: the held-out abTEM pair of an LCBOP-relaxed 13.2° boundary
  kinked by 14° with a bump (512² px at 0.16 Å; its clean images made by
  ``validation/heldout_set.py --pairs gb_13.2_annealed_kink14_bump_512``),
  blurred by a 0.3 Å source and drawn at a dose that puts about 10⁴ counts
  per pixel on an atom (``--peak-counts``).

Each command runs in a fresh process, as a user runs it, twice: the first may
load (or, after an install without ``grain3d compile``, compile) the kernels;
the table gives both.  The unit is timed before and after each command
(``_units.py``); the ratio uses their mean.

    python benchmarks/bench_cli_doses.py [--peak-counts 10000] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _units import rfft_pair_s  # noqa: E402

PAIR = HERE.parent / "validation" / "out" / "heldout" / "gb_13.2_annealed_kink14_bump_512"
LIMITS = {"fit2d": 2500, "reconstruct": 7500}


def high_dose_pair(out: Path, peak_counts: float):
    """The held-out 512² pair at ``peak_counts`` per pixel on an atom (.npy);
    returns the files and the pair's record, or None without the clean images."""
    if not (PAIR / "pair.json").exists():
        return None
    from scipy.ndimage import gaussian_filter

    rec = json.loads((PAIR / "pair.json").read_text())
    P, pad = rec["pixel_size_A"], rec["pad_px"]
    files = []
    for k, v in enumerate(rec["views"], 1):
        clean = np.load(PAIR / v["clean_file"])
        lam = gaussian_filter(clean, 0.3 / P, mode="nearest")[pad:-pad, pad:-pad]
        lam *= peak_counts / np.percentile(lam, 99.5)       # an atom's peak, about
        img = np.random.default_rng(k).poisson(lam).astype(np.float64)
        np.save(out / f"high_view{k}.npy", img)
        files.append(out / f"high_view{k}.npy")
    g = rec["views"][1]["geometry"]
    return files, dict(pixel_size=P, tilt2=g["tilt_deg"], axis=g["axis_deg"])


def sample_files(out: Path):
    sys.path.insert(0, str(HERE.parent / "src"))
    from napari_grain3d.core.samples import sample_pair

    pair = sample_pair()
    files = []
    for k, sv in ((1, pair.view1), (2, pair.view2)):
        np.save(out / f"sample_view{k}.npy", sv.view.image)
        files.append(out / f"sample_view{k}.npy")
    return files, dict(pixel_size=pair.view1.view.pixel_size, tilt2=pair.tilt2_deg,
                       axis=pair.axis_deg)


def timed(cmd):
    u0 = rfft_pair_s()
    t = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t
    u = 0.5 * (u0 + rfft_pair_s())
    if p.returncode:
        raise SystemExit(f"{' '.join(map(str, cmd))} failed:\n{p.stderr[-2000:]}")
    return wall, u


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--peak-counts", type=float, default=1e4)
    ap.add_argument("--out", default=None, help="folder for the images and outputs (a temp dir)")
    args = ap.parse_args(argv)
    out = Path(args.out or tempfile.mkdtemp(prefix="bench-doses-"))
    out.mkdir(parents=True, exist_ok=True)
    exe = str(Path(sys.executable).parent / "grain3d")
    cases = [("sample (15 counts/atom)", *sample_files(out))]
    hd = high_dose_pair(out, args.peak_counts)
    if hd is None:
        print(f"(no high-dose case: {PAIR} is missing; make it with validation/heldout_set.py)")
    else:
        cases.append((f"high dose (~{args.peak_counts:.0f} counts/atom)", *hd))
    rows = []
    for label, (f1, f2), g in cases:
        geo = ["--pixel-size", f"{g['pixel_size']:g}"]
        cmds = {"fit2d": [exe, "fit2d", str(f1), *geo, "-o", str(out / "fit"), "-q"],
                "reconstruct": [exe, "reconstruct", str(f1), str(f2), *geo, "--tilt1", "0",
                                "--tilt2", f"{g['tilt2']:g}", "--tilt-axis", f"{g['axis']:g}",
                                "-o", str(out / "rec"), "-q"]}
        for what, cmd in cmds.items():
            for run in (1, 2):
                wall, u = timed(cmd)
                rows.append((label, what, run, wall, u, wall / u))
                print(f"{label:32s} {what:12s} run {run}: {wall:7.1f} s = {wall / u:6.0f} units "
                      f"(limit {LIMITS[what]}; unit {u * 1e3:.2f} ms)", flush=True)
    print("\n| case | command | run | wall s | units | limit | units / limit |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for label, what, run, wall, u, n in rows:
        print(f"| {label} | `grain3d {what}` | {run} | {wall:.1f} | {n:.0f} | {LIMITS[what]} "
              f"| {n / LIMITS[what]:.2f} |")
    print(f"\nload average {os.getloadavg()[0]:.2f}; outputs in {out}")


if __name__ == "__main__":
    main()
