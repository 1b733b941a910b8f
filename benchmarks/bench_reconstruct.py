"""Wall time and peak memory of each phase of the two-view reconstruction.

The bundled 512×512, 8 nm kinked grain-boundary pair (``sample_pair()``, 0° and
20°) goes through :func:`iter_reconstruct_pair` with the demo's fit settings
(only C30 = 1 µm known).  Work between two consecutive yields of the
generator is charged to the phase of the later yield (the generator yields
after it has done that work); the wall time per phase is the sum of those
intervals and its peak memory the largest tracemalloc peak among them
(``tracemalloc.reset_peak()`` at every yield; numpy reports its buffers to
tracemalloc; tracing starts after the pair is simulated, so the input images
are not counted).  "Δ over start" is that peak minus what was live when the
phase began.

cpu s is the process CPU time (both numba threads) per phase: with other
jobs on the machine (load average printed) wall times go up, CPU times much
less.  tracemalloc slows pure-Python code a lot (the identification several times),
so by default the pipeline runs twice, each in its own subprocess: once
untraced, for the wall times of each phase, and once traced, for the memory
(its wall times are printed too, to show the overhead).  The process max RSS
is that of each child at its end.

``grain3d reconstruct`` itself, everything included (the interpreter, the
imports, reading the two files, writing every output), runs once more in its
own process on the same pair saved as .npy files; its wall time and peak
resident memory are the numbers issue 10 limits (≤ 30 s and ≤ 7,500 units of
the machine's 512² rfft pair, ≤ 1.5 GB).

    python benchmarks/bench_reconstruct.py [--peak 15] [--only time|memory|cli]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _units import load_average, rfft_pair_s  # noqa: E402

LIMIT_S = 30.0           # issue 10: grain3d reconstruct of a 512² pair, everything included
LIMIT_UNITS = 7500
LIMIT_MB = 1500

# Progress phase → table row (in pipeline order)
ROWS = [("fit2d view 1", "fit2d view 1"),
        ("fit2d view 2", "fit2d view 2"),
        ("identify", "identify"),
        ("positions", "phase 1 positions"),
        ("images", "phase 2 images"),
        ("done", "3D finish (uncertainties)"),
        ("analyze", "analyze")]


def run(peak: float, traced: bool) -> dict:
    import tracemalloc

    import numpy as np

    from napari_grain3d.core.fit2d import FitSettings
    from napari_grain3d.core.pipeline import iter_reconstruct_pair
    from napari_grain3d.core.samples import sample_pair
    from napari_grain3d.core.types import Aberrations, ProbeParams

    pair = sample_pair(peak_counts=peak)
    v1, v2 = pair.view1.view, pair.view2.view
    fit = FitSettings(probe=ProbeParams(
        aberrations=Aberrations(C30=pair.view1.probe.aberrations.C30)))
    if traced:
        tracemalloc.start()
    wall, cpu = {}, {}
    peak_b = {}
    start_b = {}
    gen = iter_reconstruct_pair(v1, v2, tilt1_deg=pair.tilt1_deg, tilt2_deg=pair.tilt2_deg,
                                axis_deg=pair.axis_deg, fit_settings=fit)
    load0 = os.getloadavg()
    t0 = last = time.perf_counter()
    c_last = time.process_time()
    cur0 = tracemalloc.get_traced_memory()[0] if traced else 0
    done = False
    while not done:
        try:
            phase = next(gen).phase
        except StopIteration as stop:
            rec = stop.value
            phase = "analyze"          # building the result after the last yield
            done = True
        now, c_now = time.perf_counter(), time.process_time()
        wall[phase] = wall.get(phase, 0.0) + now - last
        cpu[phase] = cpu.get(phase, 0.0) + c_now - c_last
        if traced:
            cur, pk = tracemalloc.get_traced_memory()
            peak_b[phase] = max(peak_b.get(phase, 0), pk)
            start_b.setdefault(phase, cur0)
            tracemalloc.reset_peak()
            cur0 = cur
        last, c_last = time.perf_counter(), time.process_time()   # bookkeeping not charged
    total = sum(wall.values())
    if traced:
        tracemalloc.stop()
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rep = rec.report
    return dict(traced=traced, peak=peak, wall_s=wall, cpu_s=cpu, total_s=total,
                load_avg_start=load0, load_avg_end=os.getloadavg(),
                elapsed_s=time.perf_counter() - t0,
                peak_traced_mb={k: v / 2**20 for k, v in peak_b.items()},
                start_traced_mb={k: v / 2**20 for k, v in start_b.items()},
                max_rss_mb=rss_mb, pipeline_timings_s=rec.timings_s,
                n_atoms_2d=[rec.model1.n_atoms, rec.model2.n_atoms],
                n_atoms_3d=rec.model.n_atoms,
                matched_fraction=rec.model.params["identification"]["matched_fraction"],
                theta_deg=rep.theta_deg, kink_deg=rep.kink_angle_deg,
                shape=list(v1.shape), cores=os.cpu_count(),
                median_sigma_z_A=float(np.median(rec.model.uncertainties[:, 2])))


def run_cli(peak: float) -> dict:
    """``grain3d reconstruct`` on the sample pair saved as files, timed from outside."""
    import tempfile

    import numpy as np

    from napari_grain3d.core.samples import sample_pair

    pair = sample_pair(peak_counts=peak)
    with tempfile.TemporaryDirectory() as tmp:
        f1, f2 = os.path.join(tmp, "view1.npy"), os.path.join(tmp, "view2.npy")
        np.save(f1, pair.view1.view.image)
        np.save(f2, pair.view2.view.image)
        exe = os.path.join(os.path.dirname(sys.executable), "grain3d")
        cmd = [exe, "reconstruct", f1, f2, "--pixel-size", str(pair.view1.view.pixel_size),
               "--tilt1", str(pair.tilt1_deg), "--tilt2", str(pair.tilt2_deg),
               "--tilt-axis", str(pair.axis_deg), "--C30", str(pair.view1.probe.aberrations.C30),
               "-o", os.path.join(tmp, "out"), "-q"]
        t0 = time.perf_counter()
        out = subprocess.run(cmd, capture_output=True, text=True, env=os.environ)
        wall = time.perf_counter() - t0
        if out.returncode != 0:
            sys.stderr.write(out.stderr)
            raise SystemExit(f"grain3d reconstruct failed (exit {out.returncode})")
        written = sorted(os.listdir(os.path.join(tmp, "out")))
    rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return dict(wall_s=wall, max_rss_mb=rss, outputs=written)


def _child(mode, peak):
    out = subprocess.run([sys.executable, __file__, "--_child", mode, "--peak", str(peak)],
                         capture_output=True, text=True, env=os.environ, check=False)
    if out.returncode != 0:
        sys.stderr.write(out.stderr)
        raise SystemExit(f"the {mode} run failed (exit {out.returncode})")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--peak", type=float, default=15.0,
                    help="dose: counts of a carbon atom's peak above the background (15)")
    ap.add_argument("--only", choices=["time", "memory", "cli"], default=None,
                    help="run only the untraced (time), the traced (memory) or the CLI pass")
    ap.add_argument("--json", default=None, help="also write the raw numbers here")
    ap.add_argument("--_child", choices=["time", "memory", "cli"], help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a._child:
        print(json.dumps(run_cli(a.peak) if a._child == "cli"
                         else run(a.peak, a._child == "memory")))
        return
    unit = rfft_pair_s()
    print(f"unit: one 512² rfft pair = {unit * 1e3:.2f} ms; load average {load_average()}")
    modes = [a.only] if a.only else ["time", "memory", "cli"]
    res = {m: _child(m, a.peak) for m in modes}
    cli = res.pop("cli", None)
    if cli:
        print(f"grain3d reconstruct (a fresh process, files in and out): {cli['wall_s']:.2f} s "
              f"= {cli['wall_s'] / unit:.0f} units ({cli['wall_s'] / LIMIT_S:.2f}× the "
              f"{LIMIT_S:.0f} s limit, {cli['wall_s'] / unit / LIMIT_UNITS:.2f}× the "
              f"{LIMIT_UNITS} units); peak memory {cli['max_rss_mb']:.0f} MB "
              f"({cli['max_rss_mb'] / LIMIT_MB:.2f}× the {LIMIT_MB} MB limit); wrote "
              f"{len(cli['outputs'])} files")
    if not res:
        return
    any_r = next(iter(res.values()))
    H, W = any_r["shape"]
    print(f"3D reconstruction, bundled {H}×{W} kinked-GB pair (0°/20°), {a.peak:g} counts/atom "
          f"peak, {any_r['cores']} cores; {any_r['n_atoms_2d'][0]}/{any_r['n_atoms_2d'][1]} "
          f"atoms in 2D, {any_r['n_atoms_3d']} in 3D ({any_r['matched_fraction']:.1%} "
          f"identified), θ = {any_r['theta_deg']}, α = {any_r['kink_deg']}")
    tr, mr = res.get("time"), res.get("memory")
    hdr = f"{'phase':<28}"
    if tr:
        hdr += f"{'wall s':>9}{'units':>8}{'cpu s':>8}{'share':>7}"
    if mr:
        hdr += f"{'wall s (traced)':>17}{'peak traced MB':>16}{'Δ over start MB':>17}"
    print(hdr)
    known = {k for k, _ in ROWS}
    extra = sorted({k for r in res.values() for k in r["wall_s"] if k not in known})
    for key, label in ROWS + [(k, k) for k in extra]:
        line = f"{label:<28}"
        if tr:
            w = tr["wall_s"].get(key, 0.0)
            line += (f"{w:>9.2f}{w / unit:>8.0f}{tr['cpu_s'].get(key, 0.0):>8.1f}"
                     f"{w / tr['total_s']:>7.1%}")
        if mr:
            w = mr["wall_s"].get(key, 0.0)
            pk = mr["peak_traced_mb"].get(key, float("nan"))
            st = mr["start_traced_mb"].get(key, float("nan"))
            line += f"{w:>17.2f}{pk:>16.1f}{pk - st:>17.1f}"
        print(line)
    line = f"{'total':<28}"
    if tr:
        line += (f"{tr['total_s']:>9.2f}{tr['total_s'] / unit:>8.0f}"
                 f"{sum(tr['cpu_s'].values()):>8.1f}{1:>7.0%}")
    if mr:
        line += (f"{mr['total_s']:>17.2f}"
                 f"{max(mr['peak_traced_mb'].values()):>16.1f}{'':>17}")
    print(line)
    for m, r in res.items():
        print(f"process max RSS ({'untraced' if m == 'time' else 'traced'} run): "
              f"{r['max_rss_mb']:.0f} MB; load average (1 min) at start/end "
              f"{r['load_avg_start'][0]:.2f}/{r['load_avg_end'][0]:.2f} on "
              f"{r['cores']} cores")
    r = tr or mr
    w = r["wall_s"]
    t3d = sum(w.get(k, 0.0) for k in ("identify", "positions", "images"))
    t3d_fin = t3d + w.get("done", 0.0)
    tall = r["total_s"]
    which = "untraced" if tr else "TRACED (times inflated by tracemalloc)"
    print(f"against issue 10's limit ({LIMIT_S:.0f} s for a 512×512 pair on 2 cores), "
          f"{which} run of the pipeline (no process start, no files):")
    print(f"  3D reconstruction only (identify + phase 1 + phase 2): {t3d:7.2f} s = "
          f"{t3d / LIMIT_S:.3f} × limit  (with the final uncertainties: {t3d_fin:.2f} s = "
          f"{t3d_fin / LIMIT_S:.3f} ×)")
    print(f"  whole pipeline including both 2D fits:                 {tall:7.2f} s = "
          f"{tall / LIMIT_S:.3f} × limit  -> {'PASS' if tall <= LIMIT_S else 'FAIL'}")
    if tr and mr:
        print(f"tracemalloc overhead on the whole pipeline: "
              f"{mr['total_s'] / tr['total_s']:.2f}× wall time")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
