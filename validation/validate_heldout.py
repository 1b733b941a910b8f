"""Score the pipeline on the held-out abTEM set (issue 8 acceptance).

Reads the clean abTEM images that ``validation/heldout_set.py`` cached under
``--heldout`` (default ``validation/out/heldout/<pair>/``), and for every pair
and noise draw:

1. blurs the clean image by a Gaussian source of ``--source-sigma`` (0.3 Å)
   standard deviation (abTEM has no source size), crops the padding, and draws
   counts = Poisson(dose × detected fraction) at ``--dose`` 15,000 e/px; the
   noisy images are saved as ``view{1,2}.npy`` in the run folder;
2. runs ``grain3d reconstruct view1.npy view2.npy --pixel-size 0.16 --tilt1 0
   --tilt2 20 --tilt-axis 15 --seed DRAW`` exactly as a user would (default
   options; nominal pixel size, tilts and axis), in a subprocess, timed;
3. scores its outputs (``atoms_view*.csv``, ``model.extxyz``,
   ``report.json``) against the true structure:

Where ``grain3d reconstruct`` refuses a pair, ``grain3d fit2d`` is run on each
view (first draw by default, ``--fit2d-on-refusal``) so that the 2D scores
still exist; they are marked as such.

* 2D, per view (positions in image pixels at the nominal pixel size, should
  the pipeline have used a lattice-measured one; the one used is recorded):
  recall and precision within 0.5 Å of the true projected
  positions ≥ 0.5 Å inside the field (``compare.detection_score``); the mean
  position deviation |Δ| of the matched atoms against the mean of the fit's
  own Cramér–Rao prediction ``E|Δ| = sqrt(π/2 · mean(σx², σy²))`` per atom (as
  ``tests/test_acceptance_2d.py``).  Targets: recall ≥ 99.8 %, ratio ≤ 1.2.
* 3D: the mean in-plane and out-of-plane deviation after rigid alignment
  (``compare.truth_for_model`` + ``compare.deviation_3d``) against the two-view
  limit at the truth (``compare.noise_limit_3d`` with the true geometry, the
  true probe — point-reflected, see ``heldout_set.point_reflected`` — and the
  dose, atom intensity and background of the project's model fitted to the
  clean abTEM image at the true atoms).  Targets ≤ 1.15×.  Also the limit from
  the model's own ``sigma_xyz`` (Monte Carlo after the same alignment), for
  reference.  Recall ≥ 99 %: true atoms inside the overlap of both fields that
  have a model atom (matched through view 1 within 0.5 Å); "inside" is ≥ 0.5 Å
  from both fields' edges, as for the 2D recall (also shown ≥ 2 Å inside).  No interior atom
  missing: true atoms ≥ 3 Å inside both fields with no model atom within 0.7 Å
  (x, y of view 1).  ``matched_fraction`` (report.json) ≥ 99 %.  θ within 0.5°
  and α within 1° of the structure's, measured by the same
  ``analyze_boundary`` on the true atoms of the overlap (a rippled grain's
  plane is not the one it was built with; the structure file's own θ and α are
  in the JSON as ``info_*``); no boundary (θ None) where it has none.
  For the ad-dimer every atom more than 1 Å above the mean plane must be in the
  model.  The pristine ``periodic`` pair must be refused (non-zero exit with a
  message); any other refusal fails every criterion of that run.

Masks and more views.  A view whose record has a ``mask_file`` (the
``_masked`` pairs) gets it through ``--masks`` (the other views ``none``;
pairs without masks run as before, the CLI's default ``auto``); its true and
found atoms within 0.5 Å of the mask are not scored (2D), and the 3D
deviations, their limit (the masked view's pixels dropped), the overlap,
recall and interior atoms are those away from every mask.  A record of
three or more views runs them all (``--tilts``, ``--tilt-axis`` or
``--tilt-axes``), and the limit is over all of them; ``--first-views 2``
runs only its first two (``draw<d>_first2/``, row ``<pair>_first2``; the
same noise draws).  Per run also: the registration's shift error (the
identification's ``shift_A`` against the view's true ``shift_A``; also
against the affine shift of the true projections, which differs where the
sample is not at z = 0), ``matched_fraction``, the atoms flagged as changed
(``changed_atoms`` of report.json) and whether the identification is
``ambiguous``.

Prints one table (rows: pair × draw) with PASS/FAIL per criterion, and the
wall time per run; writes ``scores.csv`` and ``scores.json`` into
``--heldout``.  ``--rescore`` reuses the runs that exist (``cli.json``) and runs
only the missing ones; without it every run is repeated (do that after the
pipeline changed).

    python validation/validate_heldout.py [--heldout DIR] [--pairs NAME ...]
        [--draws 3] [--dose 15000] [--source-sigma 0.3] [--rescore] [--first-views K]
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
import time
import zlib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from scipy.ndimage import gaussian_filter
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.dont_write_bytecode = True

from napari_grain3d.core import geometry  # noqa: E402
from napari_grain3d.core.compare import (detection_score, deviation_3d, in_field,  # noqa: E402
                                         truth_for_model)
from napari_grain3d.core.types import Aberrations, ProbeParams, ViewGeometry  # noqa: E402

HERE = Path(__file__).resolve().parent
TOL_2D, TOL_MISSING, EDGE_A = 0.5, 0.7, 3.0
TARGETS = dict(recall_2d=0.998, ratio_2d=1.2, ratio_3d=1.15, recall_3d=0.99,
               matched_fraction=0.99, theta_deg=0.5, kink_deg=1.0)


# --------------------------------------------------------------------------- #
# Inputs
# --------------------------------------------------------------------------- #
def load_pair(d: Path):
    rec = json.loads((d / "pair.json").read_text())
    t = np.load(d / "truth.npz")
    clean = [np.load(d / v["clean_file"]) for v in rec["views"]]
    return rec, t["positions"], t["Z"], clean


def load_masks(d: Path, rec):
    """Each view's contamination mask (bool, True = masked) or None."""
    return [np.load(d / v["mask_file"]).astype(bool) if v.get("mask_file") else None
            for v in rec["views"]]


def unmasked(pos_A, mask, P, margin_A=0.0):
    """(N,) bool: positions (Å, image frame) at least ``margin_A`` from every
    masked pixel (all True without a mask; outside the image counts as free)."""
    pos_A = np.asarray(pos_A, float)
    if mask is None or not mask.any():
        return np.ones(len(pos_A), bool)
    from scipy.ndimage import distance_transform_edt

    dist = distance_transform_edt(~mask) * P
    H, W = mask.shape
    c = np.rint(pos_A[:, 0] / P).astype(int)
    r = np.rint(pos_A[:, 1] / P).astype(int)
    inside = (c >= 0) & (c < W) & (r >= 0) & (r < H)
    out = np.ones(len(pos_A), bool)
    out[inside] = dist[r[inside], c[inside]] >= max(margin_A, 1e-9)
    return out


def geometries(rec):
    return [ViewGeometry(g["tilt_deg"], g["axis_deg"], g["rotation_deg"], g["scale"],
                         tuple(g["shift_A"])) for g in (v["geometry"] for v in rec["views"])]


def noisy_images(rec, clean, name, draw, dose, source_sigma_A):
    """Source blur, crop, Poisson counts; deterministic per (pair, draw)."""
    pad = rec["pad_px"]
    P = rec["pixel_size_A"]
    out, expected = [], []
    for k, img in enumerate(clean, 1):
        blurred = gaussian_filter(img, source_sigma_A / P, mode="nearest") if source_sigma_A else img
        lam = dose * blurred[pad:-pad, pad:-pad]
        rng = np.random.default_rng(zlib.crc32(f"{name}/draw{draw}/view{k}".encode()))
        out.append(rng.poisson(lam).astype(np.float64))
        expected.append(lam)
    return out, expected


# --------------------------------------------------------------------------- #
# Running the CLI
# --------------------------------------------------------------------------- #
_BROKEN_TREE = ("SyntaxError", "IndentationError", "ImportError", "ModuleNotFoundError")


def mask_args(d: Path, rec, K: int):
    """``--masks M1,…,MK`` where a view of the record has a mask (a view
    without one gets ``none``); nothing where none has (the CLI's default)."""
    files = [v.get("mask_file") for v in rec["views"][:K]]
    if not any(files):
        return []
    return ["--masks", ",".join(str(d / f) if f else "none" for f in files)]


def run_cli(rundir: Path, rec, seed: int, K: int = 2, pairdir: Path | None = None):
    exe = Path(sys.executable).parent / "grain3d"
    gs = [v["geometry"] for v in rec["views"][:K]]
    g2 = gs[1]
    images = [str(rundir / f"view{k}.npy") for k in range(1, K + 1)]
    if K == 2:
        geo = ["--tilt1", "0", "--tilt2", f"{g2['tilt_deg']:g}", "--tilt-axis",
               f"{g2['axis_deg']:g}"]
    else:
        geo = ["--tilts", ",".join(f"{g['tilt_deg']:g}" for g in gs)]
        axes = [g["axis_deg"] for g in gs[1:]]
        geo += (["--tilt-axis", f"{axes[0]:g}"] if len(set(axes)) == 1 else
                ["--tilt-axes", ",".join(f"{a:g}" for a in axes)])
    cmd = [str(exe), "reconstruct", *images, "--pixel-size", f"{rec['pixel_size_A']:g}", *geo,
           *mask_args(pairdir or rundir.parent, rec, K),
           "--seed", str(seed), "-o", str(rundir / "out"), "-q"]
    # the working tree changes under a long run: record what ran
    git = ["git", "-C", str(HERE.parent)]
    commit = subprocess.run(git + ["rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    dirty = subprocess.run(git + ["status", "--porcelain", "--", "src"], capture_output=True,
                           text=True).stdout.split("\n")
    for attempt in range(12):
        t = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t
        # other people edit the tree while this runs: a half-written module is
        # not a result; wait for it to be whole again
        if p.returncode == 0 or not any(e in p.stderr for e in _BROKEN_TREE):
            break
        print(f"    the package did not import ({p.stderr.strip().splitlines()[-1][:120]}); "
              f"retrying in 60 s", flush=True)
        time.sleep(60)
    status = dict(command=" ".join(cmd[1:]), returncode=p.returncode, wall_s=wall,
                  commit=commit, uncommitted_src=[d.strip() for d in dirty if d.strip()],
                  finished_utc=time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
                  stdout=p.stdout[-4000:], stderr=p.stderr[-4000:])
    (rundir / "cli.json").write_text(json.dumps(status, indent=2))
    return status


def run_fit2d(rundir: Path, rec, seed: int, K: int = 2, pairdir: Path | None = None):
    """``grain3d fit2d`` on each view, for the 2D scores of a refused pair."""
    exe = Path(sys.executable).parent / "grain3d"
    margs = mask_args(pairdir or rundir.parent, rec, K)
    masks = margs[1].split(",") if margs else [None] * K
    for k in range(1, K + 1):
        out = rundir / f"fit2d_view{k}"
        if (out / "atoms.csv").exists():
            continue
        cmd = [str(exe), "fit2d", str(rundir / f"view{k}.npy"), "--pixel-size",
               f"{rec['pixel_size_A']:g}", "--seed", str(seed), "-o", str(out), "-q"]
        if masks[k - 1] is not None:
            cmd += ["--mask", masks[k - 1]]
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0:
            print(f"    grain3d fit2d view {k} failed: {p.stderr.strip()[-200:]}", flush=True)


def read_fit2d(rundir: Path, k: int):
    a = np.atleast_1d(np.genfromtxt(rundir / f"fit2d_view{k}" / "atoms.csv", delimiter=",",
                                    names=True))
    return np.c_[a["x_A"], a["y_A"]], np.c_[a["sigma_x_A"], a["sigma_y_A"]]


def read_view_atoms(outdir: Path, k: int):
    a = np.atleast_1d(np.genfromtxt(outdir / f"atoms_view{k}.csv", delimiter=",", names=True))
    return np.c_[a["x_A"], a["y_A"]], np.c_[a["sigma_x_A"], a["sigma_y_A"]]


def read_outputs(outdir: Path):
    from ase.io import read

    def atoms(k):
        a = np.genfromtxt(outdir / f"atoms_view{k}.csv", delimiter=",", names=True)
        a = np.atleast_1d(a)
        return (np.c_[a["x_A"], a["y_A"]], np.c_[a["sigma_x_A"], a["sigma_y_A"]])

    m = read(outdir / "model.extxyz", format="extxyz")
    model = SimpleNamespace(positions=m.get_positions(), sigma=m.arrays.get("sigma_xyz"),
                            index1=m.arrays["index_view1"].astype(int),
                            index2=m.arrays["index_view2"].astype(int))
    report = json.loads((outdir / "report.json").read_text())
    try:       # atoms added in 3D (index_view1 −1) are placed in view 1 by its geometry
        g1 = dict(report["views"][0]["geometry"])
        g1["shift_A"] = tuple(g1["shift_A"])
        model.geometry1 = ViewGeometry(**g1)
    except (KeyError, IndexError, TypeError):
        pass
    return atoms(1), atoms(2), model, report


# --------------------------------------------------------------------------- #
# Scoring
# --------------------------------------------------------------------------- #
def efficient_ratio(sigma, common_cov, n=2000, seed=0):
    """What an efficient, unbiased fit would score: the ratio mean |Δ| / mean
    E|Δ| of errors drawn from the fit's own covariance (one common offset
    ~ N(0, common_cov) shared by all atoms, plus each atom's remaining
    independent part).  Returns (median, 95th percentile, P(ratio ≤ 1.2))."""
    rng = np.random.default_rng(seed)
    C = np.asarray(common_cov, float)
    own = np.sqrt(np.clip(sigma**2 - np.diag(C), 0, None))
    e_mean = np.mean(np.sqrt(np.pi / 2 * np.mean(sigma**2, axis=1)))
    c = rng.multivariate_normal(np.zeros(2), C, size=n)
    r = np.array([np.mean(np.hypot(*(ci + rng.normal(size=own.shape) * own).T)) / e_mean
                  for ci in c])
    return float(np.median(r)), float(np.quantile(r, 0.95)), float(np.mean(r <= 1.2))


def score_2d(truth_A, found, sigma, P, shape, common_cov=None):
    ds = detection_score(truth_A, found, P, shape, tolerance_A=TOL_2D)
    pairs = ds.match.pairs
    sel = in_field(truth_A[pairs[:, 0]], P, shape, 0.5)
    err = ds.match.errors[sel]
    crb = sigma[pairs[sel, 1]]
    mean_err = float(np.mean(np.hypot(*err.T))) if len(err) else float("nan")
    mean_crb = float(np.mean(np.sqrt(np.pi / 2 * np.mean(crb**2, axis=1)))) if len(err) \
        else float("nan")
    # The image fixes where the atoms are relative to each other, not where the
    # whole set sits: a common shift trades off against the probe's odd
    # aberrations (coma moves an atom's image), which the per-atom Cramér–Rao
    # limit holds known.  So also the deviation with the common shift removed.
    shift = err.mean(axis=0) if len(err) else np.zeros(2)
    mean_rel = float(np.mean(np.hypot(*(err - shift).T))) if len(err) else float("nan")
    out = dict(recall=ds.recall, precision=ds.precision, n_truth=ds.n_truth,
               n_found=ds.n_found, mean_dev_A=mean_err, mean_crlb_A=mean_crb,
               ratio=mean_err / mean_crb, common_shift_A=[float(v) for v in shift],
               mean_dev_rel_A=mean_rel, ratio_rel=mean_rel / mean_crb)
    if common_cov is not None and len(err):
        # is the common offset as uncertain as the fit says?  d² ~ χ²(2) if so
        C = np.asarray(common_cov, float)
        out["common_sd_pred_A"] = [float(v) for v in np.sqrt(np.diag(C))]
        out["common_d2"] = float(shift @ np.linalg.solve(C, shift))
        med, q95, p = efficient_ratio(crb, C)
        out.update(efficient_ratio_median=med, efficient_ratio_q95=q95,
                   efficient_p_pass=p)
    return out


def true_views(rec, truth, Z, expected, geoms, masks=None):
    """SyntheticView-like records for ``compare.noise_limit_3d``: the true
    probe, and one atom intensity and a background fitted (linear least
    squares) to the noise-free image at the true atoms.  A masked view's
    image has the mask (its pixels carry no information), the fit uses the
    pixels outside it, and atoms more than 1 Å inside it are left out."""
    from heldout_set import point_reflected

    from napari_grain3d.core.probe import footprint_table
    from napari_grain3d.core.simulate import render
    from napari_grain3d.core.types import View

    P = rec["pixel_size_A"]
    out = []
    masks = masks or [None] * len(geoms)
    for v, g, lam, mask in zip(rec["views"], geoms, expected, masks):
        probe = ProbeParams(aberrations=point_reflected(Aberrations(**v["aberrations"])),
                            source_sigma_A=rec["source_sigma_A"])
        px = g.project(truth) / P
        H, W = lam.shape
        r = 2.5 / P + 2
        near = ((px[:, 0] > -r) & (px[:, 0] < W - 1 + r) & (px[:, 1] > -r)
                & (px[:, 1] < H - 1 + r))
        if mask is not None:     # keep atoms within 1 Å of a pixel that counts
            from scipy.ndimage import distance_transform_edt

            inside = distance_transform_edt(mask) * P
            c = np.clip(np.rint(px[:, 0]).astype(int), 0, W - 1)
            rr = np.clip(np.rint(px[:, 1]).astype(int), 0, H - 1)
            near &= inside[rr, c] <= 1.0
        px = px[near]
        table = footprint_table(probe, P)
        m = render(lam.shape, px, 1.0, table, 0.0)
        sel = np.ones(m.size, bool) if mask is None else ~mask.ravel()
        A = np.c_[m.ravel()[sel], np.ones(sel.sum())]
        (s, b), *_ = np.linalg.lstsq(A, lam.ravel()[sel], rcond=None)
        out.append(SimpleNamespace(view=View(lam, P, mask=mask), probe=probe, truth_px=px,
                                   truth_A=px * P, amplitudes=np.full(len(px), s),
                                   background=float(b), model_fit=dict(scale=s, background=b)))
    return out


def mc_limit(truth, sig, n=100, seed=0):
    rng = np.random.default_rng(seed)
    ip, oop = [], []
    for _ in range(n):
        d = deviation_3d(truth + rng.normal(size=truth.shape) * sig, truth)
        ip.append(d["mean_in_plane_A"])
        oop.append(d["mean_out_of_plane_A"])
    return float(np.mean(ip)), float(np.mean(oop))


def plane_residual(pos):
    A = np.c_[pos[:, 0], pos[:, 1], np.ones(len(pos))]
    c, *_ = np.linalg.lstsq(A, pos[:, 2], rcond=None)
    return pos[:, 2] - A @ c


def _masked_2d(t_k, found, sig, mask, P):
    """The true and found atoms that count in a masked view: those not within
    ``TOL_2D`` of a masked pixel (true) or not on one (found)."""
    kt = unmasked(t_k, mask, P, TOL_2D)
    kf = unmasked(found, mask, P, 0.0)
    return t_k[kt], found[kf], sig[kf], int((~kt).sum())


def registration_scores(rec, report, truth, geoms, used, P, shape, masks):
    """Per view k ≥ 2: the identification's shift (``p_k ≈ M p_1 + t``, in Å
    at the nominal pixel size) against the true shift of the view's geometry,
    and against the affine map's shift of the true projections of the atoms
    in both fields (what the shift is when z is not 0); the identification's
    ``ambiguous``."""
    idn = report.get("identification") or {}
    per = idn.get("views") or [dict(idn, view=2)]
    out = {}
    t1 = geoms[0].project(truth)
    for e in per:
        k = int(e.get("view", 2))
        if k > len(geoms) or e.get("shift_A") is None:
            continue
        t_fit = np.asarray(e["shift_A"], float) * (P / used[k - 1])
        t_true = np.asarray(rec["views"][k - 1]["geometry"]["shift_A"], float)
        tk = geoms[k - 1].project(truth)
        both = (in_field(t1, P, shape, 0.5) & in_field(tk, P, shape, 0.5)
                & unmasked(t1, masks[0], P, TOL_2D) & unmasked(tk, masks[k - 1], P, TOL_2D))
        X, *_ = np.linalg.lstsq(np.c_[t1[both], np.ones(both.sum())], tk[both], rcond=None)
        out[f"v{k}_shift_fit_A"] = [float(v) for v in t_fit]
        out[f"v{k}_shift_true_A"] = [float(v) for v in t_true]
        out[f"v{k}_shift_err_A"] = float(np.hypot(*(t_fit - t_true)))
        out[f"v{k}_shift_err_affine_A"] = float(np.hypot(*(t_fit - X[2])))
        out[f"v{k}_ambiguous"] = bool(e.get("ambiguous"))
    errs = [v for key, v in out.items() if key.endswith("_shift_err_A")]
    out["shift_err_A"] = max(errs) if errs else None
    out["ambiguous"] = any(v for key, v in out.items() if key.endswith("_ambiguous"))
    return out


def score_run(name, rec, truth, Z, noisy, expected, outdir, status, K=2, masks=None):
    P = rec["pixel_size_A"]
    shape = tuple(rec["shape"])
    geoms = geometries(rec)[:K]
    masks = (masks or [None] * len(rec["views"]))[:K]
    info = rec["info"]
    kind = str(info.get("kind", ""))
    periodic = kind == "pristine"
    row = dict(pair=name, kind=kind, returncode=status["returncode"], wall_s=status["wall_s"],
               n_views=K, field_px=shape[0],
               masked_views=[k for k, m in enumerate(masks, 1) if m is not None])
    refused = status["returncode"] != 0
    if refused:
        msg = (status["stderr"].strip().splitlines() or ["(no message)"])[-1]
        crashed = "Traceback (most recent call last)" in status["stderr"]
        row.update(refused=True, crashed=crashed,
                   message=("CRASHED: " if crashed else "") + msg[:300])
        row["pass_refusal"] = periodic
        if (outdir.parent / f"fit2d_view{K}" / "atoms.csv").exists():
            for k in range(1, K + 1):
                found, sig = read_fit2d(outdir.parent, k)
                tk, found, sig, _ = _masked_2d(geoms[k - 1].project(truth), found, sig,
                                               masks[k - 1], P)
                sc = score_2d(tk, found, sig, P, shape)
                row.update({f"v{k}_{key}": val for key, val in sc.items()})
            row["scores_2d_from"] = "grain3d fit2d (the pair was refused)"
        return row
    row["refused"] = False
    row["pass_refusal"] = not periodic
    (a1, s1), (a2, s2), model, report = read_outputs(outdir)
    views_2d = [(a1, s1), (a2, s2)] + [read_view_atoms(outdir, k) for k in range(3, K + 1)]
    t2d = [g.project(truth) for g in geoms]
    used = [v.get("pixel_size_A", P) for v in report.get("views", [{}] * K)]
    for k, (found, sig) in enumerate(views_2d, 1):
        # the pipeline may have replaced the given pixel size by a lattice-measured
        # one: detection is scored in image pixels (at the nominal size), and the
        # pixel size used is recorded
        f = P / used[k - 1]
        fp = report.get("params", {}).get(f"fit2d_view{k}", {})
        cc = fp.get("position_common_cov_A2")
        # a masked view: only the atoms away from the mask count
        tk, fk, sk, n_masked = _masked_2d(t2d[k - 1], found * f, sig * f, masks[k - 1], P)
        sc = score_2d(tk, fk, sk, P, shape, None if cc is None else np.asarray(cc) * f**2)
        row.update({f"v{k}_{key}": val for key, val in sc.items()})
        row[f"v{k}_pixel_size_used_A"] = used[k - 1]
        if masks[k - 1] is not None:
            row[f"v{k}_n_truth_masked"] = n_masked
            row[f"v{k}_mask_px"] = int(masks[k - 1].sum())
    # 3D
    a1 = a1 * (P / used[0])          # view 1 defines the model's frame
    truth_m, ok = truth_for_model(model, a1, truth, geoms[0].tilt_deg, geoms[0].axis_deg,
                                  tolerance_A=TOL_2D)
    row["n_model"] = int(len(model.positions))
    row["n_model_matched"] = int(ok.sum())
    # the deviations and their limit over the model's atoms away from every mask
    free = ok.copy()
    for g, m in zip(geoms, masks):
        free &= unmasked(g.project(truth_m), m, P, TOL_2D)
    row["n_model_near_mask"] = int((ok & ~free).sum())
    dev = deviation_3d(model.positions[free], truth_m[free])
    row.update(in_plane_A=dev["mean_in_plane_A"], out_of_plane_A=dev["mean_out_of_plane_A"])
    try:
        from napari_grain3d.core.compare import noise_limit_3d

        lim = noise_limit_3d(true_views(rec, truth, Z, expected[:K], geoms, masks),
                             truth_m[free], geoms)
        row.update(limit_in_plane_A=lim["mean_in_plane_A"],
                   limit_out_of_plane_A=lim["mean_out_of_plane_A"])
    except Exception as exc:       # noqa: BLE001 - the table says what happened
        row.update(limit_error=f"{type(exc).__name__}: {exc}", limit_in_plane_A=float("nan"),
                   limit_out_of_plane_A=float("nan"))
    row["ratio_in_plane"] = row["in_plane_A"] / row["limit_in_plane_A"]
    row["ratio_out_of_plane"] = row["out_of_plane_A"] / row["limit_out_of_plane_A"]
    if model.sigma is not None:
        mi, mo = mc_limit(truth_m[free], model.sigma[free])
        row.update(model_sigma_limit_in_plane_A=mi, model_sigma_limit_out_of_plane_A=mo)

    def seen(margin):      # true atoms inside every field used and away from every mask
        sel = np.ones(len(truth), bool)
        for t, m in zip(t2d, masks):
            sel &= in_field(t, P, shape, margin) & unmasked(t, m, P, margin)
        return sel

    # overlap: true atoms inside all fields (and away from the masks)
    overlap = seen(0.5)
    i1 = model.index1[model.index1 >= 0]
    _, nn = cKDTree(geometry.project(truth, geoms[0].tilt_deg, geoms[0].axis_deg)).query(
        a1[i1])
    d1 = np.hypot(*(a1[i1] - t2d[0][nn]).T)
    have = np.zeros(len(truth), bool)
    have[nn[d1 < TOL_2D]] = True
    row["n_overlap"] = int(overlap.sum())
    row["recall_3d"] = float(have[overlap].mean()) if overlap.any() else float("nan")
    inner = seen(2.0)
    row["recall_3d_inner"] = float(have[inner].mean()) if inner.any() else float("nan")
    interior = seen(EDGE_A)
    dm, _ = cKDTree(model.positions[:, :2]).query(t2d[0][interior])
    row["n_interior"] = int(interior.sum())
    row["interior_missing"] = int((dm > TOL_MISSING).sum())
    row["matched_fraction"] = report.get("matched_fraction")
    if row["matched_fraction"] is None:
        row["matched_fraction"] = (report.get("identification") or {}).get("matched_fraction")
    # registration, changes, ambiguity
    row.update(registration_scores(rec, report, truth, geoms, used, P, shape, masks))
    changed = report.get("changed_atoms")
    if changed is None:
        changed = report.get("params", {}).get("reconstruct", {}).get("changed_atoms") or []
    row["n_changed"] = int(len(changed))
    row["n_changed_excluded"] = int(sum(bool(c.get("excluded_from_fit")) for c in changed))
    row["theta_deg"] = report.get("theta_deg")
    row["kink_deg"] = report.get("kink_angle_deg")
    row["kink_sd_deg"] = report.get("kink_angle_sd_deg")      # the pipeline's own ± for α
    # the reference: the same analysis on the true atoms of the overlap (a rippled
    # grain's plane is not the one it was built with); the structure's own numbers too
    from napari_grain3d.core.analysis import analyze_boundary

    ref = analyze_boundary(truth[overlap])
    row["info_theta_deg"] = info.get("theta_deg")
    row["info_kink_deg"] = info.get("kink_deg")
    row["true_theta_deg"] = ref.theta_deg if ref.theta_deg is not None else info.get("theta_deg")
    row["true_kink_deg"] = (ref.kink_angle_deg if ref.kink_angle_deg is not None
                            else info.get("kink_deg"))
    # and on the true positions of exactly the model's atoms: what the 3D errors
    # alone do to α (the overlap's reference also differs in which atoms it has)
    same = analyze_boundary(truth_m[ok]) if ok.sum() > 60 else None
    row["true_kink_same_atoms_deg"] = None if same is None else same.kink_angle_deg
    # θ's, Δz's and σz's own ± (analyze_model, from the atoms' σ), and σz with
    # the height noise taken out, against the true atoms of the model
    for k in ("theta_sd_deg", "delta_z_A", "delta_z_sd_A", "sigma_z_A", "sigma_z_sd_A",
              "sigma_z_corrected_A"):
        row[k] = report.get(k)
    row["true_delta_z_same_atoms_A"] = None if same is None else same.delta_z_A
    row["true_sigma_z_same_atoms_A"] = None if same is None else same.sigma_z_A
    row["tilt2_refined_deg"] = report.get("tilt2_deg")
    row["registration"] = json.dumps(report.get("identification", {}).get("registration"))[:200] \
        if isinstance(report.get("identification"), dict) else None
    if "addimer" in name or "addimer" in kind:
        res = plane_residual(truth[overlap])
        bump = np.flatnonzero(overlap)[res > 1.0]
        row["n_bump"] = int(len(bump))
        row["bump_missing"] = int((~have[bump]).sum())
    row["warnings"] = "; ".join(report.get("warnings", []))[:300]
    # fitted against true aberrations (the true odd orders are as abTEM's probe)
    for k, (v, fv) in enumerate(zip(rec["views"], report.get("views", [])), 1):
        row[f"v{k}_aberrations_true"] = v["aberrations"]
        row[f"v{k}_aberrations_fitted"] = (fv.get("probe") or {}).get("aberrations")
    return row


def judge(row):
    """PASS/FAIL per criterion (None = not applicable)."""
    T = TARGETS
    periodic = row["kind"] == "pristine"
    j = {"refusal": row["pass_refusal"]}
    views = range(1, row.get("n_views", 2) + 1)
    f = lambda v: v is not None and isinstance(v, (int, float)) and math.isfinite(v)  # noqa
    if row["refused"]:
        if not periodic:
            for k in ("recall_2d", "ratio_2d", "ratio_3d", "recall_3d", "matched", "interior",
                      "theta", "kink"):
                j[k] = False
            if "v1_recall" in row:      # the 2D fits alone, from grain3d fit2d
                j["recall_2d"] = all(f(row.get(f"v{k}_recall")) and
                                     row[f"v{k}_recall"] >= T["recall_2d"] for k in views)
                j["ratio_2d"] = all(f(row.get(f"v{k}_ratio")) and
                                    row[f"v{k}_ratio"] <= T["ratio_2d"] for k in views)
        return j
    if periodic:
        return j
    j["recall_2d"] = all(f(row[f"v{k}_recall"]) and row[f"v{k}_recall"] >= T["recall_2d"]
                         for k in views)
    j["ratio_2d"] = all(f(row[f"v{k}_ratio"]) and row[f"v{k}_ratio"] <= T["ratio_2d"]
                        for k in views)
    j["ratio_2d_rel"] = all(f(row.get(f"v{k}_ratio_rel")) and
                            row[f"v{k}_ratio_rel"] <= T["ratio_2d"] for k in views)
    j["ratio_3d"] = (f(row["ratio_in_plane"]) and f(row["ratio_out_of_plane"])
                     and row["ratio_in_plane"] <= T["ratio_3d"]
                     and row["ratio_out_of_plane"] <= T["ratio_3d"])
    j["recall_3d"] = f(row["recall_3d"]) and row["recall_3d"] >= T["recall_3d"]
    # the paper's "edge atoms are excluded": atoms 2 Å or more inside both fields
    j["recall_3d_2A"] = f(row.get("recall_3d_inner")) and row["recall_3d_inner"] >= T["recall_3d"]
    j["matched"] = f(row["matched_fraction"]) and row["matched_fraction"] >= T["matched_fraction"]
    j["interior"] = row["interior_missing"] == 0
    has_gb = row["true_theta_deg"] is not None
    if has_gb:
        j["theta"] = f(row["theta_deg"]) and abs(row["theta_deg"] - row["true_theta_deg"]) <= \
            T["theta_deg"]
        tk = row["true_kink_deg"] or 0.0
        j["kink"] = f(row["kink_deg"]) and abs(row["kink_deg"] - tk) <= T["kink_deg"]
    else:
        j["theta"] = row["theta_deg"] is None and row["kink_deg"] is None
        j["kink"] = None
    if "n_bump" in row:
        j["bump"] = row["bump_missing"] == 0 and row["n_bump"] > 0
    return j


# --------------------------------------------------------------------------- #
def _fmt(v, spec, width):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—".rjust(width)
    return format(v, spec).rjust(width)


def uncertainty_summary(rows):
    """How the report's own ± compare with the errors against the truth."""
    def pairs(val, ref, sd=None):
        out = []
        for r in rows:
            if r.get("refused") or r.get(val) is None or r.get(ref) is None:
                continue
            if sd is not None and not r.get(sd):
                continue
            out.append((r[val] - r[ref], r[sd] if sd else None))
        return out

    lines = []
    for lab, val, ref, sd in (("θ", "theta_deg", "true_theta_deg", "theta_sd_deg"),
                              ("α", "kink_deg", "true_kink_same_atoms_deg", "kink_sd_deg"),
                              ("Δz", "delta_z_A", "true_delta_z_same_atoms_A", "delta_z_sd_A")):
        e = pairs(val, ref, sd)
        if e:
            err, s = np.array([x for x, _ in e]), np.array([y for _, y in e])
            lines.append(f"{lab}: {len(e)} runs, error rms {np.sqrt(np.mean(err**2)):.3f}, mean "
                         f"{err.mean():+.3f}; reported sd median {np.median(s):.3f}; "
                         f"rms of error/sd {np.sqrt(np.mean((err / s) ** 2)):.2f} (1 if right)")
    raw, cor = pairs("sigma_z_A", "true_sigma_z_same_atoms_A"), \
        pairs("sigma_z_corrected_A", "true_sigma_z_same_atoms_A")
    if raw and cor:
        lines.append(f"σz: {len(raw)} runs, mean error {np.mean([x for x, _ in raw]):+.3f} Å "
                     f"as measured, {np.mean([x for x, _ in cor]):+.3f} Å with the height "
                     f"noise taken out (rms {np.sqrt(np.mean([x * x for x, _ in raw])):.3f} / "
                     f"{np.sqrt(np.mean([x * x for x, _ in cor])):.3f} Å)")
    if lines:
        print("\nthe report's uncertainties against the truth (true atoms of the model):")
        for ln in lines:
            print("  " + ln)


def print_table(rows):
    def pf(j, k):
        v = j.get(k)
        return "  n/a" if v is None else (" PASS" if v else " FAIL")

    print("\nHeld-out abTEM set: grain3d reconstruct with default options "
          "(2D recall ≥ 99.8 %, |Δ|/CRLB ≤ 1.2; 3D dev/limit ≤ 1.15, recall ≥ 99 %, "
          "matched ≥ 99 %, no interior atom missing, θ ± 0.5°, α ± 1°)")
    head = (f"{'pair':<34}{'dr':>3}{'rec1':>7}{'rec2':>7}{'prec1':>7}{'prec2':>7}"
            f"{'r2D1':>6}{'r2D2':>6}{'ip Å':>7}{'×lim':>6}{'oop Å':>7}{'×lim':>6}"
            f"{'rec3D':>7}{'in2Å':>6}{'match':>7}{'miss':>5}{'θ':>7}{'θtrue':>7}{'α':>6}{'αtrue':>6}"
            f"{'dt Å':>6}{'chg':>5}{'amb':>4}{'wall s':>7}  verdicts")
    print(head)
    print("-" * len(head))
    for r in rows:
        j = r["judge"]
        v = " ".join(f"{k}:{pf(j, k).strip()}" for k in j)
        if r["refused"]:
            two = ""
            if "v1_recall" in r:
                two = (f"{_fmt(100 * r['v1_recall'], '.2f', 7)}{_fmt(100 * r['v2_recall'], '.2f', 7)}"
                       f"{_fmt(100 * r['v1_precision'], '.2f', 7)}"
                       f"{_fmt(100 * r['v2_precision'], '.2f', 7)}"
                       f"{_fmt(r['v1_ratio'], '.2f', 6)}{_fmt(r['v2_ratio'], '.2f', 6)} (fit2d) ")
            print(f"{r['pair']:<34}{r['draw']:>3}{two}  REFUSED ({r['wall_s']:.0f} s): "
                  f"{r['message'][:160]}   {v}")
            continue
        print(f"{r['pair']:<34}{r['draw']:>3}"
              f"{_fmt(100 * r['v1_recall'], '.2f', 7)}{_fmt(100 * r['v2_recall'], '.2f', 7)}"
              f"{_fmt(100 * r['v1_precision'], '.2f', 7)}{_fmt(100 * r['v2_precision'], '.2f', 7)}"
              f"{_fmt(r['v1_ratio'], '.2f', 6)}{_fmt(r['v2_ratio'], '.2f', 6)}"
              f"{_fmt(r['in_plane_A'], '.3f', 7)}{_fmt(r['ratio_in_plane'], '.2f', 6)}"
              f"{_fmt(r['out_of_plane_A'], '.3f', 7)}{_fmt(r['ratio_out_of_plane'], '.2f', 6)}"
              f"{_fmt(100 * r['recall_3d'], '.1f', 7)}{_fmt(100 * r['recall_3d_inner'], '.1f', 6)}"
              f"{_fmt(None if r['matched_fraction'] is None else 100 * r['matched_fraction'], '.1f', 7)}"
              f"{r['interior_missing']:>5}{_fmt(r['theta_deg'], '.2f', 7)}"
              f"{_fmt(r['true_theta_deg'], '.2f', 7)}{_fmt(r['kink_deg'], '.1f', 6)}"
              f"{_fmt(r['true_kink_deg'], '.1f', 6)}{_fmt(r.get('shift_err_A'), '.2f', 6)}"
              f"{_fmt(r.get('n_changed'), 'd', 5)}{('yes' if r.get('ambiguous') else 'no'):>4}"
              f"{r['wall_s']:>7.0f}  {v}")
    uncertainty_summary(rows)
    print("\nrec = 2D recall (%), prec = precision (%), r2D = mean |Δ| / mean Cramér–Rao "
          "E|Δ|, ip/oop = mean in-plane / out-of-plane deviation after rigid alignment, "
          "×lim = over compare.noise_limit_3d at the truth; rec3D = true atoms of the overlap "
          "(≥ 0.5 Å inside both fields) in the model (%), the criterion; in2Å = the same ≥ 2 Å "
          "inside; match = matched_fraction (%); miss = interior atoms with no "
          "model atom within 0.7 Å; dt = |identification shift − true shift| (Å, the worst "
          "view); chg = atoms flagged as changed; amb = identification ambiguous; wall = "
          "grain3d reconstruct wall time.  A masked view: atoms within 0.5 Å of its mask "
          "are not scored; a pair of more than two views: columns 1, 2 are views 1, 2, the "
          "verdicts cover every view")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--heldout", type=Path, default=HERE / "out" / "heldout")
    ap.add_argument("--pairs", nargs="*", default=None)
    ap.add_argument("--draws", type=int, default=3)
    ap.add_argument("--dose", type=float, default=15000.0, help="electrons per pixel")
    ap.add_argument("--source-sigma", type=float, default=0.3,
                    help="Gaussian source size (standard deviation, Å) applied to the "
                         "clean images")
    ap.add_argument("--rescore", action="store_true",
                    help="reuse existing runs (run grain3d only where none exists)")
    ap.add_argument("--no-run", action="store_true",
                    help="with --rescore: skip the runs that do not exist yet")
    ap.add_argument("--first-views", type=int, default=None, metavar="K",
                    help="run the pairs of more than K views with their first K only (runs "
                         "in draw<d>_first<K>/, rows named <pair>_first<K>)")
    ap.add_argument("--fit2d-on-refusal", choices=["none", "first", "all"], default="first",
                    help="where grain3d reconstruct refuses, run grain3d fit2d on each view "
                         "for the 2D scores: never, for the first draw (default), always")
    args = ap.parse_args(argv)
    pairs = sorted(p.parent.name for p in args.heldout.glob("*/pair.json"))
    if args.pairs:
        pairs = [p for p in pairs if p in args.pairs]
    if not pairs:
        raise SystemExit(f"no simulated pairs in {args.heldout}: run "
                         f"validation/heldout_set.py first")
    rows = []
    t0 = time.perf_counter()
    data = {}
    for draw in range(args.draws):          # every pair's first draw first
        for name in pairs:
            d = args.heldout / name
            if name not in data:
                data[name] = load_pair(d)
                data[name][0]["source_sigma_A"] = args.source_sigma
            rec, truth, Z, clean = data[name]
            masks = load_masks(d, rec)
            n_all = len(rec["views"])
            K = min(args.first_views or n_all, n_all)
            if K < 2:
                raise SystemExit("--first-views: at least 2")
            label = name if K == n_all else f"{name}_first{K}"
            rundir = d / (f"draw{draw}" if K == n_all else f"draw{draw}_first{K}")
            rundir.mkdir(exist_ok=True)
            # noise per (pair, draw, view): the first K views are the same draws either way
            noisy, expected = noisy_images(rec, clean[:K], name, draw, args.dose,
                                           args.source_sigma)
            if args.rescore and (rundir / "cli.json").exists():
                status = json.loads((rundir / "cli.json").read_text())
            elif args.no_run:
                continue
            else:
                for k, img in enumerate(noisy, 1):
                    np.save(rundir / f"view{k}.npy", img)
                masked = any(m is not None for m in masks[:K])
                print(f"[{time.perf_counter() - t0:6.0f} s] {label} draw {draw}: grain3d "
                      f"reconstruct ({K} views{', masks' if masked else ''}) ...", flush=True)
                status = run_cli(rundir, rec, seed=draw, K=K, pairdir=d)
            if (status["returncode"] != 0 and rec["info"].get("kind") != "pristine"
                    and not args.no_run
                    and "Traceback" not in status["stderr"]
                    and (args.fit2d_on_refusal == "all"
                         or (args.fit2d_on_refusal == "first" and draw == 0))):
                print(f"    refused; 2D scores from grain3d fit2d per view", flush=True)
                run_fit2d(rundir, rec, seed=draw, K=K, pairdir=d)
            try:
                row = score_run(label, rec, truth, Z, noisy, expected, rundir / "out", status,
                                K=K, masks=masks)
            except Exception as exc:      # noqa: BLE001 - a broken output is a result too
                row = dict(pair=label, kind=str(rec["info"].get("kind")), refused=True,
                           returncode=status["returncode"], wall_s=status["wall_s"],
                           message=f"scoring failed: {type(exc).__name__}: {exc}",
                           pass_refusal=False)
            row["draw"] = draw
            row["judge"] = judge(row)
            rows.append(row)
            extra = ""
            if not row.get("refused"):
                mf = row.get("matched_fraction")
                extra = (f"; shift error {_fmt(row.get('shift_err_A'), '.3f', 0)} Å, matched "
                         f"{_fmt(None if mf is None else 100 * mf, '.1f', 0)} %, changed "
                         f"{row.get('n_changed')}, ambiguous {row.get('ambiguous')}")
            print(f"[{time.perf_counter() - t0:6.0f} s]   {label} draw {draw}: "
                  f"rc {status['returncode']}, {status['wall_s']:.0f} s, "
                  + ", ".join(f"{k} {'PASS' if v else 'FAIL'}" for k, v in row["judge"].items()
                              if v is not None) + extra, flush=True)
    rows.sort(key=lambda r: (r["pair"], r["draw"]))
    print_table(rows)
    meta = dict(dose_e_per_px=args.dose, source_sigma_A=args.source_sigma, draws=args.draws,
                targets=TARGETS, wall_s=time.perf_counter() - t0)
    (args.heldout / "scores.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=2,
                                                         default=_plain))
    keys = sorted({k for r in rows for k in r if k != "judge"})
    with open(args.heldout / "scores.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        jkeys = sorted({k for r in rows for k in r["judge"]})
        w.writerow(keys + [f"pass_{k}" for k in jkeys])
        for r in rows:
            w.writerow([r.get(k) for k in keys] + [r["judge"].get(k) for k in jkeys])
    print(f"\nwrote {args.heldout / 'scores.csv'} and scores.json "
          f"({time.perf_counter() - t0:.0f} s)")


def _plain(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


if __name__ == "__main__":
    main()
