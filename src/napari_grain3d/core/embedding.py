"""A reconstructed model embedded in a large pristine graphene supercell.

The paper (Methods) embeds a reconstructed defect in a 72 × 62 nm pristine
sheet and minimises it with LCBOP, so that the far field is pristine and the
borders carry no strain.  Here the model is taken into the supercell's frame
(its best-fit plane level, its lattice rotated, shifted and scaled onto the
supercell's), the supercell's atoms inside the model's footprint are replaced
by the model's, and after the relaxation the same transform, inverted, takes
the model's atoms back into the model's frame and order.

Frames: the model's (x, y of view 1, z = 0 on its best-fit plane, Å) and the
cell's (the periodic rectangle ``[0, Lx) × [0, Ly)``, zigzag along x, the
far-field sheet at z = 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull, cKDTree

from .analysis import _circ_mean, _find_grains, _fit_plane, _in_plane_frame
from .network import bond_network
from .relax import LCBOP_LATTICE_A
from .structures import Structure, graphene_cell

__all__ = ["Embedding", "embed_model", "PAPER_SUPERCELL_NM"]

#: the paper's supercell, nm (173,000 atoms)
PAPER_SUPERCELL_NM = (72.0, 62.0)
_CLEAR_A = 1.1            # a sheet atom this close to a model atom is the model's
_EDGE_BAND_A = 3.0        # the model's rim, whose mean height joins the far field


@dataclass
class Embedding:
    """The supercell with the model in it, and the way back.

    Parameters
    ----------
    structure : Structure
        All atoms (the model's first, in its order), cell frame, Å.
    cell_A : tuple of float
        ``(Lx, Ly)`` of the periodic cell (Å).
    n_model : int
        The first ``n_model`` atoms are the model's.
    rotation : (3, 3) ndarray
        Model frame → cell frame (applied after subtracting ``centre``).
    centre : (3,) ndarray
        The model's centroid (model frame, Å) that goes to ``offset``.
    offset : (3,) ndarray
        Where the centroid sits in the cell frame (Å).
    scale : float
        In-plane factor taking the model's lattice onto LCBOP's 2.46 Å.
    info : dict, optional
        How the lattice was matched (angle, scale, residual, grains).
    """

    structure: Structure
    cell_A: tuple
    n_model: int
    rotation: np.ndarray
    centre: np.ndarray
    offset: np.ndarray
    scale: float
    info: dict = field(default_factory=dict)

    def to_cell(self, pos_model):
        """Take model-frame positions into the cell frame.

        Parameters
        ----------
        pos_model : (K, 3) array_like
            Positions in the model frame (Å).

        Returns
        -------
        (K, 3) ndarray
            The same in the cell frame (Å).
        """
        p = (np.asarray(pos_model, float) - self.centre) @ self.rotation.T
        p[:, :2] *= self.scale
        return p + self.offset

    def to_model(self, pos_cell):
        """Take cell-frame positions back into the model frame (the inverse of
        :meth:`to_cell`).

        Parameters
        ----------
        pos_cell : (K, 3) array_like
            Positions in the cell frame (Å).

        Returns
        -------
        (K, 3) ndarray
            The same in the model frame (Å).
        """
        p = np.asarray(pos_cell, float) - self.offset
        p[:, :2] /= self.scale
        return p @ self.rotation + self.centre


def _lattice_match(xy, grain, bonds, bond_A):
    """Angle (deg, of the lattice like ``graphene_cell``'s at 0°) and scale
    (``bond_A`` over the grain's median bond) of one grain."""
    g = np.zeros(len(xy), bool)
    g[grain] = True
    b = bonds[g[bonds[:, 0]] & g[bonds[:, 1]]]
    v = xy[b[:, 1]] - xy[b[:, 0]]
    phi = np.degrees(np.arctan2(v[:, 1], v[:, 0]))
    # bonds of a lattice at 0° point at 30°, 90°, …: the lattice angle is the
    # bonds' 60°-periodic mean minus 30°
    angle = _circ_mean(phi - 30.0)
    scale = bond_A / float(np.median(np.linalg.norm(v, axis=1)))
    return angle, scale


def embed_model(positions, supercell_nm=PAPER_SUPERCELL_NM,
                lattice_A: float = LCBOP_LATTICE_A) -> Embedding:
    """Embed a 3D model in a periodic pristine supercell.

    Parameters
    ----------
    positions : (N, 3) array_like
        The model (Å, e.g. ``Model3D.positions``).
    supercell_nm : tuple of float, optional
        ``(width, height)`` of the supercell in nm (at least the model's
        extent plus 2 nm on every side).
    lattice_A : float, optional
        The sheet's lattice constant (Å; LCBOP's, so it is strain free).

    Returns
    -------
    Embedding
        The supercell with the model in it.  With a model of two grains the far field continues the larger grain's
        lattice, so the model's rim on the other grain's side is a second
        boundary (recorded in ``info["warning"]``): compare there with care.

    Raises
    ------
    ValueError
        Not an (N, 3) array of finite numbers, too few atoms or no hexagonal
        lattice to match, or a supercell that does not hold the model.
    """
    pos = np.asarray(positions, float)
    if pos.ndim != 2 or pos.shape[1] != 3 or len(pos) < 12:
        raise ValueError(f"positions must be (N, 3) Å with N >= 12 atoms, got {pos.shape}")
    if not np.all(np.isfinite(pos)):
        raise ValueError("positions contain NaN or infinite values; drop those atoms first")
    w, h = (10.0 * float(s) for s in supercell_nm)
    centre = pos.mean(axis=0)
    n = _fit_plane(pos)
    e1, e2 = _in_plane_frame(n)
    R = np.array([e1, e2, n])                     # rows: the model's plane axes
    p = (pos - centre) @ R.T
    net = bond_network(p)
    grains = _find_grains(p, net, 30)[0]    # as analyze_boundary finds grains
    if not grains:
        raise ValueError("the model has no patch of hexagons to match the supercell's "
                         "lattice to; a pristine far field needs the model's lattice")
    bond = lattice_A / math.sqrt(3)
    angle, scale = _lattice_match(p[:, :2], grains[0], net.bonds, bond)
    c, s = math.cos(math.radians(-angle)), math.sin(math.radians(-angle))
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    rot = Rz @ R
    q = (pos - centre) @ rot.T
    q[:, :2] *= scale
    ext = q[:, :2].max(axis=0) - q[:, :2].min(axis=0)
    if w < ext[0] + 40 or h < ext[1] + 40:
        raise ValueError(f"a {supercell_nm[0]:g}×{supercell_nm[1]:g} nm supercell does not "
                         f"hold the model ({ext[0] / 10:.1f}×{ext[1] / 10:.1f} nm) with 2 nm "
                         "of pristine sheet around it; give a larger supercell")
    sheet = graphene_cell((w, h), lattice_A=lattice_A)
    L = np.asarray(sheet.info["cell_A"], float)
    sites = sheet.positions
    # the shift that puts the grain's atoms on the sheet's sites: graphene's
    # sites repeat every (a1 + a2)/3 in "3 × fractional" coordinates, so the
    # mean of 3f (mod 1) fixes the shift up to ninths; the ninth that puts the
    # grain on sites (not on hexagon centres) is the one with the least misfit
    shift, d = _site_shift(q[grains[0], :2], sites, L, lattice_A)
    # the model's rim joins the far field at z = 0
    qxy = q[:, :2] + shift
    hull = ConvexHull(qxy)
    rim = _rim_atoms(qxy, hull, _EDGE_BAND_A, qxy)
    z0 = float(np.mean(q[rim, 2])) if rim.any() else 0.0
    offset = np.r_[shift, -z0]
    model_cell = q + offset
    keep = _sheet_atoms_kept(model_cell, sites, hull, qxy)
    all_pos = np.r_[model_cell, sites[keep]]
    info = _info(L, all_pos, pos, keep, angle, scale, grains, d, z0, bond)
    st = Structure(all_pos, 6, {"cell_A": [float(L[0]), float(L[1])],
                                "cell_origin_A": [0.0, 0.0], "kind": "embedded model"})
    return Embedding(st, (float(L[0]), float(L[1])), len(pos), rot, centre, offset,
                     float(scale), info)


def _info(L, all_pos, pos, keep, angle, scale, grains, d, z0, bond):
    """``Embedding.info``: the supercell, the counts, the match, and what to
    take care of (a second grain's rim, a model scaled to fit)."""
    info = {"supercell_nm": [L[0] / 10, L[1] / 10], "n_atoms": int(len(all_pos)),
            "n_model": int(len(pos)), "n_sheet": int(keep.sum()),
            "lattice_angle_deg": float(angle), "scale": float(scale),
            "grain_atoms": int(len(grains[0])), "n_grains": len(grains),
            "site_misfit_median_A": float(np.median(d)), "rim_height_A": z0}
    if len(grains) > 1:
        info["warning"] = ("the model has two grains; the far field continues the larger "
                           f"one's lattice ({len(grains[0])} atoms), so the model's rim on the "
                           "other grain's side meets it as a second boundary: compare the "
                           "interior")
    if abs(scale - 1) > 0.02:
        info.setdefault("notes", []).append(
            f"the model's bonds are {100 * (1 / scale - 1):+.1f} % off LCBOP's {bond:.3f} Å: "
            "its pixel size may be off; it is scaled into the supercell and back")
    return info


def _site_shift(gq, sites, L, lattice_A):
    """The in-plane shift that puts a grain's atoms ``gq`` on the sheet's
    ``sites``, and each atom's distance to its site after it.

    Graphene's sites repeat every (a1 + a2)/3 in "3 × fractional" coordinates,
    so the mean of 3f (mod 1) fixes the shift up to ninths; the ninth that puts
    the grain on sites (not on hexagon centres) is the one with the least misfit.
    """
    mid = L / 2
    a1, a2 = np.array([lattice_A, 0.0]), np.array([lattice_A / 2, lattice_A * math.sqrt(3) / 2])
    B = np.c_[a1, a2]
    site0 = sites[np.argmin(np.linalg.norm(sites[:, :2] - mid, axis=1)), :2]
    f = np.linalg.solve(B, (gq + mid - site0).T).T
    ang = np.angle(np.exp(2j * np.pi * 3 * f).mean(axis=0)) / (2 * np.pi)   # 3τ mod 1
    tree = cKDTree(sites[:, :2])
    best = None
    for i in range(3):
        for j in range(3):
            tau = (ang + [i, j]) / 3.0
            shift = mid - B @ tau
            d, _ = tree.query(gq + shift)
            if best is None or np.median(d) < best[0]:
                best = (float(np.median(d)), shift)
    shift = best[1]
    d, k = tree.query(gq + shift)
    shift = shift + np.median(sites[k, :2] - (gq + shift), axis=0)      # refine
    d, _ = tree.query(gq + shift)
    return shift, d


def _sheet_atoms_kept(model_cell, sites, hull, qxy):
    """The sheet's atoms that stay: those crowding a model atom, or inside the
    model's footprint, go; those in the footprint's outer 1.5 Å stay where no
    model atom is near, to close the gaps along the model's cut edge."""
    near = cKDTree(model_cell[:, :2]).query(sites[:, :2], distance_upper_bound=_CLEAR_A)[0] \
        < _CLEAR_A
    inside = _inside(hull, sites[:, :2])
    deep = inside.copy()
    deep[inside] = ~_rim_atoms(sites[inside, :2], hull, 1.5, qxy)
    return ~(deep | near)


def _inside(hull, xy):
    """(K,) bool: the points ``xy`` inside the convex hull (its half-planes)."""
    eq = hull.equations                            # (F, 3): n·x + c <= 0 inside
    return np.all(xy @ eq[:, :2].T + eq[:, 2] <= 1e-9, axis=1)


def _rim_atoms(xy, hull, band_A, hull_points):
    """Points ``xy`` within ``band_A`` of the edge of the convex hull of
    ``hull_points``."""
    eq = hull.simplices                            # (K, 2) point indices of edges
    a, b = hull_points[eq[:, 0]], hull_points[eq[:, 1]]
    ab = b - a
    t = np.clip(np.einsum("nkd,kd->nk", xy[:, None, :] - a[None], ab) /
                np.maximum(np.einsum("kd,kd->k", ab, ab), 1e-12), 0, 1)
    d = np.linalg.norm(xy[:, None, :] - (a[None] + t[..., None] * ab[None]), axis=2).min(axis=1)
    return d < band_A
