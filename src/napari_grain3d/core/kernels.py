"""Compiled inner loops of the image model (numba).

All positions here are in pixels, ``(col, row)``; tables as in
:class:`napari_grain3d.core.probe.FootprintTable`.  Each atom touches only the
``(2R+2)²`` pixels of its footprint, so every routine costs what it touches.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

_JIT = dict(cache=True, nogil=True, fastmath=False)
N_CHUNKS = 2       # scatter buffers of the parallel image kernels (one per core)


@nb.njit(**_JIT)
def _phase(c, S):
    c0 = math.floor(c)
    g = (c - c0) * S
    gi = math.floor(g)
    return int(c0), int(gi), g - gi


@nb.njit(**_JIT)
def render_into(img, pos, amp, T, S, R):
    """``img += Σ_j amp_j T(· − pos_j)``."""
    H, W = img.shape
    for j in range(pos.shape[0]):
        cx0, gix, fx = _phase(pos[j, 0], S)
        cy0, giy, fy = _phase(pos[j, 1], S)
        a = amp[j]
        for dy in range(-R, R + 2):
            row = cy0 + dy
            if row < 0 or row >= H:
                continue
            qy = (dy + R + 1) * S - giy - 1
            for dx in range(-R, R + 2):
                col = cx0 + dx
                if col < 0 or col >= W:
                    continue
                qx = (dx + R + 1) * S - gix - 1
                v = (fy * (fx * T[qy, qx] + (1 - fx) * T[qy, qx + 1])
                     + (1 - fy) * (fx * T[qy + 1, qx] + (1 - fx) * T[qy + 1, qx + 1]))
                img[row, col] += a * v


@nb.njit(**_JIT)
def _sample(T, qy, qx, fy, fx):
    return (fy * (fx * T[qy, qx] + (1 - fx) * T[qy, qx + 1])
            + (1 - fy) * (fx * T[qy + 1, qx] + (1 - fx) * T[qy + 1, qx + 1]))


@nb.njit(**_JIT)
def pixel_loss(m, d, poisson):
    """Loss of one pixel: Poisson deviance or squared error."""
    if poisson:
        mm = m if m > 1e-9 else 1e-9
        if d > 0:
            return 2.0 * (d * math.log(d / mm) - (d - mm))
        return 2.0 * mm
    r = m - d
    return r * r


@nb.njit(**_JIT)
def local_delta(model, data, valid, pos, amp, T, S, R, poisson, apply):
    """Change in the loss from adding ``amp_j T(· − pos_j)`` for each j (signed amps).

    The pixels touched by all listed footprints are evaluated once, so a move
    (remove old, add new) or a merge is priced exactly.  With ``apply`` the
    change is written into ``model``; otherwise ``model`` is left untouched.
    """
    H, W = model.shape
    # bounding box of the touched pixels
    r0 = H
    r1 = -1
    c0 = W
    c1 = -1
    for j in range(pos.shape[0]):
        cx = int(math.floor(pos[j, 0]))
        cy = int(math.floor(pos[j, 1]))
        r0 = min(r0, max(cy - R, 0))
        r1 = max(r1, min(cy + R + 1, H - 1))
        c0 = min(c0, max(cx - R, 0))
        c1 = max(c1, min(cx + R + 1, W - 1))
    if r1 < r0 or c1 < c0:
        return 0.0
    patch = np.zeros((r1 - r0 + 1, c1 - c0 + 1))
    for j in range(pos.shape[0]):
        cx0, gix, fx = _phase(pos[j, 0], S)
        cy0, giy, fy = _phase(pos[j, 1], S)
        for dy in range(-R, R + 2):
            row = cy0 + dy
            if row < r0 or row > r1:
                continue
            qy = (dy + R + 1) * S - giy - 1
            for dx in range(-R, R + 2):
                col = cx0 + dx
                if col < c0 or col > c1:
                    continue
                qx = (dx + R + 1) * S - gix - 1
                patch[row - r0, col - c0] += amp[j] * _sample(T, qy, qx, fy, fx)
    delta = 0.0
    for row in range(r0, r1 + 1):
        for col in range(c0, c1 + 1):
            p = patch[row - r0, col - c0]
            if p == 0.0:
                continue
            if valid[row, col]:
                m = model[row, col]
                delta += pixel_loss(m + p, data[row, col], poisson) - pixel_loss(
                    m, data[row, col], poisson)
            if apply:
                model[row, col] += p
    return delta


@nb.njit(**_JIT)
def newton_sweep(model, data, valid, pos, amp, idx, T, Tx, Ty, S, R, poisson, floor, clip):
    """One Gauss–Seidel sweep of damped Newton steps over the atoms ``idx``.

    Each atom's gradient and Gauss–Newton curvature are taken from the
    current ``model`` (so coupled neighbours see each other's moves); its
    parameters are ``(col, row)`` or, with ``floor`` (n, 3), also its
    intensity; ``floor`` is added to the curvature's diagonal; the step is
    clipped to ``clip`` px (the intensity to a factor of two), priced exactly
    and kept only if the loss decreases.  Updates ``model``, ``pos`` and
    ``amp`` in place; returns the loss gained.
    """
    H, W = model.shape
    k = floor.shape[1]
    gain = 0.0
    pair = np.empty((2, 2))
    amps = np.empty(2)
    Hk = np.empty((k, k))
    gk = np.empty(k)
    jac = np.empty(3)
    for n in range(idx.shape[0]):
        j = idx[n]
        cx0, gix, fx = _phase(pos[j, 0], S)
        cy0, giy, fy = _phase(pos[j, 1], S)
        a = amp[j]
        Hk[:, :] = 0.0
        gk[:] = 0.0
        for dy in range(-R, R + 2):
            row = cy0 + dy
            if row < 0 or row >= H:
                continue
            qy = (dy + R + 1) * S - giy - 1
            for dx in range(-R, R + 2):
                col = cx0 + dx
                if col < 0 or col >= W or not valid[row, col]:
                    continue
                qx = (dx + R + 1) * S - gix - 1
                jac[0] = -a * _sample(Tx, qy, qx, fy, fx)
                jac[1] = -a * _sample(Ty, qy, qx, fy, fx)
                if k == 3:
                    jac[2] = _sample(T, qy, qx, fy, fx)
                gp, wp = _pixel_grad_weight(model[row, col], data[row, col], poisson)
                for u in range(k):
                    gk[u] += gp * jac[u]
                    for v in range(u, k):
                        Hk[u, v] += wp * jac[u] * jac[v]
        for u in range(k):
            Hk[u, u] += floor[n, u]
            for v in range(u):
                Hk[u, v] = Hk[v, u]
        if not Hk[0, 0] * Hk[1, 1] - Hk[0, 1] * Hk[1, 0] > 0.0:
            continue
        step = -np.linalg.solve(Hk, gk)
        if not np.all(np.isfinite(step)):
            continue
        new_a = a
        if k == 3:
            new_a = min(max(a + step[2], 0.5 * a), 2.0 * a)
        pair[0, 0] = pos[j, 0]
        pair[0, 1] = pos[j, 1]
        pair[1, 0] = pos[j, 0] + min(max(step[0], -clip), clip)
        pair[1, 1] = pos[j, 1] + min(max(step[1], -clip), clip)
        amps[0] = -a
        amps[1] = new_a
        dL = local_delta(model, data, valid, pair, amps, T, S, R, poisson, False)
        if dL < 0.0:
            local_delta(model, data, valid, pair, amps, T, S, R, poisson, True)
            pos[j, 0] = pair[1, 0]
            pos[j, 1] = pair[1, 1]
            amp[j] = new_a
            gain -= dL
    return gain


@nb.njit(parallel=True, **_JIT)
def fisher_blocks(pos, amp, T, Tx, Ty, S, R, inv_var, nbr_ptr, nbr_idx, out):
    """Fisher information between each atom and its listed neighbours.

    Parameters per atom are ``(col, row, amp)``.  ``inv_var`` is the inverse
    noise variance per pixel (0 where masked).  ``out[p]`` is the 3×3 block
    between atom ``i`` and neighbour ``nbr_idx[p]`` for ``p`` in
    ``nbr_ptr[i]:nbr_ptr[i+1]``.
    """
    H, W = inv_var.shape
    for i in nb.prange(pos.shape[0]):
        cxi, gxi, fxi = _phase(pos[i, 0], S)
        cyi, gyi, fyi = _phase(pos[i, 1], S)
        for p in range(nbr_ptr[i], nbr_ptr[i + 1]):
            k = nbr_idx[p]
            cxk, gxk, fxk = _phase(pos[k, 0], S)
            cyk, gyk, fyk = _phase(pos[k, 1], S)
            acc = np.zeros((3, 3))
            for dy in range(-R, R + 2):
                row = cyi + dy
                if row < 0 or row >= H:
                    continue
                dyk = row - cyk
                if dyk < -R or dyk > R + 1:
                    continue
                qyi = (dy + R + 1) * S - gyi - 1
                qyk = (dyk + R + 1) * S - gyk - 1
                for dx in range(-R, R + 2):
                    col = cxi + dx
                    if col < 0 or col >= W:
                        continue
                    w = inv_var[row, col]
                    if w == 0.0:
                        continue
                    dxk = col - cxk
                    if dxk < -R or dxk > R + 1:
                        continue
                    qxi = (dx + R + 1) * S - gxi - 1
                    qxk = (dxk + R + 1) * S - gxk - 1
                    gi0 = -amp[i] * _sample(Tx, qyi, qxi, fyi, fxi)
                    gi1 = -amp[i] * _sample(Ty, qyi, qxi, fyi, fxi)
                    gi2 = _sample(T, qyi, qxi, fyi, fxi)
                    gk0 = -amp[k] * _sample(Tx, qyk, qxk, fyk, fxk)
                    gk1 = -amp[k] * _sample(Ty, qyk, qxk, fyk, fxk)
                    gk2 = _sample(T, qyk, qxk, fyk, fxk)
                    a = (gi0, gi1, gi2)
                    b = (gk0, gk1, gk2)
                    for u in range(3):
                        for v in range(3):
                            acc[u, v] += w * a[u] * b[v]
            out[p] = acc


# --------------------------------------------------------------------------
# Gauss–Newton products over footprints sampled once per linear system.
# Within one Gauss–Newton step the atoms stand still, so each atom's footprint
# (and its two derivatives) is interpolated once into a small contiguous patch
# and every product of the conjugate-gradient solve reads those patches
# instead of re-interpolating the oversampled tables.


@nb.njit(parallel=True, **_JIT)
def footprint_patches(pos, amp, T, Tx, Ty, S, R, Rh, nc=3):
    """Per-atom patches ``(−amp ∂T/∂col, −amp ∂T/∂row, T)`` over the
    ``(2Rh+2)²`` pixels nearest each atom (``Rh ≤ R``), float32, shape
    (N, 2Rh+2, 2Rh+2, nc), and each patch's top-left pixel (row, col).
    ``nc = 2`` leaves out ``T`` (the intensity's column): with one shared
    scale no product needs it, and every product reads a third less."""
    N = pos.shape[0]
    nf = 2 * Rh + 2
    F = np.empty((N, nf, nf, nc), np.float32)
    org = np.empty((N, 2), np.int64)
    for j in nb.prange(N):
        cx0, gix, fx = _phase(pos[j, 0], S)
        cy0, giy, fy = _phase(pos[j, 1], S)
        org[j, 0] = cy0 - Rh
        org[j, 1] = cx0 - Rh
        for a in range(nf):
            qy = (a - Rh + R + 1) * S - giy - 1
            for b in range(nf):
                qx = (b - Rh + R + 1) * S - gix - 1
                F[j, a, b, 0] = -amp[j] * _sample(Tx, qy, qx, fy, fx)
                F[j, a, b, 1] = -amp[j] * _sample(Ty, qy, qx, fy, fx)
                if nc == 3:
                    F[j, a, b, 2] = _sample(T, qy, qx, fy, fx)
    return F, org


@nb.njit(**_JIT)
def _jvp_patch_chunk(img, F, org, dpos, damp, v, j0, j1):
    H, W = img.shape
    nf = F.shape[1]
    three = F.shape[3] == 3
    for j in range(j0, j1):
        cx, cy, ca = dpos[v, j, 0], dpos[v, j, 1], damp[v, j]
        r0, c0 = org[j, 0], org[j, 1]
        b0 = max(0, -c0)
        b1 = min(nf, W - c0)
        for a in range(max(0, -r0), min(nf, H - r0)):
            row = r0 + a
            for b in range(b0, b1):
                d = cx * F[j, a, b, 0] + cy * F[j, a, b, 1]
                if three:
                    d += ca * F[j, a, b, 2]
                img[row, c0 + b] += d


@nb.njit(**_JIT)
def _jvp_patch_chunk_m(img, F, org, dpos, damp, j0, j1):
    H, W, m = img.shape
    nf = F.shape[1]
    c = np.empty((m, 3))
    for j in range(j0, j1):
        for v in range(m):
            c[v, 0] = dpos[v, j, 0]
            c[v, 1] = dpos[v, j, 1]
            c[v, 2] = damp[v, j]
        r0, c0 = org[j, 0], org[j, 1]
        for a in range(max(0, -r0), min(nf, H - r0)):
            row = r0 + a
            for b in range(max(0, -c0), min(nf, W - c0)):
                f0, f1 = F[j, a, b, 0], F[j, a, b, 1]
                f2 = F[j, a, b, 2] if F.shape[3] == 3 else 0.0
                for v in range(m):
                    img[row, c0 + b, v] += c[v, 0] * f0 + c[v, 1] * f1 + c[v, 2] * f2


@nb.njit(parallel=True, **_JIT)
def jvp_patches(F, org, dpos, damp, shape, n_chunks):
    """``J · (dpos, damp)`` for ``m`` perturbations at once: the first-order
    image change (H, W, m) when atom j moves by ``dpos[v, j]`` (pixels) and
    its intensity changes by ``damp[v, j]``, over :func:`footprint_patches`.
    Atoms are split into chunks, each scattered into its own buffer (no
    write races), then summed."""
    m = dpos.shape[0]
    N = F.shape[0]
    if m == 1:      # every CG product: 2-D buffers, no loop over m
        buf = np.zeros((n_chunks, shape[0], shape[1]))
        for c in nb.prange(n_chunks):
            _jvp_patch_chunk(buf[c], F, org, dpos, damp, 0,
                             c * N // n_chunks, (c + 1) * N // n_chunks)
        out = np.zeros((shape[0], shape[1], 1))
        for c in range(n_chunks):
            out[:, :, 0] += buf[c]
        return out
    bufm = np.zeros((n_chunks, shape[0], shape[1], m))
    for c in nb.prange(n_chunks):
        _jvp_patch_chunk_m(bufm[c], F, org, dpos, damp, c * N // n_chunks, (c + 1) * N // n_chunks)
    outm = bufm[0]
    for c in range(1, n_chunks):
        outm += bufm[c]
    return outm


@nb.njit(parallel=True, **_JIT)
def vjp_patches(r, F, org):
    """``Jᵀ · r`` for ``m`` images ``r`` (H, W, m) at once: (m, N, 3) with
    per-atom ``(∂/∂col, ∂/∂row, ∂/∂amp)``, over :func:`footprint_patches`
    (``∂/∂amp`` zero for two-channel patches)."""
    H, W, m = r.shape
    N = F.shape[0]
    nf = F.shape[1]
    three = F.shape[3] == 3
    out = np.zeros((m, N, 3))
    if m == 1:      # every CG product: scalar sums, no per-atom allocation
        rv = np.ascontiguousarray(r[:, :, 0])
        for j in nb.prange(N):
            r0, c0 = org[j, 0], org[j, 1]
            b0 = max(0, -c0)
            b1 = min(nf, W - c0)
            s0 = 0.0
            s1 = 0.0
            s2 = 0.0
            for a in range(max(0, -r0), min(nf, H - r0)):
                row = r0 + a
                for b in range(b0, b1):
                    x = rv[row, c0 + b]
                    s0 += x * F[j, a, b, 0]
                    s1 += x * F[j, a, b, 1]
                    if three:
                        s2 += x * F[j, a, b, 2]
            out[0, j, 0] = s0
            out[0, j, 1] = s1
            out[0, j, 2] = s2
        return out
    for j in nb.prange(N):
        acc = np.zeros((m, 3))
        r0, c0 = org[j, 0], org[j, 1]
        for a in range(max(0, -r0), min(nf, H - r0)):
            row = r0 + a
            for b in range(max(0, -c0), min(nf, W - c0)):
                f0, f1 = F[j, a, b, 0], F[j, a, b, 1]
                f2 = F[j, a, b, 2] if three else 0.0
                for v in range(m):
                    x = r[row, c0 + b, v]
                    acc[v, 0] += x * f0
                    acc[v, 1] += x * f1
                    acc[v, 2] += x * f2
        for v in range(m):
            out[v, j, 0] = acc[v, 0]
            out[v, j, 1] = acc[v, 1]
            out[v, j, 2] = acc[v, 2]
    return out


@nb.njit(**_JIT)
def _add_footprint(patch, r0, c0, x, y, a, T, S, R):
    """``patch += a T(· − (x, y))`` on a patch whose pixel (0, 0) is (r0, c0)."""
    h, w = patch.shape
    cx0, gix, fx = _phase(x, S)
    cy0, giy, fy = _phase(y, S)
    for dy in range(-R, R + 2):
        i = cy0 + dy - r0
        if i < 0 or i >= h:
            continue
        qy = (dy + R + 1) * S - giy - 1
        for dx in range(-R, R + 2):
            k = cx0 + dx - c0
            if k < 0 or k >= w:
                continue
            qx = (dx + R + 1) * S - gix - 1
            patch[i, k] += a * _sample(T, qy, qx, fy, fx)


@nb.njit(parallel=True, **_JIT)
def split_deltas(model, data, valid, pos, amp, a_new, half_seps, n_dir, T, S, R, poisson):
    """For every atom j, the loss change of replacing it by two atoms of
    intensity ``a_new`` ``2·half_seps[k]`` apart through its place, the best of
    ``n_dir`` directions: (N, len(half_seps)), priced against ``model`` as it is
    (each atom alone, nothing applied); positive where every split costs."""
    H, W = model.shape
    N = pos.shape[0]
    K = half_seps.shape[0]
    out = np.zeros((N, K))
    reach = 0
    for k in range(K):
        reach = max(reach, int(math.ceil(half_seps[k])) + 1)
    for j in nb.prange(N):
        cx, cy = int(math.floor(pos[j, 0])), int(math.floor(pos[j, 1]))
        r0, r1 = max(cy - R - reach, 0), min(cy + R + 1 + reach, H - 1)
        c0, c1 = max(cx - R - reach, 0), min(cx + R + 1 + reach, W - 1)
        if r1 < r0 or c1 < c0:
            continue
        h, w = r1 - r0 + 1, c1 - c0 + 1
        l0 = np.empty((h, w))              # each pixel's loss as the model stands
        for i in range(h):
            for k in range(w):
                if valid[r0 + i, c0 + k]:
                    l0[i, k] = pixel_loss(model[r0 + i, c0 + k], data[r0 + i, c0 + k], poisson)
        patch = np.empty((h, w))
        for kk in range(K):
            best = math.inf
            for d in range(n_dir):
                ang = math.pi * d / n_dir
                ux = half_seps[kk] * math.cos(ang)
                uy = half_seps[kk] * math.sin(ang)
                patch[:, :] = 0.0
                _add_footprint(patch, r0, c0, pos[j, 0], pos[j, 1], -amp[j], T, S, R)
                _add_footprint(patch, r0, c0, pos[j, 0] + ux, pos[j, 1] + uy, a_new, T, S, R)
                _add_footprint(patch, r0, c0, pos[j, 0] - ux, pos[j, 1] - uy, a_new, T, S, R)
                dL = 0.0
                for i in range(h):
                    for k in range(w):
                        pv = patch[i, k]
                        if pv != 0.0 and valid[r0 + i, c0 + k]:
                            dL += pixel_loss(model[r0 + i, c0 + k] + pv, data[r0 + i, c0 + k],
                                             poisson) - l0[i, k]
                if dL < best:
                    best = dL
            out[j, kk] = best
    return out


@nb.njit(**_JIT)
def _pixel_grad_weight(m, d, poisson):
    """∂loss/∂model and its Gauss–Newton (Fisher) curvature at one pixel."""
    if poisson:
        mm = m if m > 1e-9 else 1e-9
        return 2.0 * (1.0 - d / mm), 2.0 / (mm if mm > 1e-6 else 1e-6)
    return 2.0 * (m - d), 2.0


@nb.njit(**_JIT)
def polish_positions(model, data, valid, rpos, ramp, ppos, pamp, T, Tx, Ty, S, R, poisson,
                     reach, n_iter):
    """Take out the atoms ``rpos`` (their intensities ``ramp`` > 0) and put in
    ``ppos`` (intensities ``pamp``), the placed positions refined by damped
    Gauss–Newton on the pixels they touch, none moved by more than ``reach``
    pixels from where it started.  Returns (loss change, refined positions);
    the change is never worse than with the positions unrefined."""
    H, W = model.shape
    n = ppos.shape[0]
    lo_r, hi_r, lo_c, hi_c = H, -1, W, -1
    for i in range(rpos.shape[0]):
        cy, cx = int(math.floor(rpos[i, 1])), int(math.floor(rpos[i, 0]))
        lo_r, hi_r = min(lo_r, cy - R), max(hi_r, cy + R + 1)
        lo_c, hi_c = min(lo_c, cx - R), max(hi_c, cx + R + 1)
    ext = int(math.ceil(reach)) + 1
    for i in range(n):
        cy, cx = int(math.floor(ppos[i, 1])), int(math.floor(ppos[i, 0]))
        lo_r, hi_r = min(lo_r, cy - R - ext), max(hi_r, cy + R + 1 + ext)
        lo_c, hi_c = min(lo_c, cx - R - ext), max(hi_c, cx + R + 1 + ext)
    r0, r1 = max(lo_r, 0), min(hi_r, H - 1)
    c0, c1 = max(lo_c, 0), min(hi_c, W - 1)
    q0 = ppos.copy()
    if r1 < r0 or c1 < c0:
        return 0.0, q0
    h, w = r1 - r0 + 1, c1 - c0 + 1
    base = np.empty((h, w))
    L_orig = 0.0
    for a in range(h):
        for b in range(w):
            base[a, b] = model[r0 + a, c0 + b]
            if valid[r0 + a, c0 + b]:
                L_orig += pixel_loss(base[a, b], data[r0 + a, c0 + b], poisson)
    for i in range(rpos.shape[0]):             # the removed atoms, once
        _add_footprint(base, r0, c0, rpos[i, 0], rpos[i, 1], -ramp[i], T, S, R)
    J = np.zeros((2 * n, h, w))
    local = np.empty((h, w))

    def evaluate(q, with_jac):
        local[:, :] = base
        if with_jac:
            J[:, :, :] = 0.0
        for i in range(n):
            _add_footprint(local, r0, c0, q[i, 0], q[i, 1], pamp[i], T, S, R)
            if with_jac:
                _add_footprint(J[2 * i], r0, c0, q[i, 0], q[i, 1], -pamp[i], Tx, S, R)
                _add_footprint(J[2 * i + 1], r0, c0, q[i, 0], q[i, 1], -pamp[i], Ty, S, R)
        L = 0.0
        for a in range(h):
            for b in range(w):
                if valid[r0 + a, c0 + b]:
                    L += pixel_loss(local[a, b], data[r0 + a, c0 + b], poisson)
        return L

    q = ppos.copy()
    L = evaluate(q, True)
    lam = 1e-3
    for _ in range(n_iter):
        g = np.zeros(2 * n)
        Hm = np.zeros((2 * n, 2 * n))
        for a in range(h):
            for b in range(w):
                if not valid[r0 + a, c0 + b]:
                    continue
                gv, wv = _pixel_grad_weight(local[a, b], data[r0 + a, c0 + b], poisson)
                for u in range(2 * n):
                    ju = J[u, a, b]
                    if ju == 0.0:
                        continue
                    g[u] += gv * ju
                    for v in range(u, 2 * n):
                        Hm[u, v] += wv * ju * J[v, a, b]
        for u in range(2 * n):
            for v in range(u):
                Hm[u, v] = Hm[v, u]
        improved = False
        for _try in range(6):
            A = Hm.copy()
            for u in range(2 * n):
                A[u, u] += lam * Hm[u, u] + 1e-12
            step = -np.linalg.solve(A, g)
            qn = q.copy()
            biggest = 0.0
            for i in range(n):
                sx = min(max(step[2 * i], -1.0), 1.0)
                sy = min(max(step[2 * i + 1], -1.0), 1.0)
                nx, ny = q[i, 0] + sx, q[i, 1] + sy
                ox, oy = nx - q0[i, 0], ny - q0[i, 1]
                d = math.sqrt(ox * ox + oy * oy)
                if d > reach:                       # back onto the reach disc
                    nx, ny = q0[i, 0] + ox * reach / d, q0[i, 1] + oy * reach / d
                biggest = max(biggest, abs(nx - q[i, 0]), abs(ny - q[i, 1]))
                qn[i, 0], qn[i, 1] = nx, ny
            L_new = evaluate(qn, False)
            if L_new < L:
                q = qn
                L = evaluate(q, True)
                lam = max(lam * 0.3, 1e-6)
                improved = True
                break
            lam *= 10.0
        if not improved or biggest < 0.005:
            break
    return L - L_orig, q


@nb.njit(parallel=True, **_JIT)
def patch_gram(w, F, org):
    """Per-atom ``Σ_px w · f fᵀ`` (N, 3, 3) over :func:`footprint_patches`:
    each atom's own Gauss–Newton block (``w`` the per-pixel weight; zero in
    the intensity's row and column for two-channel patches)."""
    H, W = w.shape
    N = F.shape[0]
    nf = F.shape[1]
    out = np.zeros((N, 3, 3))
    for j in nb.prange(N):
        acc = np.zeros((3, 3))
        r0, c0 = org[j, 0], org[j, 1]
        for a in range(max(0, -r0), min(nf, H - r0)):
            row = r0 + a
            for b in range(max(0, -c0), min(nf, W - c0)):
                wv = w[row, c0 + b]
                if wv == 0.0:
                    continue
                f0, f1 = F[j, a, b, 0], F[j, a, b, 1]
                f2 = F[j, a, b, 2] if F.shape[3] == 3 else 0.0
                acc[0, 0] += wv * f0 * f0
                acc[0, 1] += wv * f0 * f1
                acc[0, 2] += wv * f0 * f2
                acc[1, 1] += wv * f1 * f1
                acc[1, 2] += wv * f1 * f2
                acc[2, 2] += wv * f2 * f2
        acc[1, 0] = acc[0, 1]
        acc[2, 0] = acc[0, 2]
        acc[2, 1] = acc[1, 2]
        out[j] = acc
    return out


@nb.njit(**_JIT)
def local_fisher(i, ptr, idx, blocks):
    """The Fisher information (3m, 3m) of atom i and its m listed neighbours
    (:func:`fisher_blocks`' ``ptr``, ``idx`` sorted per atom, ``blocks``),
    regularised by 1e-12 of its mean diagonal, and atom i's place among them.
    A block between two neighbours of atom i is there only if they are listed
    as each other's neighbours."""
    loc = idx[ptr[i]:ptr[i + 1]]
    m = loc.shape[0]
    F = np.zeros((3 * m, 3 * m))
    me = -1
    for a in range(m):
        ia = loc[a]
        if ia == i:
            me = a
        for p in range(ptr[ia], ptr[ia + 1]):
            b = np.searchsorted(loc, idx[p])
            if b < m and loc[b] == idx[p]:
                F[3 * a:3 * a + 3, 3 * b:3 * b + 3] = blocks[p]
    tr = 0.0
    for u in range(3 * m):
        tr += F[u, u]
    reg = 1e-12 * (tr / (3 * m) + 1e-300)
    for u in range(3 * m):
        F[u, u] += reg
    return F, me


@nb.njit(parallel=True, **_JIT)
def local_position_sd(ptr, idx, blocks):
    """Cramér–Rao sd of each atom's (col, row) from the Fisher information of
    it and its listed neighbours alone (:func:`local_fisher`): (N, 2), NaN
    where that is not numerically positive definite."""
    N = ptr.shape[0] - 1
    out = np.full((N, 2), np.nan)
    for i in nb.prange(N):
        F, me = local_fisher(i, ptr, idx, blocks)
        m = F.shape[0] // 3
        # the two wanted columns of F⁻¹, by Cholesky (F is positive definite)
        ok = True
        Lc = np.zeros((3 * m, 3 * m))
        for u in range(3 * m):
            s = F[u, u]
            for k in range(u):
                s -= Lc[u, k] * Lc[u, k]
            if not s > 0.0:
                ok = False
                break
            Lc[u, u] = math.sqrt(s)
            for v in range(u + 1, 3 * m):
                t = F[v, u]
                for k in range(u):
                    t -= Lc[v, k] * Lc[u, k]
                Lc[v, u] = t / Lc[u, u]
        if not ok or me < 0:
            continue
        for c in range(2):
            col = 3 * me + c
            # diag(F⁻¹)[col] = ‖L⁻¹ e_col‖²
            y = np.zeros(3 * m)
            for u in range(col, 3 * m):
                t = 1.0 if u == col else 0.0
                for k in range(col, u):
                    t -= Lc[u, k] * y[k]
                y[u] = t / Lc[u, u]
            s2 = 0.0
            for u in range(3 * m):
                s2 += y[u] * y[u]
            out[i, c] = math.sqrt(s2)
    return out


@nb.njit(parallel=True, **_JIT)
def render_stack_into(imgs, pos, amp, Ts, S, R):
    """``imgs[k] += Σ_j amp_j Ts[k](· − pos_j)`` for a stack of tables
    (one image per table, the tables split over the threads)."""
    for k in nb.prange(Ts.shape[0]):
        render_into(imgs[k], pos, amp, Ts[k], S, R)


@nb.njit(parallel=True, **_JIT)
def render_chunks_into(img, pos, amp, T, S, R, n_chunks):
    """:func:`render_into` with the atoms split over the threads (each into
    its own buffer, then summed)."""
    N = pos.shape[0]
    buf = np.zeros((n_chunks, img.shape[0], img.shape[1]))
    for c in nb.prange(n_chunks):
        render_into(buf[c], pos[c * N // n_chunks:(c + 1) * N // n_chunks],
                    amp[c * N // n_chunks:(c + 1) * N // n_chunks], T, S, R)
    for c in range(n_chunks):
        img += buf[c]
