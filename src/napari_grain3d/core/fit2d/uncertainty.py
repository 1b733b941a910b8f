"""Cramér–Rao uncertainties of the 2D fit from the Fisher information."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .. import _kernels
from ..probe import PROBE_PARAM_KEYS
from .refine import _global_images, _GNSystem, _pcg
from .settings import N_PROBE

UNCERTAINTY_RTOL = 3e-3   # CG tolerance of the Schur solves (their error enters squared)
COMMON_BORDER_A = 0.5     # the common offset is that of the atoms this far inside the field


def _uncertainties(prob, pos, amp, bg, pvec, with_probe, r_local_A=3.0):
    """Cramér–Rao standard deviations: per atom (col, row), of the probe params,
    and (with the probe free) the 2×2 covariance (Å²) of the common offset of
    the atoms inside the field (``COMMON_BORDER_A`` in from its edge), which is
    part of each atom's uncertainty (None with the probe known)."""
    table = prob.table(pvec, derivatives=True)
    pos = np.ascontiguousarray(pos, float)
    amp = np.ascontiguousarray(amp, float)
    model = prob.model(pos, amp, bg, table)
    iv = prob.inv_var(model, pos, amp)
    N = len(pos)
    S, R = table.oversample, table.radius
    tree = cKDTree(pos)
    nbrs = tree.query_ball_point(pos, r_local_A / prob.P)
    ptr = np.zeros(N + 1, np.int64)
    ptr[1:] = np.cumsum([len(n) for n in nbrs])
    idx = np.fromiter((k for n in nbrs for k in sorted(n)), np.int64, count=ptr[-1])
    blocks = np.zeros((ptr[-1], 3, 3))
    _kernels.fisher_blocks(pos, amp, table.T, table.Tx, table.Ty, S, R, iv, ptr, idx, blocks)
    sig = _kernels.local_position_sd(ptr, idx, blocks)
    for i in np.nonzero(np.isnan(sig[:, 0]))[0]:
        # numerically not positive definite (an atom the data barely see):
        # the general inverse, as far as it goes
        sig[i] = _local_sd_by_inverse(i, ptr, idx, blocks)
    probe_sig, common = {}, None
    if with_probe:
        # Exact Schur complement of the atoms (coupled to each other through
        # overlapping footprints): the probe's uncertainty includes every
        # collective atom motion that mimics it (coma looks like a shift).
        G = _global_images(prob, pos, amp, table, np.ones(N_PROBE, bool), True, None)
        fisher = _GNSystem(prob, pos, amp, table, G, iv, np.zeros_like(model), True,
                           floor_scale=1e-6, hessian_radius_A=None)
        M = fisher.atom_preconditioner()
        rhs = fisher.H_ga.reshape(N, len(G), 3).transpose(1, 0, 2).reshape(len(G), -1)
        X = _pcg(fisher.atom_matvec, M, rhs, 60, UNCERTAINTY_RTOL)          # (ng, 3N)
        Sg = fisher.H_gg - rhs @ X.T
        try:
            cov = np.linalg.inv(0.5 * (Sg + Sg.T))
            keys = ("background",) + PROBE_PARAM_KEYS
            probe_sig = {k_: float(np.sqrt(abs(v))) for k_, v in zip(keys, np.diag(cov))}
            # positions inherit the globals' uncertainty through their coupling
            Xa = X.T.reshape(N, 3, len(G))[:, :2, :]
            extra = np.einsum("nag,gh,nah->na", Xa, cov, Xa)
            sig = np.sqrt(sig**2 + extra)
            # the part every atom shares: the whole set's position (coma moves
            # all atom images alike), the covariance of the atoms' mean offset
            # (the atoms' own noise averages out over N).  The mean is over the
            # atoms in the field, COMMON_BORDER_A or more inside (as scored):
            # atoms fitted beyond the edge, seen by part of their footprint,
            # follow the odd aberrations several times less, and averaging them
            # in (a third of a 200² field's atoms) shrank the reported offset
            # sd by a quarter
            Hh, Ww = prob.data.shape
            b = COMMON_BORDER_A / prob.P
            inside = ((pos[:, 0] >= -0.5 + b) & (pos[:, 0] <= Ww - 0.5 - b)
                      & (pos[:, 1] >= -0.5 + b) & (pos[:, 1] <= Hh - 0.5 - b))
            Xm = Xa[inside].mean(axis=0) if inside.any() else Xa.mean(axis=0)
            common = Xm @ cov @ Xm.T * prob.P**2
        except np.linalg.LinAlgError:
            probe_sig = {}
    return sig * prob.P, probe_sig, common


def _local_sd_by_inverse(i, ptr, idx, blocks):
    """:func:`_kernels.local_position_sd` for one atom, by a general inverse."""
    F, me = _kernels.local_fisher(i, ptr, idx, blocks)
    try:
        return np.sqrt(np.abs(np.diag(np.linalg.inv(F))[3 * me:3 * me + 2]))
    except np.linalg.LinAlgError:
        return np.full(2, np.nan)
