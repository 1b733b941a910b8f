"""Where a low-dose 2D fit's "missed" and "invented" atoms come from (issue 23).

Fits one synthetic view of a known structure (the 3D acceptance test's kinked
21.8° boundary or its Stone–Wales bump, 256² px at 0.156 Å, sample probe) at
a fraction of the paper-SNR dose and prints

* 2D recall and precision within 0.5 Å;
* the histogram of every fitted atom's distance to its nearest true atom,
  beside the Rayleigh distribution that the fit's own Cramér–Rao σ predicts
  (a tail beyond it is where the fit is not at its limit);
* for each true atom with no fitted atom within 0.5 Å: the loss change of
  adding one there, raw and with its three nearest atoms polished, and how
  far the nearest fitted atom is; for each fitted atom with no true atom
  within 0.5 Å, the loss change of removing it (positive: the image needs it).

Usage::

    python validation/low_dose_position_tail.py --kind kink --view 1 --dose-fraction 0.111
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from napari_grain3d.core.compare import detection_score, in_field, match_points
from napari_grain3d.core.fit2d import FitSettings, fit_atoms_2d
from napari_grain3d.core.fit2d.structure import _Structure
from napari_grain3d.core.image_model import ImageModel
from napari_grain3d.core.samples import SAMPLE_PROBE
from napari_grain3d.core.simulate import synthetic_view
from napari_grain3d.core.types import Aberrations, ProbeParams

# the structures, field and dose of the 3D acceptance test (one definition)
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_acceptance_3d import AXIS, N_PX, P, PEAK, TILT2, structure  # noqa: E402

BACKGROUND = 3.0          # the paper-SNR dose's background, with PEAK


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kind", choices=["kink", "bump"], default="kink")
    ap.add_argument("--view", type=int, choices=[1, 2], default=1)
    ap.add_argument("--dose-fraction", type=float, default=1 / 9)
    ap.add_argument("--seed", type=int, default=10)
    a = ap.parse_args()
    st = structure(a.kind)
    tilt, extra = (0.0, {}) if a.view == 1 else (TILT2, dict(shift_A=(1.5, -2.0), rotation_deg=3.0, scale=1.01))
    sv = synthetic_view(st, tilt_deg=tilt, seed=a.seed + a.view, shape=(N_PX, N_PX), pixel_size=P,
                        probe=SAMPLE_PROBE, axis_deg=AXIS, peak_counts=PEAK * a.dose_fraction,
                        background=BACKGROUND * a.dose_fraction, **extra)
    t0 = time.perf_counter()
    m = fit_atoms_2d(sv.view, FitSettings(probe=ProbeParams(aberrations=Aberrations(C30=1.0e4)), seed=1))
    # scored up to the view's common translation (issue 8: a coma-like shift of a
    # whole view is not observable with the probe unknown): the truth is moved
    # into the fit's frame
    m0 = match_points(sv.truth_A, m.positions, 0.7)
    common = m0.errors.mean(axis=0) if len(m0.pairs) else np.zeros(2)
    truth = sv.truth_A + common
    d = detection_score(truth, m.positions, P, (N_PX, N_PX))
    print(f"{a.kind}, view {a.view}, dose × {a.dose_fraction:.3g}: fit {time.perf_counter() - t0:.1f} s; "
          f"common shift ({common[0]:+.3f}, {common[1]:+.3f}) Å removed; recall {d.recall:.3f}, "
          f"precision {d.precision:.3f} ({d.n_truth} true, {d.n_found} found)")

    fin = in_field(m.positions, P, (N_PX, N_PX), 0.5)
    dist = cKDTree(truth).query(m.positions[fin])[0]
    sig = float(np.median(np.sqrt(np.mean(m.uncertainties[fin] ** 2, axis=1))))
    edges = np.arange(0.0, 1.05, 0.1)
    h, _ = np.histogram(dist, edges)
    ray = len(dist) * -np.diff(np.exp(-edges ** 2 / (2 * sig ** 2)))
    print(f"distance to the nearest true atom (median Cramér–Rao σ {sig:.3f} Å per coordinate):")
    print("| Å | atoms | Rayleigh(σ) |\n|---|---:|---:|")
    for lo, n, r in zip(edges[:-1], h, ray):
        print(f"| {lo:.1f}–{lo + 0.1:.1f} | {n} | {r:.1f} |")

    # the fit's own loss around the misses, with its final probe
    prob = ImageModel(sv.view, FitSettings(probe=m.probe, seed=1))
    table = prob.table(prob.probe_vector(m.probe))
    pos, amp = m.positions / P, m.intensities
    S = _Structure(prob, table, pos, amp, m.background, np.random.default_rng(0))
    mt = match_points(truth, m.positions, 0.5)
    tin = in_field(truth, P, (N_PX, N_PX), 0.5)
    t_ok = np.zeros(len(truth), bool)
    t_ok[mt.pairs[:, 0]] = True
    f_ok = np.zeros(len(pos), bool)
    f_ok[mt.pairs[:, 1]] = True
    a0 = float(np.median(amp))
    tree = S._tree()
    rows = []
    for k in np.nonzero(tin & ~t_ok)[0]:
        xy = tuple(truth[k] / P)
        nb = S._neighbours([xy], set(), tree)
        dLp, _ = S._polished(nb, [(tuple(pos[n]), amp[n]) for n in nb] + [(xy, a0)])
        rows.append((S._delta([xy], [a0], False), dLp, tree.query(xy)[0] * P))
    pct = (10, 50, 90)
    if rows:
        r = np.array(rows)
        print(f"{len(r)} true atoms missed: adding one there changes the loss by "
              f"{np.percentile(r[:, 0], pct).round(1)} raw, {np.percentile(r[:, 1], pct).round(1)} "
              f"polished (10/50/90 %); nearest fitted atom {np.percentile(r[:, 2], pct).round(2)} Å")
    inv = np.nonzero(fin & ~f_ok)[0]
    if len(inv):
        rem = np.array([S._delta([pos[j]], [-amp[j]], False) for j in inv])
        near = cKDTree(truth).query(m.positions[inv])[0]
        print(f"{len(inv)} fitted atoms with no true atom within 0.5 Å: removing one changes the "
              f"loss by {np.percentile(rem, pct).round(1)}; nearest true atom "
              f"{np.percentile(near, pct).round(2)} Å")
    ok = np.nonzero(fin & f_ok)[0]
    rem_ok = np.array([S._delta([pos[j]], [-amp[j]], False) for j in ok])
    print(f"{len(ok)} fitted atoms matched: removing one changes the loss by "
          f"{np.percentile(rem_ok, (1, 10, 50)).round(1)} (1/10/50 %)")


if __name__ == "__main__":
    main()
