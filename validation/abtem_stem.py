"""Drive abTEM for MAADF images of graphene on the project's pixel grid.

One place for the abTEM calls that the validation scripts share:

* :func:`configure_abtem` — one thread, CPU, no progress bar;
* :func:`abtem_aberrations` — the project's aberrations (Å, degrees, Krivanek)
  as abTEM's polar dict (Å, radians; abTEM's ``defocus = −C10``);
* :func:`abtem_probe` — an abTEM probe of the project's voltage/aperture;
* :func:`maadf_image` — a large (e.g. 200×200 px) MAADF scan of a finite,
  non-periodic atom set, in tiles.

Tiling.  A 200×200 px scan over a 50 Å potential would need ~1000² grid
points for each of 40,000 probe positions.  The probe is local, so each tile of
``tile_px`` × ``tile_px`` scan positions is simulated in its own small cell
holding the atoms within ``margin_A`` of the tile (the probe sits at least
``margin_A`` from the cell's edge, so its periodic wrap-around sees nothing of
the cut).  Every tile is one slice (graphene is one atomic layer); the slice's
height is accounted for by a defocus: a probe focused at the plane ``z_ref``
meets atoms at height z with ``C10 + (z − z_ref)`` (free propagation by d adds
d to C10; beam along +z, as the project's frame, +z away from the viewer).
So a tilted sample sees the defocus change across the field that a real
one does.

Pixel grid.  abTEM's scan position ``(x_i, y_k) = (i, k)·sampling`` is the
project's pixel ``[row=k, col=i]`` (pixel centres on integer indices, ``x =
col·P``); abTEM's arrays are ``[x, y]`` and are transposed to ``[row, col]``.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

from napari_grain3d.core.types import Aberrations

VOLTAGE_KV = 60.0
SEMIANGLE_MRAD = 30.0
DETECTOR_MRAD = (60.0, 200.0)

__all__ = ["VOLTAGE_KV", "SEMIANGLE_MRAD", "DETECTOR_MRAD", "configure_abtem",
           "abtem_aberrations", "abtem_probe", "maadf_image"]


def configure_abtem(threads: int = 1, precision: str = "float64"):
    """Import abTEM and set it up for one CPU thread; returns the module."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))
    try:
        import abtem
        import dask
    except ImportError as exc:         # pragma: no cover - depends on the environment
        raise ImportError("abTEM is needed here: install it with "
                          "`.venv/bin/python -m pip install abtem` (the 'validation' extra)"
                          ) from exc
    dask.config.set(scheduler="synchronous")
    abtem.config.set({"device": "cpu", "precision": precision, "fftw.threads": threads,
                      "diagnostics.progress_bar": False})
    return abtem


def abtem_aberrations(ab: Aberrations, extra_C10: float = 0.0) -> dict:
    """Project aberrations (Å, degrees) → abTEM's polar dict (Å, radians)."""
    return {"C10": ab.C10 + extra_C10, "C12": ab.C12, "phi12": math.radians(ab.phi12),
            "C21": ab.C21, "phi21": math.radians(ab.phi21),
            "C23": ab.C23, "phi23": math.radians(ab.phi23), "C30": ab.C30}


def abtem_probe(ab: Aberrations, soft=True, extra_C10: float = 0.0, **grid):
    """abTEM probe at the project's voltage and aperture with these aberrations."""
    import abtem

    return abtem.Probe(semiangle_cutoff=SEMIANGLE_MRAD, energy=VOLTAGE_KV * 1e3, soft=soft,
                       aberrations=abtem_aberrations(ab, extra_C10), **grid)


def _good_fft_size(n: int) -> int:
    """Smallest integer ≥ n whose prime factors are 2, 3 and 5."""
    while True:
        m = n
        for p in (2, 3, 5):
            while m % p == 0:
                m //= p
        if m == 1:
            return n
        n += 1


def maadf_image(positions, Z, shape, scan_sampling, aberrations: Aberrations, *,
                z_ref=0.0, tile_px=40, margin_A=5.0, pot_sampling=0.05,
                parametrization="lobato", engine="fast", log=None, height_atoms=None):
    """MAADF image (fraction of the beam on the 60–200 mrad detector).

    Parameters
    ----------
    positions : (N, 3) Å in the microscope frame: beam along +z, ``x, y`` the
        physical coordinates of the scan, whose pixel ``[row, col]`` sits at
        ``(col, row)·scan_sampling``.  Atoms must cover the scan and
        ``margin_A`` beyond it (no vacuum at the edges).
    Z : (N,) atomic numbers.
    shape : (rows, cols) of the scan.
    scan_sampling : Å between scan positions (physical).
    aberrations : the probe's aberrations, focused on the plane ``z = z_ref``.
    height_atoms : optional (N,) bool, the atoms whose mean height under a
        tile sets its defocus offset (default all; e.g. the sheet without a
        contamination clump above it).
    tile_px, margin_A, pot_sampling : tiling (see the module docstring) and
        the potential's grid (Å); 0.075 Å reaches 216 mrad after abTEM's
        anti-aliasing, beyond the detector's 200 mrad.
    engine : ``"abtem"`` runs abTEM's own scan (``Probe.scan``) per tile;
        ``"fast"`` (default) takes abTEM's potential, band-limited
        transmission function and probe, and does the one-slice scan and the
        annular integration here, batched (about 5× faster;
        :func:`compare_engines` measures the difference).

    Returns
    -------
    image : (rows, cols) float array, ``[row, col]``.
    info : dict with the timing and the tiles' grid and defocus range.
    """
    import abtem
    from ase import Atoms

    pos = np.asarray(positions, float)
    Z = np.broadcast_to(np.asarray(Z, int), (len(pos),))
    if height_atoms is not None:
        height_atoms = np.asarray(height_atoms, bool)
    H, W = shape
    img = np.zeros((H, W))
    detector = abtem.AnnularDetector(inner=DETECTOR_MRAD[0], outer=DETECTOR_MRAD[1])
    t0 = time.perf_counter()
    dz_used = []
    extent_tile = tile_px * scan_sampling + 2 * margin_A
    gpts = _good_fft_size(int(math.ceil(extent_tile / pot_sampling)))
    n_tiles = math.ceil(H / tile_px) * math.ceil(W / tile_px)
    done = 0
    for r0 in range(0, H, tile_px):
        for c0 in range(0, W, tile_px):
            nr, nc = min(tile_px, H - r0), min(tile_px, W - c0)
            origin = np.array([c0 * scan_sampling - margin_A, r0 * scan_sampling - margin_A])
            rel = pos[:, :2] - origin
            keep = ((rel[:, 0] >= 0) & (rel[:, 0] < extent_tile)
                    & (rel[:, 1] >= 0) & (rel[:, 1] < extent_tile))
            if not keep.any():
                raise ValueError(f"no atoms under the scan tile at row {r0}, col {c0}: the "
                                 f"structure must cover the whole field and {margin_A} Å "
                                 f"beyond it")
            # the tile's height: mean z of the atoms under its scan positions
            under = (keep & (rel[:, 0] >= margin_A) & (rel[:, 0] < margin_A + nc * scan_sampling)
                     & (rel[:, 1] >= margin_A) & (rel[:, 1] < margin_A + nr * scan_sampling))
            z = pos[keep, 2]
            if height_atoms is not None:
                hk = keep & height_atoms
                under = under & height_atoms
                z_all = pos[hk, 2] if hk.any() else z
            else:
                z_all = z
            z_tile = float(pos[under, 2].mean()) if under.any() else float(z_all.mean())
            thick = float(z.max() - z.min()) + 4.0
            xyz = np.c_[rel[keep], z - z.min() + 2.0]
            atoms = Atoms(numbers=Z[keep], positions=xyz,
                          cell=[extent_tile, extent_tile, thick], pbc=True)
            potential = abtem.Potential(atoms, gpts=gpts, slice_thickness=thick,
                                        projection="infinite", parametrization=parametrization)
            dz = z_tile - z_ref
            dz_used.append(dz)
            start = (margin_A, margin_A)
            scan = abtem.GridScan(start=start, end=(margin_A + nc * scan_sampling,
                                                    margin_A + nr * scan_sampling),
                                  gpts=(nc, nr), endpoint=False)
            if engine == "abtem":
                probe = abtem_probe(aberrations, extra_C10=dz)
                meas = probe.scan(potential, scan=scan, detectors=detector).compute()
                arr = np.asarray(meas.array, float)
            else:
                arr = _fast_scan(potential, aberrations, dz, scan.get_positions())
            if arr.shape != (nc, nr):
                raise RuntimeError(f"abTEM returned shape {arr.shape}, expected {(nc, nr)}")
            img[r0:r0 + nr, c0:c0 + nc] = arr.T
            done += 1
            if log:
                log(f"    tile {done}/{n_tiles} ({time.perf_counter() - t0:.0f} s)")
    info = dict(time_s=time.perf_counter() - t0, tile_px=tile_px, margin_A=margin_A,
                tile_extent_A=extent_tile, tile_gpts=gpts,
                pot_sampling_A=extent_tile / gpts, parametrization=parametrization,
                projection="infinite, one slice per tile", frozen_phonons=0, engine=engine,
                defocus_offset_range_A=[float(min(dz_used)), float(max(dz_used))],
                voltage_kv=VOLTAGE_KV, semiangle_mrad=SEMIANGLE_MRAD,
                detector_mrad=list(DETECTOR_MRAD), aperture="abTEM soft edge")
    return img, info


def _fast_scan(potential, aberrations: Aberrations, extra_C10, positions, batch=64):
    """One-slice STEM scan from abTEM's pieces: the exit wave of a probe at r0
    is ``ψ(r − r0) t(r)`` with t abTEM's band-limited transmission function;
    the signal is the fraction of the incident intensity that lands between
    the detector's angles (after abTEM's anti-aliasing aperture)."""
    import scipy.fft as sfft
    from abtem.antialias import AntialiasAperture
    from abtem.core.energy import energy2wavelength

    energy = VOLTAGE_KV * 1e3
    pa = potential.build().compute()
    tf = pa.transmission_function(energy)
    tf = AntialiasAperture().bandlimit(tf, in_place=False)
    t = np.asarray(tf.array)[0]                                   # [x, y]
    nx, ny = t.shape
    ex, ey = potential.extent
    probe = abtem_probe(aberrations, extra_C10=extra_C10, gpts=(nx, ny), extent=(ex, ey))
    w0 = np.asarray(probe.build(scan=np.array([[0.0, 0.0]])).compute().array).reshape(nx, ny)
    W0 = sfft.fft2(w0)
    kx = sfft.fftfreq(nx, ex / nx)[:, None]
    ky = sfft.fftfreq(ny, ey / ny)[None, :]
    lam = energy2wavelength(energy)
    alpha = lam * np.sqrt(kx**2 + ky**2) * 1e3                    # mrad
    # abTEM's anti-aliasing limit: 2/3 of the Nyquist frequency of the coarser axis
    k_aa = 2.0 / 3.0 * min(nx / (2 * ex), ny / (2 * ey))
    if DETECTOR_MRAD[1] > lam * k_aa * 1e3:
        raise ValueError(f"potential sampling too coarse: anti-aliasing at "
                         f"{lam * k_aa * 1e3:.0f} mrad < detector {DETECTOR_MRAD[1]} mrad")
    det = ((alpha >= DETECTOR_MRAD[0]) & (alpha < DETECTOR_MRAD[1])).astype(np.float32)
    norm = float(np.sum(np.abs(W0) ** 2))
    W0c = W0.astype(np.complex64)
    t = t.astype(np.complex64)
    pos = np.asarray(positions, float).reshape(-1, 2)
    out = np.empty(len(pos))
    for i in range(0, len(pos), batch):
        p = pos[i:i + batch]
        # the shift theorem, separable in x and y
        rx = np.exp(-2j * np.pi * kx[None] * p[:, 0, None, None]).astype(np.complex64)
        ry = np.exp(-2j * np.pi * ky[None] * p[:, 1, None, None]).astype(np.complex64)
        psi = sfft.ifft2(W0c[None] * rx * ry, workers=1)
        D = np.abs(sfft.fft2(psi * t[None], workers=1)) ** 2
        out[i:i + batch] = np.einsum("bxy,xy->b", D, det) / norm
    shape = np.asarray(positions).shape[:-1]
    return out.reshape(shape)


def compare_engines(positions, Z, aberrations: Aberrations, scan_sampling=0.16, n_px=24,
                    **kw):
    """The same small scan with ``engine="abtem"`` and ``"fast"``: returns the
    max relative difference, the mean ratio and both timings."""
    a, ia = maadf_image(positions, Z, (n_px, n_px), scan_sampling, aberrations,
                        tile_px=n_px, engine="abtem", **kw)
    b, ib = maadf_image(positions, Z, (n_px, n_px), scan_sampling, aberrations,
                        tile_px=n_px, engine="fast", **kw)
    return dict(max_rel_diff=float(np.abs(a - b).max() / a.max()),
                mean_ratio_fast_over_abtem=float(np.mean(b) / np.mean(a)),
                pearson_r=float(np.corrcoef(a.ravel(), b.ravel())[0, 1]),
                time_abtem_s=ia["time_s"], time_fast_s=ib["time_s"])
