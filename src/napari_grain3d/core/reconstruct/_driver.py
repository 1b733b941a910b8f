"""The driver: the public entry points and the order of the steps (:mod:`._steps`)."""

from __future__ import annotations

from dataclasses import replace

from ..identify import Identification
from ..progress import Progress, drive
from ..threads import blas_one_thread
from ..types import Model2D, Model3D, View
from . import _steps as steps
from ._settings import ReconstructSettings


def iter_reconstruct_3d(view1: View, model1: Model2D, view2: View, model2: Model2D,
                        settings: ReconstructSettings | None = None,
                        identification: Identification | None = None, **kwargs):
    """Generator form of :func:`reconstruct_3d`: yields :class:`Progress`,
    returns the :class:`Model3D`."""
    idns = None if identification is None else [identification]
    return (yield from iter_reconstruct_3d_views([view1, view2], [model1, model2], settings,
                                              idns, **kwargs))


def iter_reconstruct_3d_views(views, models, settings: ReconstructSettings | None = None,
                           identifications=None, **kwargs):
    """Generator form of :func:`reconstruct_3d_views`: yields :class:`Progress`,
    returns the :class:`Model3D`."""
    with blas_one_thread():
        return (yield from _iter_reconstruct(list(views), list(models), settings,
                                             identifications, **kwargs))


def _iter_reconstruct(views, models, settings, identifications, **kwargs):
    """The steps of :mod:`._steps` in order, over one state."""
    s = settings or ReconstructSettings()
    if kwargs:
        s = replace(s, **kwargs)
    run = steps.Run(list(views), list(models), s)
    steps.identify(run, identifications)        # it checks the views and models first
    match_min = min(idn.matched_fraction for idn in run.ident.identifications)
    yield Progress("identify", 0, float("nan"), len(run.index), 0.05,
                   f"{len(run.index)} atoms identified ({match_min:.1%} of the overlap)")
    steps.start_geometry(run)
    yield from steps.iter_positions(run)
    yield from steps.iter_images(run)
    yield from steps.iter_add_atoms(run)
    steps.settle_changes(run)
    steps.uncertainties_and_residuals(run)
    slope = steps.check_geometry(run)
    steps.collect_params(run, slope)
    model = steps.model_3d(run)
    yield Progress("done", 0, float(run.trace2.sigma[-1] if run.trace2.sigma else run.chi2_1),
                   len(run.r), 1.0, f"3D model of {len(run.r)} atoms")
    return model


def reconstruct_3d(view1: View, model1: Model2D, view2: View, model2: Model2D,
                   settings: ReconstructSettings | None = None,
                   identification: Identification | None = None, progress=None,
                   **kwargs) -> Model3D:
    """Reconstruct the 3D atom positions from two views and their 2D models.

    Parameters
    ----------
    view1, view2 : the two :class:`View` s (images, pixel sizes, masks).
    model1, model2 : their :class:`Model2D` from :func:`fit_atoms_2d`.
    settings : :class:`ReconstructSettings` (nominal tilts and axis, …);
        keyword arguments override its fields.
    identification : a ready :class:`Identification` (e.g. corrected by hand);
        found by :func:`identify_atoms` if not given.
    progress : optional callable receiving each :class:`Progress`.

    Returns
    -------
    Model3D

    Examples
    --------
    >>> m3 = reconstruct_3d(v1, fit_atoms_2d(v1), v2, fit_atoms_2d(v2),
    ...                     tilt1_deg=0, tilt2_deg=20, axis_deg=90)   # doctest: +SKIP
    """
    return drive(iter_reconstruct_3d(view1, model1, view2, model2, settings,
                                      identification, **kwargs), progress)


def reconstruct_3d_views(views, models, settings: ReconstructSettings | None = None,
                      identifications=None, progress=None, **kwargs) -> Model3D:
    """Reconstruct the 3D atom positions from two or more views and their 2D models.

    Parameters
    ----------
    views : the :class:`View` s, view 1 first (it defines the frame).
    models : their :class:`Model2D` s, in the same order.
    settings : :class:`ReconstructSettings`; with more than two views set
        ``tilts_deg`` (one per view) and ``axes_deg`` (one per view after the
        first, or one for all).  Keyword arguments override its fields.
    identifications : optional ready :class:`Identification` of view 1 with
        each other view (found by :func:`identify_atoms` if not given).
    progress : optional callable receiving each :class:`Progress`.

    Returns
    -------
    Model3D
        ``indices`` (N, K) and ``geometries`` give every view; an atom is in
        the model when view 1 and at least one other view have it.

    Examples
    --------
    >>> m3 = reconstruct_3d_views([v1, v2, v3], [m1, m2, m3], tilts_deg=(0, 20, -15),
    ...                        axes_deg=(80, 70))                  # doctest: +SKIP
    """
    return drive(iter_reconstruct_3d_views(views, models, settings, identifications, **kwargs),
                 progress)
