"""False flags of the change detector on the held-out abTEM set (issue 12).

Nothing changes between the two views of a held-out pair, so every atom that
:func:`napari_grain3d.core.changes.changed_atoms` flags there is a false flag.
This reads the 2D atoms that ``validation/validate_heldout.py`` left in each
run folder (``validation/out/heldout/<pair>/draw<k>/out/atoms_view{1,2}.csv``,
with the masks and field sizes from ``report.json``), identifies the views as
``grain3d reconstruct`` does (nominal 0°/20° about 15°) and runs the detector.
No fitting: run ``validate_heldout.py`` first.

    python validation/validate_changes_heldout.py [--heldout validation/out/heldout]
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys

import numpy as np

from napari_grain3d.core.changes import changed_atoms
from napari_grain3d.core.identify import eligible_atoms, identify_atoms
from napari_grain3d.core.network import bond_network


def run_folder(d):
    rep = json.load(open(os.path.join(d, "report.json")))
    p = []
    for k in (1, 2):
        a = np.genfromtxt(os.path.join(d, f"atoms_view{k}.csv"), delimiter=",", names=True)
        p.append(np.c_[a["x_A"], a["y_A"]])
    fields = [(tuple(v["shape"]), v["pixel_size_A"]) for v in rep["views"]]
    valid = []
    for k in (1, 2):
        f = os.path.join(d, f"mask_view{k}.npy")
        m = np.load(f) if os.path.exists(f) else None
        valid.append(None if m is None or m.size == 0 else ~m)
    edge = rep["params"]["reconstruct"].get("edge_used_A", 0.5)
    nets = [bond_network(q) for q in p]
    el = [eligible_atoms(q, P, sh, v, edge) for q, (sh, P), v in zip(p, fields, valid)]
    idn = identify_atoms(p[0], p[1], 0.0, 20.0, 15.0, nets[0], nets[1], el[0], el[1],
                         fields=fields)
    ch = changed_atoms(p[0], p[1], nets[0], nets[1], idn.pairs, idn.matrix, idn.shift_A,
                       fields, tuple(valid))
    return idn, ch


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--heldout", default="validation/out/heldout")
    a = ap.parse_args(argv)
    runs = sorted(glob.glob(os.path.join(a.heldout, "*", "draw*", "out", "atoms_view1.csv")))
    if not runs:
        print(f"no runs under {a.heldout}: run validation/validate_heldout.py first")
        return 2
    total = n_runs = 0
    print(f"{'pair':26s} {'draw':5s} {'matched':>8s} {'flagged':>8s}")
    for f in runs:
        d = os.path.dirname(f)
        pair, draw = d.split(os.sep)[-3], d.split(os.sep)[-2]
        idn, ch = run_folder(d)
        total += ch.n_flagged
        n_runs += 1
        kinds = ", ".join(sorted({r["kind"] for r in ch.records}))
        print(f"{pair:26s} {draw:5s} {idn.matched_fraction:8.4f} {ch.n_flagged:8d}  {kinds}")
    print(f"{n_runs} runs, {total} atoms flagged (all false: nothing changed between the views)")
    return 0 if total == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
