"""The image model of one view: the forward model, its Gauss–Newton system
and its Fisher information.

One documented interface shared by the 2D fit (:mod:`~napari_grain3d.core.fit2d`),
the image phase of the 3D reconstruction and :mod:`~napari_grain3d.core.compare`:

- :class:`ImageModel`: a view's data, valid pixels and noise model (Poisson
  deviance for raw counts, least squares otherwise), the probe's footprint
  table, the rendered model ``b + s Σ T(r − r_j)`` and its loss.
- :func:`global_images`, :func:`gauss_newton_weights`, :class:`GaussNewtonSystem`,
  :func:`schur_preconditioner`, :func:`solve_pcg`: the Gauss–Newton normal
  equations of atoms, background and probe, solved matrix-free by
  preconditioned conjugate gradients.
- :func:`fisher_uncertainties`: the Cramér–Rao standard deviations of the
  atoms from the Fisher information of the same system, and the probe's
  through the exact Schur complement of the atoms (their sparse Fisher block
  factorised once).

Positions and the footprint table are in pixels inside; ``ImageModel.P`` is
the pixel size in Å.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from . import kernels
from .geometry import in_field
from .prepare import estimate_noise_model, high_pass
from .probe import PROBE_PARAM_KEYS, FootprintTable, footprint_table
from .simulate import render
from .types import Aberrations, ProbeParams, View

__all__ = ["ImageModel", "global_images", "gauss_newton_weights", "GaussNewtonSystem",
           "schur_preconditioner", "solve_pcg", "fisher_uncertainties", "HESSIAN_RADIUS_A"]

N_PROBE = len(PROBE_PARAM_KEYS)
PCG_RTOL = 1e-2                 # relative residual of each Gauss–Newton step's CG solve

#: The conjugate-gradient products use each footprint out to this radius (Å) only:
#: beyond it lie 0.1 % of the position derivatives' energy, so the solve's
#: curvature is as good while each product touches a third of the pixels.
#: The gradient, the loss and every accepted step use the whole footprint.
HESSIAN_RADIUS_A = 1.75


class ImageModel:
    """Data, noise model and the image model for one view, in pixel units.

    Parameters
    ----------
    view : View
        The image, its pixel size and mask.
    settings : FitSettings
        Its ``noise`` (``"poisson"``, ``"gaussian"`` or ``"auto"``),
        ``high_pass_A``, ``probe`` (whose C30 is held), ``radius_A`` and
        ``oversample`` are used.

    Attributes
    ----------
    view : View
        The view.
    s : FitSettings
        The settings.
    P : float
        The pixel size in Å.
    valid : (rows, cols) bool ndarray
        The pixels fitted.
    data : (rows, cols) ndarray
        The image (high-passed if ``settings.high_pass_A``), 0 at invalid
        pixels.
    noise : {"poisson", "gaussian"}
        The noise model (``"auto"`` resolved from the image).
    poisson : bool
        ``noise == "poisson"``: the loss is the Poisson deviance, else the
        sum of squares.
    n_valid : int
        Number of valid pixels.
    C30 : float
        The spherical aberration held fixed, Å.

    Raises
    ------
    ValueError
        For Poisson noise on a high-passed image or on negative counts.
    """

    def __init__(self, view: View, settings):
        self.view = view
        self.s = settings
        self.P = view.pixel_size
        valid = view.valid
        self.valid = valid
        image = view.image
        noise = settings.noise
        if settings.high_pass_A:
            image = high_pass(image, view.pixel_size, settings.high_pass_A, mask=view.mask)
            if noise == "poisson":
                raise ValueError("a high-pass filtered image has no counting statistics: "
                                 "use noise='gaussian' (or 'auto') with high_pass_A")
            noise = "gaussian"
        self.data = np.where(valid, image, 0.0)
        if noise == "auto":
            noise = estimate_noise_model(view.image, valid)
        self.noise = noise
        self.poisson = noise == "poisson"
        if self.poisson and view.image[valid].min() < 0:
            raise ValueError("noise='poisson' needs non-negative counts; use noise='gaussian' "
                             "for background-subtracted or filtered images.")
        self.n_valid = int(valid.sum())
        self.C30 = settings.probe.aberrations.C30
        self._cache = None

    def in_field(self, pos, border_A=None):
        """Which atoms lie in the field, ``border_A`` (default
        ``COMMON_BORDER_A``) or more inside its edge: the atoms that are
        scored, not those fitted beyond the edge from their footprint's tail.

        Parameters
        ----------
        pos : (N, 2) ndarray
            Atom positions ``(col, row)`` in pixels.
        border_A : float, optional
            How far inside (Å).

        Returns
        -------
        (N,) bool ndarray
        """
        return in_field(pos * self.P, self.P, self.data.shape,
                        COMMON_BORDER_A if border_A is None else border_A)

    # probe parameter vector ↔ ProbeParams
    def probe_vector(self, probe: ProbeParams) -> np.ndarray:
        """The probe's fitted parameters as a vector.

        Parameters
        ----------
        probe : ProbeParams
            The probe.

        Returns
        -------
        (8,) ndarray
            The Cartesian aberrations (Å) and ``source_sigma_A``, in the order
            of ``PROBE_PARAM_KEYS``.
        """
        return np.r_[probe.aberrations.to_vector(), probe.source_sigma_A]

    def probe_from(self, v) -> ProbeParams:
        """The probe of a parameter vector (the inverse of :meth:`probe_vector`).

        Parameters
        ----------
        v : (8,) array_like
            Cartesian aberrations (Å) and source size (Å, clipped at 0).

        Returns
        -------
        ProbeParams
            The settings' probe with these aberrations (C30 held) and source
            size.
        """
        return replace(self.s.probe, aberrations=Aberrations.from_vector(v[:7], self.C30),
                       source_sigma_A=float(max(v[7], 0.0)))

    def table(self, v, derivatives=False) -> FootprintTable:
        """The footprint table of a probe parameter vector (the last one cached).

        Parameters
        ----------
        v : (8,) array_like
            The probe parameters (:meth:`probe_vector`).
        derivatives : bool, optional
            Also the derivatives with respect to the probe parameters.

        Returns
        -------
        FootprintTable
            The table at this view's pixel size.
        """
        key = (tuple(np.round(v, 12)), derivatives)
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        if self._cache is not None and derivatives is False and self._cache[0][0] == key[0]:
            return self._cache[1]
        t = footprint_table(self.probe_from(v), self.P, self.s.radius_A, self.s.oversample,
                            derivatives=derivatives)
        self._cache = (key, t)
        return t

    def model(self, pos, amp, bg, table):
        """The model image ``bg + Σ amp_j T(r − pos_j)``.

        Parameters
        ----------
        pos : (N, 2) ndarray
            Atom positions ``(col, row)`` in pixels.
        amp : (N,) ndarray
            Integrated intensities.
        bg : float
            Background.
        table : FootprintTable
            The footprint.

        Returns
        -------
        (rows, cols) ndarray
            The model image.
        """
        return render(self.data.shape, pos, amp, table, bg)

    def loss(self, model, grad=False):
        """The loss of a model image over the valid pixels.

        Parameters
        ----------
        model : (rows, cols) ndarray
            The model image.
        grad : bool, optional
            Also return the gradient with respect to the model image.

        Returns
        -------
        float or tuple of (float, ndarray)
            The Poisson deviance ``2 Σ [d log(d/m) − (d − m)]`` or the sum of
            squares ``Σ (m − d)²``; with ``grad`` also its (rows, cols)
            gradient per pixel (0 at invalid pixels).
        """
        d, v = self.data, self.valid
        if self.poisson:
            m = np.maximum(model, 1e-9)
            with np.errstate(divide="ignore", invalid="ignore"):
                term = np.where(d > 0, d * np.log(d / m), 0.0) - (d - m)
            L = 2.0 * float(np.sum(term[v]))
            if grad:
                g = np.where(v, 2.0 * (1.0 - d / m), 0.0)
                # below the floor the deviance is flat; push the model up again
                g = np.where(model < 1e-9, -2.0 * d / 1e-9, g) * v
                return L, g
            return L
        r = np.where(v, model - d, 0.0)
        L = float(np.sum(r * r))
        return (L, 2.0 * r) if grad else L

    def inv_var(self, model, pos=None, amp=None):
        """Inverse noise variance per pixel (0 where masked).

        Parameters
        ----------
        model : (rows, cols) ndarray
            The model image (the Poisson variance).
        pos : (N, 2) ndarray, optional
            The atoms, counted as 3 parameters each in the Gaussian variance's
            degrees of freedom.
        amp : (N,) ndarray, optional
            Not used.

        Returns
        -------
        (rows, cols) ndarray
            ``1 / model`` for Poisson noise, else one over the residual
            variance (sum of squares over the degrees of freedom).
        """
        if self.poisson:
            return np.where(self.valid, 1.0 / np.maximum(model, 1e-6), 0.0)
        r = np.where(self.valid, model - self.data, 0.0)
        n_par = 3 * (0 if pos is None else len(pos)) + 1
        var = float(np.sum(r * r)) / max(self.n_valid - n_par, 1)
        return np.where(self.valid, 1.0 / max(var, 1e-30), 0.0)


def global_images(prob, pos, amp, table, free_probe, per_atom, Zg):
    """Image derivatives w.r.t. the global parameters: background, the free
    probe parameters and (without per-atom intensities) the scale.

    Parameters
    ----------
    prob : ImageModel
        The view.
    pos : (N, 2) ndarray
        Atom positions ``(col, row)`` in pixels.
    amp : (N,) ndarray
        Integrated intensities.
    table : FootprintTable
        The footprint, with probe derivatives if any probe parameter is free.
    free_probe : (8,) bool ndarray or None
        Which probe parameters (``PROBE_PARAM_KEYS``) are free.
    per_atom : bool
        Per-atom intensities (then there is no scale).
    Zg : (N,) ndarray
        ``Z**γ`` of each atom, the image of a unit scale.

    Returns
    -------
    (ng, rows, cols) ndarray
        The background's image (the valid pixels), one per free probe
        parameter, and the scale's.
    """
    G = [prob.valid.astype(float)]
    if free_probe is not None and free_probe.any():
        dT = table.probe_derivative_tables()
        G += list(render(prob.data.shape, pos, amp, table, T=dT[np.nonzero(free_probe)[0]]))
    if not per_atom:
        G.append(render(prob.data.shape, pos, Zg, table))
    return np.ascontiguousarray(np.array(G))


def gauss_newton_weights(prob, model):
    """Gauss–Newton (Fisher-scoring) curvature of the per-pixel loss.

    Parameters
    ----------
    prob : ImageModel
        The view (its noise model and valid pixels).
    model : (rows, cols) ndarray
        The model image.

    Returns
    -------
    (rows, cols) ndarray
        ``2 / model`` (Poisson) or 2 (least squares) on valid pixels, else 0.
    """
    if prob.poisson:
        return np.where(prob.valid, 2.0 / np.maximum(model, 1e-6), 0.0)
    return 2.0 * prob.valid


class GaussNewtonSystem:
    """The Gauss–Newton normal equations ``(JᵀWJ + λD) δ = −∇L`` at one point,
    applied matrix-free (render the perturbation, weight it, gather it back),
    so atoms are coupled to each other and to the globals; the products use
    the footprints out to ``hessian_radius_A`` (``None``: all of them, as the
    Fisher information of the uncertainties needs).

    The unknowns are ordered atoms first (``k`` per atom: column, row and,
    with per-atom intensities, amplitude), then the ``ng`` globals.

    Parameters
    ----------
    prob : ImageModel
        The view.
    pos : (N, 2) ndarray
        Atom positions ``(col, row)`` in pixels.
    amp : (N,) ndarray
        Integrated intensities.
    table : FootprintTable
        The footprint.
    G : (ng, rows, cols) ndarray
        The globals' images (:func:`global_images`).
    w : (rows, cols) ndarray
        Per-pixel curvature (:func:`gauss_newton_weights`).
    g : (rows, cols) ndarray
        The loss's gradient with respect to the model image (zero for the
        Fisher information).
    per_atom : bool
        Per-atom intensities are free (``k = 3``, else 2).
    floor_scale : float, optional
        Scale of the curvature floor given to parameters the data barely see.
    hessian_radius_A : float or None, optional
        Footprint radius (Å) of the matrix-free products; None for all of it.
    """

    def __init__(self, prob, pos, amp, table, G, w, g, per_atom, floor_scale=1.0,
                 hessian_radius_A=HESSIAN_RADIUS_A):
        self.hessian_radius_A = hessian_radius_A     # None: the whole footprint
        self.prob, self.pos, self.amp, self.table, self.G, self.w = prob, pos, amp, table, G, w
        self.k = 3 if per_atom else 2
        N, ng = len(pos), len(G)
        self.N, self.ng = N, ng
        grad_a = np.zeros((N, 3))
        H_aa = np.zeros((N, 3, 3))
        H_ga = np.zeros((N, ng, 3))
        self._full = self._patches = None
        self._H_ga_h = np.zeros((N, ng, self.k))
        if N:
            # every atom's footprint and derivatives, sampled once for this system
            self._full = kernels.footprint_patches(pos, amp, table.T, table.Tx, table.Ty,
                                                    table.oversample, table.radius, table.radius,
                                                    self.k)
            grad_a = kernels.vjp_patches(np.ascontiguousarray(g[:, :, None]), *self._full)[0]
            H_aa = kernels.patch_gram(w, *self._full)
            if ng:
                GW = np.ascontiguousarray(np.moveaxis(G * w, 0, -1))
                H_ga = kernels.vjp_patches(GW, *self._full).transpose(1, 0, 2)
                # the same coupling over the patches the products use, so that
                # the products (the Gram matrix of one Jacobian, positive
                # definite) take the globals' blocks from it and H_gg instead
                # of from two products over the whole image each
                H_ga_h = (H_ga if hessian_radius_A is None else
                          kernels.vjp_patches(GW, *self.patches()).transpose(1, 0, 2))
                self._H_ga_h = np.ascontiguousarray(H_ga_h[:, :, :self.k])
        self.Gf = G.reshape(ng, -1)
        self.grad = np.concatenate([grad_a[:, :self.k].ravel(), self.Gf @ g.ravel()])
        self.H_aa = H_aa[:, :self.k, :self.k]
        self.H_ga = H_ga[:, :, :self.k]
        self.H_gg = (self.Gf * w.ravel()) @ self.Gf.T
        self.diag = np.concatenate([np.einsum("nii->ni", self.H_aa).ravel(), np.diag(self.H_gg)])
        # Parameters the data barely see (atoms at the very edge) get a floor of
        # curvature, a step prior of ~0.5 px and ~50 % intensity; the rest a
        # negligible one (~5 px).  In loss units: deviance, or squared counts
        # scaled by the noise variance.
        # (the Fisher system passes g = 0 and weights 1/variance: unit scale)
        v = (1.0 if prob.poisson or not np.any(g)
             else max(float(np.sum((g / 2) ** 2)) / max(prob.n_valid, 1), 1e-30))
        a_typ = float(np.median(amp)) if N else 1.0
        fl_atom = np.array([8.0, 8.0, 8.0 / (0.5 * a_typ) ** 2])[:self.k] * v * floor_scale
        d_atoms = self.diag[:N * self.k].reshape(N, self.k)
        med = np.median(d_atoms, axis=0) if N else np.ones(self.k)
        weak = d_atoms < 0.2 * med
        # weak atoms are held in the joint step and moved by _weak_sweeps
        fl = np.where(weak, fl_atom * 1e6, 0.01 * fl_atom)
        self.weak = np.nonzero(weak.any(axis=1))[0]
        fl_g = 1e-9 * np.maximum(np.diag(self.H_gg), 1e-300)
        self.floor = np.concatenate([fl.ravel(), fl_g])
        self.diag = np.maximum(self.diag, self.floor)

    def patches(self):
        """Each atom's footprint and derivatives sampled once for this system.

        Returns
        -------
        F : (N, 2Rh+2, 2Rh+2, k) ndarray
            Per atom ``(−amp ∂T/∂col, −amp ∂T/∂row[, T])`` over the pixels
            within ``hessian_radius_A`` (``T`` only with per-atom intensities).
        org : (N, 2) int ndarray
            Each patch's top-left pixel ``(row, col)``.
        """
        if self._patches is None:
            R = Rh = self.table.radius
            if self.hessian_radius_A is not None:
                Rh = min(R, max(2, int(np.ceil(self.hessian_radius_A / self.prob.P))))
            F, org = self._full
            off = R - Rh                     # the central (2Rh+2)² of each patch
            self._patches = (np.ascontiguousarray(F[:, off:off + 2 * Rh + 2,
                                                    off:off + 2 * Rh + 2]), org + off)
        return self._patches

    def matvec(self, v, lam):
        """``(JᵀWJ + λD + floor) v`` for one vector (n,) or several (m, n).

        Parameters
        ----------
        v : (n,) or (m, n) ndarray
            The vector(s), ordered (atoms, globals).
        lam : float
            The damping λ.

        Returns
        -------
        ndarray
            The product, of the shape of ``v``.
        """
        V = np.atleast_2d(v)
        m = len(V)
        N, k = self.N, self.k
        va = V[:, :N * k]
        vg = V[:, N * k:]
        # only the atom–atom block needs images; the blocks with the globals
        # are the assembled H_ga and H_gg (no product over the whole image)
        oa = np.zeros((m, N * k))
        if N:
            F, org = self.patches()
            v3 = va.reshape(m, N, k)
            dpos = np.ascontiguousarray(v3[:, :, :2])
            damp = np.ascontiguousarray(v3[:, :, 2]) if k == 3 else np.zeros((m, N))
            img = kernels.jvp_patches(F, org, dpos, damp, self.prob.data.shape, kernels.N_CHUNKS)
            img *= self.w[:, :, None]
            oa = kernels.vjp_patches(img, F, org)[:, :, :k].reshape(m, -1)
        H_ga = self._H_ga_h
        oa = oa + np.einsum("ngi,mg->mni", H_ga, vg).reshape(m, -1)
        og = np.einsum("ngi,mni->mg", H_ga, va.reshape(m, N, k)) + vg @ self.H_gg
        out = np.concatenate([oa, og], axis=1) + (lam * self.diag + self.floor) * V
        return out if np.ndim(v) == 2 else out[0]

    def preconditioner(self, lam):
        """Exact inverse of the system with the atom–atom coupling dropped.

        Parameters
        ----------
        lam : float
            The damping λ.

        Returns
        -------
        callable
            ``apply(r)`` for (n,) or (m, n) vectors (:func:`schur_preconditioner`).
        """
        N, k = self.N, self.k
        dg = self.diag[:N * k].reshape(N, k)
        fa = self.floor[:N * k].reshape(N, k)
        Haa = self.H_aa + (lam * dg + fa)[:, :, None] * np.eye(k)
        Hgg = self.H_gg + np.diag(lam * self.diag[N * k:] + self.floor[N * k:])
        return schur_preconditioner(Haa, self.H_ga, Hgg)

    def solve(self, lam, maxiter=30, rtol=None):
        """The damped GN step by preconditioned conjugate gradients.

        Parameters
        ----------
        lam : float
            The damping λ.
        maxiter : int, optional
            Conjugate-gradient iterations at most.
        rtol : float, optional
            Relative residual at which to stop (default ``PCG_RTOL``).

        Returns
        -------
        (n,) ndarray
            The step δ, ordered (atoms, globals).
        """
        rtol = PCG_RTOL if rtol is None else rtol
        return solve_pcg(lambda v: self.matvec(v, lam), self.preconditioner(lam), -self.grad,
                         maxiter, rtol)

    def atom_matvec(self, va):
        """``H_aa · v`` (atoms only, no damping) for (m, N·k) vectors.

        Parameters
        ----------
        va : (m, N·k) ndarray
            The atoms' part of m vectors.

        Returns
        -------
        (m, N·k) ndarray
            The atom–atom block times ``va`` (with the curvature floor).
        """
        v = np.concatenate([va, np.zeros((len(va), self.ng))], axis=1)
        return self.matvec(v, 0.0)[:, :self.N * self.k]

    def atom_preconditioner(self):
        """Inverse of the per-atom blocks of ``H_aa`` (atom–atom coupling dropped).

        Returns
        -------
        callable
            ``apply(r)`` for (m, N·k) vectors.
        """
        k, N = self.k, self.N
        fa = self.floor[:N * k].reshape(N, k)
        eps = 1e-12 * float(self.diag.max()) + 1e-300
        inv_aa = np.linalg.inv(self.H_aa + (fa + eps)[:, :, None] * np.eye(k))
        return lambda r: np.einsum("nij,mnj->mni", inv_aa, r.reshape(len(r), N, k)).reshape(len(r), -1)


def schur_preconditioner(H_aa, H_ga, H_gg):
    """Inverse of a block system with per-atom blocks ``H_aa`` (N, k, k), dense
    globals ``H_gg`` (g, g) and their coupling ``H_ga`` (N, g, k), the
    atom–atom coupling dropped: joined exactly by the globals' Schur
    complement.

    Parameters
    ----------
    H_aa : (N, k, k) ndarray
        The per-atom blocks.
    H_ga : (N, g, k) ndarray
        The globals' coupling to each atom.
    H_gg : (g, g) ndarray
        The globals' block.

    Returns
    -------
    callable
        ``apply(r)`` for (n,) or (m, n) vectors ordered (atoms, globals).
    """
    N, k = H_aa.shape[0], H_aa.shape[-1]
    inv_aa = np.linalg.inv(H_aa) if N else np.zeros((0, k, k))
    Y = np.einsum("nij,ngj->nig", inv_aa, H_ga)            # H_aa⁻¹ H_ag, (N, k, g)
    inv_s = np.linalg.inv(H_gg - np.einsum("ngi,nih->gh", H_ga, Y))

    def apply(r):
        R2 = np.atleast_2d(r)
        ra = R2[:, :N * k].reshape(len(R2), N, k)
        xa = np.einsum("nij,mnj->mni", inv_aa, ra)
        xg = (R2[:, N * k:] - np.einsum("ngi,mni->mg", H_ga, xa)) @ inv_s.T
        xa = xa - np.einsum("nig,mg->mni", Y, xg)
        out = np.concatenate([xa.reshape(len(R2), -1), xg], axis=1)
        return out if np.ndim(r) == 2 else out[0]
    return apply


def solve_pcg(matvec, M, b, maxiter, rtol):
    """Preconditioned conjugate gradients for ``A x = b`` (A symmetric
    positive definite); ``b`` may hold several right-hand sides (m, n),
    solved in lockstep so each operator application serves all of them.

    Parameters
    ----------
    matvec : callable
        ``A`` applied to (m, n) vectors.
    M : callable
        The preconditioner (≈ ``A⁻¹``) applied to (m, n) vectors.
    b : (n,) or (m, n) ndarray
        The right-hand side(s).
    maxiter : int
        Iterations at most.
    rtol : float
        A right-hand side is done when its residual's ``M``-norm falls below
        ``rtol`` times that of ``b``.

    Returns
    -------
    ndarray
        The solution(s) ``x``, of the shape of ``b``.
    """
    B = np.atleast_2d(b)
    X = M(B)
    Rr = B - matvec(X)
    Z = M(Rr)
    Pp = Z.copy()
    rz = np.einsum("mi,mi->m", Rr, Z)
    b_norm = np.sqrt(np.maximum(np.einsum("mi,mi->m", B, M(B)), 0.0))
    for _ in range(maxiter):
        active = np.sqrt(np.abs(rz)) > rtol * b_norm
        if not active.any():
            break
        Ap = matvec(Pp)
        pAp = np.einsum("mi,mi->m", Pp, Ap)
        alpha = np.where(active, rz / np.where(pAp != 0, pAp, 1.0), 0.0)
        X += alpha[:, None] * Pp
        Rr -= alpha[:, None] * Ap
        Z = M(Rr)
        rz_new = np.einsum("mi,mi->m", Rr, Z)
        beta = np.where(active, rz_new / np.where(rz != 0, rz, 1.0), 0.0)
        Pp = Z + beta[:, None] * Pp
        rz = rz_new
    return X if np.ndim(b) == 2 else X[0]


UNCERTAINTY_RTOL = 3e-3   # CG tolerance of the Schur solves where the direct one fails
COMMON_BORDER_A = 0.5     # the common offset is that of the atoms this far inside the field


def fisher_uncertainties(prob, pos, amp, bg, pvec, with_probe, r_local_A=3.0):
    """Cramér–Rao standard deviations of the atoms, the probe and their common offset.

    Parameters
    ----------
    prob : ImageModel
        The view.
    pos, amp : ndarray
        (N, 2) atom positions ``(col, row)`` in pixels, (N,) intensities.
    bg : float
        Background.
    pvec : (8,) ndarray
        The probe parameters (:meth:`ImageModel.probe_vector`).
    with_probe : bool
        The probe parameters and background are unknowns too.
    r_local_A : float, optional
        Atoms within this distance (Å) are coupled in the per-atom Fisher blocks.

    Returns
    -------
    tuple
        ``(sigma, probe_sigma, common)``: (N, 2) sd of each atom's (x, y) in Å; the
        background's and probe parameters' sd (dict, ``{}`` with the probe known);
        the 2×2 covariance (Å²) of the field's atoms' common offset (None, probe known)."""
    table = prob.table(pvec, derivatives=True)
    pos = np.ascontiguousarray(pos, float)
    amp = np.ascontiguousarray(amp, float)
    model = prob.model(pos, amp, bg, table)
    iv = prob.inv_var(model, pos, amp)
    N = len(pos)
    # with the probe free, every pair of atoms whose footprints overlap (the
    # exact atom block, for the Schur complement); else the local ones only
    ptr, idx = (_neighbour_lists(pos, 2 * table.radius + 2, p=np.inf) if with_probe
                else _neighbour_lists(pos, r_local_A / prob.P))
    blocks = np.zeros((ptr[-1], 3, 3))
    kernels.fisher_blocks(pos, amp, table.T, table.Tx, table.Ty, table.oversample, table.radius,
                          iv, ptr, idx, blocks)
    lp, li, lb = _within(pos, ptr, idx, blocks, r_local_A / prob.P) if with_probe else (ptr, idx, blocks)
    sig = kernels.local_position_sd(lp, li, lb)
    for i in np.nonzero(np.isnan(sig[:, 0]))[0]:
        # numerically not positive definite (an atom the data barely see):
        # the general inverse, as far as it goes
        sig[i] = _local_sd_by_inverse(i, lp, li, lb)
    probe_sig, common = {}, None
    if with_probe:
        # Exact Schur complement of the atoms (coupled to each other through
        # overlapping footprints): the probe's uncertainty includes every
        # collective atom motion that mimics it (coma looks like a shift).
        G = global_images(prob, pos, amp, table, np.ones(N_PROBE, bool), True, None)
        fisher = GaussNewtonSystem(prob, pos, amp, table, G, iv, np.zeros_like(model), True,
                           floor_scale=1e-6, hessian_radius_A=None)
        rhs = fisher.H_ga.reshape(N, len(G), 3).transpose(1, 0, 2).reshape(len(G), -1)
        X = _atom_block_solve(fisher, ptr, idx, blocks, rhs)                  # (ng, 3N)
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
            inside = prob.in_field(pos)
            Xm = Xa[inside].mean(axis=0) if inside.any() else Xa.mean(axis=0)
            common = Xm @ cov @ Xm.T * prob.P**2
        except np.linalg.LinAlgError:
            probe_sig = {}
    return sig * prob.P, probe_sig, common


def _neighbour_lists(pos, r_px, p=2):
    """Each atom's neighbours (itself included, sorted) within ``r_px`` as CSR
    ``(ptr, idx)``; the distance is the Minkowski ``p``-norm (``np.inf``: along
    both axes, i.e. footprints that overlap)."""
    nbrs = cKDTree(pos).query_ball_point(pos, r_px, p=p)
    ptr = np.zeros(len(pos) + 1, np.int64)
    ptr[1:] = np.cumsum([len(n) for n in nbrs])
    idx = np.fromiter((k for n in nbrs for k in sorted(n)), np.int64, count=ptr[-1])
    return ptr, idx


def _within(pos, ptr, idx, blocks, r_px):
    """The part of neighbour lists ``(ptr, idx, blocks)`` within ``r_px``."""
    rows = np.repeat(np.arange(len(pos)), np.diff(ptr))
    keep = np.linalg.norm(pos[rows] - pos[idx], axis=1) <= r_px
    ptr_k = np.zeros_like(ptr)
    ptr_k[1:] = np.cumsum(np.bincount(rows[keep], minlength=len(pos)))
    return ptr_k, idx[keep], np.ascontiguousarray(blocks[keep])


def _atom_block_solve(fisher, ptr, idx, blocks, rhs):
    """``H_aa⁻¹ rhsᵀ`` for the Fisher system's atom block, assembled exactly
    from the footprint-overlap blocks and factorised once (sparse LU: the
    block is positive definite and sparse, and CG on it at ~10⁴ counts per
    atom did not converge in 60 iterations); by CG where it is numerically
    singular."""
    n = 3 * fisher.N
    K = (sp.bsr_matrix((blocks, idx, ptr), shape=(n, n)).tocsc()
         + sp.diags(fisher.floor[:n])).tocsc()
    try:
        lu = spla.splu(K, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options=dict(SymmetricMode=True))
        X = lu.solve(np.ascontiguousarray(rhs.T)).T
        if np.all(np.isfinite(X)):
            return X
    except RuntimeError:           # exactly singular
        pass
    return solve_pcg(fisher.atom_matvec, fisher.atom_preconditioner(), rhs, 60, UNCERTAINTY_RTOL)


def _local_sd_by_inverse(i, ptr, idx, blocks):
    """:func:`kernels.local_position_sd` for one atom, by a general inverse."""
    F, me = kernels.local_fisher(i, ptr, idx, blocks)
    try:
        return np.sqrt(np.abs(np.diag(np.linalg.inv(F))[3 * me:3 * me + 2]))
    except np.linalg.LinAlgError:
        return np.full(2, np.nan)
