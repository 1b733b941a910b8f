"""3D accuracy against the number of views (issue 12): 2, 3 and 4 views of one
relaxed, corrugated structure, side by side with their Cramér–Rao limits.

The structure is the bundled sample's (LCBOP-relaxed θ = 21.8° boundary
folded by 10°, with a Stone–Wales defect), imaged by :func:`sample_views` at
0°, +20°, −15° and +10° about axes at 80°, 80° and 60° (view k re-found
slightly rotated, magnified and shifted).  Each view is fitted in 2D once,
with only C30 known; then the first 2, 3 and 4 views are reconstructed with
:func:`reconstruct_3d_views` (default settings).  The mean in-plane and
out-of-plane deviations after rigid alignment are compared with
:func:`compare.noise_limit_3d` for the same views at the truth (probe known).
Target: each within 1.15× its limit, the limits and the deviations falling as
views are added.  "no v1" counts the model atoms that view 1 lacks (seen in
two later views); "changed" the atoms flagged as changed (none should be).

    python benchmarks/bench_views.py [--size 256] [--fov 40] [--peak 15] [--draws 1]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _units import load_average  # noqa: E402

from napari_grain3d.core.compare import deviation_3d, noise_limit_3d, truth_for_model  # noqa: E402
from napari_grain3d.core.fit2d import FitSettings, fit_atoms_2d  # noqa: E402
from napari_grain3d.core.reconstruct import reconstruct_3d_views  # noqa: E402
from napari_grain3d.core.samples import sample_views  # noqa: E402
from napari_grain3d.core.types import Aberrations, ProbeParams, ViewGeometry  # noqa: E402

TILTS = (0.0, 20.0, -15.0, 10.0)
AXES = (80.0, 80.0, 60.0)
TARGET = 1.15


def true_geometry(sv):
    p = sv.params
    return ViewGeometry(p["tilt_deg"], p["axis_deg"], p["rotation_deg"], p["scale"],
                        tuple(p["shift_A"]))


def one_draw(size, fov, peak, seed):
    svs = sample_views(TILTS, AXES, peak_counts=peak, size_px=size, fov_A=fov, seed=seed)
    st = svs[0].structure
    fs = FitSettings(probe=ProbeParams(aberrations=Aberrations(C30=1.0e4)), seed=seed)
    t = time.perf_counter()
    models = [fit_atoms_2d(sv.view, fs) for sv in svs]
    t_fit = time.perf_counter() - t
    rows = []
    for n in (2, 3, 4):
        t = time.perf_counter()
        m3 = reconstruct_3d_views([sv.view for sv in svs[:n]], models[:n],
                               tilts_deg=TILTS[:n], axes_deg=AXES[:n - 1], seed=seed)
        wall = time.perf_counter() - t
        truth, ok = truth_for_model(m3, models[0].positions, st.positions, TILTS[0], AXES[0])
        dev = deviation_3d(m3.positions[ok], truth[ok])
        lim = noise_limit_3d(svs[:n], truth[ok], [true_geometry(sv) for sv in svs[:n]])
        rows.append(dict(n=n, atoms=m3.n_atoms, ip=dev["mean_in_plane_A"],
                         ip_lim=lim["mean_in_plane_A"], oop=dev["mean_out_of_plane_A"],
                         oop_lim=lim["mean_out_of_plane_A"],
                         sz=float(np.median(m3.uncertainties[:, 2])),
                         sz_lim=float(np.median(lim["sigma_xyz_A"][:, 2])), wall=wall,
                         changed=len(m3.params.get("changed_atoms") or []),
                         no_v1=int(np.sum(m3.indices[:, 0] < 0))))
    return rows, t_fit


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=256, help="pixels per side (256)")
    ap.add_argument("--fov", type=float, default=40.0, help="field of view in Å (40)")
    ap.add_argument("--peak", type=float, default=15.0, help="peak counts per atom (15)")
    ap.add_argument("--draws", type=int, default=1, help="noise draws (1)")
    a = ap.parse_args(argv)
    print(f"{len(TILTS)} views at {', '.join(f'{t:+g}°' for t in TILTS)}, axes "
          f"{', '.join(f'{x:g}°' for x in AXES)}; {a.size}² px over {a.fov:g} Å, peak "
          f"{a.peak:g} counts; load average {load_average()}")
    hdr = (f"{'draw':>4} {'views':>5} {'atoms':>5} {'ip Å':>7} {'limit':>7} {'×lim':>5} "
           f"{'oop Å':>7} {'limit':>7} {'×lim':>5} {'med σz':>7} {'CR σz':>7} "
           f"{'changed':>7} {'no v1':>5} {'3D s':>6}  verdict")
    print(hdr)
    print("-" * len(hdr))
    worst = 0.0
    for d in range(a.draws):
        rows, t_fit = one_draw(a.size, a.fov, a.peak, 2018 + 7 * d)
        for r in rows:
            ri, ro = r["ip"] / r["ip_lim"], r["oop"] / r["oop_lim"]
            worst = max(worst, ri, ro)
            ok = "PASS" if max(ri, ro) <= TARGET else "FAIL"
            print(f"{d:>4} {r['n']:>5} {r['atoms']:>5} {r['ip']:>7.4f} {r['ip_lim']:>7.4f} "
                  f"{ri:>5.2f} {r['oop']:>7.4f} {r['oop_lim']:>7.4f} {ro:>5.2f} "
                  f"{r['sz']:>7.4f} {r['sz_lim']:>7.4f} {r['changed']:>7} {r['no_v1']:>5} "
                  f"{r['wall']:>6.1f}  "
                  f"{ok}")
        lims = [r["oop_lim"] for r in rows]
        devs = [r["oop"] for r in rows]
        print(f"     out-of-plane limit 2→3→4 views: {lims[0]:.4f} → {lims[1]:.4f} → "
              f"{lims[2]:.4f} Å (×{lims[1] / lims[0]:.2f}, ×{lims[2] / lims[0]:.2f}); "
              f"found {devs[0]:.4f} → {devs[1]:.4f} → {devs[2]:.4f} Å; 2D fits {t_fit:.0f} s")
    print(f"worst ratio {worst:.2f} (target ≤ {TARGET})")
    return 0 if worst <= TARGET else 1


if __name__ == "__main__":
    sys.exit(main())
