"""Behaviour unchanged by a refactor: the same outputs on a fixed set of inputs.

Run once on the commit before a change (``--save ref.npz``), then after it
(``--compare ref.npz``): prints each output's largest difference and whether
it is within the tolerance (1e-9 Å for positions, 1e-9 relative elsewhere).

    .venv/bin/python benchmarks/check_unchanged.py --save /tmp/before.npz
    git checkout NEW && .venv/bin/python benchmarks/check_unchanged.py --compare /tmp/before.npz

The inputs (all synthetic, seeded): a 2D fit of the 128² sample view; the whole
two-view pipeline (``reconstruct_pair`` with defaults) on the 128² sample pair;
a three-view reconstruction from 2D positions (phase 1 only, view 1 and view 2
each missing a strip); the boundary analysis of each model.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def outputs() -> dict:
    from napari_grain3d.core.analysis import analyze_boundary
    from napari_grain3d.core.fit2d import fit_atoms_2d
    from napari_grain3d.core.geometry import project
    from napari_grain3d.core.pipeline import reconstruct_pair
    from napari_grain3d.core.reconstruct import reconstruct_3d_views
    from napari_grain3d.core.samples import sample_pair
    from napari_grain3d.core.structures import grain_boundary
    from napari_grain3d.core.types import Model2D, ProbeParams, View

    out = {}
    pair = sample_pair(size_px=128, fov_A=20.0)
    m = fit_atoms_2d(pair.view1.view)
    out["fit2d.positions"] = m.positions
    out["fit2d.uncertainties"] = m.uncertainties
    out["fit2d.sigma"] = np.array([m.sigma])
    out["fit2d.probe"] = np.r_[m.probe.aberrations.to_vector(), m.probe.source_sigma_A]

    rec = reconstruct_pair(pair.view1.view.image, pair.view2.view.image,
                           pair.view1.view.pixel_size, 0.0, pair.tilt2_deg, pair.axis_deg)
    out["pair.positions"] = rec.model.positions
    out["pair.uncertainties"] = rec.model.uncertainties
    out["pair.indices"] = rec.model.indices.astype(float)
    out["pair.bonds"] = np.sort(rec.model.bonds, axis=1)[np.lexsort(np.sort(
        rec.model.bonds, axis=1).T[::-1])].astype(float)
    r = rec.report
    out["pair.report"] = np.array([np.nan if v is None else v for v in (
        r.theta_deg, r.kink_angle_deg, r.delta_z_A, r.sigma_z_A)], float)

    # three views from positions, each of views 1 and 2 missing a strip
    P, shape = 0.15625, (200, 200)
    W = shape[0] * P
    st = grain_boundary(13.2, size=(W + 6, W + 6))
    rr = st.positions - [3.0, 3.0, 0.0]
    rr[:, 2] = 0.5 * np.sin(rr[:, 0] / 5.0)
    rng = np.random.default_rng(0)
    tilts, axes = (0.0, 20.0, -15.0), (80.0, 60.0)
    models = []
    for k, (t, a, sh) in enumerate(zip(tilts, (80.0, 80.0, 60.0),
                                       [(0, 0), (2.3, -1.7), (-1.5, 1.0)])):
        xy = project(rr, t, a, sh) + rng.normal(0, 0.02, (len(rr), 2))
        keep = np.all((xy > 1.0) & (xy < W - 1.0), axis=1)
        keep &= {0: xy[:, 0] > 7.0, 1: xy[:, 0] < W - 7.0, 2: True}[k]
        n = int(keep.sum())
        models.append(Model2D(positions=xy[keep], intensities=np.ones(n),
                              uncertainties=np.full((n, 2), 0.02), Z=np.full(n, 6),
                              probe=ProbeParams(), background=0.0, scale=1.0, pixel_size=P,
                              image_shape=shape))
    views = [View(np.random.default_rng(k).random(shape), P) for k in range(3)]
    m3 = reconstruct_3d_views(views, models, tilts_deg=tilts, axes_deg=axes, image_phase=False)
    out["views3.positions"] = m3.positions
    out["views3.indices"] = m3.indices.astype(float)
    a = analyze_boundary(m3.positions)
    out["views3.report"] = np.array([np.nan if v is None else v for v in (
        a.theta_deg, a.kink_angle_deg, a.delta_z_A, a.sigma_z_A)], float)
    return out


def compare(ref: dict, new: dict, tol=1e-9) -> bool:
    ok = True
    print(f"{'output':24s} {'shape':>12s} {'max |diff|':>12s}  verdict")
    for k in sorted(set(ref) | set(new)):
        if k not in ref or k not in new:
            print(f"{k:24s} {'':>12s} {'':>12s}  {'missing in ' + ('ref' if k not in ref else 'new')}")
            ok = False
            continue
        a, b = np.asarray(ref[k]), np.asarray(new[k])
        if a.shape != b.shape:
            print(f"{k:24s} {str(a.shape) + '≠' + str(b.shape):>12s} {'':>12s}  DIFFERENT")
            ok = False
            continue
        d = float(np.nanmax(np.abs(a - b))) if a.size else 0.0
        same_nan = np.array_equal(np.isnan(a), np.isnan(b))
        scale = 1.0 if "positions" in k or "indices" in k or "bonds" in k else max(
            1.0, float(np.nanmax(np.abs(a))) if a.size else 1.0)
        good = same_nan and d <= tol * scale
        ok &= good
        print(f"{k:24s} {str(a.shape):>12s} {d:12.3g}  {'same' if good else 'DIFFERENT'}")
    return ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--save", metavar="NPZ")
    g.add_argument("--compare", metavar="NPZ")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    new = outputs()
    print(f"outputs computed in {time.perf_counter() - t0:.1f} s")
    if args.save:
        np.savez(args.save, **new)
        print(f"saved {len(new)} outputs to {args.save}")
        return 0
    ref = dict(np.load(args.compare))
    ok = compare(ref, new)
    print("behaviour unchanged" if ok else "behaviour CHANGED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
