"""Comparing a fitted atom list with a reference (ground truth or a peer's)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from .geometry import in_field

__all__ = ["match_points", "MatchScore", "DetectionScore", "detection_score", "rigid_align",
           "deviation_3d", "truth_for_model", "noise_limit_3d"]


@dataclass
class MatchScore:
    """One-to-one matching of ``found`` against ``reference`` within ``tolerance``.

    Made by :func:`match_points`; lengths in the units of the points.

    Parameters
    ----------
    n_reference : int
        Number of reference points.
    n_found : int
        Number of found points.
    n_matched : int
        Number of matched pairs M.
    recall : float
        ``n_matched / n_reference`` (NaN without reference points).
    precision : float
        ``n_matched / n_found`` (NaN without found points).
    mean_error : float
        Mean Euclidean distance of the matched pairs (NaN if none).
    rms_error_per_coord : float
        ``sqrt(mean(dx² + dy²) / 2)`` over the matched pairs (NaN if none).
    pairs : (M, 2) int ndarray
        Indices ``(reference, found)`` of the matched pairs.
    errors : (M, 2) ndarray
        ``found − reference`` of each pair.
    """

    n_reference: int
    n_found: int
    n_matched: int
    recall: float
    precision: float
    mean_error: float            # mean Euclidean distance of matched pairs
    rms_error_per_coord: float   # sqrt(mean(dx² + dy²) / 2)
    pairs: np.ndarray            # (M, 2) indices (reference, found)
    errors: np.ndarray           # (M, 2) found − reference

    def as_dict(self) -> dict:
        """The scalar scores.

        Returns
        -------
        dict
            Counts, recall, precision and errors (not ``pairs``, ``errors``).
        """
        return {k: getattr(self, k) for k in (
            "n_reference", "n_found", "n_matched", "recall", "precision",
            "mean_error", "rms_error_per_coord")}


def match_points(reference, found, tolerance: float) -> MatchScore:
    """Optimal one-to-one assignment of points within ``tolerance``.

    Parameters
    ----------
    reference : (N, 2) array_like
        Reference points.
    found : (K, 2) array_like
        Points to match against them, same units.
    tolerance : float
        Only points closer than this are paired.

    Returns
    -------
    MatchScore
        The pairs (the assignment of least total distance) and the scores.
    """
    ref = np.asarray(reference, float).reshape(-1, 2)
    fnd = np.asarray(found, float).reshape(-1, 2)
    pairs = np.zeros((0, 2), int)
    if len(ref) and len(fnd):
        near = cKDTree(fnd).query_ball_point(ref, tolerance)
        ri = np.repeat(np.arange(len(ref)), [len(n) for n in near])
        fi = np.fromiter((j for n in near for j in n), int, count=len(ri))
        if len(ri):
            rows, cols = np.unique(ri), np.unique(fi)
            big = 1e6
            cost = np.full((len(rows), len(cols)), big)
            cost[np.searchsorted(rows, ri), np.searchsorted(cols, fi)] = np.hypot(
                *(fnd[fi] - ref[ri]).T)
            a, b = linear_sum_assignment(cost)
            ok = cost[a, b] < big
            pairs = np.c_[rows[a[ok]], cols[b[ok]]]
    err = fnd[pairs[:, 1]] - ref[pairs[:, 0]] if len(pairs) else np.zeros((0, 2))
    m = len(pairs)
    d = np.hypot(err[:, 0], err[:, 1])
    return MatchScore(
        n_reference=len(ref), n_found=len(fnd), n_matched=m,
        recall=m / len(ref) if len(ref) else float("nan"),
        precision=m / len(fnd) if len(fnd) else float("nan"),
        mean_error=float(d.mean()) if m else float("nan"),
        rms_error_per_coord=float(np.sqrt(np.mean(err**2))) if m else float("nan"),
        pairs=pairs, errors=err)


@dataclass
class DetectionScore:
    """Recall and precision of atoms inside the field of view.

    Made by :func:`detection_score`.

    Parameters
    ----------
    recall : float
        Fraction of the truth atoms in the field matched to a found atom.
    precision : float
        Fraction of the found atoms in the field matched to a truth atom.
    mean_error_A : float
        Mean distance of the matched pairs in the field, Å.
    rms_error_per_coord_A : float
        rms error per coordinate of those pairs, Å.
    n_truth : int
        Truth atoms in the field.
    n_found : int
        Found atoms in the field.
    match : MatchScore
        The matching of all atoms, in the field or not.
    """

    recall: float
    precision: float
    mean_error_A: float
    rms_error_per_coord_A: float
    n_truth: int
    n_found: int
    match: MatchScore

    def as_dict(self) -> dict:
        """The scores.

        Returns
        -------
        dict
            Recall, precision, errors and the atom counts in the field.
        """
        return {"recall": self.recall, "precision": self.precision,
                "mean_error_A": self.mean_error_A,
                "rms_error_per_coord_A": self.rms_error_per_coord_A,
                "n_truth_in_field": self.n_truth, "n_found_in_field": self.n_found}


def detection_score(truth_A, found_A, pixel_size, shape, tolerance_A=0.5,
                    border_A=0.5, valid=None) -> DetectionScore:
    """Score atoms within the field, ``border_A`` in from its edge (and on
    valid pixels, if given): recall counts truth atoms there matched to any
    found atom, precision found atoms there matched to any truth atom, one to
    one within ``tolerance_A``.

    Parameters
    ----------
    truth_A : (N, 2) array_like
        True atom positions ``(x, y)`` in Å.
    found_A : (K, 2) array_like
        Found atom positions ``(x, y)`` in Å.
    pixel_size : float
        Pixel size in Å.
    shape : tuple of int
        ``(rows, cols)`` of the image.
    tolerance_A : float, optional
        Match radius in Å.
    border_A : float, optional
        Atoms within this distance (Å) of the image's edge are not scored.
    valid : (rows, cols) bool ndarray, optional
        Only atoms on valid pixels are scored.

    Returns
    -------
    DetectionScore
        The scores of the atoms in the field.
    """
    t = np.asarray(truth_A, float).reshape(-1, 2)
    f = np.asarray(found_A, float).reshape(-1, 2)
    m = match_points(t, f, tolerance_A)
    t_in = in_field(t, pixel_size, shape, border_A)
    f_in = in_field(f, pixel_size, shape, border_A)
    if valid is not None:
        for pts, sel in ((t, t_in), (f, f_in)):
            px = np.clip(np.round(pts / pixel_size).astype(int), 0, np.array(shape)[::-1] - 1)
            sel &= valid[px[:, 1], px[:, 0]]
    t_matched = np.zeros(len(t), bool)
    f_matched = np.zeros(len(f), bool)
    t_matched[m.pairs[:, 0]] = True
    f_matched[m.pairs[:, 1]] = True
    sel = t_in[m.pairs[:, 0]]
    err = m.errors[sel]
    d = np.hypot(err[:, 0], err[:, 1])
    return DetectionScore(
        recall=float(t_matched[t_in].mean()) if t_in.any() else float("nan"),
        precision=float(f_matched[f_in].mean()) if f_in.any() else float("nan"),
        mean_error_A=float(d.mean()) if len(d) else float("nan"),
        rms_error_per_coord_A=float(np.sqrt(np.mean(err**2))) if len(d) else float("nan"),
        n_truth=int(t_in.sum()), n_found=int(f_in.sum()), match=m)


def rigid_align(moving, reference):
    """Best rigid motion (rotation + translation, no mirror) of ``moving`` onto
    ``reference`` (Kabsch).

    Parameters
    ----------
    moving : (N, 3) array_like
        The points to move.
    reference : (N, 3) array_like
        The points to align to, in the same order.

    Returns
    -------
    (N, 3) ndarray
        The moved points.
    """
    a = np.asarray(moving, float)
    b = np.asarray(reference, float)
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    U, _, Vt = np.linalg.svd((b - cb).T @ (a - ca))
    d = np.sign(np.linalg.det(U @ Vt)) or 1.0
    R = U @ np.diag([1.0, 1.0, d]) @ Vt
    return (a - ca) @ R.T + cb


def deviation_3d(found, truth, align=True) -> dict:
    """Mean in-plane (x, y distance) and out-of-plane (``|z|``) deviation of a
    3D model from the truth after the best rigid alignment, as in the paper's
    validation (Å).

    Parameters
    ----------
    found : (N, 3) array_like
        The model's positions in Å.
    truth : (N, 3) array_like
        The true positions in Å, same atom order.
    align : bool, optional
        Rigidly align ``found`` onto ``truth`` first (:func:`rigid_align`).

    Returns
    -------
    dict
        ``n_atoms``, ``mean_in_plane_A``, ``mean_out_of_plane_A``, ``rms_z_A``
        and ``max_out_of_plane_A`` (Å).
    """
    f = rigid_align(found, truth) if align else np.asarray(found, float)
    e = f - np.asarray(truth, float)
    return {"n_atoms": int(len(e)),
            "mean_in_plane_A": float(np.mean(np.hypot(e[:, 0], e[:, 1]))),
            "mean_out_of_plane_A": float(np.mean(np.abs(e[:, 2]))),
            "rms_z_A": float(np.sqrt(np.mean(e[:, 2] ** 2))),
            "max_out_of_plane_A": float(np.max(np.abs(e[:, 2]))) if len(e) else float("nan")}


def truth_for_model(model3d, model1_positions, structure_positions, tilt1_deg, axis_deg,
                    tolerance_A=0.5):
    """The true 3D position of each model atom: its view-1 atom matched to the
    structure projected into view 1.

    Parameters
    ----------
    model3d : Model3D
        The 3D model (its ``index1``; atoms added in 3D are projected with
        its ``geometry1``).
    model1_positions : (M, 2) array_like
        View 1's 2D model positions ``(x, y)`` in Å.
    structure_positions : (S, 3) array_like
        The true structure in Å.
    tilt1_deg : float
        View 1's tilt in degrees.
    axis_deg : float
        Tilt-axis angle in degrees.
    tolerance_A : float, optional
        A model atom whose nearest projected true atom is farther than this
        (Å) is not found.

    Returns
    -------
    truth : (N, 3) ndarray
        The nearest true atom of each model atom, Å.
    found : (N,) bool ndarray
        Whether it lies within ``tolerance_A``.
    """
    from .geometry import project

    p1 = project(structure_positions, tilt1_deg, axis_deg)
    idx = np.asarray(model3d.index1)
    q = np.asarray(model1_positions)[np.maximum(idx, 0)]
    if (idx < 0).any():         # added in 3D, not in view 1's 2D model: its projection
        q[idx < 0] = model3d.geometry1.project(model3d.positions[idx < 0])
    d, nn = cKDTree(p1).query(q)
    return np.asarray(structure_positions)[nn], d < tolerance_A


def noise_limit_3d(synthetic_views, truth_3d, geometries, n_draws=400, seed=0) -> dict:
    """The two-view Cramér–Rao limit of a 3D model at the truth.

    Per view the position covariance is that of all its atoms with the probe
    known (what is left after a rigid alignment); the views are independent.

    Parameters
    ----------
    synthetic_views : sequence of SyntheticView
        The two views (their true atoms, intensities, probe, background).
    truth_3d : (N, 3) array_like
        The true positions of the model's atoms in Å.
    geometries : sequence of ViewGeometry
        Each view's true geometry.
    n_draws : int, optional
        Monte Carlo draws of the deviations.
    seed : int, optional
        Seed of the draws.

    Returns
    -------
    dict
        ``sigma_xyz_A``, the per-atom (N, 3) ``(σx, σy, σz)`` in Å, and the
        expected ``mean_in_plane_A`` and ``mean_out_of_plane_A`` deviations
        (Monte Carlo over the per-atom 3×3 covariances).
    """
    from .fit2d import FitSettings
    from .image_model import ImageModel, fisher_uncertainties

    H = 0.0
    for sv, g in zip(synthetic_views, geometries):
        prob = ImageModel(sv.view, FitSettings(probe=sv.probe, noise="poisson"))
        sig, _, _ = fisher_uncertainties(prob, np.ascontiguousarray(sv.truth_px, float),
                                np.ascontiguousarray(sv.amplitudes, float), sv.background,
                                prob.probe_vector(sv.probe), with_probe=False)
        _, nn = cKDTree(sv.truth_A).query(g.project(truth_3d))
        w = 1.0 / np.maximum(sig[nn], 1e-6) ** 2
        M = g.matrix()
        H = H + np.einsum("ka,nk,kb->nab", M, w, M)
    cov = np.linalg.inv(H)
    L = np.linalg.cholesky(cov)
    rng = np.random.default_rng(seed)
    e = np.einsum("nab,mnb->mna", L, rng.normal(size=(n_draws,) + cov.shape[:2]))
    return {"sigma_xyz_A": np.sqrt(np.einsum("nii->ni", cov)),
            "mean_in_plane_A": float(np.mean(np.hypot(e[..., 0], e[..., 1]))),
            "mean_out_of_plane_A": float(np.mean(np.abs(e[..., 2])))}
