"""Write ``tests/data/corrugated_512_fits.npz`` (issue 21): the 2D fits of one
held-out run of the 512² corrugated pair, with the true atom of each fitted atom.

Needs the pair made by ``heldout_set.py --pairs gb_13.2_annealed_kink14_bump_512``
and its draw 0 run by ``validate_heldout.py --pairs gb_13.2_annealed_kink14_bump_512``.
Stored per view k: ``positions{k}`` and ``sigma{k}`` (Å, float32, from
``atoms_view{k}.csv``), ``true_index{k}`` (the nearest projected true atom
within 0.5 Å, −1 where none), plus ``shape``, ``pixel_size`` and
``true_shift_A`` (view 2's).

    .venv-validation/bin/python validation/make_corrugated_testdata.py
"""

import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from validate_heldout import geometries  # noqa: E402

PAIR = HERE / "out" / "heldout" / "gb_13.2_annealed_kink14_bump_512"
OUT = HERE.parent / "tests" / "data" / "corrugated_512_fits.npz"


def main():
    rec = json.loads((PAIR / "pair.json").read_text())
    truth = np.load(PAIR / "truth.npz")["positions"]
    out = {}
    for k, g in enumerate(geometries(rec), 1):
        a = np.genfromtxt(PAIR / f"draw0/out/atoms_view{k}.csv", delimiter=",", names=True)
        p = np.c_[a["x_A"], a["y_A"]]
        dist, j = cKDTree(g.project(truth)).query(p)
        out[f"positions{k}"] = p.astype(np.float32)
        out[f"sigma{k}"] = np.c_[a["sigma_x_A"], a["sigma_y_A"]].astype(np.float32)
        out[f"true_index{k}"] = np.where(dist < 0.5, j, -1).astype(np.int32)
        print(f"view {k}: {len(p)} atoms, {np.mean(dist < 0.5):.1%} on a true atom")
    out.update(shape=np.array(rec["shape"]), pixel_size=np.array(rec["pixel_size_A"]),
               true_shift_A=np.array(rec["views"][1]["geometry"]["shift_A"]))
    np.savez_compressed(OUT, **out)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
