"""Acceptance table: 3D accuracy on synthetic pairs of known structures at 20° tilt.

Structures (0.156 Å/px, field of view = size × 80/512 Å, views at 0° and 20°
about an axis at 80°, view 2 re-found 3° rotated, 1 % magnified and shifted
by (2, −3) Å, both with the bundled probe, as :func:`sample_pair`):

* ``gb``   the kinked grain boundary of :func:`sample_pair` (θ = 21.8°, kink
  10°, a Stone–Wales defect in one grain);
* ``bump`` graphene with a Stone–Wales defect at the centre of the field and
  a Gaussian bump ``z += h exp(−r²/2w²)`` (h = 2 Å, w = 6 Å) centred on it;
* ``gb_sloped`` the kinked boundary (θ = 21.8°, kink 10°, Stone–Wales) with
  its grain planes rippled (four plane waves of 15–30 Å wavelength,
  ``--ripple`` Å rms, 0.35) and the whole field sloped by ``--slope`` degrees
  (5), a rotation (bond lengths kept) about an in-plane axis 30° from the tilt
  axis, so mostly across it: the case the ``"level"`` gauge gets wrong;
* ``file`` the structure in ``--structure-file`` (any ASE-readable file, e.g.
  an LCBOP-relaxed ``validation/out/structures/*.extxyz``), centred on the
  field (θ and α are then compared only if ``--theta``/``--kink`` are given).

``--gauges prior level nominal`` adds a row per two-view gauge
(``ReconstructSettings.tilt_gauge``) on the same 2D models.

Noise levels: ``nominal`` = ``--peak`` counts (10) over ``--background`` (3),
for which one view's in-plane Cramér–Rao limit is ≈ 0.06 Å per coordinate
(checked: the limit at the true positions, and the fitted models' median
uncertainty, are printed); ``3x noise`` = the dose divided by 9 (peak and
background / 9, so every Cramér–Rao limit is exactly 3× larger; with
``--worse-background fixed`` only the peak is divided by 9).

Per structure × noise, both views are fitted once (the demo's FitSettings:
only C30 = 1 µm known) and reconstructed with
* the default settings, and ``prior="bending"``;
* a *mirrored z* control: the same 2D models with tilt2 = −20°;
* at the 3× noise level (all levels with ``--given-all``), *detection given*:
  the 2D fits start from the true atom list of each view
  (``FitSettings(init=truth_A, max_rounds=0)``: no atom added or removed,
  positions, scale, background and probe refined from the demo start), and
  *detection + probe given* (also the true probe, held, as in
  tests/test_acceptance_3d.py), so the 3D accuracy relative to the noise limit
  is measured even where detection breaks down.

Reported: the mean in-plane and out-of-plane deviation from the truth after
the best rigid alignment (``truth_for_model`` + ``deviation_3d``); the
two-view noise limit from the Model3D's ``uncertainties`` (the two-view
Cramér–Rao limit from both 2D fits), as the expected mean deviations of
Gaussian errors of those σ after the same rigid alignment (Monte Carlo; the
analytic E|dz| = sqrt(2/π)·σz is in the JSON); achieved/limit, also against
``compare.noise_limit_3d`` (the limit at the truth with the probe known: the
2D fits' σ include the probe's uncertainty, which moves atoms alike and is
largely taken out by view 2's refined shift and the rigid alignment); θ and α
errors (gb) or their absence (bump); identified fraction; the fraction of
identified pairs that are the same true atom in both views; refined tilt,
axis and view-2 rotation; and the 2D fits' recall/precision against the truth
(``detection_score``).

    python validation/accuracy_3d.py [--size 512|256] [--peak 10] [--background 3]
        [--structures gb bump] [--levels nominal 3x] [--given-all]
        [--out validation/results/accuracy_3d.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import traceback
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from napari_grain3d.core.compare import (detection_score, deviation_3d, noise_limit_3d,
                                         truth_for_model)
from napari_grain3d.core.fit2d import FitSettings, fit_atoms_2d
from napari_grain3d.core.image_model import ImageModel, fisher_uncertainties
from napari_grain3d.core.geometry import mean_slope, project
from napari_grain3d.core.pipeline import reconstruct_pair
from napari_grain3d.core.reconstruct import ReconstructSettings
from napari_grain3d.core.samples import SAMPLE_PROBE, sample_pair
from napari_grain3d.core.simulate import synthetic_view
from napari_grain3d.core.structures import add_bump, add_stone_wales, graphene
from napari_grain3d.core.types import Aberrations, ProbeParams, ViewGeometry

PIXEL_A = 80.0 / 512
TILT2, AXIS = 20.0, 80.0
V2_GEOM = dict(shift_A=(2.0, -3.0), rotation_deg=3.0, scale=1.01)
SEED = 2018
THETA_TRUE, KINK_TRUE = 21.8, 10.0
BUMP_H, BUMP_W = 2.0, 6.0
MC_DRAWS = 200


@dataclass
class Pair:
    view1: object
    view2: object
    structure: object
    name: str


def sloped_rippled(st, slope_deg, ripple_rms, seed=4):
    """Ripple the sheet (four plane waves, ``ripple_rms`` Å rms), then rotate it
    by ``slope_deg`` about an in-plane axis 30° from the tilt axis."""
    from napari_grain3d.core.structures import add_ripple_and_slope

    return add_ripple_and_slope(st, slope_deg, ripple_rms, AXIS + 30.0, seed)


def _views_of(st, size, peak, background, name):
    common = dict(shape=(size, size), pixel_size=PIXEL_A, probe=SAMPLE_PROBE, axis_deg=AXIS,
                  peak_counts=peak, background=background)
    v1 = synthetic_view(st, tilt_deg=0.0, seed=SEED, name=f"{name} view 1 (0°)", **common)
    v2 = synthetic_view(st, tilt_deg=TILT2, seed=SEED + 1, name=f"{name} view 2 (20°)",
                        **V2_GEOM, **common)
    return v1, v2


def make_pair(kind, size, peak, background, opts=None):
    fov = size * PIXEL_A
    margin = 10.0
    if kind == "gb_sloped":
        from napari_grain3d.core.structures import add_kink, grain_boundary

        side = fov + 2 * margin
        st = grain_boundary(THETA_TRUE, size=(side, side))
        st = add_kink(add_stone_wales(st, centre=(margin + 0.3 * fov, margin + 0.6 * fov)),
                      KINK_TRUE)
        st.positions[:, :2] -= margin
        st = sloped_rippled(st, opts.slope, opts.ripple)
        return Pair(*_views_of(st, size, peak, background, "sloped GB"), st,
                    f"GB sloped {opts.slope:g}°, rippled {opts.ripple:g} Å")
    if kind == "file":
        import ase.io

        from napari_grain3d.core.structures import Structure

        at = ase.io.read(opts.structure_file)
        pos = at.get_positions()
        pos[:, :2] += fov / 2 - pos[:, :2].mean(axis=0)
        pos[:, 2] -= pos[:, 2].mean()
        st = Structure(pos, at.get_atomic_numbers())
        return Pair(*_views_of(st, size, peak, background, Path(opts.structure_file).stem), st,
                    Path(opts.structure_file).name)
    if kind == "gb":
        sp = sample_pair(peak_counts=peak, background=background, theta_deg=THETA_TRUE,
                         kink_deg=KINK_TRUE, size_px=size, fov_A=fov, tilt2_deg=TILT2,
                         axis_deg=AXIS, seed=SEED)
        return Pair(sp.view1, sp.view2, sp.structure, "kinked GB")
    side = fov + 2 * margin
    st = graphene(size=(side, side))
    st = add_stone_wales(st, centre=(margin + fov / 2, margin + fov / 2))
    sw = st.info["stone_wales"][0]
    st = add_bump(st, BUMP_H, BUMP_W, centre=sw)
    st.positions[:, :2] -= margin
    st.positions[:, 2] -= st.positions[:, 2].mean()
    common = dict(shape=(size, size), pixel_size=PIXEL_A, probe=SAMPLE_PROBE, axis_deg=AXIS,
                  peak_counts=peak, background=background)
    v1 = synthetic_view(st, tilt_deg=0.0, seed=SEED, name="bump view 1 (0°)", **common)
    v2 = synthetic_view(st, tilt_deg=TILT2, seed=SEED + 1, name="bump view 2 (20°)",
                        **V2_GEOM, **common)
    return Pair(v1, v2, st, "SW + bump")


def crlb_at_truth(sv):
    """Median per-coordinate Cramér–Rao σ (Å) of a view at its true atoms,
    probe and dose (probe refined too, as in the fit)."""
    s = FitSettings(probe=sv.probe, noise="poisson")
    prob = ImageModel(sv.view, s)
    sig, _, _ = fisher_uncertainties(prob, sv.truth_px, sv.amplitudes, sv.background,
                                     prob.probe_vector(sv.probe), True)
    H, W = sv.view.shape
    m = 1.5 / sv.view.pixel_size
    px = sv.truth_px
    inside = (px[:, 0] > m) & (px[:, 0] < W - 1 - m) & (px[:, 1] > m) & (px[:, 1] < H - 1 - m)
    return float(np.nanmedian(sig[inside]))


def fit_view(sv, settings):
    t = time.perf_counter()
    m = fit_atoms_2d(sv.view, settings)
    dt = time.perf_counter() - t
    d = detection_score(sv.truth_A, m.positions, sv.view.pixel_size, sv.view.shape)
    return m, dict(time_s=dt, n_atoms=m.n_atoms, n_truth_imaged=len(sv.truth_A),
                   median_sigma_A=float(np.nanmedian(m.uncertainties)), **d.as_dict())


def noise_limit(truth, sig, rng):
    """Expected mean deviations of Gaussian errors with per-atom σ (N, 3) after
    the same rigid alignment as the measurement (Monte Carlo)."""
    ip, oop = [], []
    for _ in range(MC_DRAWS):
        d = deviation_3d(truth + rng.normal(size=truth.shape) * sig, truth)
        ip.append(d["mean_in_plane_A"])
        oop.append(d["mean_out_of_plane_A"])
    return dict(mean_in_plane_A=float(np.mean(ip)), mean_out_of_plane_A=float(np.mean(oop)),
                mc_sd_in_plane_A=float(np.std(ip)), mc_sd_out_of_plane_A=float(np.std(oop)),
                analytic_mean_abs_dz_A=float(np.mean(math.sqrt(2 / math.pi) * sig[:, 2])),
                median_sigma_xyz_A=[float(v) for v in np.median(sig, axis=0)])


def identification_correct(pair, m3, m1, m2, tol=0.5):
    """Fraction of identified pairs whose view-1 and view-2 atoms are the same
    true atom (each matched to the structure projected with the true geometry)."""
    st = pair.structure.positions
    p1 = project(st, 0.0, AXIS)
    p2 = project(st, TILT2, AXIS, V2_GEOM["shift_A"], V2_GEOM["rotation_deg"],
                 V2_GEOM["scale"])
    d1, a = cKDTree(p1).query(m1.positions[m3.index1])
    d2, b = cKDTree(p2).query(m2.positions[m3.index2])
    return float(np.mean((a == b) & (d1 < tol) & (d2 < tol)))


TRUE_GEOMETRIES = (ViewGeometry(0.0, AXIS),
                   ViewGeometry(TILT2, AXIS, V2_GEOM["rotation_deg"], V2_GEOM["scale"],
                                V2_GEOM["shift_A"]))


def reconstruct(pair, m1, m2, prior, tilt2, rng, fit_aberrations=True, gauge="prior"):
    rs = ReconstructSettings(tilt1_deg=0.0, tilt2_deg=tilt2, axis_deg=AXIS, prior=prior, seed=0,
                             fit_aberrations=fit_aberrations, tilt_gauge=gauge)
    out = dict(prior=prior, tilt2_nominal_deg=tilt2, gauge=gauge)
    t = time.perf_counter()
    try:
        rec = reconstruct_pair(pair.view1.view, pair.view2.view, model1=m1, model2=m2,
                               settings=rs, seed=0)
    except Exception as exc:       # noqa: BLE001 - the table reports what happened
        out.update(status="raised", error=f"{type(exc).__name__}: {exc}",
                   traceback=traceback.format_exc(), time_s=time.perf_counter() - t)
        return out
    out["time_s"] = time.perf_counter() - t
    m3, rep = rec.model, rec.report
    truth, ok = truth_for_model(m3, m1.positions, pair.structure.positions, 0.0, AXIS)
    dev = deviation_3d(m3.positions[ok], truth[ok])
    lim = noise_limit(truth[ok], m3.uncertainties[ok], rng)
    lim0 = noise_limit_3d((pair.view1, pair.view2), truth[ok], TRUE_GEOMETRIES)
    lim0.pop("sigma_xyz_A")
    idn = m3.params["identification"]
    g2 = m3.geometry2
    out.update(
        status="ok", n_atoms_3d=m3.n_atoms, n_truth_matched=int(ok.sum()),
        matched_fraction=idn["matched_fraction"], identification_ambiguous=idn["ambiguous"],
        identification_correct=identification_correct(pair, m3, m1, m2),
        deviation=dev, limit=lim,
        ratio_in_plane=dev["mean_in_plane_A"] / lim["mean_in_plane_A"],
        ratio_out_of_plane=dev["mean_out_of_plane_A"] / lim["mean_out_of_plane_A"],
        limit_at_truth=lim0,
        ratio_in_plane_at_truth=dev["mean_in_plane_A"] / lim0["mean_in_plane_A"],
        ratio_out_of_plane_at_truth=dev["mean_out_of_plane_A"] / lim0["mean_out_of_plane_A"],
        theta_deg=rep.theta_deg, kink_angle_deg=rep.kink_angle_deg,
        delta_z_A=rep.delta_z_A, sigma_z_A=rep.sigma_z_A,
        tilt2_refined_deg=g2.tilt_deg, axis_refined_deg=g2.axis_deg,
        view2_rotation_deg=g2.rotation_deg, view2_scale=g2.scale,
        view2_shift_A=list(g2.shift_A), identification=idn, residuals=m3.residuals.to_dict(),
        sample_slope=m3.params.get("sample_slope"),
        true_slope=mean_slope(truth[ok], AXIS),
        n_added_atoms=(m3.params.get("added_atoms") or {}).get("n_added"),
        warnings=list(m3.warnings), timings_s=rec.timings_s)
    return out


def run_case(kind, level, size, peak, bg, fit_base, given, check_crlb, rng, log, opts=None):
    pair = make_pair(kind, size, peak, bg, opts)
    case = dict(structure=kind, structure_name=pair.name, level=level, size_px=size,
                peak_counts=peak, background=bg, fov_A=size * PIXEL_A,
                n_structure_atoms=len(pair.structure))
    if check_crlb:
        case["crlb_at_truth_view1_A"] = crlb_at_truth(pair.view1)
        log(f"  Cramér–Rao σ at the truth, view 1: {case['crlb_at_truth_view1_A']:.4f} Å")
    inputs = ["fitted"] + (["detection given", "det.+probe given"] if given else [])
    case["fits"], case["rows"] = {}, []
    for label in inputs:
        models = []
        for k, sv in ((1, pair.view1), (2, pair.view2)):
            if label == "fitted":
                s = fit_base
            elif label == "detection given":      # the true atom list, probe refined
                s = replace(fit_base, init=sv.truth_A, max_rounds=0)
            else:                                  # true atoms and probe, probe held
                s = replace(fit_base, probe=sv.probe, init=sv.truth_A, max_rounds=0,
                            fit_aberrations=False, fit_source_size=False)
            m, info = fit_view(sv, s)
            models.append(m)
            case["fits"][f"{label} view{k}"] = info
            log(f"  2D fit ({label}) view {k}: {info['n_atoms']} atoms, recall "
                f"{info['recall']:.3f}, precision {info['precision']:.3f}, median σ "
                f"{info['median_sigma_A']:.4f} Å, {info['time_s']:.1f} s")
        gauges = opts.gauges if opts is not None else ["prior"]
        variants = [(None, TILT2, "", g) for g in gauges] + [("bending", TILT2, "", gauges[0])]
        if label == "fitted":
            variants.append((None, -TILT2, "mirrored z", gauges[0]))
        for prior, tilt2, extra, gauge in variants:
            row = reconstruct(pair, *models, prior, tilt2, rng,
                              fit_aberrations=label != "det.+probe given", gauge=gauge)
            row.update(input=label, control=extra)
            case["rows"].append(row)
            if row["status"] == "ok":
                log(f"  3D ({label}, prior {prior}, tilt2 {tilt2:+g}°): in-plane "
                    f"{row['deviation']['mean_in_plane_A']:.3f} Å, out-of-plane "
                    f"{row['deviation']['mean_out_of_plane_A']:.3f} Å "
                    f"(×{row['ratio_out_of_plane']:.2f} limit), {row['time_s']:.1f} s")
            else:
                log(f"  3D ({label}, prior {prior}, tilt2 {tilt2:+g}°): {row['error']}")
    return case


def _f(v, fmt, none="—"):
    return none if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def print_tables(cases, size):
    print(f"\n3D accuracy on synthetic pairs, {size}×{size} px at {PIXEL_A:.4f} Å/px "
          f"({size * PIXEL_A:.0f} Å), tilts 0°/20° about {AXIS:g}°; deviations after rigid "
          f"alignment, mean over the identified atoms (Å); limit = the two-view Cramér–Rao "
          f"limit of the Model3D uncertainties")
    print("\n2D fits against the truth (recall/precision within 0.5 Å, atoms ≥ 0.5 Å inside "
          "the field; med σ = the fit's median Cramér–Rao σ per coordinate; CRLB@truth = the "
          "same at the true atoms, probe and dose)")
    print(f"{'structure':<10}{'noise':<18}{'2D input':<17}{'view':>5}{'atoms':>7}{'recall':>8}"
          f"{'precis.':>8}{'med σ Å':>9}{'CRLB@truth':>11}{'time s':>8}")
    for c in cases:
        noise = f"{c['level']} ({c['peak_counts']:.3g}/{c['background']:.3g})"
        for key, f in c["fits"].items():
            label, view = key.rsplit(" view", 1)
            crlb = c.get("crlb_at_truth_view1_A") if view == "1" else None
            print(f"{c['structure']:<10}{noise:<18}{label:<17}{view:>5}{f['n_atoms']:>7}"
                  f"{f['recall']:>8.3f}{f['precision']:>8.3f}{f['median_sigma_A']:>9.4f}"
                  f"{_f(crlb, '11.4f', ' ' * 10 + '—')}{f['time_s']:>8.1f}")
    print("\n3D reconstruction against the truth")
    print(f"{'structure':<10}{'noise':<9}{'2D input':<17}{'variant':<21}{'ident.':>7}"
          f"{'id ok':>7}{'in-pl.':>7}{'limit':>7}{'ratio':>6}{'rT':>6}{'out-pl.':>8}"
          f"{'limit':>7}{'ratio':>6}{'rT':>6}{'θ err°':>8}{'α err°':>8}{'tilt2°':>8}"
          f"{'axis°':>7}{'ψ2°':>7}{'s':>5}")
    for c in cases:
        for r in c["rows"]:
            var = ("prior bending" if r["prior"] else f"gauge {r.get('gauge', 'prior')}")
            if r["control"]:
                var = f"{r['control']} (β2 {r['tilt2_nominal_deg']:+g}°)"
            head = f"{c['structure']:<10}{c['level']:<9}{r['input']:<17}{var:<21}"
            if r["status"] != "ok":
                print(head + f"  RAISED {r['error'][:150]}")
                continue
            d, lim = r["deviation"], r["limit"]
            if c["structure"] in ("gb", "gb_sloped"):
                th = _f(None if r["theta_deg"] is None else abs(r["theta_deg"] - THETA_TRUE),
                        ".2f", "absent")
                al = _f(None if r["kink_angle_deg"] is None else
                        abs(r["kink_angle_deg"] - KINK_TRUE), ".2f", "absent")
            else:      # must be absent (None)
                th = "None" if r["theta_deg"] is None else f"{r['theta_deg']:.2f}!"
                al = "None" if r["kink_angle_deg"] is None else f"{r['kink_angle_deg']:.2f}!"
            idok = f"{r['identification_correct']:.1%}"
            print(head + f"{r['matched_fraction']:>7.1%}{idok:>7}"
                  f"{d['mean_in_plane_A']:>7.3f}{lim['mean_in_plane_A']:>7.3f}"
                  f"{r['ratio_in_plane']:>6.2f}{r['ratio_in_plane_at_truth']:>6.2f}"
                  f"{d['mean_out_of_plane_A']:>8.3f}{lim['mean_out_of_plane_A']:>7.3f}"
                  f"{r['ratio_out_of_plane']:>6.2f}{r['ratio_out_of_plane_at_truth']:>6.2f}"
                  f"{th:>8}{al:>8}{r['tilt2_refined_deg']:>8.2f}{r['axis_refined_deg']:>7.1f}"
                  f"{r['view2_rotation_deg']:>7.1f}{r['time_s']:>5.0f}")
    print(f"\nident. = identified fraction of the overlap; id ok = identified pairs that are "
          f"the same true atom in both views; limit = expected mean deviation from the Model3D "
          f"uncertainties (the 2D fits' Cramér–Rao σ, probe uncertainty included), ratio = "
          f"achieved/limit; rT = achieved / compare.noise_limit_3d (the two-view limit at the "
          f"truth, probe known); θ/α err vs {THETA_TRUE}°/{KINK_TRUE:g}° (gb); for the bump θ "
          f"and α must be None ('!' = reported without a boundary); truth: axis {AXIS:g}°, "
          f"ψ2 = {V2_GEOM['rotation_deg']:g}°; s = reconstruction wall time. 'detection given': "
          f"2D fits from the true atom list (max_rounds=0, probe refined from the demo start); "
          f"'det.+probe given': also the true probe, held (as tests/test_acceptance_3d.py).")
    for c in cases:
        for r in c["rows"]:
            for w in r.get("warnings", []):
                print(f"warning [{c['structure']} {c['level']} {r['input']} "
                      f"{r['prior'] or r['control'] or 'default'}]: {w}")


def jsonable(o):
    if isinstance(o, dict):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if isinstance(o, (np.floating, float)):
        return float(o) if math.isfinite(o) else None
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.ndarray):
        return jsonable(o.tolist())
    return o


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=512, help="image side in pixels (512; 256 quick)")
    ap.add_argument("--peak", type=float, default=10.0, help="nominal dose: peak counts (10)")
    ap.add_argument("--background", type=float, default=3.0, help="nominal background (3)")
    ap.add_argument("--worse-background", choices=["dose", "fixed"], default="dose",
                    help="3× noise: divide the background by 9 too (dose, default) or keep it")
    ap.add_argument("--structures", nargs="+", choices=["gb", "bump", "gb_sloped", "file"],
                    default=["gb", "bump"])
    ap.add_argument("--gauges", nargs="+", choices=["prior", "level", "nominal"],
                    default=["prior"], help="two-view gauges to compare (first: the others' rows)")
    ap.add_argument("--slope", type=float, default=5.0, help="gb_sloped: slope of the field, °")
    ap.add_argument("--ripple", type=float, default=0.35, help="gb_sloped: ripple rms, Å")
    ap.add_argument("--structure-file", default=None, help="for --structures file")
    ap.add_argument("--levels", nargs="+", choices=["nominal", "3x"], default=["nominal", "3x"])
    ap.add_argument("--given-all", action="store_true",
                    help="add the detection-given rows at every noise level, not only 3×")
    ap.add_argument("--no-crlb-check", action="store_true",
                    help="skip the Cramér–Rao limit at the true positions")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "accuracy_3d.json"))
    a = ap.parse_args()
    fit_base = FitSettings(probe=ProbeParams(aberrations=Aberrations(
        C30=SAMPLE_PROBE.aberrations.C30)), seed=0)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t0:7.1f} s] {msg}", file=sys.stderr, flush=True)

    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(size_px=a.size, pixel_size_A=PIXEL_A, tilt2_deg=TILT2, axis_deg=AXIS,
                view2_geometry=V2_GEOM, seed=SEED, nominal_peak=a.peak,
                nominal_background=a.background, worse_background=a.worse_background,
                bump_height_A=BUMP_H, bump_width_A=BUMP_W, mc_draws=MC_DRAWS,
                fit_settings=fit_base.to_dict(), cores=os.cpu_count())
    cases = []
    for kind in a.structures:
        for level in a.levels:
            peak, bg = a.peak, a.background
            if level == "3x":
                peak = a.peak / 9
                bg = a.background / 9 if a.worse_background == "dose" else a.background
            log(f"{kind}, {level} noise: peak {peak:.3g}, background {bg:.3g}")
            cases.append(run_case(kind, level, a.size, peak, bg, fit_base,
                                  a.given_all or level == "3x", not a.no_crlb_check, rng, log,
                                  a))
            meta["wall_s"] = time.perf_counter() - t0
            out.write_text(json.dumps(jsonable(dict(meta=meta, cases=cases)), indent=2,
                                      allow_nan=False))
    print_tables(cases, a.size)
    print(f"\nwrote {out} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
