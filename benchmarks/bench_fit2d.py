"""Wall time, time to the noise floor and peak memory of the default 2D fit.

The bundled 512×512, 8 nm synthetic grain boundary (LCBOP-relaxed, 15
counts/atom peak over 3 counts background) is fitted from nothing (no atoms
given: the fit starts from the image's peaks), only C30 known, in its own
subprocess (so its peak memory is its own).  Printed:

* the machine's unit, one 512² rfft pair (``benchmarks/_units.py``), and every
  time also as a multiple of it (issue 10's limits: a fit to the noise floor
  in ≤ 10 s and ≤ 2,500 units, peak memory ≤ 1.5 GB);
* the time per phase of the fit.  Work between two consecutive yields of
  :func:`iter_fit_atoms_2d` is charged to the phase of the later yield; the
  last yield's phase ("done") is the Cramér–Rao uncertainties;
* "to floor": the first yield at which the loss the fit minimises (Poisson
  deviance for counts) is at or below that of the noise-free truth image
  against the same data, the σ of a perfect model.

``--paper`` also runs the faithful paper-style loop (capped by
``--paper-cap-s``) for the speed ratio against it.

    python benchmarks/bench_fit2d.py [--peak 15] [--seed 0] [--paper]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _units import load_average, peak_rss_mb, rfft_pair_s  # noqa: E402

# Progress phase → table row, in the fit's order
ROWS = [("init", "peak-finding start"),
        ("structure", "stochastic structure moves"),
        ("aberration", "aberration trials"),
        ("refine", "Gauss–Newton refinement"),
        ("mirror", "mirrored-branch check"),
        ("done", "uncertainties")]


def run_mode(mode, cap_s, peak, seed):
    import numpy as np

    from napari_grain3d.core import fit2d
    from napari_grain3d.core.image_model import ImageModel
    from napari_grain3d.core.samples import sample_grain_boundary
    from napari_grain3d.core.types import Aberrations, ProbeParams

    sv = sample_grain_boundary(peak_counts=peak)
    settings = fit2d.FitSettings(probe=ProbeParams(aberrations=Aberrations(C30=1e4)),
                                 seed=seed)
    prob = ImageModel(sv.view, settings)
    floor = prob.loss(sv.expected)          # the σ of the noise-free truth
    phases, reached = {}, None
    t0 = last = time.perf_counter()
    cpu0 = time.process_time()

    def progress(p):
        nonlocal last, reached
        now = time.perf_counter()
        key = "mirror" if p.phase == "refine" and "mirrored" in (p.message or "") else p.phase
        phases[key] = phases.get(key, 0.0) + now - last
        last = now
        if reached is None and np.isfinite(p.sigma) and p.sigma <= floor:
            reached = now - t0

    if mode == "default":
        model = fit2d.fit_atoms_2d(sv.view, settings, progress=progress)
    else:
        model = fit2d.fit_atoms_2d_paper(sv.view, settings, progress=progress,
                                         max_steps=10**9, max_time_s=cap_s,
                                         target_sigma=floor, record_every=200)
    wall = time.perf_counter() - t0
    return dict(mode=mode, wall_s=wall, cpu_s=time.process_time() - cpu0, phases=phases,
                reached_s=reached, floor=floor, sigma=model.sigma, n_atoms=model.n_atoms,
                n_true=len(sv.truth_A), peak_rss_mb=peak_rss_mb(),
                steps=model.params.get("steps_done"))


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--peak", type=float, default=15.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--paper", action="store_true", help="also run the paper-style loop")
    ap.add_argument("--paper-cap-s", type=float, default=1500.0)
    ap.add_argument("--_child", choices=["default", "paper"])
    a = ap.parse_args()
    if a._child:
        print(json.dumps(run_mode(a._child, a.paper_cap_s, a.peak, a.seed)))
        return
    unit = rfft_pair_s()
    rows = []
    for mode in ("default", "paper") if a.paper else ("default",):
        out = subprocess.run([sys.executable, __file__, "--_child", mode, "--peak", str(a.peak),
                              "--seed", str(a.seed), "--paper-cap-s", str(a.paper_cap_s)],
                             capture_output=True, text=True, check=True, env=os.environ)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    d = rows[0]
    print(f"2D fit, bundled 512×512 sample, {a.peak:g} counts/atom peak, seed {a.seed}, "
          f"{os.cpu_count()} cores, load average {load_average()}")
    print(f"unit: one 512² rfft pair = {unit * 1e3:.2f} ms")
    print(f"\n{'phase':<30}{'wall s':>9}{'units':>9}{'share':>8}")
    for key, name in ROWS:
        t = d["phases"].get(key, 0.0)
        print(f"{name:<30}{t:>9.2f}{t / unit:>9.0f}{t / d['wall_s']:>8.0%}")
    print(f"{'total':<30}{d['wall_s']:>9.2f}{d['wall_s'] / unit:>9.0f}"
          f"   (cpu {d['cpu_s']:.1f} s: {d['cpu_s'] / d['wall_s']:.2f} cores busy)")
    print(f"\n{'mode':<10}{'wall s':>9}{'units':>9}{'to floor s':>12}{'units':>9}"
          f"{'σ/floor':>10}{'atoms':>7}{'true':>6}{'peak MB':>9}")
    for r in rows:
        reached = r["reached_s"]
        rs, ru = ((f"{reached:.1f}", f"{reached / unit:.0f}") if reached is not None
                  else (f">{r['wall_s']:.0f}", "—"))
        print(f"{r['mode']:<10}{r['wall_s']:>9.1f}{r['wall_s'] / unit:>9.0f}{rs:>12}{ru:>9}"
              f"{r['sigma'] / r['floor']:>10.4f}{r['n_atoms']:>7}{r['n_true']:>6}"
              f"{r['peak_rss_mb']:>9.0f}")
    t_d = d["reached_s"] if d["reached_s"] is not None else d["wall_s"]
    print(f"\nissue 10 limits: to the floor ≤ 10 s and ≤ 2,500 units, peak ≤ 1,500 MB: "
          f"{t_d:.1f} s ({t_d / 10:.2f}× the limit), {t_d / unit:.0f} units "
          f"({t_d / unit / 2500:.2f}×), {d['peak_rss_mb']:.0f} MB")
    if a.paper:
        p = rows[1]
        if p["reached_s"] is not None:
            print(f"speed ratio to the noise floor (paper/default): {p['reached_s'] / t_d:.1f}×")
        else:
            print(f"speed ratio to the noise floor: ≥ {p['wall_s'] / t_d:.1f}× (the paper-style "
                  f"loop was stopped at {p['wall_s']:.0f} s, σ/floor = "
                  f"{p['sigma'] / p['floor']:.3f})")


if __name__ == "__main__":
    main()
