"""``grain3d``: the command line over the public API.

    grain3d fit2d IMAGE --pixel-size P [--mask MASK] [--seed S] -o OUTDIR
    grain3d demo [-o OUTDIR]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from .core.fit2d import FitSettings, fit_atoms_2d
from .core.io import read_image, read_mask, write_model2d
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


def _settings_from(args) -> FitSettings:
    return FitSettings(probe=_probe_from(args), init=args.init, noise=args.noise,
                       fit_aberrations=not args.no_fit_aberrations, seed=args.seed,
                       high_pass_A=args.high_pass)


def _progress(quiet):
    t0 = time.perf_counter()

    def report(p):
        if not quiet:
            print(f"  [{time.perf_counter() - t0:6.1f} s] {p.phase:<10} σ = {p.sigma:12.1f}  "
                  f"atoms = {p.n_atoms:5d}  {p.message}", file=sys.stderr)
    return report


def cmd_fit2d(args) -> int:
    image = read_image(args.image)
    mask = read_mask(args.mask, np.shape(image)) if args.mask else None
    view = View(image, args.pixel_size, mask=mask, name=Path(args.image).name)
    model = fit_atoms_2d(view, _settings_from(args), progress=_progress(args.quiet))
    paths = write_model2d(model, args.output, extra={
        "command": "grain3d fit2d", "image": str(args.image),
        "mask": str(args.mask) if args.mask else None})
    print(f"{model.n_atoms} atoms, residual {model.sigma:.1f} "
          f"({model.params['noise_model']}), {model.runtime_s:.1f} s -> {paths['atoms']}")
    return 0


def cmd_demo(args) -> int:
    from .core.samples import sample_grain_boundary

    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    sv = sample_grain_boundary()
    np.save(out / "sample_image.npy", sv.view.image)
    print(f"bundled sample: {sv.view.shape[0]}×{sv.view.shape[1]} px, "
          f"{sv.view.pixel_size:.4f} Å/px, grain boundary θ = "
          f"{sv.structure.info['theta_deg']:.1f}°", file=sys.stderr)
    settings = FitSettings(probe=ProbeParams(aberrations=Aberrations(C30=sv.probe.aberrations.C30)),
                           seed=args.seed)
    model = fit_atoms_2d(sv.view, settings, progress=_progress(args.quiet))
    H, W = sv.view.shape
    truth = sv.truth_A
    score = _field_score(truth, model.positions, sv.view.pixel_size, (H, W))
    paths = write_model2d(model, out, extra={
        "command": "grain3d demo", "sample": sv.params,
        "against_truth": score})
    from .core.figures import fit2d_figure

    fig_path = fit2d_figure(sv.view, model, out / "fit2d.png", truth_A=truth)
    print(f"{model.n_atoms} atoms in {model.runtime_s:.1f} s; against the known truth: "
          f"recall {score['recall']:.4f}, precision {score['precision']:.4f}, "
          f"mean error {score['mean_error_A']:.4f} Å")
    print(f"wrote {paths['atoms']}, {paths['fit']}, {fig_path}")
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
    f.add_argument("--pixel-size", type=float, required=True, help="Å per pixel")
    f.add_argument("--mask", help=".npy or TIFF of the same shape, true = excluded")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("-o", "--output", required=True, help="output folder")
    f.add_argument("--init", choices=["peaks", "empty"], default="peaks",
                   help="start from image peaks (default) or from no atoms (paper)")
    f.add_argument("--noise", choices=["auto", "poisson", "gaussian"], default="auto",
                   help="noise model: Poisson for raw counts, Gaussian otherwise (auto)")
    f.add_argument("--high-pass", type=float, default=None, metavar="SIGMA_A",
                   help="fit the image high-pass filtered at this width (Å), for experimental "
                        "images with long-range intensity variations (Gaussian noise model)")
    f.add_argument("-q", "--quiet", action="store_true")
    _add_probe_args(f)
    f.set_defaults(func=cmd_fit2d)

    d = sub.add_parser("demo", help="run the pipeline on the bundled synthetic sample")
    d.add_argument("-o", "--output", default="grain3d-demo", help="output folder")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("-q", "--quiet", action="store_true")
    d.set_defaults(func=cmd_demo)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, TypeError) as exc:
        print(f"grain3d {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
