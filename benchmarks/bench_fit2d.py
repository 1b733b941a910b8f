"""Default 2D fit against the faithful paper-style loop, side by side.

For the bundled 512×512, 8 nm synthetic grain boundary (15 counts/atom peak
over 3 counts background), each mode runs in its own subprocess (so peak
memory is its own) and the table reports wall time, the paper's error
σ = Σ(I_exp − I_sim)² at the end, and the time at which σ first came within
1 % of the noise floor (σ of the noise-free truth against the data).  The
paper-style loop is capped; if it has not reached the floor by then, its
time is a lower bound and so is the speed ratio.

    python benchmarks/bench_fit2d.py [--paper-cap-s 1500] [--peak 15]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time


def run_mode(mode, cap_s, peak):
    import numpy as np

    from napari_grain3d.core import fit2d
    from napari_grain3d.core.samples import sample_grain_boundary
    from napari_grain3d.core.types import Aberrations, ProbeParams

    sv = sample_grain_boundary(peak_counts=peak)
    valid = sv.view.valid
    floor = float(np.sum((sv.expected - sv.view.image)[valid] ** 2))
    target = 1.01 * floor
    settings = fit2d.FitSettings(probe=ProbeParams(aberrations=Aberrations(C30=1e4)))
    prob = fit2d._Problem(sv.view, fit2d.FitSettings(noise="gaussian", probe=sv.probe))
    t0 = time.perf_counter()
    reached = None
    if mode == "default":
        model = fit2d.fit_atoms_2d(sv.view, settings)
        elapsed = time.perf_counter() - t0
    else:
        def progress(p):
            nonlocal reached
            if reached is None and p.sigma <= target:
                reached = time.perf_counter() - t0
        model = fit2d.fit_atoms_2d_paper(sv.view, settings, progress=progress,
                                         max_steps=10**9, max_time_s=cap_s,
                                         target_sigma=target, record_every=200)
        elapsed = time.perf_counter() - t0
    # the paper's σ of the final model, on the same footing for both modes
    table = prob.table(prob.probe_vector(model.probe))
    amp = model.intensities
    sim = prob.model(model.positions_px, amp, model.background, table)
    sse = float(np.sum((sim - sv.view.image)[valid] ** 2))
    if mode == "default" and sse <= target:
        reached = elapsed
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return dict(mode=mode, wall_s=elapsed, sse=sse, floor=floor, reached_s=reached,
                n_atoms=model.n_atoms, peak_rss_mb=rss_mb,
                steps=model.params.get("steps_done"))


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--paper-cap-s", type=float, default=1500.0)
    ap.add_argument("--peak", type=float, default=15.0)
    ap.add_argument("--_child", choices=["default", "paper"])
    a = ap.parse_args()
    if a._child:
        print(json.dumps(run_mode(a._child, a.paper_cap_s, a.peak)))
        return
    rows = []
    for mode in ("default", "paper"):
        out = subprocess.run([sys.executable, __file__, "--_child", mode,
                              "--paper-cap-s", str(a.paper_cap_s), "--peak", str(a.peak)],
                             capture_output=True, text=True, check=True, env=os.environ)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(f"2D fit, bundled 512×512 sample, {a.peak:g} counts/atom peak, "
          f"{os.cpu_count()} cores; noise floor σ = {rows[0]['floor']:.0f}")
    print(f"{'mode':<10}{'wall s':>10}{'to floor s':>14}{'final σ':>14}{'σ/floor':>10}"
          f"{'atoms':>8}{'peak MB':>10}")
    for r in rows:
        reached = f"{r['reached_s']:.1f}" if r["reached_s"] is not None else f">{r['wall_s']:.0f}"
        print(f"{r['mode']:<10}{r['wall_s']:>10.1f}{reached:>14}{r['sse']:>14.0f}"
              f"{r['sse'] / r['floor']:>10.4f}{r['n_atoms']:>8}{r['peak_rss_mb']:>10.0f}")
    d, p = rows
    t_d = d["reached_s"] if d["reached_s"] is not None else d["wall_s"]
    if p["reached_s"] is not None:
        print(f"speed ratio to the noise floor: {p['reached_s'] / t_d:.1f}×")
    else:
        print(f"speed ratio to the noise floor: ≥ {p['wall_s'] / t_d:.1f}× (lower bound: the "
              f"paper-style loop was stopped at {p['wall_s']:.0f} s, {p['steps']} steps, "
              f"σ/floor = {p['sse'] / p['floor']:.3f})")
    print(f"memory ratio (paper/default): {p['peak_rss_mb'] / d['peak_rss_mb']:.2f}")


if __name__ == "__main__":
    main()
