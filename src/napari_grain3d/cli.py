"""``grain3d``: the command line over the public API.

    grain3d fit2d IMAGE [--pixel-size P] [--mask auto|none|MASK] [--seed S] -o OUTDIR
    grain3d reconstruct VIEW1 VIEW2 [--pixel-size P] [--pixel-size2 P2] --tilt1 B1
            --tilt2 B2 --tilt-axis PHI [--mask1 auto|none|M1] [--mask2 ...] [--seed S] -o OUTDIR
    grain3d reconstruct VIEW1 VIEW2 VIEW3 … --tilts B1,B2,B3,… --tilt-axis PHI
            [--tilt-axes PHI2,PHI3,…] [--pixel-sizes P1,P2,…] [--masks M1,M2,…] -o OUTDIR

Before fitting, each image is prepared from what it shows (and every decision
printed and recorded): the pixel size is checked on graphene's lattice
(``--pixel-size-from``), bright contamination is masked (``--mask auto``), and
the background handling and noise model follow from the intensities
(``--high-pass auto``).
    grain3d batch TABLE -o OUT [--scheduler ADDRESS] [--seeds K] [--workers N]
    grain3d relax MODEL.extxyz -o OUT [--supercell-nm 72x62] [--np N]
    grain3d demo [-o OUTDIR]

Lengths in Å, angles in degrees; the tilt axis is measured from +x (columns)
toward +y (rows) in image 1.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from .core.analysis import analyze_boundary, plus_minus
from .core.fit2d import FitSettings, fit_atoms_2d
from .core.io import (atomic_write_bytes, load_view_file, mask_argument, mask_npy_bytes,
                      pixel_size_calibration, pixel_size_record, read_image_calibrated, resolve_pixel_size,
                      write_model2d)
from .core.identify import max_registration_mismatch
from .core.reconstruct import ReconstructSettings
from .core.types import Aberrations, ProbeParams, View

# the defaults live in the settings' dataclasses; the options read them there
_START = FitSettings().probe
_FIT = FitSettings()
_REC = ReconstructSettings()


def _add_probe_args(p):
    g = p.add_argument_group("probe (Å, degrees, kV, mrad)")
    g.add_argument("--voltage", type=float, default=_START.voltage_kv,
                   help="acceleration voltage, kV (%(default)g)")
    g.add_argument("--semiangle", type=float, default=_START.semiangle_mrad,
                   help="convergence semi-angle, mrad (%(default)g)")
    g.add_argument("--C30", type=float, default=_START.aberrations.C30,
                   help="spherical aberration C30 in Å, held fixed (%(default)g); it fixes "
                        "the sign of defocus, which the image alone cannot")
    g.add_argument("--C10", type=float, default=_START.aberrations.C10,
                   help="starting defocus C10, Å (%(default)g)")
    g.add_argument("--source-sigma", type=float, default=_START.source_sigma_A,
                   help="starting Gaussian source size (standard deviation), Å "
                        "(%(default)g)")
    g.add_argument("--no-fit-aberrations", action="store_true",
                   help="keep the aberrations at their starting values")


def _probe_from(args) -> ProbeParams:
    return ProbeParams(voltage_kv=args.voltage, semiangle_mrad=args.semiangle,
                       aberrations=Aberrations(C10=args.C10, C30=args.C30),
                       source_sigma_A=args.source_sigma)


def _high_pass(text):
    """``--high-pass``: ``auto`` (decided from the image), ``none`` or a width in Å."""
    t = str(text).strip().lower()
    if t in ("auto", "none"):
        return t
    try:
        v = float(t)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--high-pass must be 'auto', 'none' or a width in Å, got {text!r}")
    if not (np.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"--high-pass must be >= 0 Å, got {text!r}")
    return "none" if v == 0 else v


def _settings_from(args) -> FitSettings:
    return FitSettings(probe=_probe_from(args), init=args.init, noise=args.noise,
                       fit_aberrations=not args.no_fit_aberrations, seed=args.seed)


def _add_preparation_args(p, masks):
    """The options of the preparation before the fit, shared by fit2d and reconstruct."""
    g = p.add_argument_group("preparation (decided from the image unless given)")
    for flag in masks:
        g.add_argument(flag, default="auto", metavar="auto|none|FILE",
                       help="contamination mask: 'auto' (default) suggests one from the image, "
                            "'none' masks nothing, or a .npy/TIFF of the image's shape "
                            "(true = excluded); NaN pixels are always masked")
    g.add_argument("--pixel-size-from", choices=["lattice", "given"], default="lattice",
                   help="'lattice' (default): measure the pixel size on graphene's lattice "
                        "and use it where the given one is more than 2 %% off; 'given': "
                        "keep the given one")
    g.add_argument("--high-pass", type=_high_pass, default="auto", metavar="auto|none|SIGMA_A",
                   help="'auto' (default): raw counts are fitted raw (Poisson), other "
                        "intensities with Gaussian noise, and an image with a slow "
                        "background high-pass filtered at 0.8 Å (Gaussian noise); 'none' fits the raw image; a number is the "
                        "filter width in Å")


def _write_mask(mask, path, shape):
    """The mask used, as ``.npy`` (true = excluded), written atomically."""
    atomic_write_bytes(path, mask_npy_bytes(mask, shape))
    return path


def _say(lines):
    """Each preparation decision on the terminal (not only in fit.json)."""
    for line in lines:
        print(line, file=sys.stderr)


def _progress(args):
    """A progress bar per stage on a terminal; a log line per step with
    ``--verbose`` or when stderr is not a terminal; nothing with ``-q``
    (see :mod:`napari_grain3d._terminal`)."""
    from ._terminal import progress_reporter

    return progress_reporter(quiet=args.quiet, verbose=getattr(args, "verbose", False))


def _add_verbosity_args(p):
    g = p.add_mutually_exclusive_group()
    g.add_argument("-q", "--quiet", action="store_true", help="no progress (decisions are "
                   "still printed)")
    g.add_argument("-v", "--verbose", action="store_true",
                   help="a log line per step instead of a progress bar per stage (the "
                        "default when stderr is not a terminal)")


def _check_output(path):
    """Refuse, before any work and without creating anything, an output folder
    that cannot be made or written (a fit is not lost to it at the end)."""
    import os

    p = Path(path).absolute()
    for q in (p, *p.parents):
        if not q.exists():
            continue
        fix = "choose an output folder you can write to (-o)"
        if not q.is_dir():
            raise ValueError(f"cannot write {path}: {q} is a file, not a folder; {fix}")
        if not os.access(q, os.W_OK | os.X_OK):
            raise ValueError(f"cannot write {path}: {q} is not writable (permission "
                             f"denied); {fix}")
        return


def cmd_fit2d(args) -> int:
    from .core.preparation import prepare_view

    _check_output(args.output)
    image, calibration = read_image_calibrated(args.image)
    P, p_rec, p_msgs = resolve_pixel_size(args.pixel_size, calibration,
                                          name=Path(args.image).name)
    _say(p_msgs)
    mask = mask_argument(args.mask, np.shape(image))
    view = View(image, P, mask=None if isinstance(mask, str) else mask,
                tilt_deg=args.tilt, name=Path(args.image).name)
    prep = prepare_view(view, _settings_from(args), axis_deg=args.tilt_axis,
                        pixel_size_from=args.pixel_size_from, mask=mask,
                        background=args.high_pass)
    _say(prep.messages)
    progress = _progress(args)
    try:
        model = fit_atoms_2d(prep.view, prep.settings, progress=progress)
    finally:
        progress.close()
    out = Path(args.output)
    p_used = pixel_size_record(p_rec, prep.record)
    paths = write_model2d(model, out, extra={
        "command": "grain3d fit2d", "image": str(args.image),
        "mask": args.mask if args.mask in ("auto", "none") else str(args.mask),
        "mask_file": "mask.npy", "preparation": prep.record,
        "pixel_size_calibration": p_used})
    paths["mask"] = _write_mask(prep.view.mask, out / "mask.npy", view.shape)
    rec = prep.record
    print(f"{model.n_atoms} atoms, residual {model.sigma:.1f} "
          f"({model.params['noise_model']}), pixel size {prep.view.pixel_size:.5f} Å "
          f"({p_used['from']}), {100 * rec['mask']['masked_fraction']:.1f} % "
          f"masked, {model.runtime_s:.1f} s -> {paths['atoms']}")
    print(_dose_line(model.params.get("dose")))
    return 0


def _dose_line(d):
    """The dose and the limit it gives, one line (fit.json's ``params.dose``)."""
    if not d:
        return "dose: not measured (no atoms)"
    counts = (f"{d['counts_per_A2']:.0f} counts/Å² detected, " if "counts_per_A2" in d
              else f"noise sd {d['noise_sd']:.3g}, ")
    sd = d.get("median_position_sd_A")
    return (f"dose: {counts}an atom's peak {d['atom_peak_over_background']:.3g} over the "
            f"background (SNR {d['atom_peak_snr']:.1f}); Cramér–Rao limit of a position "
            f"{'n/a' if sd is None else f'{sd:.3f} Å'} (median)")


def _reconstruct_settings(args, **geometry):
    from .core.reconstruct import ReconstructSettings

    return ReconstructSettings(image_phase=not args.no_image_phase, prior=args.prior,
                               tilt_gauge=args.tilt_gauge, tilt_accuracy_deg=args.tilt_accuracy,
                               add_atoms=not args.no_add_atoms,
                               max_rotation_deg=args.max_rotation,
                               max_mismatch=args.max_mismatch, **geometry)


def _number_list(text, flag):
    """``"0,20,-15"`` → [0.0, 20.0, -15.0], with an error naming ``flag``."""
    try:
        values = [float(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{flag} takes numbers separated by commas (e.g. {flag} 0,20,-15), "
                         f"got {text!r}") from None
    if not values or not all(np.isfinite(values)):
        raise ValueError(f"{flag} takes finite numbers separated by commas, got {text!r}")
    return values


def _view_arguments(args):
    """Per view ``(image, mask, pixel size, its option's name, tilt)`` and the
    tilt axes of the views after the first, from either the two-view flags
    (``--tilt1 --tilt2 --tilt-axis --pixel-size2 --mask1 --mask2``) or the
    list flags (``--tilts --tilt-axes --pixel-sizes --masks``)."""
    images = [args.view1, args.view2] + list(args.more_views or [])
    K = len(images)
    if args.tilts is not None:
        tilts = _number_list(args.tilts, "--tilts")
        if args.tilt1 is not None or args.tilt2 is not None:
            raise ValueError("give the tilts either as --tilts or as --tilt1/--tilt2, not both")
    elif K == 2 and args.tilt1 is not None and args.tilt2 is not None:
        tilts = [args.tilt1, args.tilt2]
    else:
        raise ValueError(f"{K} images need their tilts: --tilts B1,B2{',…' if K > 2 else ''}"
                         + (" (or --tilt1 and --tilt2)" if K == 2 else ""))
    if len(tilts) != K:
        raise ValueError(f"{K} images but {len(tilts)} tilts in --tilts {args.tilts}: give "
                         f"one tilt per image, in the order of the images")
    if args.tilt_axes is not None:
        axes = _number_list(args.tilt_axes, "--tilt-axes")
        if len(axes) not in (1, K - 1):
            raise ValueError(f"--tilt-axes takes one axis per image after the first ({K - 1}), "
                             f"got {len(axes)}")
    elif args.tilt_axis is not None:
        axes = [args.tilt_axis]
    else:
        raise ValueError("the tilt axis is missing: --tilt-axis PHI (° from +x toward +y in "
                         "image 1), or --tilt-axes PHI2,PHI3,… for one per image after the "
                         "first")
    axes = axes * (K - 1) if len(axes) == 1 else axes
    if args.pixel_sizes is not None:
        if args.pixel_size2 is not None:
            raise ValueError("give --pixel-sizes or --pixel-size2, not both")
        ps = _number_list(args.pixel_sizes, "--pixel-sizes")
        if len(ps) != K:
            raise ValueError(f"{K} images but {len(ps)} pixel sizes in --pixel-sizes")
        sizes = [(p, f"--pixel-sizes (image {k})") for k, p in enumerate(ps, 1)]
    else:
        sizes = [(args.pixel_size, "--pixel-size")] + [
            (args.pixel_size2 if args.pixel_size2 is not None else args.pixel_size,
             "--pixel-size2" if args.pixel_size2 is not None else
             "--pixel-size2 (or --pixel-size)")] + [
            (args.pixel_size, "--pixel-sizes (or --pixel-size)")] * (K - 2)
    if args.masks is not None:
        masks = [m.strip() for m in args.masks.split(",")]
        if len(masks) != K:
            raise ValueError(f"{K} images but {len(masks)} entries in --masks (auto, none or "
                             f"a file for each image)")
    else:
        masks = [args.mask1, args.mask2] + ["auto"] * (K - 2)
    return [(img, msk, p, opt, t) for img, msk, (p, opt), t in zip(images, masks, sizes, tilts)
            ], axes


def cmd_reconstruct(args) -> int:
    from .core.io import write_reconstruction
    from .core.pipeline import reconstruct_views

    per_view, axes = _view_arguments(args)
    _check_output(args.output)
    files = []
    for k, (img, msk, given, opt, tilt) in enumerate(per_view, 1):
        vf = load_view_file(img, given, tilt_deg=tilt, mask=msk, name=f"view {k}", option=opt,
                            say=_say)
        files.append(vf)
    tilts = [t for *_, t in per_view]
    settings = _reconstruct_settings(args, seed=args.seed, tilts_deg=tuple(tilts),
                                     axes_deg=tuple(axes))
    progress = _progress(args)
    try:
        rec = reconstruct_views([vf.view for vf in files], settings=settings, seed=args.seed,
                                fit_settings=_settings_from(args), progress=progress,
                                pixel_size_from=args.pixel_size_from,
                                auto_mask=tuple(vf.auto_mask for vf in files),
                                background=args.high_pass)
    finally:
        progress.close()
    paths = write_reconstruction(rec, args.output, extra={
        "pixel_size_calibration": pixel_size_calibration(rec, files)})
    _print_summary(rec)
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def cmd_batch(args) -> int:
    from .core.batch import read_pair_table, run_batch

    _check_output(args.output)
    specs = read_pair_table(args.table)
    settings = _reconstruct_settings(args)     # each row gives its tilts and axis
    # a folder made with other options is not reused
    options = {k: v for k, v in sorted(vars(args).items())
               if k not in ("func", "command", "table", "output", "scheduler", "workers",
                            "threads_per_pair", "quiet", "verbose")}
    bar = None
    if not (args.quiet or args.verbose):     # -v: a line per task instead of the bar
        from tqdm import tqdm

        bar = tqdm(total=None, unit="task", desc="grain3d batch", file=sys.stderr,
                   dynamic_ncols=True)

    def report(event, data):
        if event == "submitted" and bar is not None:
            bar.reset(total=data)
        elif event == "task" and bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"{data.name} seed {data.seed}: "
                                f"{'ok' if data.ok else 'failed'}")
        elif event == "task" and args.verbose:
            print(f"task {data.name} seed {data.seed}: {'ok' if data.ok else 'failed'} "
                  f"({data.runtime_s:.1f} s)", file=sys.stderr)
        elif event in ("pair", "reused") and not args.quiet:
            line = _batch_line(event, data)
            (bar.write(line, file=sys.stderr) if bar is not None else print(line, file=sys.stderr))

    threads = args.threads_per_pair
    if threads is None:
        threads = 1 if args.scheduler else max(1, (os.cpu_count() or 1) // max(1, args.workers))
    where = args.scheduler or f"a LocalCluster of {args.workers} workers"
    print(f"{len(specs)} pairs × {args.seeds} seed(s) on {where}", file=sys.stderr)
    try:
        rows = run_batch(specs, args.output, scheduler=args.scheduler, n_workers=args.workers,
                         seeds=args.seeds, seed=args.seed, progress=report,
                         fit_settings=_settings_from(args), settings=settings,
                         pixel_size_from=args.pixel_size_from, background=args.high_pass,
                         threads_per_task=threads, options=options)
    finally:
        if bar is not None:
            bar.close()
    out = Path(args.output)
    n_ok = sum(r["status"] == "ok" for r in rows)
    print(f"{n_ok} of {len(rows)} pairs reconstructed "
          f"({sum(bool(r.get('reused')) for r in rows)} reused); wrote {out / 'summary.csv'}, "
          f"{out / 'fig7.png'}, {out / 'fig7.svg'}")
    return 0 if n_ok == len(rows) else 1


def cmd_relax(args) -> int:
    from .core.figures import relax_figure
    from .core.io import read_model3d, write_files
    from .core.relax import lammps_available
    from .core.relax_model import iter_relax_model, parse_supercell_nm, relax_files

    _check_output(args.output)
    supercell = parse_supercell_nm(args.supercell_nm)
    if not Path(args.model).is_file():
        raise ValueError(f"model file {args.model} not found; give a model.extxyz written by "
                         "grain3d reconstruct")
    try:
        pos, sigma, info = read_model3d(args.model)
    except Exception as exc:          # noqa: BLE001 - any parse error of the file
        raise ValueError(f"cannot read {args.model} as extended XYZ ({exc})") from None
    if not lammps_available():
        raise ValueError("grain3d relax needs LAMMPS with LCBOP: pip install "
                         "'napari-grain3d[relax]'")
    progress = _progress(args)
    try:
        from .core.progress import drive

        result = drive(iter_relax_model(pos, sigma, supercell_nm=supercell, n_ranks=args.np,
                                        fmax_eV_A=args.fmax,
                                        keep_supercell=args.write_supercell,
                                        **({} if args.max_steps is None else dict(
                                            max_steps_per_round=args.max_steps,
                                            max_rounds=1))),
                       progress)
    finally:
        progress.close()
    out = Path(args.output)
    files = relax_files(result, extra={"command": "grain3d relax", "model": str(args.model),
                                       "n_ranks": args.np})
    paths = write_files(out, files)
    paths["figure"] = relax_figure(result, out / "relax.png")
    s, r = result.summary, result.relax_info
    for w in filter(None, [result.embedding_info.get("warning"),
                           *result.embedding_info.get("notes", []), s.get("warning")]):
        print(f"warning: {w}", file=sys.stderr)
    print(f"relaxed {result.embedding_info['n_atoms']} atoms on {args.np} rank(s) in "
          f"{r.get('wall_s', float('nan')):.0f} s ({r.get('steps')} steps, max force "
          f"{r.get('fmax_eV_A', float('nan')):.1e} eV/Å"
          f"{'' if r.get('converged') else ', NOT converged'}); reconstructed − relaxed: "
          f"mean |Δz| {s['mean_abs_dz_A']:.3f} Å, in-plane {s['mean_in_plane_A']:.3f} Å, "
          f"max |Δz| {s['max_abs_dz_A']:.2f} Å")
    dr = s.get("defect_region") or {}
    if dr.get("n_atoms"):
        print(f"around the defect ({dr['n_atoms']} atoms within {dr['radius_A']:g} Å of the atom "
              f"furthest from the plane): mean |Δz| {dr['mean_abs_dz_A']:.3f} Å"
              + (f", its σz alone would give {dr['expected_mean_abs_dz_from_sigma_A']:.3f} Å"
                 if dr.get("expected_mean_abs_dz_from_sigma_A") else ""))
    if s.get("expected_mean_abs_dz_from_sigma_A"):
        print(f"the reconstruction's own σz alone would give mean |Δz| "
              f"{s['expected_mean_abs_dz_from_sigma_A']:.3f} Å "
              f"(ratio {s['mean_abs_dz_over_expected']:.2f})")
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def _batch_line(event, row):
    if row["status"] != "ok":
        return f"{row['name']}: FAILED: {row['error']}"

    def f(key, unit):
        v = row.get(key)
        return "absent" if v is None else f"{v:.2f}{unit}"
    return (f"{row['name']}: {'complete, reused' if event == 'reused' else 'ok'}: θ = "
            f"{f('theta_deg', '°')}, α = {f('kink_angle_deg', '°')}, Δz = "
            f"{f('delta_z_A', ' Å')}, σz = {f('sigma_z_A', ' Å')}, {row['n_atoms']} atoms")


def _print_summary(rec):
    r, m = rec.report, rec.model

    def fmt(v, unit):
        return "absent" if v is None else f"{v:.2f}{unit}"
    tilts = " / ".join([f"{m.geometry1.tilt_deg:g}°"]
                       + [f"{g.tilt_deg:.2f}°" for g in m.geometries[1:]])
    axes = ", ".join(f"{g.axis_deg:.2f}°" for g in m.geometries[1:])
    print(f"{m.n_atoms} atoms in 3D ({m.params['identification']['matched_fraction']:.1%} of "
          f"the overlap identified); tilt {tilts}, "
          f"axis {axes}; θ = {fmt(r.theta_deg, '°')}{plus_minus(r.theta_sd_deg, '°')}, α = "
          f"{fmt(r.kink_angle_deg, '°')}{plus_minus(r.kink_angle_sd_deg, '°')}, "
          f"Δz = {fmt(r.delta_z_A, ' Å')}{plus_minus(r.delta_z_sd_A, ' Å')}, "
          f"σz = {r.sigma_z_A:.2f}{plus_minus(r.sigma_z_sd_A)} Å; {rec.runtime_s:.1f} s")
    if r.theta_deg is None:
        print(f"no boundary: {r.params.get('no_boundary_because', 'no two grains found')}")
    sl, add = m.params.get("sample_slope"), m.params.get("added_atoms")
    if sl:
        print(f"mean slope of the sample: {sl['x_deg']:+.2f}° along x, {sl['y_deg']:+.2f}° along "
              f"y ({'measured' if sl['measured'] else 'assumed level'}, gauge "
              f"'{m.params.get('tilt_gauge')}')")
    if add and add["n_added"]:
        print(f"{add['n_added']} atoms added in 3D that one view's 2D fit missed "
              f"(of {add['n_proposed']} proposed)")
    if m.n_views > 2:
        for k in range(1, m.n_views + 1):
            res = m.residuals.view(k)
            print(f"view {k}: {res.n_atoms} model atoms, position rms "
                  f"{res.position_rms_A:.3f} Å")
    for w in m.warnings:
        print(f"warning: {w}", file=sys.stderr)


def cmd_demo(args) -> int:
    """The whole pipeline on the bundled synthetic pair, scored against its truth."""
    from .core.compare import deviation_3d, truth_for_model
    from .core.figures import fit2d_figure, reconstruction_figure
    from .core.io import write_reconstruction
    from .core.pipeline import reconstruct_pair
    from .core.samples import sample_pair

    _check_output(args.output)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    pair = sample_pair()
    st = pair.structure
    v1, v2 = pair.view1, pair.view2
    np.save(out / "sample_view1.npy", v1.view.image)
    np.save(out / "sample_view2.npy", v2.view.image)
    print(f"bundled sample pair: {v1.view.shape[0]}×{v1.view.shape[1]} px at "
          f"{v1.view.pixel_size:.4f} Å/px, tilts {pair.tilt1_deg:g}° and {pair.tilt2_deg:g}° "
          f"about {pair.axis_deg:g}°; θ = {st.info['theta_deg']:.1f}°, kink "
          f"{st.info['kink_deg']:g}°", file=sys.stderr)
    fit = FitSettings(probe=ProbeParams(aberrations=Aberrations(C30=v1.probe.aberrations.C30)))
    progress = _progress(args)
    try:
        rec = reconstruct_pair(v1.view, v2.view, tilt1_deg=pair.tilt1_deg,
                               tilt2_deg=pair.tilt2_deg, axis_deg=pair.axis_deg,
                               seed=args.seed, fit_settings=fit, progress=progress)
    finally:
        progress.close()
    truth, ok = truth_for_model(rec.model, rec.model1.positions, st.positions,
                                pair.tilt1_deg, pair.axis_deg)
    dev = deviation_3d(rec.model.positions[ok], truth[ok])
    # the reference for the report's numbers (and their ±): the same analysis of
    # the true positions of the model's atoms; the built kink's nominal angle is
    # not what the field's own planes give (a rippled grain's plane moves)
    ref = analyze_boundary(truth[ok])
    score2d = [_field_score(sv.truth_A, m.positions, sv.view.pixel_size, sv.view.shape)
               for sv, m in ((v1, rec.model1), (v2, rec.model2))]
    paths = write_reconstruction(rec, out)
    import json

    from .core.io import jsonable, atomic_write_text

    truth_info = {"sample": {"theta_deg": st.info["theta_deg"], "kink_deg": st.info["kink_deg"],
                             "tilt1_deg": pair.tilt1_deg, "tilt2_deg": pair.tilt2_deg,
                             "axis_deg": pair.axis_deg, "view2": v2.params},
                  "deviation_3d": dev, "fit2d_view1": score2d[0], "fit2d_view2": score2d[1],
                  "true_atoms_of_the_model": {"theta_deg": ref.theta_deg,
                                              "kink_angle_deg": ref.kink_angle_deg,
                                              "delta_z_A": ref.delta_z_A,
                                              "sigma_z_A": ref.sigma_z_A}}
    atomic_write_text(out / "against_truth.json",
                      json.dumps(jsonable(truth_info), indent=2, allow_nan=False))
    fig1 = fit2d_figure(v1.view, rec.model1, out / "fit2d.png", truth_A=v1.truth_A)
    fig3 = reconstruction_figure(rec, out / "reconstruction.png")
    _print_summary(rec)
    r = rec.report
    print(f"against the known truth: 2D recall {score2d[0]['recall']:.4f} / "
          f"{score2d[1]['recall']:.4f}; 3D mean deviation in-plane "
          f"{dev['mean_in_plane_A']:.3f} Å, out-of-plane {dev['mean_out_of_plane_A']:.3f} Å; "
          f"θ, α, Δz errors {_error(r.theta_deg, ref.theta_deg, '°', '.3f')}, "
          f"{_error(r.kink_angle_deg, ref.kink_angle_deg, '°', '.3f')}, "
          f"{_error(r.delta_z_A, ref.delta_z_A, ' Å', '.3f')} against the same analysis of "
          f"the model's atoms at their true positions (θ {_fmt_or(ref.theta_deg, '.2f')}°, "
          f"α {_fmt_or(ref.kink_angle_deg, '.2f')}°; the sample was built with θ = "
          f"{st.info['theta_deg']:.2f}° and a {st.info['kink_deg']:g}° kink)")
    print(f"wrote {', '.join(str(p) for p in paths.values())}, {out / 'against_truth.json'}, "
          f"{fig1}, {fig3}")
    return 0


def _fmt_or(v, spec):
    return "absent" if v is None else format(v, spec)


def _error(value, reference, unit, spec):
    if value is None or reference is None:
        return "n/a"
    return f"{value - reference:+{spec}}{unit}"


def _field_score(truth_A, found_A, pixel_size, shape):
    from .core.compare import detection_score

    return detection_score(truth_A, found_A, pixel_size, shape).as_dict()


def _add_reconstruct_options(p):
    """The options of a reconstruction, shared by reconstruct and batch."""
    p.add_argument("--init", choices=["peaks", "empty"], default=_FIT.init,
                   help="start each 2D fit from image peaks (default) or from no atoms")
    p.add_argument("--noise", choices=["auto", "poisson", "gaussian"], default=_FIT.noise)
    p.add_argument("--prior", choices=["bending"], default=_REC.prior,
                   help="optional physical prior on the heights (off by default)")
    p.add_argument("--no-image-phase", action="store_true",
                   help="stop after phase 1 (fit to the 2D positions only)")
    p.add_argument("--tilt-gauge", choices=["prior", "level", "nominal"],
                   default=_REC.tilt_gauge,
                   help="what fixes the two-view gauge (tilt vs. height scale and slope): "
                        "the goniometer within --tilt-accuracy (prior, default), a level "
                        "field of view (level), or the nominal tilt and axis held (nominal)")
    p.add_argument("--tilt-accuracy", type=float, default=_REC.tilt_accuracy_deg, metavar="DEG",
                   help="the goniometer's accuracy of the tilt difference, ° (1 sd; %(default)g)")
    p.add_argument("--no-add-atoms", action="store_true",
                   help="do not add atoms that one view's 2D fit missed where both images "
                        "need them")
    p.add_argument("--max-rotation", type=float, default=_REC.max_rotation_deg, metavar="DEG",
                   help="largest in-plane rotation between the views that the registration "
                        "searches, ° (%(default)g: a re-found area is turned by a few "
                        "degrees; up to 180 for views rotated on purpose)")
    p.add_argument("--max-mismatch", type=float, default=None, metavar="FRACTION",
                   help="refuse the registration when its best map gets more than this "
                        f"fraction of the atoms it expects wrong (default: "
                        f"{max_registration_mismatch(0.0):g} at low noise, down to "
                        f"{max_registration_mismatch(1.0):g} at a tenth of the paper's dose, "
                        "where the marker atoms no longer tell the right map)")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="grain3d", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)

    f = sub.add_parser("fit2d", help="fit atoms (and the probe) to one image")
    f.add_argument("image", help="2D image: .npy or TIFF (other formats via rosettasciio)")
    f.add_argument("--pixel-size", type=float, default=None,
                   help="nominal Å per pixel (field of view / pixels); checked on the lattice. "
                        "Optional when the file carries a calibration (DM3/DM4, EMD, hspy, "
                        "TIFF resolution): given, it wins and a >1 %% disagreement is reported")
    f.add_argument("--tilt", type=float, default=0.0,
                   help="sample tilt of the image, ° (its foreshortening is undone when the "
                        "lattice is measured)")
    f.add_argument("--tilt-axis", type=float, default=0.0,
                   help="tilt axis, ° from +x (columns) toward +y (rows)")
    f.add_argument("--seed", type=int, default=_FIT.seed)
    f.add_argument("-o", "--output", required=True, help="output folder")
    f.add_argument("--init", choices=["peaks", "empty"], default=_FIT.init,
                   help="start from image peaks (default) or from no atoms (paper)")
    f.add_argument("--noise", choices=["auto", "poisson", "gaussian"], default=_FIT.noise,
                   help="noise model: Poisson for raw counts, Gaussian otherwise (auto)")
    _add_verbosity_args(f)
    _add_preparation_args(f, ["--mask"])
    _add_probe_args(f)
    f.set_defaults(func=cmd_fit2d)

    r = sub.add_parser("reconstruct", help="3D structure from two (or more) images at "
                                           "different tilts")
    r.add_argument("view1", help="image 1 (.npy, TIFF, or via rosettasciio); NaN = masked")
    r.add_argument("view2", help="image 2, the same area at another tilt")
    r.add_argument("more_views", nargs="*", metavar="VIEW",
                   help="images 3, 4, …: more views of the same area (give --tilts)")
    r.add_argument("--pixel-size", type=float, default=None,
                   help="Å per pixel of image 1 (and of image 2 without --pixel-size2); "
                        "optional when the file carries a calibration")
    r.add_argument("--pixel-size2", type=float, default=None,
                   help="Å per pixel of image 2 (default: --pixel-size, else image 2's "
                        "file calibration)")
    r.add_argument("--tilt1", type=float, default=None, help="sample tilt of image 1, °")
    r.add_argument("--tilt2", type=float, default=None, help="sample tilt of image 2, °")
    r.add_argument("--tilt-axis", type=float, default=None,
                   help="tilt axis in image 1, ° from +x (columns) toward +y (rows)")
    r.add_argument("--tilts", default=None, metavar="B1,B2,…",
                   help="every image's sample tilt, ° (instead of --tilt1/--tilt2; needed "
                        "for more than two images)")
    r.add_argument("--tilt-axes", default=None, metavar="PHI2,PHI3,…",
                   help="the tilt axis of each image after the first, ° (instead of "
                        "--tilt-axis, which is the same axis for all)")
    r.add_argument("--pixel-sizes", default=None, metavar="P1,P2,…",
                   help="Å per pixel of each image (instead of --pixel-size/--pixel-size2)")
    r.add_argument("--masks", default=None, metavar="M1,M2,…",
                   help="contamination mask of each image: auto, none or a file (instead "
                        "of --mask1/--mask2; images after the second default to auto)")
    r.add_argument("--seed", type=int, default=_FIT.seed)
    r.add_argument("-o", "--output", required=True, help="output folder")
    _add_reconstruct_options(r)
    _add_verbosity_args(r)
    _add_preparation_args(r, ["--mask1", "--mask2"])
    _add_probe_args(r)
    r.set_defaults(func=cmd_reconstruct)

    b = sub.add_parser("batch", help="many pairs at once on dask (a CSV with a row per pair)")
    b.add_argument("table", help="CSV with the columns name, view1, view2, pixel_size, tilt1, "
                                 "tilt2, tilt_axis (optionally pixel_size2, mask1, mask2); "
                                 "paths relative to the table's folder")
    b.add_argument("-o", "--output", required=True,
                   help="output folder: OUT/NAME/ per pair, OUT/summary.csv, OUT/fig7.png/.svg")
    b.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing dask scheduler (e.g. tcp://host:8786); default: a "
                        "LocalCluster on this machine")
    b.add_argument("--workers", type=int, default=2,
                   help="worker processes of the LocalCluster (2)")
    b.add_argument("--threads-per-pair", type=int, default=None, metavar="T",
                   help="compiled-kernel threads of each reconstruction (default: this "
                        "machine's cores shared out among the LocalCluster's workers, at "
                        "least 1; with --scheduler, 1); with 1 the two views are fitted in "
                        "turn")
    b.add_argument("--seeds", type=int, default=1, metavar="K",
                   help="random restarts per pair: the best fit to both images is kept, the "
                        "spread reported (1)")
    b.add_argument("--seed", type=int, default=_FIT.seed, help="first seed (seeds SEED … SEED+K−1)")
    _add_reconstruct_options(b)
    _add_verbosity_args(b)
    _add_preparation_args(b, [])
    _add_probe_args(b)
    b.set_defaults(func=cmd_batch)

    x = sub.add_parser("relax", help="LCBOP-relax a 3D model in a pristine supercell and "
                                     "compare (needs the relax extra: LAMMPS)")
    x.add_argument("model", help="model.extxyz written by grain3d reconstruct")
    x.add_argument("-o", "--output", required=True,
                   help="output folder: relaxed.extxyz, deviations.csv, relax.json, relax.png")
    x.add_argument("--supercell-nm", default="72x62", metavar="WxH",
                   help="the pristine supercell, nm (the paper's 72x62, about 173,000 atoms)")
    x.add_argument("--np", type=int, default=1, metavar="N",
                   help="MPI ranks for LAMMPS (the cores to use; 1)")
    x.add_argument("--fmax", type=float, default=1e-3, metavar="EV_PER_A",
                   help="force target of the minimisation, eV/Å (the paper's 1e-3)")
    x.add_argument("--max-steps", type=int, default=None, metavar="N",
                   help="cap on the minimiser's steps per stage (default: until converged, "
                        "up to 600,000); a capped run is marked not converged in relax.json "
                        "and on the terminal")
    x.add_argument("--write-supercell", action="store_true",
                   help="also write the whole relaxed supercell (supercell_relaxed.extxyz)")
    _add_verbosity_args(x)
    x.set_defaults(func=cmd_relax)

    c = sub.add_parser("compile", help="compile the image kernels now (once after an install; "
                                       "otherwise the first fit does it, about a minute)")
    c.add_argument("--force", action="store_true",
                   help="compile even when the cache already holds them")
    c.set_defaults(func=cmd_compile)

    d = sub.add_parser("demo", help="run the pipeline on the bundled synthetic sample")
    d.add_argument("-o", "--output", default="grain3d-demo", help="output folder")
    d.add_argument("--seed", type=int, default=_FIT.seed)
    _add_verbosity_args(d)
    d.set_defaults(func=cmd_demo)
    return ap


def cmd_compile(args) -> int:
    from .core.precompile import kernels_cached, precompile_kernels

    if not args.force and kernels_cached():
        print("grain3d compile: the image kernels are compiled already (numba's cache)")
        return 0
    print("grain3d compile: compiling the image kernels on a tiny synthetic pair "
          "(once after an install, about a minute) ...", flush=True)
    s = precompile_kernels(force=True)
    print(f"grain3d compile: done in {s:.0f} s; fits start at once from now on"
          + ("" if kernels_cached() else " (but numba's cache could not be written: "
             "every new process compiles again; see NUMBA_CACHE_DIR)"))
    return 0


# the commands whose first kernel call would compile them
_FITTING = ("fit2d", "reconstruct", "batch", "demo")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.command in _FITTING:
        from .core.precompile import PRECOMPILE_NOTE, kernels_cached

        if not kernels_cached():        # no silent minute: say why the first fit is slow
            print(f"grain3d {args.command}: {PRECOMPILE_NOTE}", file=sys.stderr, flush=True)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, TypeError) as exc:
        print(f"grain3d {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:          # the output folder (reading errors are ValueErrors)
        name = str(exc.filename or "")
        out = Path(getattr(args, "output", None) or ".").resolve()
        where = Path(name).resolve() if name else None
        if where is not None and (where == out or out in where.parents
                                  or where in out.parents):
            msg = (f"cannot write {name}: {exc.strerror or exc}; choose an output folder "
                   f"you can write to (-o)")
        else:
            msg = f"{name + ': ' if name else ''}{exc.strerror or exc}"
        print(f"grain3d {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # results are written only at the end, each file atomically: an
        # interrupted run leaves the output folder as it was
        print(f"\ngrain3d {args.command}: interrupted; no results were written (those of "
              f"an earlier run are untouched)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
