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
    view, view 1 first; ``view1``, ``view2``, ``model1``, ``model2`` the first two)."""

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
    ``positions``, ``images``, ``analyze``), returns a :class:`Reconstruction`."""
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
    """Generator form of :func:`reconstruct_views`: yields :class:`Progress`
    (phases ``prepare``, ``fit2d view k``, ``identify``, ``positions``,
    ``images``, ``analyze``), returns a :class:`Reconstruction`."""
    t0 = time.perf_counter()
    images = list(images)
    K = len(images)
    if K < 2:
        raise ValueError(f"a 3D model needs at least two images, got {K}")
    pixel_sizes = list(pixel_sizes) if pixel_sizes is not None else [None] * K
    masks = list(masks) if masks is not None else [None] * K
    models = list(models) if models is not None else [None] * K
    for name, lst in (("pixel_sizes", pixel_sizes), ("masks", masks), ("models", models)):
        if len(lst) != K:
            raise ValueError(f"{K} images but {len(lst)} {name}: give one per image "
                             f"(None for the default)")
    if settings is None:
        tilts = [float(t) for t in np.atleast_1d(tilts_deg)]
        if len(tilts) != K:
            raise ValueError(f"{K} images but {len(tilts)} tilts: give one tilt per image")
        axes = [float(a) for a in np.atleast_1d(axes_deg)]
        extra = dict(tilts_deg=tuple(tilts), axes_deg=tuple(axes)) if K > 2 else {}
        settings = ReconstructSettings(tilt1_deg=tilts[0], tilt2_deg=tilts[1],
                                       axis_deg=axes[0], seed=seed, **extra)
    tilts, axes = settings.view_tilts(K), settings.view_axes(K)
    views = [_as_view(img, pixel_size if ps is None else ps, mk, tk, f"view {k}")
             for k, (img, ps, mk, tk) in enumerate(zip(images, pixel_sizes, masks, tilts), 1)]
    fs = fit_settings or FitSettings()
    fs = replace(fs, seed=seed)
    view_fs, preps = [fs] * K, []
    auto = tuple(auto_mask) if isinstance(auto_mask, (tuple, list)) else (auto_mask,) * K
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

    # the views still to fit are prepared and fitted at once, sharing the
    # cores (their progress comes out one view after the other, as if in turn)
    t = time.perf_counter()
    runs = side_by_side(prepare_and_fit(k) for k in todo)
    done = yield from relay(runs, lambda ip: (ip[1] if ip[1].phase == "prepare"
                                              else _fit_progress(todo[ip[0]], ip[1], K)))
    timings = {"prepare": sum(prep_s.values())} if prepare else {}
    for k, (v, f, record, m) in zip(todo, done or []):
        views[k - 1], view_fs[k - 1], models[k - 1] = v, f, m
        if record is not None:
            preps.append(record)
        timings[f"fit2d_view{k}"] = m.runtime_s
    if todo:
        timings["prepare_and_fit2d_wall"] = time.perf_counter() - t
    m3 = yield from relay(iter_reconstruct_3d_views(views, models, settings),
                          lambda p: replace(p, fraction=0.8 + 0.15 * np.nan_to_num(p.fraction),
                                            inner_phase=p.phase, inner_fraction=p.fraction))
    timings.update(m3.timings_s)
    t = time.perf_counter()
    report = analyze_model(m3)
    timings["analyze"] = time.perf_counter() - t
    yield Progress("analyze", 0, float("nan"), m3.n_atoms, 1.0,
                   "θ = " + ("absent" if report.theta_deg is None else f"{report.theta_deg:.2f}°"))
    return Reconstruction(views[0], views[1], models[0], models[1], m3, report,
                          timings_s=timings, runtime_s=time.perf_counter() - t0,
                          preparation=preps, views=views, models=models)


def reconstruct_views(images, pixel_size=None, tilts_deg=(0.0, 20.0), axes_deg=(0.0,), *,
                      progress=None, **kwargs) -> Reconstruction:
    """Two or more images in, the 3D structure and its grain-boundary numbers out.

    Parameters
    ----------
    images : 2D arrays (raw counts; NaN = masked) or :class:`View` s, view 1
        first (it defines the frame).
    pixel_size : Å per pixel (of every image without its own in ``pixel_sizes``).
    tilts_deg : every image's nominal sample tilt (degrees).
    axes_deg : the tilt axis of each image after the first, degrees from +x
        toward +y in image 1 (one value: the same for all).
    pixel_sizes, masks, models : optional, one per image (None: the default,
        a fit).
    progress : optional callable receiving each :class:`Progress`.
    **kwargs : as :func:`reconstruct_pair` (``seed``, ``fit_settings``,
        ``settings``, ``prepare``, ``pixel_size_from``, ``auto_mask``,
        ``background``).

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
    image1, image2 : 2D arrays (raw counts; NaN = masked) or :class:`View` s.
    pixel_size : Å per pixel of image 1 (and of image 2 unless ``pixel_size2``).
    tilt1_deg, tilt2_deg : nominal sample tilts (degrees).
    axis_deg : tilt axis, degrees from +x toward +y in image 1.
    pixel_size2, mask1, mask2, seed : see the CLI (``grain3d reconstruct``).
    fit_settings : :class:`FitSettings` for both 2D fits.
    settings : :class:`ReconstructSettings` (overrides the tilts and axis).
    model1, model2 : ready 2D models (e.g. edited by hand) instead of fitting.
    prepare : decide from each image, before its fit, what the defaults of
        ``grain3d`` decide (:func:`~napari_grain3d.core.preparation.prepare_view`):
    pixel_size_from : ``"lattice"`` (default: the pixel size measured on
        graphene's lattice where the given one is > 2 % off) or ``"given"``.
    auto_mask : add the suggested contamination mask to each view's mask (a
        bool, or one per view).
    background : ``"auto"``, ``"none"`` or a high-pass width (Å).
    progress : optional callable receiving each :class:`Progress`.

    Returns
    -------
    Reconstruction
        ``.model`` (the :class:`Model3D`), ``.report`` (θ, α, σz, Δz), both
        2D models and views.
    """
    return drive(iter_reconstruct_pair(image1, image2, pixel_size, tilt1_deg, tilt2_deg,
                                        axis_deg, **kwargs), progress)


def report_dict(rec: Reconstruction) -> dict:
    """The numbers of ``report.json`` (plain JSON types)."""
    m, rep = rec.model, rec.report
    idn = m.params.get("identification", {})
    g1, g2 = m.geometry1, m.geometry2
    return {
        "theta_deg": rep.theta_deg,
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
        "tilt_gauge": m.params.get("tilt_gauge"),
        "sample_slope": m.params.get("sample_slope"),
        "added_atoms": m.params.get("added_atoms"),
        "residuals": m.residuals,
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
                   "geometry": g.to_dict(), "residuals": m.residuals.get(f"view{k}"),
                   "probe": p.to_dict(), "background": b, "scale": s}
                  for k, (v, mm, g, p, b, s) in enumerate(zip(
                      rec.views, rec.models, m.geometries, m.probes, m.backgrounds, m.scales),
                      1)],
        "params": {"reconstruct": {k: v for k, v in m.params.items() if k != "identification"},
                   **{f"fit2d_view{k}": mm.params for k, mm in enumerate(rec.models, 1)}},
    }
