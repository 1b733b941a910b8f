"""The whole method in one call: two (or more) images → 2D models → identified
atoms → 3D model → grain-boundary report.  The CLI, the demo and batch scripts
use this; each stage is also available on its own."""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from .analysis import BoundaryReport, analyze_model
from .fit2d import FitSettings, iter_fit_atoms_2d
from .progress import Progress, drive, relay
from .threads import side_by_side
from .identify import Identification
from .preparation import prepare_view
from .reconstruct import ReconstructSettings, iter_reconstruct_3d_views
from .types import Model2D, Model3D, View

__all__ = ["Reconstruction", "reconstruct_pair", "iter_reconstruct_pair", "reconstruct_views",
           "iter_reconstruct_views", "report_dict"]


@dataclass
class Reconstruction:
    """Everything one reconstruction produced (``views``/``models`` hold every
    view, view 1 first; ``view1``, ``view2``, ``model1``, ``model2`` the first two).

    Parameters
    ----------
    view1, view2 : View
        The first two views, as fitted (after their preparation).
    model1, model2 : Model2D
        Their 2D models.
    model : Model3D
        The 3D model.
    report : BoundaryReport
        The grain-boundary analysis of ``model`` (θ, α, σz, Δz).
    identification : Identification or None, optional
        The identification of the atoms between views 1 and 2.
    timings_s : dict, optional
        Wall time of each stage in seconds.
    runtime_s : float, optional
        Total wall time in seconds.
    preparation : list of dict, optional
        Per prepared view, the record of
        :func:`~napari_grain3d.core.preparation.prepare_view`.
    views : list of View, optional
        Every view, view 1 first (default ``[view1, view2]``).
    models : list of Model2D, optional
        Every view's 2D model (default ``[model1, model2]``).
    """

    view1: View
    view2: View
    model1: Model2D
    model2: Model2D
    model: Model3D
    report: BoundaryReport
    identification: Identification | None = None
    timings_s: dict = field(default_factory=dict)
    runtime_s: float = 0.0
    preparation: list = field(default_factory=list)   # per view, see prepare_view
    views: list = field(default_factory=list)
    models: list = field(default_factory=list)

    def __post_init__(self):
        if not self.views:
            self.views = [self.view1, self.view2]
        if not self.models:
            self.models = [self.model1, self.model2]


def _as_view(image, pixel_size, mask, tilt, name):
    if isinstance(image, View):
        return image
    if pixel_size is None:
        raise ValueError(f"{name}: the pixel size is missing; give it in Å per pixel "
                         f"(e.g. field of view / number of pixels)")
    return View(np.asarray(image), pixel_size, mask=mask, tilt_deg=tilt, name=name)


def _fit_progress(k, p, n_views=2):
    """A view's fit progress as a stage of the pipeline (the fits take 80 %)."""
    return replace(p, phase=f"fit2d view {k}", message=f"view {k}: {p.message}",
                   inner_phase=p.phase, inner_fraction=p.fraction,
                   fraction=(k - 1 + np.nan_to_num(p.fraction)) * 0.8 / n_views)


def iter_reconstruct_pair(image1, image2, pixel_size=None, tilt1_deg=0.0, tilt2_deg=20.0,
                          axis_deg=0.0, *, pixel_size2=None, mask1=None, mask2=None,
                          model1: Model2D | None = None, model2: Model2D | None = None,
                          **kwargs):
    """Generator form of :func:`reconstruct_pair`: yields :class:`Progress`
    (phases ``prepare``, ``fit2d view 1``, ``fit2d view 2``, ``identify``,
    ``positions``, ``images``, ``analyze``), returns a :class:`Reconstruction`.

    Parameters
    ----------
    image1, image2 : 2D ndarray or View
        The two images (raw counts; NaN = masked) or views.
    pixel_size : float, optional
        Å per pixel of image 1 (and of image 2 unless ``pixel_size2``);
        needed unless the images are views.
    tilt1_deg, tilt2_deg : float, optional
        Nominal sample tilts in degrees.
    axis_deg : float, optional
        Tilt axis, degrees from +x toward +y in image 1.
    pixel_size2 : float, optional
        Å per pixel of image 2.
    mask1, mask2 : 2D bool ndarray, optional
        Masks of the two images (true = excluded).
    model1, model2 : Model2D, optional
        Ready 2D models (e.g. edited by hand) instead of fitting.
    **kwargs
        Passed to :func:`iter_reconstruct_views`: ``seed``,
        ``fit_settings``, ``settings``, ``prepare``, ``pixel_size_from``,
        ``auto_mask``, ``background`` (see :func:`reconstruct_pair`).

    Yields
    ------
    Progress
        Progress of the current stage.

    Returns
    -------
    Reconstruction
        As :func:`reconstruct_pair`.
    """
    return (yield from iter_reconstruct_views(
        [image1, image2], pixel_size, [tilt1_deg, tilt2_deg], [axis_deg],
        pixel_sizes=[None, pixel_size2], masks=[mask1, mask2], models=[model1, model2],
        **kwargs))


def iter_reconstruct_views(images, pixel_size=None, tilts_deg=(0.0, 20.0), axes_deg=(0.0,),
                           *, pixel_sizes=None, masks=None, models=None, seed=0,
                           fit_settings: FitSettings | None = None,
                           settings: ReconstructSettings | None = None,
                           prepare: bool = True, pixel_size_from: str = "lattice",
                           auto_mask=True, background="auto"):
    """Generator form of :func:`reconstruct_views`.

    Parameters
    ----------
    images, pixel_size, tilts_deg, axes_deg, pixel_sizes, masks, models, seed, \
fit_settings, settings, prepare, pixel_size_from, auto_mask, background
        As :func:`reconstruct_views`.

    Yields
    ------
    Progress
        Phases ``prepare``, ``fit2d view k``, ``identify``, ``positions``,
        ``images``, ``analyze``.

    Returns
    -------
    Reconstruction
    """
    t0 = time.perf_counter()
    images = list(images)
    K = len(images)
    if K < 2:
        raise ValueError(f"a 3D model needs at least two images, got {K}")
    pixel_sizes, masks, models = (_one_per_image(K, lst, name) for lst, name in (
        (pixel_sizes, "pixel_sizes"), (masks, "masks"), (models, "models")))
    settings = _with_tilts(settings, tilts_deg, axes_deg, K, seed)
    tilts = settings.view_tilts(K)
    views = [_as_view(img, pixel_size if ps is None else ps, mk, tk, f"view {k}")
             for k, (img, ps, mk, tk) in enumerate(zip(images, pixel_sizes, masks, tilts), 1)]
    fs = replace(fit_settings or FitSettings(), seed=seed)
    auto = tuple(auto_mask) if isinstance(auto_mask, (tuple, list)) else (auto_mask,) * K
    preps, timings = yield from _iter_prepare_and_fit(
        views, models, fs, settings.view_axes(K), prepare, pixel_size_from, auto, background)
    m3 = yield from relay(iter_reconstruct_3d_views(views, models, settings),
                          lambda p: replace(p, fraction=0.8 + 0.15 * np.nan_to_num(p.fraction),
                                            inner_phase=p.phase, inner_fraction=p.fraction))
    timings.update(m3.timings_s.to_dict())
    t = time.perf_counter()
    report = analyze_model(m3)
    timings["analyze"] = time.perf_counter() - t
    yield Progress("analyze", 0, float("nan"), m3.n_atoms, 1.0,
                   "θ = " + ("absent" if report.theta_deg is None else f"{report.theta_deg:.2f}°"))
    return Reconstruction(views[0], views[1], models[0], models[1], m3, report,
                          timings_s=timings, runtime_s=time.perf_counter() - t0,
                          preparation=preps, views=views, models=models)


def _one_per_image(K, lst, name):
    """``lst`` as a list of one entry per image (None entries: the default)."""
    out = list(lst) if lst is not None else [None] * K
    if len(out) != K:
        raise ValueError(f"{K} images but {len(out)} {name}: give one per image "
                         f"(None for the default)")
    return out


def _with_tilts(settings, tilts_deg, axes_deg, K, seed):
    """The reconstruction's settings with every image's tilt: ``settings``'
    own, else ``tilts_deg`` (one per image) and ``axes_deg``."""
    if settings is not None and settings.tilts_deg is not None:
        return settings
    tilts = [float(t) for t in np.atleast_1d(tilts_deg)]
    if len(tilts) != K:
        raise ValueError(f"{K} images but {len(tilts)} tilts: give one tilt per image")
    if settings is not None:
        return replace(settings, tilts_deg=tuple(tilts))
    return ReconstructSettings(tilts_deg=tuple(tilts), axes_deg=tuple(
        float(a) for a in np.atleast_1d(axes_deg)), seed=seed)


def _iter_prepare_and_fit(views, models, fs, axes, prepare, pixel_size_from, auto, background):
    """Prepare and fit every view without a ready model (in place in ``views``
    and ``models``), at once, sharing the cores; returns (preparation records,
    timings)."""
    K = len(views)
    todo = [k for k in range(1, K + 1) if models[k - 1] is None]   # a ready model keeps its view
    prep_s = {}

    def prepare_and_fit(k):
        v, f, record = views[k - 1], fs, None
        if prepare:
            t = time.perf_counter()
            # the view's foreshortening is about its own axis (view 1: view 2's)
            prep = prepare_view(v, fs, axis_deg=axes[max(k - 2, 0)],
                                pixel_size_from=pixel_size_from,
                                mask="auto" if auto[k - 1] else "none", background=background)
            prep_s[k] = time.perf_counter() - t
            v, f, record = prep.view, prep.settings, dict(view=k, **prep.record)
            for msg in prep.messages:
                yield Progress("prepare", 0, float("nan"), 0, 0.0, msg)
        m = yield from iter_fit_atoms_2d(v, f)
        return v, f, record, m

    # their progress comes out one view after the other, as if in turn
    t = time.perf_counter()
    runs = side_by_side(prepare_and_fit(k) for k in todo)
    done = yield from relay(runs, lambda ip: (ip[1] if ip[1].phase == "prepare"
                                              else _fit_progress(todo[ip[0]], ip[1], K)))
    timings = {"prepare": sum(prep_s.values())} if prepare else {}
    preps = []
    for k, (v, f, record, m) in zip(todo, done or []):
        views[k - 1], models[k - 1] = v, m
        if record is not None:
            preps.append(record)
        timings[f"fit2d_view{k}"] = m.runtime_s
    if todo:
        timings["prepare_and_fit2d_wall"] = time.perf_counter() - t
    return preps, timings


def reconstruct_views(images, pixel_size=None, tilts_deg=(0.0, 20.0), axes_deg=(0.0,), *,
                      progress=None, **kwargs) -> Reconstruction:
    """Two or more images in, the 3D structure and its grain-boundary numbers out.

    Parameters
    ----------
    images : sequence of 2D ndarray or View
        Two or more images (raw counts; NaN = masked) or views, view 1 first
        (it defines the frame).
    pixel_size : float, optional
        Å per pixel (of every image without its own in ``pixel_sizes``).
    tilts_deg : sequence of float, optional
        Every image's nominal sample tilt (degrees).
    axes_deg : float or sequence of float, optional
        The tilt axis of each image after the first, degrees from +x toward
        +y in image 1 (one value: the same for all).
    progress : callable, optional
        Receives each :class:`Progress`.
    **kwargs
        Passed to :func:`iter_reconstruct_views`:

        pixel_sizes : sequence of float or None, optional
            One per image (None: ``pixel_size``).
        masks : sequence of 2D bool ndarray or None, optional
            One per image (true = excluded; None: no mask).
        models : sequence of Model2D or None, optional
            Ready 2D models, one per image (None: a fit).
        seed : int, optional
            Seed of the fits and the reconstruction (default 0).
        fit_settings : FitSettings, optional
            Settings of every 2D fit (default ``FitSettings()``).
        settings : ReconstructSettings, optional
            Settings of the 3D reconstruction; they override the tilts and axes.
        prepare : bool, optional
            Decide from each image, before its fit, what the defaults of
            ``grain3d`` decide (pixel size on the lattice, contamination mask,
            background and noise model;
            :func:`~napari_grain3d.core.preparation.prepare_view`); default True.
        pixel_size_from : {"lattice", "given"}, optional
            ``"lattice"`` (default): the pixel size measured on graphene's
            lattice where the given one is more than 2 % off; ``"given"`` keeps
            the given one.
        auto_mask : bool or sequence of bool, optional
            Add the suggested contamination mask to each view's mask (one
            value, or one per view); default True.
        background : {"auto", "none"} or float, optional
            ``"auto"`` (default), ``"none"`` or a high-pass width in Å.

    Returns
    -------
    Reconstruction
        ``.views`` and ``.models`` hold every view; ``.model.indices`` (N, K)
        says which 2D atom of each view each 3D atom is.
    """
    return drive(iter_reconstruct_views(images, pixel_size, tilts_deg, axes_deg, **kwargs),
                 progress)


def reconstruct_pair(image1, image2, pixel_size=None, tilt1_deg=0.0, tilt2_deg=20.0,
                     axis_deg=0.0, *, progress=None, **kwargs) -> Reconstruction:
    """Two images in, the 3D structure and its grain-boundary numbers out.

    Parameters
    ----------
    image1, image2 : 2D ndarray or View
        The two images (raw counts; NaN = masked) or views.
    pixel_size : float, optional
        Å per pixel of image 1 (and of image 2 unless ``pixel_size2``).
    tilt1_deg, tilt2_deg : float, optional
        Nominal sample tilts (degrees).
    axis_deg : float, optional
        Tilt axis, degrees from +x toward +y in image 1.
    progress : callable, optional
        Receives each :class:`Progress`.
    **kwargs
        Passed to :func:`iter_reconstruct_pair`:

        pixel_size2 : float, optional
            Å per pixel of image 2.
        mask1, mask2 : 2D bool ndarray, optional
            Masks of the two images (true = excluded).
        model1, model2 : Model2D, optional
            Ready 2D models (e.g. edited by hand) instead of fitting.
        seed, fit_settings, settings, prepare, pixel_size_from, auto_mask, background
            As :func:`reconstruct_views`.

    Returns
    -------
    Reconstruction
        ``.model`` (the :class:`Model3D`), ``.report`` (θ, α, σz, Δz), both
        2D models and views.
    """
    return drive(iter_reconstruct_pair(image1, image2, pixel_size, tilt1_deg, tilt2_deg,
                                        axis_deg, **kwargs), progress)


def report_dict(rec: Reconstruction) -> dict:
    """The numbers of ``report.json``.

    Parameters
    ----------
    rec : Reconstruction
        The reconstruction.

    Returns
    -------
    dict
        The boundary's numbers, the geometry, per-view summaries, timings,
        warnings, traces and parameters (the writers pass it through
        :func:`~napari_grain3d.core.io.jsonable`).
    """
    m, rep = rec.model, rec.report
    idn = m.params.get("identification", {})
    g1, g2 = m.geometry1, m.geometry2
    return {
        "theta_deg": rep.theta_deg,
        # what was looked for and missing when there is no θ (None with a boundary)
        "no_boundary_because": rep.params.get("no_boundary_because"),
        "kink_angle_deg": rep.kink_angle_deg,
        "kink_angle_sd_deg": rep.kink_angle_sd_deg,
        "theta_sd_deg": rep.theta_sd_deg,
        "delta_z_A": rep.delta_z_A,
        "delta_z_sd_A": rep.delta_z_sd_A,
        "sigma_z_A": rep.sigma_z_A,
        "sigma_z_sd_A": rep.sigma_z_sd_A,
        "sigma_z_corrected_A": rep.sigma_z_corrected_A,
        "n_atoms": m.n_atoms,
        "matched_fraction": idn.get("matched_fraction"),
        "tilt1_deg": g1.tilt_deg,
        "tilt2_deg": g2.tilt_deg,
        "tilt_axis_deg": g2.axis_deg,
        "view2_rotation_deg": g2.rotation_deg,
        "view2_scale": g2.scale,
        "view2_shift_A": list(g2.shift_A),
        "median_sigma_z_A": float(np.median(m.uncertainties[:, 2])),
        "median_sigma_xy_A": float(np.median(m.uncertainties[:, :2])),
        "tilt_gauge": m.params.get("tilt_gauge"),
        "sample_slope": m.params.get("sample_slope"),
        "added_atoms": m.params.get("added_atoms"),
        "residuals": m.residuals.to_dict(),
        "runtime_s": rec.runtime_s,
        "timings_s": rec.timings_s,
        "warnings": list(m.warnings),
        "analysis": rep.to_dict(),
        "identification": idn,
        "preparation": list(rec.preparation),
        "traces": {"phase1_positions": m.trace1.to_dict(), "phase2_images": m.trace2.to_dict()},
        "changed_atoms": m.params.get("changed_atoms") or [],
        "views": [{"view": k, "pixel_size_A": v.pixel_size, "shape": list(v.shape),
                   "n_masked_pixels": int((~v.valid).sum()), "n_atoms_2d": mm.n_atoms,
                   "n_atoms_in_model": int(np.sum(m.indices[:, k - 1] >= 0)),
                   "geometry": g.to_dict(), "residuals": m.residuals.view(k).to_dict(),
                   "probe": p.to_dict(), "background": b, "scale": s,
                   "dose": mm.params.get("dose")}
                  for k, (v, mm, g, p, b, s) in enumerate(zip(
                      rec.views, rec.models, m.geometries, m.probes, m.backgrounds, m.scales),
                      1)],
        "params": {"reconstruct": {k: v for k, v in m.params.items() if k != "identification"},
                   **{f"fit2d_view{k}": mm.params for k, mm in enumerate(rec.models, 1)}},
    }
