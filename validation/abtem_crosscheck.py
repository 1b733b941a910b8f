"""Cross-check the fast STEM image model against abTEM multislice for graphene.

What it does
------------
1. Builds a periodic, rectangular graphene sheet (default 4 x 3 orthogonal
   cells, 9.84 x 12.78 Å, 48 C atoms, a = 2.46 Å) and simulates a MAADF image
   (annular detector 60-200 mrad) with abTEM's multislice code at 60 kV with a
   30 mrad probe-forming aperture, scanning on a grid starting at (0, 0) with
   a sampling of 0.15625 Å/pixel.  No frozen phonons, no source-size blur.
2. Renders the project's fast model
   ``I = b + s * sum_j T(r - r_j)`` (``napari_grain3d.core.simulate``) on the
   *same* pixel grid: abTEM's scan position ``(x_i, y_k) = (i, k) * sampling``
   is the project's pixel ``[row=k, col=i]`` (pixel centres on integer indices,
   ``x = col * pixel_size``), so no shift is needed; abTEM's ``Images.array`` is
   indexed ``[x, y]`` and is transposed to ``[row, col]``.  Atoms of the 3 x 3
   neighbouring periodic images are included so edge pixels see their
   neighbours.
3. For each probe, fits the project's model to the abTEM image by linear least
   squares in (scale, background), first at ``source_sigma_A = 0`` and then with
   a bounded 1D search of ``source_sigma_A`` in [0, 0.5] Å, and reports the
   Pearson correlation, the relative RMS residual
   ``rms(residual) / rms(abtem - mean(abtem))``, the best source sigma, the
   best-fitting sub-pixel shift (a check of the grid alignment) and the
   peak-to-valley contrast ``(max - min) / (max + min)`` of both images.

Probes: (a) aberration-free; (b) C10 = -10 Å, C12 = 8 Å at 30°, C30 = 1e4 Å
(= 1 µm).  Both codes use the same Krivanek form
``chi = 2 pi / lambda * (1/2 C10 a^2 + 1/2 C12 a^2 cos 2(phi - phi12) + 1/4 C30 a^4)``
with ``phi = atan2(ky, kx)`` and ``psi = IFFT[A exp(-i chi)]``; abTEM takes
``aberrations={"C10", "C12", "phi12" (radian), "C30"}`` in Å (its
``defocus = -C10``), the project takes the angle in degrees.  A control row
renders the project's model with the *mirrored* convention (C10 -> -C10,
phi12 -> -phi12), to show the comparison can tell the conventions apart.

How to run
----------
Set up a separate environment (only PyPI is needed)::

    python3 -m venv /work/venv-abtem
    /work/venv-abtem/bin/pip install abtem
    /work/venv-abtem/bin/pip install -e /work/main

then, from the repository root::

    /work/venv-abtem/bin/python validation/abtem_crosscheck.py

It runs on the CPU with one thread (a few minutes in total: about a minute of
abTEM per probe).  ``--reps NX NY`` changes the number of orthogonal graphene
cells, ``--npz PATH`` saves the images.  The script writes nothing else.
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

from napari_grain3d.core.probe import footprint_table  # noqa: E402
from napari_grain3d.core.simulate import render  # noqa: E402
from napari_grain3d.core.types import Aberrations, ProbeParams  # noqa: E402

A_GRAPHENE = 2.46          # lattice constant, Å
VOLTAGE_KV = 60.0
SEMIANGLE_MRAD = 30.0
DETECTOR_MRAD = (60.0, 200.0)
PIXEL_SIZE = 0.15625       # Å / pixel (scan sampling)
POT_SAMPLING = 0.05        # Å, potential / wave sampling (antialiased k_max -> ~325 mrad)

# name -> aberrations in the project's convention (Å, degrees)
CASES = {
    "(a) aberration-free": Aberrations(),
    "(b) C10=-10, C12=8@30°, C30=1e4": Aberrations(C10=-10.0, C12=8.0, phi12=30.0,
                                                   C30=1.0e4),
}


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
    # Offset so that no atom sits exactly on a pixel or the cell edge.
    basis = basis + np.array([0.3, 0.2])
    cell = np.array([a, 3 * d])
    nx, ny = reps
    shifts = np.array([[i * cell[0], j * cell[1]] for i in range(nx) for j in range(ny)])
    xy = (basis[None, :, :] + shifts[:, None, :]).reshape(-1, 2)
    return xy, cell * np.array([nx, ny])


def periodic_images(xy, L, n=1):
    """``xy`` repeated over the (2n+1)^2 neighbouring periodic images."""
    out = [xy + np.array([i * L[0], j * L[1]])
           for i in range(-n, n + 1) for j in range(-n, n + 1)]
    return np.concatenate(out)


# --------------------------------------------------------------------------- #
# abTEM
# --------------------------------------------------------------------------- #
def abtem_aberrations(ab: Aberrations) -> dict:
    """Project aberrations (Å, degrees) -> abTEM's polar dict (Å, radians)."""
    return {"C10": ab.C10, "C12": ab.C12, "phi12": math.radians(ab.phi12),
            "C21": ab.C21, "phi21": math.radians(ab.phi21),
            "C23": ab.C23, "phi23": math.radians(ab.phi23), "C30": ab.C30}


def abtem_images(xy, L, shape, cases):
    """MAADF images [row=y, col=x] from abTEM for each aberration set."""
    import abtem
    import dask
    from ase import Atoms

    dask.config.set(scheduler="synchronous")
    abtem.config.set({"device": "cpu", "precision": "float64", "fftw.threads": 1,
                      "diagnostics.progress_bar": False})

    thickness = 4.0
    atoms = Atoms(f"C{len(xy)}", positions=np.c_[xy, np.full(len(xy), thickness / 2)],
                  cell=[L[0], L[1], thickness], pbc=True)
    potential = abtem.Potential(atoms, sampling=POT_SAMPLING, slice_thickness=thickness,
                                projection="infinite", parametrization="lobato")
    ny, nx = shape
    # Scan positions x_i = i * PIXEL_SIZE, y_k = k * PIXEL_SIZE (endpoint excluded).
    scan = abtem.GridScan(start=(0.0, 0.0), end=(nx * PIXEL_SIZE, ny * PIXEL_SIZE),
                          gpts=(nx, ny), endpoint=False)
    pos = scan.get_positions()
    assert np.allclose(pos[1, 0] - pos[0, 0], [PIXEL_SIZE, 0]) and np.allclose(pos[0, 0], 0)
    detector = abtem.AnnularDetector(inner=DETECTOR_MRAD[0], outer=DETECTOR_MRAD[1])

    images, timings = {}, {}
    for name, ab in cases.items():
        probe = abtem.Probe(semiangle_cutoff=SEMIANGLE_MRAD, energy=VOLTAGE_KV * 1e3,
                            aberrations=abtem_aberrations(ab))
        t0 = time.perf_counter()
        meas = probe.scan(potential, scan=scan, detectors=detector).compute()
        timings[name] = time.perf_counter() - t0
        arr = np.asarray(meas.array, dtype=float)          # [x, y]
        assert arr.shape == (nx, ny), arr.shape
        images[name] = arr.T                                 # -> [row=y, col=x]
    info = dict(version=abtem.__version__, pot_gpts=tuple(potential.gpts),
                pot_sampling=tuple(potential.sampling))
    return images, timings, info


# --------------------------------------------------------------------------- #
# Project model and fits
# --------------------------------------------------------------------------- #
def project_unit_image(xy_all, shape, ab: Aberrations, sigma, shift=(0.0, 0.0)):
    """Project model with unit amplitude per atom and no background."""
    probe = ProbeParams(voltage_kv=VOLTAGE_KV, semiangle_mrad=SEMIANGLE_MRAD,
                        aberrations=ab, source_sigma_A=float(sigma))
    table = footprint_table(probe, PIXEL_SIZE)
    pos_px = (xy_all + np.asarray(shift)) / PIXEL_SIZE       # (col, row)
    return render(shape, pos_px, 1.0, table, 0.0)


def linfit(model, data):
    """Least squares ``data ~ s * model + b``; returns (s, b, fitted)."""
    A = np.c_[model.ravel(), np.ones(model.size)]
    (s, b), *_ = np.linalg.lstsq(A, data.ravel(), rcond=None)
    return s, b, s * model + b


def metrics(fitted, data):
    res = data - fitted
    rel_rms = np.sqrt(np.mean(res**2)) / np.sqrt(np.mean((data - data.mean()) ** 2))
    r = np.corrcoef(fitted.ravel(), data.ravel())[0, 1]
    return r, rel_rms


def contrast(img):
    return (img.max() - img.min()) / (img.max() + img.min())


def evaluate(xy_all, data, ab, sigma, shift=(0.0, 0.0)):
    model = project_unit_image(xy_all, data.shape, ab, sigma, shift)
    s, b, fitted = linfit(model, data)
    r, rel = metrics(fitted, data)
    return dict(sigma=sigma, scale=s, background=b, r=r, rel_rms=rel,
                fitted=fitted, shift=tuple(shift))


def best_sigma(xy_all, data, ab, shift=(0.0, 0.0)):
    """Bounded 1D search of source_sigma_A in [0, 0.5] Å minimising the residual."""
    grid = np.linspace(0.0, 0.5, 11)
    vals = [evaluate(xy_all, data, ab, s, shift)["rel_rms"] for s in grid]
    i = int(np.argmin(vals))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    opt = minimize_scalar(lambda s: evaluate(xy_all, data, ab, s, shift)["rel_rms"],
                          bounds=(lo, hi), method="bounded",
                          options=dict(xatol=2e-3))
    cands = [(vals[i], grid[i]), (opt.fun, opt.x)]
    return evaluate(xy_all, data, ab, min(cands)[1], shift)


def best_shift(xy_all, data, ab, sigma):
    """Sub-pixel (dx, dy) of the model atoms that minimises the residual (Å)."""
    table_probe = ProbeParams(voltage_kv=VOLTAGE_KV, semiangle_mrad=SEMIANGLE_MRAD,
                              aberrations=ab, source_sigma_A=float(sigma))
    table = footprint_table(table_probe, PIXEL_SIZE)

    def cost(d):
        model = render(data.shape, (xy_all + d) / PIXEL_SIZE, 1.0, table, 0.0)
        return metrics(linfit(model, data)[2], data)[1]

    opt = minimize(cost, x0=np.zeros(2), method="Nelder-Mead",
                   options=dict(xatol=1e-4, fatol=1e-7, initial_simplex=[
                       [0, 0], [0.02, 0], [0, 0.02]]))
    return opt.x, opt.fun


# --------------------------------------------------------------------------- #
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, nargs=2, default=(4, 3), metavar=("NX", "NY"),
                    help="orthogonal graphene cells along x and y (default 4 3)")
    ap.add_argument("--npz", default=None, help="optionally save the images here")
    args = ap.parse_args(argv)

    t_start = time.perf_counter()
    xy, L = graphene_xy(tuple(args.reps))
    shape = (int(math.floor(L[1] / PIXEL_SIZE + 1e-9)),
             int(math.floor(L[0] / PIXEL_SIZE + 1e-9)))       # (rows, cols)
    xy_all = periodic_images(xy, L)

    print(f"graphene cell {L[0]:.3f} x {L[1]:.3f} Å, {len(xy)} atoms (periodic); "
          f"scan {shape[1]} x {shape[0]} px at {PIXEL_SIZE} Å/px from (0, 0)")
    images, timings, info = abtem_images(xy, L, shape, CASES)
    print(f"abTEM {info['version']}: potential {info['pot_gpts']} gpts at "
          f"{info['pot_sampling'][0]:.4f} x {info['pot_sampling'][1]:.4f} Å, 1 slice, "
          f"lobato, infinite projection, no frozen phonons; {VOLTAGE_KV:g} kV, "
          f"{SEMIANGLE_MRAD:g} mrad, MAADF {DETECTOR_MRAD[0]:g}-{DETECTOR_MRAD[1]:g} mrad")
    for name, t in timings.items():
        print(f"  abTEM scan {name}: {t:.1f} s")

    rows = []
    saved = {}
    for name, ab in CASES.items():
        data = images[name]
        saved[f"abtem {name}"] = data
        r0 = evaluate(xy_all, data, ab, 0.0)
        rb = best_sigma(xy_all, data, ab)
        shift, rel_shift = best_shift(xy_all, data, ab, rb["sigma"])
        rows.append((name, data, r0, rb, shift, rel_shift))
        saved[f"model {name}"] = rb["fitted"]

    # Control: mirrored convention (C10 -> -C10, phi12 -> -phi12); fit with sigma search.
    controls = []
    for name, ab in CASES.items():
        if ab.C12 == 0 and ab.C10 == 0:
            continue
        mirrored = Aberrations(C10=-ab.C10, C12=ab.C12, phi12=-ab.phi12, C30=ab.C30)
        flipped_angle = Aberrations(C10=ab.C10, C12=ab.C12, phi12=-ab.phi12, C30=ab.C30)
        controls.append((name + " | control: phi12 -> -phi12",
                         best_sigma(xy_all, images[name], flipped_angle)))
        controls.append((name + " | control: C10 -> -C10, phi12 -> -phi12",
                         best_sigma(xy_all, images[name], mirrored)))

    hdr = (f"{'probe':34s} {'sigma':>6s} {'Pearson r':>10s} {'rel.RMS':>8s}"
           f" {'C(abTEM)':>9s} {'C(model)':>9s}")
    print()
    print("Fit of the project's model (scale, background by linear least squares).")
    print("sigma = source_sigma_A (Å); rel.RMS = rms(resid)/rms(abTEM - mean);")
    print("C = peak-to-valley contrast (max - min)/(max + min).")
    print(hdr)
    print("-" * len(hdr))
    for name, data, r0, rb, _, _ in rows:
        for tag, res in (("σ=0", r0), ("best σ", rb)):
            print(f"{name[:27] + ' ' + tag:34s} {res['sigma']:6.3f} {res['r']:10.6f}"
                  f" {res['rel_rms']:8.4f} {contrast(data):9.4f}"
                  f" {contrast(res['fitted']):9.4f}")
    for name, res in controls:
        print(f"{name}")
        print(f"{'':34s} {res['sigma']:6.3f} {res['r']:10.6f} {res['rel_rms']:8.4f}"
              f" {'':9s} {contrast(res['fitted']):9.4f}")
    print()
    print("Grid-alignment check: best sub-pixel shift of the model atoms (at best σ)")
    for name, data, r0, rb, shift, rel_shift in rows:
        print(f"  {name:34s} dx = {shift[0]:+.4f} Å, dy = {shift[1]:+.4f} Å"
              f" (rel.RMS {rb['rel_rms']:.4f} -> {rel_shift:.4f})")
    print()
    print("abTEM image stats (fraction of the probe intensity on the detector):")
    for name, data, *_ in rows:
        print(f"  {name:34s} min {data.min():.4e}  max {data.max():.4e}"
              f"  mean {data.mean():.4e}")
    print(f"\ntotal runtime {time.perf_counter() - t_start:.1f} s")

    if args.npz:
        np.savez_compressed(args.npz, **{k.replace(" ", "_"): v for k, v in saved.items()})
        print(f"saved images to {args.npz}")


if __name__ == "__main__":
    main()
