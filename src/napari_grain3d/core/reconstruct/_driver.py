"""The driver: the public entry points and the order of the steps (:mod:`._steps`)."""

from __future__ import annotations

from dataclasses import replace

from ..identify import Identification
from ..progress import Progress, drive
from ..threads import blas_one_thread
from ..types import Model2D, Model3D, View
from . import _steps as steps
from ._identify import check_views
from ._settings import ReconstructSettings


def iter_reconstruct_3d(view1: View, model1: Model2D, view2: View, model2: Model2D,
                        settings: ReconstructSettings | None = None,
                        identification: Identification | None = None, **kwargs):
    """Generator form of :func:`reconstruct_3d`: yields :class:`Progress`,
    returns the :class:`Model3D`.

    Parameters
    ----------
    view1, view2 : View
        The two views (images, pixel sizes in Å, masks).
    model1, model2 : Model2D
        Their 2D models from :func:`fit_atoms_2d`.
    settings : ReconstructSettings, optional
        Nominal tilts and axis, …; ``ReconstructSettings()`` if None.
    identification : Identification, optional
        A ready identification of view 1 with view 2; found if None.
    **kwargs
        :class:`ReconstructSettings` keywords (its fields, or ``tilt1_deg``,
        ``tilt2_deg``, ``axis_deg``) that override those of `settings`.

    Yields
    ------
    Progress
        After the identification, during the position and image phases and
        the adding of atoms, and at the end.

    Returns
    -------
    Model3D
        The model, as :func:`reconstruct_3d` returns it.
    """
    idns = None if identification is None else [identification]
    return (yield from iter_reconstruct_3d_views([view1, view2], [model1, model2], settings,
                                              idns, **kwargs))


def iter_reconstruct_3d_views(views, models, settings: ReconstructSettings | None = None,
                           identifications=None, **kwargs):
    """Generator form of :func:`reconstruct_3d_views`: yields :class:`Progress`,
    returns the :class:`Model3D`.

    Parameters
    ----------
    views : sequence of View
        The views, view 1 first (it defines the frame).
    models : sequence of Model2D
        Their 2D models, in the same order.
    settings : ReconstructSettings, optional
        ``ReconstructSettings()`` if None (the tilts are then the views'
        ``tilt_deg``).
    identifications : list of Identification or None, optional
        Ready identifications of view 1 with each other view; ``None``
        (or a ``None`` entry) to find them.
    **kwargs
        :class:`ReconstructSettings` keywords (its fields, or ``tilt1_deg``,
        ``tilt2_deg``, ``axis_deg``) that override those of `settings`.

    Yields
    ------
    Progress
        After the identification, during the position and image phases and
        the adding of atoms, and at the end.

    Returns
    -------
    Model3D
        The model, as :func:`reconstruct_3d_views` returns it.
    """
    with blas_one_thread():
        return (yield from _iter_reconstruct(list(views), list(models), settings,
                                             identifications, **kwargs))


def _iter_reconstruct(views, models, settings, identifications, **kwargs):
    """The steps of :mod:`._steps` in order, over one state."""
    s = settings or ReconstructSettings()
    if kwargs:
        s = replace(s, **kwargs)
    check_views(views, models)
    run = steps.Run(list(views), list(models), s.resolved(views))
    steps.identify(run, identifications)        # it checks the views and models first
    match_min = min(idn.matched_fraction for idn in run.ident.identifications)
    yield Progress("identify", 0, float("nan"), len(run.index), 0.05,
                   f"{len(run.index)} atoms identified ({match_min:.1%} of the overlap)")
    steps.start_geometry(run)
    yield from steps.iter_positions(run)
    yield from steps.iter_pair_by_heights(run)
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
    view1, view2 : View
        The two views (images, pixel sizes in Å, masks).
    model1, model2 : Model2D
        Their 2D models from :func:`fit_atoms_2d`.
    settings : ReconstructSettings, optional
        Nominal tilts (degrees) and axis, …; ``ReconstructSettings()`` if
        None (the tilts are then the views' ``tilt_deg``).
    identification : Identification, optional
        A ready identification (e.g. corrected by hand); found by
        :func:`identify_atoms` if None.
    progress : callable, optional
        Called with each :class:`Progress` as the reconstruction runs.
    **kwargs
        :class:`ReconstructSettings` keywords (its fields, or ``tilt1_deg``,
        ``tilt2_deg``, ``axis_deg``) that override those of `settings`.

    Returns
    -------
    Model3D
        The 3D positions (Å) with their uncertainties, the refined geometry
        of both views and every parameter used.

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
    views : sequence of View
        The views, view 1 first (it defines the frame).
    models : sequence of Model2D
        Their 2D models, in the same order.
    settings : ReconstructSettings, optional
        With more than two views set ``tilts_deg`` (one per view) and
        ``axes_deg`` (one per view after the first, or one for all), or give
        each View its ``tilt_deg``; ``ReconstructSettings()`` if None.
    identifications : list of Identification or None, optional
        Ready identifications of view 1 with each other view; ``None`` (or a
        ``None`` entry) to find them with :func:`identify_atoms`.
    progress : callable, optional
        Called with each :class:`Progress` as the reconstruction runs.
    **kwargs
        :class:`ReconstructSettings` keywords (its fields, or ``tilt1_deg``,
        ``tilt2_deg``, ``axis_deg``) that override those of `settings`.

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
