"""The driver: identification, phase 1, phase 2, uncertainties and the Model3D."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from .._threads import blas_one_thread
from ..progress import Progress, drive, relay
from ..geometry import mean_slope
from ..identify import EDGE_A, Identification, eligible_atoms, identify_atoms
from ..network import bond_network
from ..types import FitTrace, Model2D, Model3D, View
from ._phase1 import (GaugeTerms, _Geometry, _gauge_rows, _iter_phase1, _phase1_residual,
                      _solve_atoms, bond_check, geometry_covariance)
from ._add_atoms import propose_atoms
from ._phase2 import _ImageView, _iter_phase2, _laplacian
from ._settings import N_GEOM, ReconstructionError, ReconstructSettings


def _check_views(view1, model1, view2, model2):
    for k, (v, m) in enumerate(((view1, model1), (view2, model2)), 1):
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


def iter_reconstruct_3d(view1: View, model1: Model2D, view2: View, model2: Model2D,
                        settings: ReconstructSettings | None = None,
                        identification: Identification | None = None, **kwargs):
    """Generator form of :func:`reconstruct_3d`: yields :class:`Progress`,
    returns the :class:`Model3D`."""
    with blas_one_thread():
        return (yield from _iter_reconstruct(view1, model1, view2, model2, settings,
                                             identification, **kwargs))


def _iter_reconstruct(view1, model1, view2, model2, settings, identification, **kwargs):
    s = settings or ReconstructSettings()
    if kwargs:
        s = replace(s, **kwargs)
    _check_views(view1, model1, view2, model2)
    t0 = time.perf_counter()
    timings = {}
    warnings = []

    # identification
    # a mapped bond's end moves by the noise of four coordinates
    sig = float(np.nanmedian(np.r_[model1.uncertainties.ravel(),
                                   model2.uncertainties.ravel()]))
    sig = sig if np.isfinite(sig) else 0.05
    tol = s.identify_tol_A or float(np.clip(6 * sig, 0.45, 1.0))
    # atoms cut by a field's edge are the first a noisy fit invents or misplaces:
    # the margin grows with the noise as the identification's tolerance does,
    # from 0.5 Å where the tolerance is at its floor (the paper's dose: 2D recall
    # 0.5 Å inside ≥ 99.8 %) to 1.5 Å from 0.9 Å up (a ninth of that dose, tolerance
    # 0.91 Å: atoms 0.5-1.34 Å inside made phase 1 inconsistent, reduced χ² 4.7-5.1)
    edge = s.edge_A if s.edge_A is not None else float(
        np.interp(tol, [0.45, 0.9], [EDGE_A, 1.5]))
    el1 = eligible_atoms(model1.positions, view1.pixel_size, view1.shape, view1.valid, edge)
    el2 = eligible_atoms(model2.positions, view2.pixel_size, view2.shape, view2.valid, edge)
    net1 = bond_network(model1.positions)
    if identification is None:
        net2 = bond_network(model2.positions)
        identification = identify_atoms(
            model1.positions, model2.positions, s.tilt1_deg, s.tilt2_deg, s.axis_deg,
            net1, net2, el1, el2, tol_A=tol, seed=s.seed,
            drift_A=max(1.0, 5 * np.sqrt(2) * sig),
            fields=[(v.shape, v.pixel_size) for v in (view1, view2)])
    idn = identification
    warnings += idn.warnings
    if idn.matched_fraction < s.min_matched_fraction:
        raise ReconstructionError(
            f"identification failed: only {idn.matched_fraction:.0%} of the atoms in the "
            f"overlap of the two views were identified (at least "
            f"{s.min_matched_fraction:.0%} needed). Check the tilts and axis, the masks, and "
            f"that the 2D models are clean (spurious atoms break the bond network).")
    pairs = idn.pairs[el1[idn.pairs[:, 0]] & el2[idn.pairs[:, 1]]]
    if len(pairs) < s.min_pairs:
        raise ReconstructionError(
            f"only {len(pairs)} atoms are identified in both views (at least {s.min_pairs} "
            f"needed): do the views show the same area, and are the nominal tilts and axis "
            f"right?")
    timings["identify"] = time.perf_counter() - t0
    yield Progress("identify", 0, float("nan"), len(pairs), 0.05,
                   f"{len(pairs)} atoms identified ({idn.matched_fraction:.1%} of the overlap)")

    i1, i2 = pairs[:, 0], pairs[:, 1]
    obs = (model1.positions[i1], model2.positions[i2])
    w = []
    for m, i in ((model1, i1), (model2, i2)):
        sig = np.asarray(m.uncertainties, float)[i]
        sig = np.where(np.isfinite(sig), np.maximum(sig, 0.005), 1.0)
        w.append(1.0 / sig**2)
    F = _gauge_rows(obs[0], s.tilt_gauge == "level")
    geom = _Geometry(s.tilt1_deg)
    # start: nominal tilt and axis, view 2's rotation/scale/shift from the identification
    th0 = np.array([s.tilt2_deg, s.axis_deg, idn.rotation_deg, np.log(idn.scale),
                    *idn.shift_A])
    free = np.full(N_GEOM, s.refine_geometry)
    if s.tilt_gauge == "nominal":
        free[:2] = False
    trace1, trace2 = FitTrace(), FitTrace()

    def gauge_terms(th_start):
        """The 'prior' gauge's terms for the current atoms (None otherwise)."""
        if s.tilt_gauge != "prior" or not s.refine_geometry:
            return None
        return GaugeTerms(s.tilt2_deg, s.axis_deg, s.tilt_accuracy_deg, s.axis_accuracy_deg)

    # phase 1; then atoms whose two views disagree (a wrong partner) go to the
    # background and phase 1 runs again without them
    t1 = time.perf_counter()
    n_outliers = 0
    for attempt in range(2):
        terms = gauge_terms(th0)
        th, r = yield from relay(
            _iter_phase1(geom, th0, obs, w, F, free, s.max_iter_positions, trace1, t0, terms),
            lambda chi2: Progress("positions", len(trace1.step), chi2, len(pairs), 0.1,
                                  f"phase 1: χ² {chi2:.4g} over {4 * len(pairs)} "
                                  f"coordinates"))
        per_atom = _phase1_residual(geom, th, obs, w, F)[0].reshape(2, -1, 2)
        per_atom = np.sum(per_atom**2, axis=(0, 2))
        bad = per_atom > s.outlier_chi2
        if attempt or not bad.any() or bad.mean() > 0.2:
            break
        n_outliers = int(bad.sum())
        keep = ~bad
        pairs, i1, i2 = pairs[keep], i1[keep], i2[keep]
        obs = (obs[0][keep], obs[1][keep])
        w = [w[0][keep], w[1][keep]]
        F = _gauge_rows(obs[0], s.tilt_gauge == "level")
        th0 = th
    timings["phase1_positions"] = time.perf_counter() - t1
    res1 = _phase1_residual(geom, th, obs, w, F)[0]
    chi2_1 = float(res1 @ res1)
    cov_geom = geometry_covariance(geom, th, obs, w, F, free, terms)
    # 4 coordinates per atom fix 3: one redundant number per atom (its position
    # along the tilt axis, the same in both views) measures the consistency
    red = chi2_1 / max(len(pairs) - N_GEOM, 1)
    if red > s.max_reduced_chi2:
        raise ReconstructionError(
            f"the two 2D models are not two views of one 3D structure: the reduced χ² of "
            f"phase 1 is {red:.3g} (≈ 1 or less expected; the along-axis positions disagree "
            f"by {np.sqrt(red):.2g}× their noise). The identification is probably wrong (views "
            f"that do not overlap, a periodic boundary, inconsistent pixel sizes) or the tilt "
            f"axis is off; check --tilt-axis, --pixel-size2 and the identified pairs.")
    if n_outliers:
        warnings.append(f"{n_outliers} identified atoms disagreed between the views by more "
                        f"than {np.sqrt(s.outlier_chi2):.0f}σ and were left out of the model")

    # phase 2
    bonds = _model_bonds(net1, i1)
    Lz = None
    if s.prior == "bending":
        # in the loss's units: deviance, or squared counts for Gaussian noise
        var = [1.0 if m.params.get("noise_model") == "poisson" else
               m.sigma / max(m.params.get("n_valid_pixels", 1), 1) for m in (model1, model2)]
        Lz = _laplacian(len(r), bonds, s.prior_sigma_A / np.sqrt(np.mean(var)))
    # the images carry no information on the gauge either: in the 'prior' gauge
    # β2 and φ stay where phase 1 (positions, goniometer, bonds) put them
    free2 = free.copy()
    if terms is not None:
        free2[:2] = False
    views = None
    if s.image_phase:
        t2 = time.perf_counter()
        views = [_ImageView(view1, model1, i1, s.fit_aberrations),
                 _ImageView(view2, model2, i2, s.fit_aberrations)]
        th, r = yield from relay(
            _iter_phase2(views, geom, th, r, free2, Lz, F, s.max_iter_images, trace2, t0),
            lambda L: Progress("images", len(trace2.step), L, len(pairs), 0.5,
                               f"phase 2: image error {L:.6g}"))
        timings["phase2_images"] = time.perf_counter() - t2

    # atoms one view missed: proposed in 3D, kept where both images need them
    n_pairs = len(r)
    added = None
    obs_all, w_all = obs, w
    if views is not None and s.add_atoms:
        t3 = time.perf_counter()
        nets = (net1, bond_network(model2.positions))
        props = propose_atoms(views, geom, th, r, (model1, model2), (i1, i2), nets,
                              (view1, view2), edge, s.add_atoms_min_gain)
        acc = [p for p in props if p["accepted"]]
        if acc:
            r = np.vstack([r, [p["position_A"] for p in acc]])
            a1 = [p["index"] if p["view"] == 1 else p["partner"] for p in acc]
            a2 = [p["index"] if p["view"] == 2 else p["partner"] for p in acc]
            i1, i2 = np.r_[i1, a1].astype(int), np.r_[i2, a2].astype(int)
            states = [(v.pvec, v.bg, v.scale) for v in views]
            views = [_ImageView(view1, model1, i1, s.fit_aberrations),
                     _ImageView(view2, model2, i2, s.fit_aberrations)]
            for v, st in zip(views, states):
                v.pvec, v.bg, v.scale = st
            M1_, M2_ = geom.matrices(th)
            F = _gauge_rows(r @ M1_.T + geom.shifts(th)[0], s.tilt_gauge == "level")
            bonds = _bonds_with_added(bonds, r, n_pairs)
            if Lz is not None:
                Lz = _laplacian(len(r), bonds, s.prior_sigma_A / np.sqrt(np.mean(var)))
            th, r = yield from relay(
                _iter_phase2(views, geom, th, r, free2, Lz, F, min(6, s.max_iter_images),
                             trace2, t0, label="images, atoms added"),
                lambda L: Progress("images", len(trace2.step), L, len(r), 0.9,
                                   f"phase 2 with {len(acc)} atoms added: image error {L:.6g}"))
            obs_all, w_all = _pseudo_observations(geom, th, r, obs, w, (model1, model2),
                                                  (i1, i2), n_pairs)
        added = dict(n_added=len(acc), model_indices=list(range(n_pairs, len(r))),
                     n_added_from_view1=sum(p["view"] == 1 and p["partner"] < 0 for p in acc),
                     n_added_from_view2=sum(p["view"] == 2 for p in acc),
                     n_added_seen_in_both=sum(p["partner"] >= 0 for p in acc),
                     n_proposed=len(props), min_gain=s.add_atoms_min_gain, proposals=props)
        timings["add_atoms"] = time.perf_counter() - t3

    # uncertainties: the two-view Cramér–Rao limit from both 2D fits (an added
    # atom's missing view counts as that view's median atom)
    _, H = _solve_atoms(geom, th, obs_all, w_all, F)
    cov = np.linalg.inv(H)
    unc = np.sqrt(np.einsum("nii->ni", cov))
    g1, g2 = geom.views(th)
    residuals = {}
    for k, (g, o, m, vw) in enumerate(((g1, obs[0], model1, view1), (g2, obs[1], model2,
                                                                        view2)), 1):
        d = g.project(r[:n_pairs]) - o
        res = dict(position_rms_A=float(np.sqrt(np.mean(d**2))),
                   position_chi2_per_coord=float(np.mean(d**2 * w[k - 1])))
        if views is not None:
            v = views[k - 1]
            M, t = (g.matrix(), np.asarray(g.shift_A))
            res["image_sigma"] = float(v.loss(M, t, r))
            res["image_sigma_2d_fit"] = float(m.sigma)
            res["n_valid_pixels"] = int(v.prob.n_valid)
            res["noise_model"] = v.prob.noise
        residuals[f"view{k}"] = res
    residuals["phase1_chi2"] = chi2_1
    residuals["phase1_reduced_chi2"] = red
    residuals["n_outliers"] = n_outliers
    if abs(g2.scale - 1) > 0.05:
        warnings.append(f"view 2 appears magnified {g2.scale:.3f}× relative to view 1: the "
                        f"pixel sizes given ({view1.pixel_size:.4g}, {view2.pixel_size:.4g} Å) "
                        f"are inconsistent; view 2's is about "
                        f"{view2.pixel_size * g2.scale:.4g} Å")
    d_axis = (g2.axis_deg - s.axis_deg + 180.0) % 360.0 - 180.0
    if abs(d_axis) > 15:
        raise ReconstructionError(
            f"the refined tilt axis ({g2.axis_deg:.1f}°) is {abs(d_axis):.0f}° from the nominal "
            f"{s.axis_deg}°: the identification is almost surely wrong (a lattice symmetry), "
            f"or the axis given is. Check --tilt-axis; with tilt_gauge='nominal' the axis is "
            f"held.")
    if abs(d_axis) > 5:
        warnings.append(f"refined tilt axis {g2.axis_deg:.2f}° is {abs(d_axis):.1f}° from the "
                        f"nominal {s.axis_deg}° (a mean slope of the sample along the axis "
                        f"does this in the 'level' gauge; see docs/conventions.md)")
    if abs(g2.tilt_deg - s.tilt2_deg) > 3:
        warnings.append(f"refined tilt {g2.tilt_deg:.2f}° is far from the nominal "
                        f"{s.tilt2_deg}°: check the tilt values and their signs")
    probes = [v.prob.probe_from(v.pvec) for v in views] if views else [model1.probe,
                                                                       model2.probe]
    sd = np.sqrt(np.diag(cov_geom)[:2])
    slope = mean_slope(r, g2.axis_deg)
    slope.update(measured=s.tilt_gauge != "level",
                 across_axis_sd_deg=float(sd[0]) if terms is not None else None,
                 along_axis_sd_deg=(float(sd[1] * abs(np.tan(np.radians(g2.tilt_deg))))
                                    if terms is not None else None))
    if terms is not None:
        d_tilt = g2.tilt_deg - s.tilt2_deg
        if abs(d_tilt) > 2 * s.tilt_accuracy_deg:
            warnings.append(f"the positions moved the tilt to {g2.tilt_deg:.2f}°, "
                            f"{abs(d_tilt) / s.tilt_accuracy_deg:.1f}× the stated accuracy "
                            f"(±{s.tilt_accuracy_deg:g}°) from the nominal {s.tilt2_deg:g}°: "
                            f"check the nominal tilt, or state its accuracy (--tilt-accuracy)")
    gauge = {"level": "least-squares plane of z over view 1's (x, y) is z = 0; tilt2 and axis "
                      "refined; the sample's mean slope is assumed zero",
             "nominal": "mean z = 0; tilt2 and axis held at nominal, mean slope measured",
             "prior": f"mean z = 0; tilt2 and axis refined within the goniometer's accuracy "
                      f"(±{s.tilt_accuracy_deg:g}°, ±{s.axis_accuracy_deg:g}°)"
                      + "; mean slope measured"}[s.tilt_gauge]
    params = s.to_dict()
    params.update(identification=idn.summary(), n_model_atoms=int(len(r)), edge_used_A=edge,
                  n_background_view1=int(model1.n_atoms - np.sum(i1 >= 0)),
                  n_background_view2=int(model2.n_atoms - np.sum(i2 >= 0)),
                  gauge=gauge, sample_slope=slope,
                  tilt2_sd_deg=float(sd[0]) if np.isfinite(sd[0]) else None,
                  axis_sd_deg=float(sd[1]) if np.isfinite(sd[1]) else None,
                  bonds_3d=bond_check(r[:n_pairs], cov[:n_pairs], bonds[(bonds < n_pairs).all(1)],
                                      obs[0]),
                  added_atoms=added,
                  pixel_size1_A=view1.pixel_size, pixel_size2_A=view2.pixel_size)
    timings["total"] = time.perf_counter() - t0
    model = Model3D(
        positions=r, uncertainties=unc, index1=i1, index2=i2,
        Z=np.where(i1 >= 0, np.asarray(model1.Z)[np.maximum(i1, 0)],
                   np.asarray(model2.Z)[np.maximum(i2, 0)]),
        bonds=bonds, geometry1=g1, geometry2=g2, probes=probes,
        backgrounds=[v.bg for v in views] if views else [model1.background, model2.background],
        scales=[v.scale for v in views] if views else [model1.scale, model2.scale],
        trace1=trace1, trace2=trace2, residuals=residuals, timings_s=timings,
        params=params, warnings=warnings, runtime_s=timings["total"])
    yield Progress("done", 0, float(trace2.sigma[-1] if trace2.sigma else chi2_1), len(r), 1.0,
                   f"3D model of {len(r)} atoms")
    return model


def _bonds_with_added(bonds, r, n_old, max_A=1.8):
    """The model's bonds plus, for each added atom, up to three to its nearest
    atoms within ``max_A`` in 3D."""
    from scipy.spatial import cKDTree

    new = []
    tree = cKDTree(r)
    for a in range(n_old, len(r)):
        d, j = tree.query(r[a], k=4, distance_upper_bound=max_A)
        new += [(min(a, b), max(a, b)) for dd, b in zip(d[1:], j[1:]) if np.isfinite(dd)]
    if not new:
        return bonds
    b = np.unique(np.vstack([np.sort(bonds, axis=1).reshape(-1, 2), new]), axis=0)
    return b.astype(int)


def _pseudo_observations(geom, th, r, obs, w, models, indices, n_old):
    """obs and weights extended to added atoms for the covariance only: a view
    that has the atom gives its 2D σ, a view that lacks it its median atom's."""
    (M1, M2), (t1, t2) = geom.matrices(th), geom.shifts(th)
    o_new, w_new = [], []
    for k, (M, t, m, idx) in enumerate(zip((M1, M2), (t1, t2), models, indices)):
        sig_all = np.asarray(m.uncertainties, float)
        med = np.nanmedian(sig_all, axis=0)
        ii = idx[n_old:]
        sig = np.where((ii >= 0)[:, None], sig_all[np.maximum(ii, 0)], med)
        sig = np.where(np.isfinite(sig), np.maximum(sig, 0.005), 1.0)
        o_new.append(np.vstack([obs[k], r[n_old:] @ M.T + t]))
        w_new.append(np.vstack([w[k], 1.0 / sig**2]))
    return tuple(o_new), w_new


def _model_bonds(net, index):
    """Bonds of the view-1 network between model atoms, in model indices."""
    where = -np.ones(net.n_atoms, int)
    where[index] = np.arange(len(index))
    b = where[net.bonds]
    return b[(b >= 0).all(axis=1)]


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
