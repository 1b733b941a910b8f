"""Cross-check the fast STEM image model against abTEM multislice for graphene.

What it does
------------
1. Probe check: builds the probe intensity |psi|^2 with abTEM (40 Å cell,
   0.05 Å grid) and with the project (:func:`napari_grain3d.core.probe.probe_wave`)
   on the same grid for every probe below, with abTEM's hard and its default
   soft-edged aperture.  With the hard aperture the two must agree to rounding
   error; this pins the aberration conventions (chi, signs, angle, axes).
2. Builds a periodic, rectangular graphene sheet (default 4 x 3 orthogonal
   cells, 9.84 x 12.78 Å, 48 C atoms, a = 2.46 Å) and simulates a MAADF image
   (annular detector 60-200 mrad) with abTEM's multislice code at 60 kV with a
   30 mrad probe-forming aperture (abTEM's default soft edge), scanning on a
   grid starting at (0, 0) with a sampling of 0.15625 Å/pixel.  One slice,
   Lobato potential, infinite projection, no frozen phonons, no source size.
3. Renders the project's fast model ``I = b + s * sum_j T(r - r_j)``
   (``napari_grain3d.core.simulate``) on the *same* pixel grid: abTEM's scan
   position ``(x_i, y_k) = (i, k) * sampling`` is the project's pixel
   ``[row=k, col=i]`` (pixel centres on integer indices, ``x = col *
   pixel_size``), so no shift is needed; abTEM's ``Images.array`` is indexed
   ``[x, y]`` and is transposed to ``[row, col]``.  Atoms of the 3 x 3
   neighbouring periodic images are included so edge pixels see their
   neighbours.  A fitted sub-pixel shift checks the alignment.
4. For each probe, fits the project's model to the abTEM image by linear least
   squares in (scale, background), at ``source_sigma_A = 0`` and with a
   bounded 1D search of ``source_sigma_A`` in [0, 0.5] Å.  Reports the Pearson
   correlation, the relative RMS residual ``rms(residual) / rms(abtem -
   mean(abtem))``, the best source sigma and the peak-to-valley contrast
   ``(max - min) / (max + min)`` of both images.  It also refits with one free
   amplitude per atom (same probe) to separate the image *shape* from
   atom-to-atom intensity scatter in the abTEM image.

Probes: (a) aberration-free; (b) C10 = -10 Å, C12 = 8 Å at 30°, C30 = 1e4 Å
(= 1 µm).  Both codes use the same Krivanek form
``chi = 2 pi / lambda * (1/2 C10 a^2 + 1/2 C12 a^2 cos 2(phi - phi12) + 1/4 C30 a^4)``
with ``phi = atan2(ky, kx)`` and ``psi = IFFT[A exp(-i chi)]``; abTEM takes
``aberrations={"C10", "C12", "phi12" (radian), "C30"}`` in Å (its
``defocus = -C10``), the project takes Å and the angle in degrees.  Control
rows fit case (b) with wrong conventions (phi12 -> -phi12; and C10 -> -C10
with phi12 -> -phi12) to show the comparison can tell them apart.

How to run
----------
Set up a separate environment (only PyPI is needed)::

    python3 -m venv /work/venv-abtem
    /work/venv-abtem/bin/pip install abtem
    /work/venv-abtem/bin/pip install -e /work/main

then, from the repository root::

    /work/venv-abtem/bin/python validation/abtem_crosscheck.py

It runs on the CPU with one thread, in about 4 minutes (about 1.5 min of abTEM
per probe).  Options: ``--reps NX NY`` (orthogonal graphene cells),
``--scan-px NX NY`` (scan only the first NX x NY pixels, e.g. of a larger
cell), ``--pot-sampling`` (Å), ``--npz PATH`` (save the images).  The script
writes nothing unless ``--npz`` is given.
"""

from __future__ import annotations

import os
import sys
import tempfile

# One thread, and keep numba's on-disk cache out of the source tree (the
# project's kernels use cache=True; another environment may share that tree).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
             "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("NUMBA_CACHE_DIR",
                      os.path.join(tempfile.gettempdir(), "abtem_crosscheck_numba"))
sys.dont_write_bytecode = True

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy.optimize import minimize, minimize_scalar  # noqa: E402

from napari_grain3d.core.probe import footprint_table, probe_wave  # noqa: E402
from napari_grain3d.core.simulate import render  # noqa: E402
from napari_grain3d.core.types import Aberrations, ProbeParams  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from abtem_stem import abtem_probe, configure_abtem  # noqa: E402

A_GRAPHENE = 2.46          # lattice constant, Å
VOLTAGE_KV = 60.0
SEMIANGLE_MRAD = 30.0
DETECTOR_MRAD = (60.0, 200.0)
PIXEL_SIZE = 0.15625       # Å / pixel (scan sampling)
# Potential / wave sampling (Å).  0.05 Å already reaches the detector's outer
# angle (antialiased k_max ~ 325 mrad), but abTEM's infinite projection splats
# each atom onto the grid bilinearly, which makes equivalent atoms scatter
# differently by ~2 % rms at 0.05 Å and ~1 % at 0.03125 Å (= pixel / 5).
POT_SAMPLING = 0.03125
SLAB_THICKNESS = 4.0       # Å, one slice; graphene in its middle

# name -> aberrations in the project's convention (Å, degrees)
CASES = {
    "(a) aberration-free": Aberrations(),
    "(b) C10=-10 C12=8@30° C30=1e4": Aberrations(C10=-10.0, C12=8.0, phi12=30.0,
                                                 C30=1.0e4),
}


def probe_params(ab: Aberrations, sigma=0.0) -> ProbeParams:
    return ProbeParams(voltage_kv=VOLTAGE_KV, semiangle_mrad=SEMIANGLE_MRAD,
                       aberrations=ab, source_sigma_A=float(sigma))


# --------------------------------------------------------------------------- #
# Structure
# --------------------------------------------------------------------------- #
def graphene_xy(reps=(4, 3)):
    """Atom positions (N, 2) in Å and the rectangular cell (Lx, Ly).

    Orthogonal cell a x sqrt(3) a with 4 atoms (armchair along y); C-C = a/sqrt(3).
    """
    a = A_GRAPHENE
    d = a / math.sqrt(3.0)
    basis = np.array([[0.0, 0.0], [0.0, d], [a / 2, 1.5 * d], [a / 2, 2.5 * d]])
    basis = basis + np.array([0.3, 0.2])        # no atom exactly on a pixel or edge
    cell = np.array([a, 3 * d])
    nx, ny = reps
    shifts = np.array([[i * cell[0], j * cell[1]] for i in range(nx) for j in range(ny)])
    xy = (basis[None, :, :] + shifts[:, None, :]).reshape(-1, 2)
    return xy, cell * np.array([nx, ny])


def periodic_images(xy, L, n=1):
    """``xy`` repeated over the (2n+1)^2 neighbouring periodic images."""
    return np.concatenate([xy + np.array([i * L[0], j * L[1]])
                           for i in range(-n, n + 1) for j in range(-n, n + 1)])


# --------------------------------------------------------------------------- #
# abTEM
# --------------------------------------------------------------------------- #
# The abTEM set-up, aberration mapping and probe live in abtem_stem.py (shared
# with heldout_set.py): configure_abtem, abtem_aberrations, abtem_probe.


def probe_check(cases, extent=40.0, spacing=0.05):
    """Compare |psi|^2 of abTEM and of the project on one grid (probe at origin)."""
    n = int(round(extent / spacing))
    rows = []
    for name, ab in cases.items():
        mine = np.abs(probe_wave(probe_params(ab), spacing, n)) ** 2   # [y, x]
        mine /= mine.sum()
        for soft in (False, True):
            pr = abtem_probe(ab, soft=soft, extent=extent, gpts=n)
            I = pr.build(scan=np.array([0.0, 0.0])).intensity().compute().array
            I = np.asarray(I, float).reshape(n, n).T                   # [x, y] -> [y, x]
            I /= I.sum()
            rows.append((name, "soft" if soft else "hard",
                         np.abs(I - mine).max() / mine.max(),
                         np.corrcoef(I.ravel(), mine.ravel())[0, 1]))
    return rows


def abtem_images(xy, L, shape, cases, pot_sampling=POT_SAMPLING):
    """MAADF images [row=y, col=x] from abTEM for each aberration set."""
    import abtem
    from ase import Atoms

    atoms = Atoms(f"C{len(xy)}",
                  positions=np.c_[xy, np.full(len(xy), SLAB_THICKNESS / 2)],
                  cell=[L[0], L[1], SLAB_THICKNESS], pbc=True)
    potential = abtem.Potential(atoms, sampling=pot_sampling,
                                slice_thickness=SLAB_THICKNESS,
                                projection="infinite", parametrization="lobato")
    ny, nx = shape
    # Scan positions x_i = i * PIXEL_SIZE, y_k = k * PIXEL_SIZE (endpoint excluded).
    scan = abtem.GridScan(start=(0.0, 0.0), end=(nx * PIXEL_SIZE, ny * PIXEL_SIZE),
                          gpts=(nx, ny), endpoint=False)
    pos = scan.get_positions()
    assert np.allclose(pos[0, 0], 0.0)
    assert np.allclose(pos[-1, -1], [(nx - 1) * PIXEL_SIZE, (ny - 1) * PIXEL_SIZE])
    detector = abtem.AnnularDetector(inner=DETECTOR_MRAD[0], outer=DETECTOR_MRAD[1])

    images, timings = {}, {}
    for name, ab in cases.items():
        t0 = time.perf_counter()
        meas = abtem_probe(ab).scan(potential, scan=scan, detectors=detector).compute()
        timings[name] = time.perf_counter() - t0
        arr = np.asarray(meas.array, dtype=float)            # [x, y]
        assert arr.shape == (nx, ny), arr.shape
        images[name] = arr.T                                   # -> [row=y, col=x]
    info = dict(pot_gpts=tuple(potential.gpts), pot_sampling=tuple(potential.sampling))
    return images, timings, info


# --------------------------------------------------------------------------- #
# Project model and fits
# --------------------------------------------------------------------------- #
def unit_image(xy_all, shape, table, shift=(0.0, 0.0)):
    """Project model with unit amplitude per atom and no background."""
    return render(shape, (xy_all + np.asarray(shift)) / PIXEL_SIZE, 1.0, table, 0.0)


def linfit(model, data):
    """Least squares ``data ~ s * model + b``; returns (s, b, fitted)."""
    A = np.c_[model.ravel(), np.ones(model.size)]
    (s, b), *_ = np.linalg.lstsq(A, data.ravel(), rcond=None)
    return s, b, s * model + b


def rel_rms(fitted, data):
    return (np.sqrt(np.mean((data - fitted) ** 2))
            / np.sqrt(np.mean((data - data.mean()) ** 2)))


def contrast(img):
    return (img.max() - img.min()) / (img.max() + img.min())


def evaluate(xy_all, data, ab, sigma, shift=(0.0, 0.0)):
    table = footprint_table(probe_params(ab, sigma), PIXEL_SIZE)
    s, b, fitted = linfit(unit_image(xy_all, data.shape, table, shift), data)
    return dict(sigma=float(sigma), scale=s, background=b, fitted=fitted,
                r=np.corrcoef(fitted.ravel(), data.ravel())[0, 1],
                rel_rms=rel_rms(fitted, data))


def best_sigma(xy_all, data, ab):
    """Bounded 1D search of source_sigma_A in [0, 0.5] Å minimising the residual."""
    grid = np.linspace(0.0, 0.5, 11)
    vals = [evaluate(xy_all, data, ab, s)["rel_rms"] for s in grid]
    i = int(np.argmin(vals))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    opt = minimize_scalar(lambda s: evaluate(xy_all, data, ab, s)["rel_rms"],
                          bounds=(lo, hi), method="bounded", options=dict(xatol=1e-3))
    sigma = grid[i] if vals[i] <= opt.fun else opt.x
    return evaluate(xy_all, data, ab, sigma)


def best_shift(xy_all, data, ab, sigma):
    """Sub-pixel (dx, dy) in Å of the model atoms that minimises the residual."""
    table = footprint_table(probe_params(ab, sigma), PIXEL_SIZE)

    def cost(d):
        return rel_rms(linfit(unit_image(xy_all, data.shape, table, d), data)[2], data)

    opt = minimize(cost, x0=np.zeros(2), method="Nelder-Mead",
                   options=dict(xatol=1e-4, fatol=1e-8,
                                initial_simplex=[[0, 0], [0.02, 0], [0, 0.02]]))
    return opt.x, opt.fun


def per_atom_fit(xy, L, data, ab, sigma):
    """Refit with one amplitude per atom (+ background), probe fixed.

    Returns the relative RMS residual and the rms spread (std/mean) of the
    amplitudes of the atoms whose centre lies inside the scanned window.
    """
    table = footprint_table(probe_params(ab, sigma), PIXEL_SIZE)
    cols = [unit_image(periodic_images(xy[j:j + 1], L), data.shape, table).ravel()
            for j in range(len(xy))]
    A = np.c_[np.array(cols).T, np.ones(data.size)]
    c, *_ = np.linalg.lstsq(A, data.ravel(), rcond=None)
    fitted = (A @ c).reshape(data.shape)
    h, w = data.shape
    inside = ((xy[:, 0] < (w - 1) * PIXEL_SIZE) & (xy[:, 1] < (h - 1) * PIXEL_SIZE))
    amp = c[:-1][inside]
    return rel_rms(fitted, data), amp.std() / amp.mean()


# --------------------------------------------------------------------------- #
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, nargs=2, default=(4, 3), metavar=("NX", "NY"),
                    help="orthogonal graphene cells along x and y (default 4 3)")
    ap.add_argument("--scan-px", type=int, nargs=2, default=None, metavar=("NX", "NY"),
                    help="scan only the first NX x NY pixels (default: the whole cell)")
    ap.add_argument("--pot-sampling", type=float, default=POT_SAMPLING,
                    help=f"abTEM potential sampling in Å (default {POT_SAMPLING})")
    ap.add_argument("--npz", default=None, help="optionally save the images here")
    args = ap.parse_args(argv)

    t_start = time.perf_counter()
    abtem = configure_abtem()
    xy, L = graphene_xy(tuple(args.reps))
    shape = (int(math.floor(L[1] / PIXEL_SIZE + 1e-9)),
             int(math.floor(L[0] / PIXEL_SIZE + 1e-9)))       # (rows, cols)
    if args.scan_px:
        shape = (min(args.scan_px[1], shape[0]), min(args.scan_px[0], shape[1]))
    xy_all = periodic_images(xy, L)

    print(f"abTEM {abtem.__version__}; numpy {np.__version__}")
    print(f"graphene cell {L[0]:.3f} x {L[1]:.3f} Å, {len(xy)} atoms (periodic); "
          f"scan {shape[1]} x {shape[0]} px at {PIXEL_SIZE} Å/px starting at (0, 0)")

    print("\n1) Probe intensity |psi|^2, abTEM vs project (40 Å cell, 0.05 Å grid):")
    print(f"   {'probe':38s} {'abTEM aperture':>14s} {'max|dI|/max I':>14s} {'Pearson r':>12s}")
    for name, kind, dmax, r in probe_check(CASES):
        print(f"   {name:38s} {kind:>14s} {dmax:14.2e} {r:12.8f}")

    images, timings, info = abtem_images(xy, L, shape, CASES, args.pot_sampling)
    print(f"\n2) abTEM MAADF: potential {info['pot_gpts'][0]} x {info['pot_gpts'][1]} gpts"
          f" at {info['pot_sampling'][0]:.4f} x {info['pot_sampling'][1]:.4f} Å, 1 slice,"
          f" Lobato, infinite projection, no frozen phonons; {VOLTAGE_KV:g} kV,"
          f" {SEMIANGLE_MRAD:g} mrad (soft edge), detector {DETECTOR_MRAD[0]:g}-"
          f"{DETECTOR_MRAD[1]:g} mrad, float64, 1 thread")
    for name, t in timings.items():
        print(f"   scan {name}: {t:.1f} s")

    rows, saved = [], {}
    for name, ab in CASES.items():
        data = images[name]
        r0 = evaluate(xy_all, data, ab, 0.0)
        rb = best_sigma(xy_all, data, ab)
        shift, rel_shift = best_shift(xy_all, data, ab, rb["sigma"])
        pa_rel, pa_spread = per_atom_fit(xy, L, data, ab, rb["sigma"])
        rows.append(dict(name=name, data=data, r0=r0, rb=rb, shift=shift,
                         rel_shift=rel_shift, pa_rel=pa_rel, pa_spread=pa_spread))
        saved[f"abtem {name}"] = data
        saved[f"model {name}"] = rb["fitted"]

    ab_b = CASES["(b) C10=-10 C12=8@30° C30=1e4"]
    controls = [
        ("(b) control: phi12 -> -phi12",
         Aberrations(C10=ab_b.C10, C12=ab_b.C12, phi12=-ab_b.phi12, C30=ab_b.C30)),
        ("(b) control: C10,phi12 -> -C10,-phi12",
         Aberrations(C10=-ab_b.C10, C12=ab_b.C12, phi12=-ab_b.phi12, C30=ab_b.C30)),
    ]
    control_fits = [(label, best_sigma(xy_all, images["(b) C10=-10 C12=8@30° C30=1e4"], ab))
                    for label, ab in controls]

    print("\n3) Fit of the project's model to the abTEM image "
          "(scale and background by linear least squares)")
    print("   sigma: source_sigma_A (Å); rel.RMS = rms(resid)/rms(abTEM - mean);"
          " C = (max - min)/(max + min)")
    hdr = (f"   {'probe':38s} {'fit':>7s} {'sigma':>6s} {'Pearson r':>10s} {'rel.RMS':>8s}"
           f" {'C(abTEM)':>9s} {'C(model)':>9s}")
    print(hdr)
    print("   " + "-" * (len(hdr) - 3))
    for row in rows:
        for tag, res in (("σ=0", row["r0"]), ("best σ", row["rb"])):
            print(f"   {row['name']:38s} {tag:>7s} {res['sigma']:6.3f} {res['r']:10.6f}"
                  f" {res['rel_rms']:8.4f} {contrast(row['data']):9.4f}"
                  f" {contrast(res['fitted']):9.4f}")
    for label, res in control_fits:
        print(f"   {label:38s} {'best σ':>7s} {res['sigma']:6.3f} {res['r']:10.6f}"
              f" {res['rel_rms']:8.4f} {'':9s} {contrast(res['fitted']):9.4f}")

    print("\n4) Diagnostics (at best σ)")
    for row in rows:
        print(f"   {row['name']}:")
        print(f"     best sub-pixel shift of model atoms: dx = {row['shift'][0]:+.4f} Å,"
              f" dy = {row['shift'][1]:+.4f} Å (rel.RMS {row['rb']['rel_rms']:.4f}"
              f" -> {row['rel_shift']:.4f})")
        print(f"     one free amplitude per atom: rel.RMS {row['pa_rel']:.4f};"
              f" rms spread of abTEM per-atom amplitudes {100 * row['pa_spread']:.2f} %")
        d = row["data"]
        print(f"     abTEM image (fraction of beam on detector): min {d.min():.4e},"
              f" max {d.max():.4e}, mean {d.mean():.4e};"
              f" fitted background b = {row['rb']['background']:.4e}")
    print(f"\ntotal runtime {time.perf_counter() - t_start:.1f} s")

    if args.npz:
        np.savez_compressed(args.npz, **{k.replace(" ", "_"): v for k, v in saved.items()})
        print(f"saved images to {args.npz}")


if __name__ == "__main__":
    main()
