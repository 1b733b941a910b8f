"""Which atoms of the 2D models are the same atom: view 1 identified with each
other view, with the tolerances the reconstruction uses."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..identify import EDGE_A, eligible_atoms, identify_atoms
from ..network import Network, bond_network
from ..types import Model2D, View
from ._settings import ReconstructionError, ReconstructSettings


def check_views(views, models):
    if len(views) != len(models):
        raise TypeError(f"{len(views)} views but {len(models)} 2D models: give one model "
                        f"per view")
    if len(views) < 2:
        raise ReconstructionError(f"a 3D model needs at least two views, got {len(views)}")
    for k, (v, m) in enumerate(zip(views, models), 1):
        if not isinstance(v, View):
            raise TypeError(f"view{k} must be a napari_grain3d View")
        if not isinstance(m, Model2D):
            raise TypeError(f"model{k} must be the Model2D fitted to view {k}")
        if tuple(m.image_shape) != tuple(v.shape) or not np.isclose(m.pixel_size,
                                                                    v.pixel_size):
            raise ReconstructionError(
                f"model{k} was fitted to a {m.image_shape} image at {m.pixel_size} Å/px, "
                f"but view{k} is {v.shape} at {v.pixel_size} Å/px: pass the view the model "
                f"was fitted to")


@dataclass
class ViewsIdentified:
    """View 1 identified with every other view.

    Parameters
    ----------
    identifications : list of Identification
        View 1 with view k, for k = 2 … K.
    eligible : list of (N_k,) bool ndarray
        Per view, the atoms that may be in the model (far enough inside the
        field and from masked pixels).
    networks : list of Network
        The bond network of each view's atoms.
    tolerance_A : float
        How far a mapped bond was allowed to miss its partner (Å).
    edge_A : float
        The margin to a field's edge or a masked pixel (Å).
    warnings : list of str, optional
        The identifications' warnings (prefixed by the view for K > 2).
    """

    identifications: list
    eligible: list
    networks: list
    tolerance_A: float
    edge_A: float
    warnings: list = field(default_factory=list)


def identify_views(views, models, settings: ReconstructSettings | None = None,
                   identifications=None) -> ViewsIdentified:
    """Identify view 1's atoms with those of each other view.

    The tolerance grows with the 2D fits' noise (six times the median position
    uncertainty, 0.45–1 Å, unless ``settings.identify_tol_A``) and with it the
    margin to the field's edge (``settings.edge_A``), as in
    :func:`reconstruct_3d_views`, which calls this first.

    Parameters
    ----------
    views : sequence of View, view 1 first.
    models : sequence of Model2D, one per view.
    settings : ReconstructSettings (tilts, axes, tolerances); default settings
        if not given (the tilts are then the views' ``tilt_deg``).
    identifications : optional list of K − 1 Identification (view 1 with view
        k) to use as they are; ``None`` entries are found.

    Returns
    -------
    ViewsIdentified

    Raises
    ------
    IdentificationError
        If a pair of views cannot be registered (see :func:`identify_atoms`).
    """
    views, models = list(views), list(models)
    check_views(views, models)
    s = (settings or ReconstructSettings()).resolved(views)
    K = len(views)
    tilts, axes = s.view_tilts(K), s.view_axes(K)
    # a mapped bond's end moves by the noise of four coordinates
    sig = float(np.nanmedian(np.concatenate([m.uncertainties.ravel() for m in models])))
    sig = sig if np.isfinite(sig) else 0.05
    tol = s.identify_tol_A or float(np.clip(6 * sig, 0.45, 1.0))
    # atoms cut by a field's edge are the first a noisy fit invents or misplaces:
    # the margin grows with the noise as the identification's tolerance does,
    # 0.5 Å up to a tolerance of 0.6 Å (the paper's dose: 2D recall 0.5 Å inside
    # ≥ 99.8 %; a third of it, tolerance 0.5-0.58 Å: ≥ 99.45 % on the LCBOP pairs,
    # and a margin growing from 0.45 Å cost 3-5 % of the 3D recall there, with
    # the 3D ratios the same at either margin), 1.5 Å from 0.9 Å up (a ninth of
    # that dose, tolerance 0.91 Å: atoms 0.5-1.34 Å inside made phase 1
    # inconsistent, reduced χ² 4.7-5.1)
    edge = s.edge_A if s.edge_A is not None else float(
        np.interp(tol, [0.6, 0.9], [EDGE_A, 1.5]))
    els = [eligible_atoms(m.positions, v.pixel_size, v.shape, v.valid, edge)
           for v, m in zip(views, models)]
    nets: list[Network] = [bond_network(m.positions) for m in models]
    idns = list(identifications) if identifications is not None else [None] * (K - 1)
    if len(idns) != K - 1:
        raise TypeError(f"{K} views need {K - 1} identifications (view 1 with each other "
                        f"view), got {len(idns)}")
    for k in range(2, K + 1):
        if idns[k - 2] is None:
            idns[k - 2] = identify_atoms(
                models[0].positions, models[k - 1].positions, tilts[0], tilts[k - 1],
                axes[k - 2], nets[0], nets[k - 1], els[0], els[k - 1], tol_A=tol,
                seed=s.seed, drift_A=max(1.0, 5 * np.sqrt(2) * sig),
                fields=[(v.shape, v.pixel_size, v.valid) for v in (views[0], views[k - 1])],
                max_rotation_deg=s.max_rotation_deg, max_mismatch=s.max_mismatch)
    warnings = []
    for k, idn in enumerate(idns, 2):
        warnings += idn.warnings if K == 2 else [f"view {k}: {w}" for w in idn.warnings]
    return ViewsIdentified(idns, els, nets, tol, edge, warnings)


__all__ = ["ViewsIdentified", "identify_views"]
