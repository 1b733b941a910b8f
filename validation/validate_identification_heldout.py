"""The identification alone, on the held-out runs' 2D fits, against the truth.

``validate_heldout.py`` leaves each run's 2D atoms (``atoms_view{1,2}.csv``),
masks and ``report.json`` in ``validation/out/heldout/<pair>/draw<d>/out``.
This script identifies those 2D models again with the code as it is now
(:func:`napari_grain3d.identify_views`, the reconstruction's own first step,
its default tolerances) and scores the result against the true structure, no
fitting involved, in seconds per run:

* ``correct``: the fraction of identified pairs whose two atoms are the same
  true atom (nearest true projected atom in each view);
* ``found``: identified correct pairs over the *possible* ones, true atoms that
  both fits found (within 0.5 Å) and the identification may use (eligible in
  both views);
* whether the map was flagged ambiguous, and its shift.

A wrong map (``correct`` near 0) along a periodic boundary still gives a
plausible 3D model, but loses the atoms of one period at the overlap's end;
``found`` shows it.

    python validation/validate_identification_heldout.py [--heldout DIR] [--pairs ...]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from validate_heldout import TOL_2D, geometries, load_pair, read_outputs  # noqa: E402

from napari_grain3d import ReconstructSettings, identify_views  # noqa: E402
from napari_grain3d.core.identify import IdentificationError  # noqa: E402
from napari_grain3d.core.types import Model2D, ProbeParams, View  # noqa: E402


def _model(positions, sigma, P, shape):
    n = len(positions)
    return Model2D(positions=positions, intensities=np.ones(n), uncertainties=sigma,
                   Z=np.full(n, 6), probe=ProbeParams(), background=0.0, scale=1.0,
                   pixel_size=P, image_shape=shape)


def score_run(rundir: Path, rec, truth, draw):
    out = rundir / "out"
    (a1, s1), (a2, s2), _, report = read_outputs(out)
    P = rec["pixel_size_A"]
    shape = tuple(rec["shape"])
    used = [v.get("pixel_size_A", P) for v in report.get("views", [{}, {}])]
    geoms = geometries(rec)
    views, models = [], []
    for k, (a, s) in enumerate(((a1, s1), (a2, s2)), 1):
        mask = np.load(out / f"mask_view{k}.npy").astype(bool)
        views.append(View(np.load(rundir / f"view{k}.npy"), used[k - 1], mask=mask,
                          tilt_deg=geoms[k - 1].tilt_deg))
        models.append(_model(a, s, used[k - 1], shape))
    g2 = geoms[1]
    settings = ReconstructSettings(tilt1_deg=geoms[0].tilt_deg, tilt2_deg=g2.tilt_deg,
                                   axis_deg=g2.axis_deg, seed=draw)
    row = dict(pair=rundir.parent.name, draw=draw)
    try:
        ident = identify_views(views, models, settings)
    except IdentificationError as exc:
        row.update(refused=True, message=str(exc)[:200])
        return row
    idn = ident.identifications[0]
    # the truth of each fitted atom: the nearest true projected atom (nominal pixels)
    t = [g.project(truth) for g in geoms]
    ids, near = [], []
    for k, a in enumerate((a1, a2)):
        d, i = cKDTree(t[k]).query(a * (P / used[k]))
        ids.append(i)
        near.append(d < TOL_2D)
    i, j = idn.pairs[:, 0], idn.pairs[:, 1]
    ok = (ids[0][i] == ids[1][j]) & near[0][i] & near[1][j]
    # possible: true atoms both fits found, eligible in both views
    el1, el2 = ident.eligible
    have1 = set(ids[0][near[0] & el1].tolist())
    have2 = set(ids[1][near[1] & el2].tolist())
    possible = len(have1 & have2)
    row.update(refused=False, n_pairs=int(len(idn.pairs)), correct=float(ok.mean()),
               n_correct=int(ok.sum()), n_possible=possible,
               found=float(ok.sum() / max(possible, 1)), ambiguous=bool(idn.ambiguous),
               shift_A=[round(float(v), 2) for v in idn.shift_A],
               matched_fraction=float(idn.matched_fraction))
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--heldout", default=str(HERE / "out" / "heldout"))
    ap.add_argument("--pairs", nargs="*", default=None)
    ap.add_argument("--json", default=None, help="also write the rows here")
    a = ap.parse_args(argv)
    root = Path(a.heldout)
    rows = []
    print(f"{'pair':<28}{'draw':>5}{'pairs':>7}{'correct':>9}{'found':>8}{'possible':>9}"
          f"{'ambig':>7}  shift Å")
    for d in sorted(p for p in root.iterdir() if (p / "pair.json").exists()):
        if a.pairs and d.name not in a.pairs:
            continue
        rec, truth, _, _ = load_pair(d)
        for rundir in sorted(d.glob("draw*")):
            if not (rundir / "out" / "atoms_view2.csv").exists():
                continue
            r = score_run(rundir, rec, truth, int(rundir.name[4:]))
            rows.append(r)
            if r["refused"]:
                print(f"{r['pair']:<28}{r['draw']:>5}  refused: {r['message']}")
            else:
                print(f"{r['pair']:<28}{r['draw']:>5}{r['n_pairs']:>7}{r['correct']:>9.3f}"
                      f"{r['found']:>8.3f}{r['n_possible']:>9}{str(r['ambiguous']):>7}  "
                      f"{r['shift_A']}", flush=True)
    scored = [r for r in rows if not r["refused"]]
    wrong = [r for r in scored if r["correct"] < 0.99]
    short = [r for r in scored if r["found"] < 0.99]
    print(f"{len(rows)} runs: {len(rows) - len(scored)} refused, {len(wrong)} with < 99 % of "
          f"the pairs correct, {len(short)} with < 99 % of the possible pairs found")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
