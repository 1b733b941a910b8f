"""Does numba pay?  The image kernels against the best plain-numpy equivalents.

For the 512×512 sample (~2700 atoms, footprint 34×34 pixels) this times:

* render: all footprints summed into the image (numba ``render_into`` vs a
  vectorised numpy gather + ``np.bincount`` scatter);
* one stochastic trial: the change of the error from adding one atom, priced
  over its footprint (numba ``local_delta`` vs numpy slicing of the same
  patch);
* the Gauss–Newton operator ``JᵀWJ v`` (numba ``footprint_patches`` then
  ``jvp_patches``/``vjp_patches``, 2 threads) vs numpy gathers.

    python benchmarks/bench_kernels.py
"""

from __future__ import annotations

import time

import numpy as np

from napari_grain3d.core import kernels
from napari_grain3d.core.probe import footprint_table
from napari_grain3d.core.samples import sample_grain_boundary


def best_of(f, n=5):
    f()
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return min(ts)


def numpy_patches(pos, table, shape):
    """Footprint values and flat pixel indices of every atom (numpy, vectorised)."""
    S, R, T = table.oversample, table.radius, table.T
    c0 = np.floor(pos).astype(int)
    g = (pos - c0) * S
    gi = np.floor(g).astype(int)
    f = g - gi
    d = np.arange(-R, R + 2)
    q = (d[None, :] + R + 1) * S - gi[:, 0, None] - 1          # (N, n) columns
    qy = (d[None, :] + R + 1) * S - gi[:, 1, None] - 1
    fx, fy = f[:, 0, None, None], f[:, 1, None, None]
    Qy, Qx = qy[:, :, None], q[:, None, :]
    v = (fy * (fx * T[Qy, Qx] + (1 - fx) * T[Qy, Qx + 1])
         + (1 - fy) * (fx * T[Qy + 1, Qx] + (1 - fx) * T[Qy + 1, Qx + 1]))
    rows = c0[:, 1, None, None] + d[None, :, None]
    cols = c0[:, 0, None, None] + d[None, None, :]
    ok = (rows >= 0) & (rows < shape[0]) & (cols >= 0) & (cols < shape[1])
    idx = np.where(ok, rows * shape[1] + cols, 0)
    return np.where(ok, v, 0.0), idx


def main():
    sv = sample_grain_boundary()
    shape, P = sv.view.shape, sv.view.pixel_size
    table = footprint_table(sv.probe, P, derivatives=True)
    pos = np.ascontiguousarray(sv.truth_px)
    amp = np.ascontiguousarray(sv.amplitudes)
    N = len(pos)
    rows = []

    def numba_render():
        img = np.zeros(shape)
        kernels.render_into(img, pos, amp, table.T, table.oversample, table.radius)
        return img

    def numpy_render():
        v, idx = numpy_patches(pos, table, shape)
        return np.bincount(idx.ravel(), (v * amp[:, None, None]).ravel(),
                           minlength=shape[0] * shape[1]).reshape(shape)

    assert np.allclose(numba_render(), numpy_render())
    rows.append(("render, all atoms", best_of(numba_render), best_of(numpy_render)))

    model = numba_render() + sv.background
    data, valid = sv.view.image, sv.view.valid
    xy = np.array([[256.3, 255.7]])

    def numba_trial():
        return kernels.local_delta(model, data, valid, xy, np.array([amp[0]]), table.T,
                                    table.oversample, table.radius, True, False)

    def numpy_trial():
        v, idx = numpy_patches(xy, table, shape)
        m = model.ravel()[idx[0]]
        d = data.ravel()[idx[0]]
        new = m + amp[0] * v[0]

        def dev(mm):
            return 2 * (np.where(d > 0, d * np.log(np.maximum(d, 1e-300) / mm), 0) - (d - mm))
        return float(np.sum(dev(new) - dev(m)))

    assert np.isclose(numba_trial(), numpy_trial())
    rows.append(("one stochastic trial", best_of(numba_trial, 50), best_of(numpy_trial, 50)))

    w = 1.0 / model
    rng = np.random.default_rng(0)
    dpos = rng.normal(size=(1, N, 2))
    damp = rng.normal(size=(1, N))

    def numba_op():
        # as the fit does it: footprints sampled into patches once per step
        # (counted here in every call), then the two products over them
        F, org = kernels.footprint_patches(pos, amp, table.T, table.Tx, table.Ty,
                                            table.oversample, table.radius, table.radius)
        img = kernels.jvp_patches(F, org, dpos, damp, shape, 2)
        return kernels.vjp_patches(np.ascontiguousarray(img * w[:, :, None]), F, org)

    def numpy_op():
        vt, idx = numpy_patches(pos, table, shape)
        vx, _ = numpy_patches(pos, type(table)(table.Tx, table.Tx, table.Ty, table.oversample,
                                               table.radius, P, table.probe), shape)
        vy, _ = numpy_patches(pos, type(table)(table.Ty, table.Tx, table.Ty, table.oversample,
                                               table.radius, P, table.probe), shape)
        contrib = (-amp[:, None, None] * (dpos[0, :, 0, None, None] * vx
                                          + dpos[0, :, 1, None, None] * vy)
                   + damp[0, :, None, None] * vt)
        img = np.bincount(idx.ravel(), contrib.ravel(), minlength=shape[0] * shape[1])
        r = (img * w.ravel())[idx]
        return np.stack([-amp * np.sum(r * vx, axis=(1, 2)), -amp * np.sum(r * vy, axis=(1, 2)),
                         np.sum(r * vt, axis=(1, 2))], axis=1)

    assert np.allclose(numba_op()[0], numpy_op(), rtol=1e-5, atol=1e-6 * np.abs(numpy_op()).max())
    rows.append(("GN operator JᵀWJ·v", best_of(numba_op), best_of(numpy_op)))

    print(f"kernels on the 512×512 sample, {N} atoms, footprint "
          f"{2 * table.radius + 2}² px (best of repeats)")
    print(f"{'operation':<24}{'numba ms':>10}{'numpy ms':>10}{'numpy/numba':>13}")
    for name, a, b in rows:
        print(f"{name:<24}{a * 1e3:>10.3f}{b * 1e3:>10.3f}{b / a:>13.1f}")


if __name__ == "__main__":
    main()
