"""``grain3d``: the command line over the public API.

    grain3d fit2d IMAGE [--pixel-size P] [--mask auto|none|MASK] [--seed S] -o OUTDIR
    grain3d reconstruct VIEW1 VIEW2 [--pixel-size P] [--pixel-size2 P2] --tilt1 B1
            --tilt2 B2 --tilt-axis PHI [--mask1 auto|none|M1] [--mask2 ...] [--seed S] -o OUTDIR

Before fitting, each image is prepared from what it shows (and every decision
printed and recorded): the pixel size is checked on graphene's lattice
(``--pixel-size-from``), bright contamination is masked (``--mask auto``), and
the background handling and noise model follow from the intensities
(``--high-pass auto``).
    grain3d demo [-o OUTDIR]

Lengths in Å, angles in degrees; the tilt axis is measured from +x (columns)
toward +y (rows) in image 1.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .core.fit2d import FitSettings, fit_atoms_2d
from .core.io import read_image_calibrated, read_mask, resolve_pixel_size, write_model2d
from .core.types import Aberrations, ProbeParams, View


def _add_probe_args(p):
    g = p.add_argument_group("probe (Å, degrees, kV, mrad)")
    g.add_argument("--voltage", type=float, default=60.0, help="acceleration voltage, kV (60)")
    g.add_argument("--semiangle", type=float, default=30.0,
                   help="convergence semi-angle, mrad (30)")
    g.add_argument("--C30", type=float, default=1.0e4,
                   help="spherical aberration C30 in Å, held fixed (1e4 = 1 µm); it fixes "
                        "the sign of defocus, which the image alone cannot")
    g.add_argument("--C10", type=float, default=0.0, help="starting defocus C10, Å")
    g.add_argument("--source-sigma", type=float, default=0.3,
                   help="starting Gaussian source size (standard deviation), Å")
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
                        "intensities or a slow background high-pass filtered at 2 Å "
                        "(Gaussian noise); 'none' fits the raw image; a number is the "
                        "filter width in Å")


def _mask_arg(value, shape):
    """``auto`` / ``none`` / a file → what :func:`prepare_view` takes."""
    if value in (None, "none", "auto"):
        return value or "none"
    return read_mask(value, shape)


def _write_mask(mask, path):
    """The mask used, as ``.npy`` (true = excluded), written atomically."""
    import io

    from .core.io import atomic_write_bytes

    buf = io.BytesIO()
    np.save(buf, np.zeros((0, 0), bool) if mask is None else np.asarray(mask, bool))
    atomic_write_bytes(path, buf.getvalue())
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
    from .core.prepare import prepare_view

    _check_output(args.output)
    image, calibration = read_image_calibrated(args.image)
    P, p_rec, p_msgs = resolve_pixel_size(args.pixel_size, calibration,
                                          name=Path(args.image).name)
    _say(p_msgs)
    mask = _mask_arg(args.mask, np.shape(image))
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
    p_used = _pixel_size_record(p_rec, prep.record)
    paths = write_model2d(model, out, extra={
        "command": "grain3d fit2d", "image": str(args.image),
        "mask": args.mask if args.mask in ("auto", "none") else str(args.mask),
        "mask_file": "mask.npy", "preparation": prep.record,
        "pixel_size_calibration": p_used})
    paths["mask"] = _write_mask(prep.view.mask if prep.view.mask is not None
                                else np.zeros(view.shape, bool), out / "mask.npy")
    rec = prep.record
    print(f"{model.n_atoms} atoms, residual {model.sigma:.1f} "
          f"({model.params['noise_model']}), pixel size {prep.view.pixel_size:.5f} Å "
          f"({p_used['from']}), {100 * rec['mask']['masked_fraction']:.1f} % "
          f"masked, {model.runtime_s:.1f} s -> {paths['atoms']}")
    return 0


def _pixel_size_record(chosen, prep_record):
    """Where the pixel size came from, for fit.json / report.json: the given
    one, the file's (unit and value), the lattice's, and the one used."""
    ps = (prep_record or {}).get("pixel_size", {})
    lat = ps.get("lattice") or {}
    used_from = ps.get("from", chosen["from"])
    return {"used_A": ps.get("used_A", chosen["used_A"]),
            "from": "lattice" if used_from == "lattice" else chosen["from"],
            "given_A": chosen["given_A"], "file": chosen["file"],
            "nominal_A": chosen["used_A"], "nominal_from": chosen["from"],
            "given_vs_file": chosen.get("given_vs_file"),
            "lattice_A": lat.get("pixel_size_A") if lat.get("ok") else None,
            "lattice_uncertainty_A": lat.get("uncertainty_A") if lat.get("ok") else None,
            "lattice_requested": ps.get("requested")}


def cmd_reconstruct(args) -> int:
    from .core.io import write_reconstruction
    from .core.pipeline import reconstruct_pair
    from .core.reconstruct import ReconstructSettings

    _check_output(args.output)
    views, auto, p_recs = [], [], []
    for k, (img, msk, given, opt) in enumerate((
            (args.view1, args.mask1, args.pixel_size, "--pixel-size"),
            (args.view2, args.mask2,
             args.pixel_size2 if args.pixel_size2 is not None else args.pixel_size,
             "--pixel-size2" if args.pixel_size2 is not None else "--pixel-size2 (or "
             "--pixel-size)")), 1):
        image, calibration = read_image_calibrated(img)
        P, p_rec, p_msgs = resolve_pixel_size(given, calibration,
                                              name=f"view {k} ({Path(img).name})", option=opt)
        _say(p_msgs)
        p_recs.append(p_rec)
        mask = _mask_arg(msk, np.shape(image))
        auto.append(mask == "auto" if isinstance(mask, str) else False)
        tilt = args.tilt1 if k == 1 else args.tilt2
        views.append(View(image, P, mask=None if isinstance(mask, str) else mask,
                          tilt_deg=tilt, name=f"view {k}"))
    settings = ReconstructSettings(tilt1_deg=args.tilt1, tilt2_deg=args.tilt2,
                                   axis_deg=args.tilt_axis, seed=args.seed,
                                   image_phase=not args.no_image_phase, prior=args.prior,
                                   tilt_gauge=args.tilt_gauge,
                                   tilt_accuracy_deg=args.tilt_accuracy,
                                   add_atoms=not args.no_add_atoms)
    progress = _progress(args)
    try:
        rec = reconstruct_pair(*views, settings=settings, seed=args.seed,
                               fit_settings=_settings_from(args), progress=progress,
                               pixel_size_from=args.pixel_size_from, auto_mask=tuple(auto),
                               background=args.high_pass)
    finally:
        progress.close()
    preps = {p.get("view"): p for p in rec.preparation}
    paths = write_reconstruction(rec, args.output, extra={"pixel_size_calibration": {
        f"view{k}": _pixel_size_record(r, preps.get(k)) for k, r in enumerate(p_recs, 1)}})
    for k, v in ((1, rec.view1), (2, rec.view2)):
        paths[f"mask{k}"] = _write_mask(v.mask if v.mask is not None
                                        else np.zeros(v.shape, bool),
                                        Path(args.output) / f"mask_view{k}.npy")
    _print_summary(rec)
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def _print_summary(rec):
    r, m = rec.report, rec.model
    g2 = m.geometry2

    def fmt(v, unit):
        return "absent" if v is None else f"{v:.2f}{unit}"
    print(f"{m.n_atoms} atoms in 3D ({m.params['identification']['matched_fraction']:.1%} of "
          f"the overlap identified); tilt {m.geometry1.tilt_deg:g}° / {g2.tilt_deg:.2f}°, "
          f"axis {g2.axis_deg:.2f}°; θ = {fmt(r.theta_deg, '°')}, α = "
          f"{fmt(r.kink_angle_deg, '°')}, Δz = {fmt(r.delta_z_A, ' Å')}, "
          f"σz = {r.sigma_z_A:.2f} Å; {rec.runtime_s:.1f} s")
    sl, add = m.params.get("sample_slope"), m.params.get("added_atoms")
    if sl:
        print(f"mean slope of the sample: {sl['x_deg']:+.2f}° along x, {sl['y_deg']:+.2f}° along "
              f"y ({'measured' if sl['measured'] else 'assumed level'}, gauge "
              f"'{m.params.get('tilt_gauge')}')")
    if add and add["n_added"]:
        print(f"{add['n_added']} atoms added in 3D that one view's 2D fit missed "
              f"(of {add['n_proposed']} proposed)")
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
    score2d = [_field_score(sv.truth_A, m.positions, sv.view.pixel_size, sv.view.shape)
               for sv, m in ((v1, rec.model1), (v2, rec.model2))]
    paths = write_reconstruction(rec, out)
    import json

    from .core.io import _jsonable, atomic_write_text

    truth_info = {"sample": {"theta_deg": st.info["theta_deg"], "kink_deg": st.info["kink_deg"],
                             "tilt1_deg": pair.tilt1_deg, "tilt2_deg": pair.tilt2_deg,
                             "axis_deg": pair.axis_deg, "view2": v2.params},
                  "deviation_3d": dev, "fit2d_view1": score2d[0], "fit2d_view2": score2d[1]}
    atomic_write_text(out / "against_truth.json",
                      json.dumps(_jsonable(truth_info), indent=2, allow_nan=False))
    fig1 = fit2d_figure(v1.view, rec.model1, out / "fit2d.png", truth_A=v1.truth_A)
    fig3 = reconstruction_figure(rec, out / "reconstruction.png")
    _print_summary(rec)
    r = rec.report
    print(f"against the known truth: 2D recall {score2d[0]['recall']:.4f} / "
          f"{score2d[1]['recall']:.4f}; 3D mean deviation in-plane "
          f"{dev['mean_in_plane_A']:.3f} Å, out-of-plane {dev['mean_out_of_plane_A']:.3f} Å; "
          f"θ error {abs(r.theta_deg - st.info['theta_deg']) if r.theta_deg is not None else float('nan'):.2f}°, "
          f"α error {abs(r.kink_angle_deg - st.info['kink_deg']) if r.kink_angle_deg is not None else float('nan'):.2f}°")
    print(f"wrote {', '.join(str(p) for p in paths.values())}, {out / 'against_truth.json'}, "
          f"{fig1}, {fig3}")
    return 0


def _field_score(truth_A, found_A, pixel_size, shape):
    from .core.compare import detection_score

    return detection_score(truth_A, found_A, pixel_size, shape).as_dict()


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
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("-o", "--output", required=True, help="output folder")
    f.add_argument("--init", choices=["peaks", "empty"], default="peaks",
                   help="start from image peaks (default) or from no atoms (paper)")
    f.add_argument("--noise", choices=["auto", "poisson", "gaussian"], default="auto",
                   help="noise model: Poisson for raw counts, Gaussian otherwise (auto)")
    _add_verbosity_args(f)
    _add_preparation_args(f, ["--mask"])
    _add_probe_args(f)
    f.set_defaults(func=cmd_fit2d)

    r = sub.add_parser("reconstruct", help="3D structure from two images at different tilts")
    r.add_argument("view1", help="image 1 (.npy, TIFF, or via rosettasciio); NaN = masked")
    r.add_argument("view2", help="image 2, the same area at another tilt")
    r.add_argument("--pixel-size", type=float, default=None,
                   help="Å per pixel of image 1 (and of image 2 without --pixel-size2); "
                        "optional when the file carries a calibration")
    r.add_argument("--pixel-size2", type=float, default=None,
                   help="Å per pixel of image 2 (default: --pixel-size, else image 2's "
                        "file calibration)")
    r.add_argument("--tilt1", type=float, required=True, help="sample tilt of image 1, °")
    r.add_argument("--tilt2", type=float, required=True, help="sample tilt of image 2, °")
    r.add_argument("--tilt-axis", type=float, required=True,
                   help="tilt axis in image 1, ° from +x (columns) toward +y (rows)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("-o", "--output", required=True, help="output folder")
    r.add_argument("--init", choices=["peaks", "empty"], default="peaks")
    r.add_argument("--noise", choices=["auto", "poisson", "gaussian"], default="auto")
    r.add_argument("--prior", choices=["bending"], default=None,
                   help="optional physical prior on the heights (off by default)")
    r.add_argument("--no-image-phase", action="store_true",
                   help="stop after phase 1 (fit to the 2D positions only)")
    r.add_argument("--tilt-gauge", choices=["prior", "level", "nominal"], default="prior",
                   help="what fixes the two-view gauge (tilt vs. height scale and slope): "
                        "the goniometer within --tilt-accuracy (prior, default), a level "
                        "field of view (level), or the nominal tilt and axis held (nominal)")
    r.add_argument("--tilt-accuracy", type=float, default=0.5, metavar="DEG",
                   help="the goniometer's accuracy of the tilt difference, ° (1 sd; 0.5)")
    r.add_argument("--no-add-atoms", action="store_true",
                   help="do not add atoms that one view's 2D fit missed where both images "
                        "need them")
    _add_verbosity_args(r)
    _add_preparation_args(r, ["--mask1", "--mask2"])
    _add_probe_args(r)
    r.set_defaults(func=cmd_reconstruct)

    d = sub.add_parser("demo", help="run the pipeline on the bundled synthetic sample")
    d.add_argument("-o", "--output", default="grain3d-demo", help="output folder")
    d.add_argument("--seed", type=int, default=0)
    _add_verbosity_args(d)
    d.set_defaults(func=cmd_demo)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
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
