"""Issue 11's acceptance for ``grain3d relax``: an LCBOP-relaxed ad-dimer,
imaged by abTEM, reconstructed, relaxed again and compared.

For each draw of the held-out ``addimer`` pair (``validation/heldout_set.py``,
reconstructed by ``validation/validate_heldout.py`` into
``validation/out/heldout/addimer/drawK/out``), this runs

    grain3d relax drawK/out/model.extxyz -o drawK/relax --supercell-nm WxH --np N

and scores it against the truth (the ad-dimer LAMMPS relaxed in its own
periodic cell, which abTEM imaged):

* the criterion, on the defect's region (the atoms within 8 Å of the atom
  furthest from the relaxed plane: the ad-dimer and its bump): mean |Δz|
  (reconstructed − relaxed) within the tolerance ``1.25 × √(2/π) × mean σz``
  of the reconstruction's own uncertainties there.  Were the relaxed structure
  the truth, the mean |Δz| would be the reconstruction's own mean |error|,
  E|N(0, σz²)| = σz √(2/π); the factor 1.25 allows the σz's own calibration
  (the held-out 3D out-of-plane ratio to the limit was 0.85–0.98 for this
  pair), the sampling of a mean over ~60 atoms (±8 %) and how well the
  relaxation reproduces the truth there (0.04 Å, relaxing the exact truth
  again, in quadrature with σz ≈ 0.17 Å: +3 %).  Over the whole field the same
  numbers are printed, not judged: farther from the defect a relaxed sheet's
  gentle ripples depend on its boundary (the truth's own periodic cell, not
  the 72 × 62 nm sheet), and even the exact truth relaxed again moves there;
* that the relaxation reproduces the ad-dimer's out-of-plane distortion:
  mean |Δz| between the relaxed model and the truth (same atoms, after a rigid
  alignment), and whether the two atoms furthest from the plane in the relaxed
  model are the truth's two (the ad-atoms).

    python validation/validate_relax_addimer.py [--draws 0 1 2] [--supercell-nm 72x62]
        [--np 2] [--rescore]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.dont_write_bytecode = True

from validate_heldout import TOL_2D, geometries, load_pair, read_outputs  # noqa: E402

from napari_grain3d.core.compare import truth_for_model  # noqa: E402
from napari_grain3d.core.relax_model import _kabsch  # noqa: E402

HERE = Path(__file__).resolve().parent
FACTOR = 1.25


def score(pair_dir: Path, draw: int, relax_dir: Path):
    rec, truth, _, _ = load_pair(pair_dir)
    (a1, _), _, model, report = read_outputs(pair_dir / f"draw{draw}" / "out")
    g = geometries(rec)[0]
    P = rec["pixel_size_A"]
    used = report["views"][0].get("pixel_size_A", P)
    truth_m, ok = truth_for_model(model, a1 * (P / used), truth, g.tilt_deg, g.axis_deg,
                                  tolerance_A=TOL_2D)
    rj = json.loads((relax_dir / "relax.json").read_text())
    s = rj["summary"]
    dev = np.genfromtxt(relax_dir / "deviations.csv", delimiter=",", names=True)
    relaxed = np.c_[dev["x_relaxed_A"], dev["y_relaxed_A"], dev["z_relaxed_A"]]
    sz = dev["sigma_z_A"]
    near = s["defect_region"]
    r_near = np.linalg.norm(relaxed[:, :2] - np.asarray(near["centre_A"]), axis=1) \
        <= near["radius_A"]
    tol = FACTOR * np.sqrt(2 / np.pi) * float(np.mean(sz[r_near]))
    # relaxed vs truth, on the model's atoms that have a true counterpart
    R, t = _kabsch(relaxed[ok], truth_m[ok])
    rel_t = relaxed[ok] @ R.T + t
    dz_truth = np.abs(rel_t[:, 2] - truth_m[ok, 2])
    R2, t2 = _kabsch(model.positions[ok], truth_m[ok])
    rec_t = model.positions[ok] @ R2.T + t2
    zt = truth_m[ok, 2] - np.median(truth_m[ok, 2])
    top_truth = set(np.flatnonzero(ok)[np.argsort(-np.abs(zt))[:2]].tolist())
    near_ok = r_near[ok]
    dz_rec_truth = np.abs(rec_t[:, 2] - truth_m[ok, 2])
    return dict(draw=draw, n_atoms=int(len(relaxed)), n_matched_truth=int(ok.sum()),
                n_defect_region=int(r_near.sum()),
                defect_mean_abs_dz_A=near["mean_abs_dz_A"], tolerance_A=tol,
                pass_tolerance=bool(near["mean_abs_dz_A"] <= tol),
                defect_expected_from_sigma_A=np.sqrt(2 / np.pi) * float(np.mean(sz[r_near])),
                defect_relaxed_vs_truth_mean_abs_dz_A=float(dz_truth[near_ok].mean()),
                defect_reconstructed_vs_truth_mean_abs_dz_A=float(dz_rec_truth[near_ok].mean()),
                mean_abs_dz_A=s["mean_abs_dz_A"],
                expected_from_sigma_A=np.sqrt(2 / np.pi) * float(np.mean(sz)),
                relaxed_vs_truth_mean_abs_dz_A=float(dz_truth.mean()),
                reconstructed_vs_truth_mean_abs_dz_A=float(dz_rec_truth.mean()),
                adatoms_furthest_in_relaxed=top_truth == set(s["furthest_from_plane_relaxed"][:2]),
                adatom_height_truth_A=float(np.abs(zt).max()),
                supercell_nm=rj["embedding"]["supercell_nm"], n_supercell=rj["embedding"]["n_atoms"],
                stages=[{k: st.get(k) for k in ("n_atoms", "steps", "wall_s", "fmax_eV_A",
                                                 "converged", "n_ranks", "stress_N_m")}
                        for st in rj["relax"]["stages"]])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--heldout", default=str(HERE / "out" / "heldout"))
    ap.add_argument("--draws", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--supercell-nm", default="72x62")
    ap.add_argument("--np", type=int, default=2)
    ap.add_argument("--rescore", action="store_true", help="score existing relax folders")
    args = ap.parse_args(argv)
    pair = Path(args.heldout) / "addimer"
    if not (pair / "pair.json").exists():
        sys.exit(f"{pair} not found: run validation/heldout_set.py and validate_heldout.py")
    exe = Path(sys.executable).parent / "grain3d"
    rows = []
    for d in args.draws:
        model = pair / f"draw{d}" / "out" / "model.extxyz"
        out = pair / f"draw{d}" / f"relax_{args.supercell_nm}"
        if not args.rescore or not (out / "relax.json").exists():
            t = time.perf_counter()
            p = subprocess.run([str(exe), "relax", str(model), "-o", str(out), "--supercell-nm",
                                args.supercell_nm, "--np", str(args.np), "-q"],
                               capture_output=True, text=True)
            print(f"draw {d}: grain3d relax rc {p.returncode}, {time.perf_counter() - t:.0f} s; "
                  f"{p.stdout.strip().splitlines()[0] if p.stdout.strip() else p.stderr[-300:]}",
                  flush=True)
            if p.returncode != 0:
                continue
        rows.append(score(pair, d, out))
    print(f"\nad-dimer relaxed in a {args.supercell_nm} nm supercell; tolerance = {FACTOR} × "
          "√(2/π) × mean σz of the reconstruction")
    print("mean |Δz| in Å: recon−relaxed, the tolerance, relaxed−truth, recon−truth; "
          "first within 8 Å of the ad-dimer (judged), then over the whole model")
    print(f"{'draw':>4} | {'r−x':>6} {'tol':>6} {'pass':>5} {'x−t':>6} {'r−t':>6} | "
          f"{'r−x':>6} {'x−t':>6} {'r−t':>6} | {'ad-atoms top':>12} {'atoms':>7} {'stage-2 s':>9}")
    for r in rows:
        print(f"{r['draw']:>4} | {r['defect_mean_abs_dz_A']:6.3f} {r['tolerance_A']:6.3f} "
              f"{str(r['pass_tolerance']):>5} {r['defect_relaxed_vs_truth_mean_abs_dz_A']:6.3f} "
              f"{r['defect_reconstructed_vs_truth_mean_abs_dz_A']:6.3f} | "
              f"{r['mean_abs_dz_A']:6.3f} {r['relaxed_vs_truth_mean_abs_dz_A']:6.3f} "
              f"{r['reconstructed_vs_truth_mean_abs_dz_A']:6.3f} | "
              f"{str(r['adatoms_furthest_in_relaxed']):>12} {r['n_supercell']:>7} "
              f"{r['stages'][-1]['wall_s']:9.0f}")
    out = pair / f"relax_scores_{args.supercell_nm}.json"
    out.write_text(json.dumps(rows, indent=2, default=float))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
