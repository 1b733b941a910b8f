"""Grain-boundary analysis of a 3D atom model (Hofer et al. 2018, Figs. 5-7).

For a reconstructed boundary the paper reports the misorientation θ, the kink
angle α, the height variation σz and the maximum corrugation Δz.  This module
measures them from atom positions alone:

1. every atom gets a local lattice orientation from its bonds;
2. the atoms of hexagons split into two orientation clusters, and the largest
   connected patch of each cluster is a grain;
3. a straight boundary line is fitted to the atoms between the grains;
4. a plane is fitted to each grain away from the line; α is the angle between
   the planes, and θ is measured after unfolding both grains into one plane;
5. σz and Δz come from the heights, Δz along the line.

Angles are in degrees, measured from +x toward +y; lengths are in Å.

Notes on :func:`analyze_boundary`
---------------------------------
*Grains.*  An atom's local orientation is the circular mean of 6·φ over
the projected bonds of the atom and of its hexagonal neighbours (φ the
bond angle, a lattice at 0° has bonds at 30° + k·60°).  Atoms of hexagons
only are split into two orientation clusters (circular 2-means seeded at
the histogram peak); the largest bond-connected patch of each cluster is a
grain if it has ≥ `min_grain_atoms` atoms and most of its cluster (a noise
split gives scattered patches).  When there are not two grains whose
orientations differ by more than 1°, there is no boundary: θ, α, Δz,
the line and the profiles are None/empty, and only the largest grain's
plane and orientation are reported.  σz is always reported.

*Line.*  PCA line through the non-hexagonal-ring atoms within 4 Å of both
grains; with fewer than 6 of those, the grain atoms within 4 Å of the other
grain are added.

*θ and α.*  A plane z = a x + b y + c is fitted (least squares in z,
weighted by 1/σz² with `sigma_z_A`) to each grain's atoms farther than `exclude_A` from the line
(all its atoms if fewer than 3 are left); α is the angle between the two
normals, and its standard deviation is drawn from the planes' slope
covariances.  Each grain's bonds are rotated about
the planes' intersection line into the plane with the mean normal (no
rotation for parallel planes) and their 60°-periodic orientation is taken
there; θ is the difference folded into [0°, 30°].

*Heights.*  σz is the standard deviation of all z about the mean.  Δz is
the peak to peak of the mean z in bins of `bin_A` along the line (bins
with ≥ 3 atoms) of the atoms within `band_A` of it; ``delta_z_raw_A`` is
the unbinned peak to peak of those atoms.  Distances to the line are
measured in projection (x, y).

Notes on :func:`analyze_model`
------------------------------
Errors shared by all atoms (a common tilt or height scale of the whole model)
are not in the per-atom σ, so not in the standard deviations it reports.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .network import Network, bond_network

__all__ = ["BoundaryReport", "analyze_boundary", "analyze_model", "plus_minus"]

_MIN_DIFF_DEG = 1.0        # two clusters closer than this are one grain
_MIN_GRAIN_FRACTION = 0.5  # a grain holds most of its cluster (noise splits are scattered)
_NEAR_A = 4.0              # "between the grains": within ~3 bonds of both
_MIN_LINE_ATOMS = 6        # fewer non-hexagonal atoms than this: use the grains' contact
_MIN_BIN_ATOMS = 3         # a profile bin needs this many atoms


@dataclass
class BoundaryReport:
    """What :func:`analyze_boundary` measured.

    Parameters
    ----------
    theta_deg : float or None
        Misorientation of the two grains in [0, 30]°; None without a boundary.
    kink_angle_deg : float or None
        Angle α between the two grains' planes (0 for a flat boundary); None
        without a boundary.
    kink_angle_sd_deg : float or None, optional
        Standard deviation of α from the planes' uncertainties: the atoms'
        height uncertainties (``sigma_z_A``) where given, else the scatter of
        each grain about its plane (ripples included).  A small α is biased
        up by noise (it is the length of a difference of two normals), so
        α below ~2 sd is hardly distinguishable from a flat boundary.
    sigma_z_A : float
        Standard deviation of all atoms' z about their mean (Å).
    delta_z_A : float or None
        Maximum corrugation Δz: peak to peak of the binned mean height along
        the boundary (Å); None without a boundary line or with fewer than two
        bins.
    delta_z_raw_A : float or None
        Peak to peak of the heights of the atoms in the band (Å), unbinned.
    n_atoms : int
        Number of atoms analysed.
    boundary_point_A : (2,) ndarray or None
        A point (x, y) on the boundary line (Å): the centroid of `line_atoms`.
    boundary_direction : (2,) ndarray or None
        Unit direction (x, y) of the line, pointing into y ≥ 0 (angle in
        [0°, 180°)).  Signed distances are positive on the side of
        ``(d_y, −d_x)``, i.e. +x for a boundary along +y.
    grain_labels : (N,) int ndarray
        0 and 1 for the grains (0 on the negative side of the line), −1 for
        boundary and unassigned atoms.
    grain_orientation_deg : list of float, optional
        Lattice orientation of each grain in [−30, 30)°, measured in the
        unfolded common plane; 0° is ``graphene(angle_deg=0)``: lattice
        vector (zigzag) along x, a bond along y.  In-plane x is +x projected
        into the plane.
    plane_normals : list of (3,) ndarray, optional
        Unit normal (n_z ≥ 0) of the plane fitted to each grain.
    profile_along, profile_across : dict of ndarray, optional
        Height profiles along the line (atoms in the band) and across it (all
        atoms).  Keys: ``coord_A`` (position along the line / signed distance
        from it), ``z_A``, and the bins ``bin_centre_A``, ``bin_mean_z_A``,
        ``bin_count`` (bins with ≥ 3 atoms only).  Empty without a line.
    line_atoms : (N,) bool ndarray or None, optional
        The atoms the boundary line was fitted to.
    params : dict, optional
        The parameters used, how the line was found and the network's rules.
    theta_sd_deg, delta_z_sd_A, sigma_z_sd_A : float or None, optional
        Standard deviations of θ, Δz and σz that the atoms' own position
        uncertainties give (:func:`analyze_model`: the model re-measured with
        its atoms displaced by draws of their σ, the network held); None
        without uncertainties (:func:`analyze_boundary` alone).
    sigma_z_corrected_A : float or None, optional
        σz with the atoms' own height noise taken out, √(σz² − mean σz_i²):
        independent noise adds its variance to the heights' (Δz is biased up
        too, by an amount that depends on the bins).  None without
        uncertainties (:func:`analyze_model` only).
    """

    theta_deg: float | None
    kink_angle_deg: float | None
    sigma_z_A: float
    delta_z_A: float | None
    delta_z_raw_A: float | None
    n_atoms: int
    boundary_point_A: np.ndarray | None
    boundary_direction: np.ndarray | None
    grain_labels: np.ndarray
    grain_orientation_deg: list = field(default_factory=list)
    plane_normals: list = field(default_factory=list)
    profile_along: dict = field(default_factory=dict)
    profile_across: dict = field(default_factory=dict)
    line_atoms: np.ndarray | None = None
    params: dict = field(default_factory=dict)
    kink_angle_sd_deg: float | None = None
    theta_sd_deg: float | None = None
    delta_z_sd_A: float | None = None
    sigma_z_sd_A: float | None = None
    sigma_z_corrected_A: float | None = None

    @property
    def has_boundary(self) -> bool:
        """True when two grains of different orientation were found."""
        return self.theta_deg is not None

    def to_dict(self) -> dict:
        """JSON-serialisable copy: arrays become lists, None stays None.

        Returns
        -------
        dict
            Every field by name, with ndarrays (also inside dicts and lists)
            as lists and NumPy scalars as Python ones.
        """
        return {k: jsonable(getattr(self, k)) for k in self.__dataclass_fields__}


def jsonable(v):
    if v is None or isinstance(v, (bool, str)):
        return v
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v)
    return v


def _circ_diff(a, b):
    """Signed difference a − b of 60°-periodic angles, in [−30, 30)."""
    return (np.asarray(a) - np.asarray(b) + 30.0) % 60.0 - 30.0


def _circ_mean(deg):
    """Circular mean of 60°-periodic angles (deg) in [−30, 30)."""
    s = np.exp(6j * np.radians(deg)).sum()
    return float(_circ_diff(np.degrees(np.angle(s)) / 6, 0.0))


def _lattice_phase(vectors):
    """exp(6i(φ − 30°)) of bond vectors (…, 2): 1 for every bond of a lattice at
    0° (bonds at 30°, 90°, …) and undirected (6 · 180° is a full turn)."""
    phi = np.arctan2(vectors[..., 1], vectors[..., 0])
    return np.exp(6j * (phi - np.pi / 6))


def _two_clusters(psi):
    """Circular 2-means of 60°-periodic angles; labels 0/1 (all 0 if unimodal)."""
    hist, edges = np.histogram(psi % 60.0, bins=60, range=(0.0, 60.0))
    centres = (edges[:-1] + edges[1:]) / 2
    c0 = centres[np.argmax(hist)]
    # second seed: k-means++-like, the mass farthest from the first peak
    score = hist * _circ_diff(centres, c0) ** 2
    if score.max() == 0:
        return np.zeros(len(psi), int)
    c = np.array([c0, centres[np.argmax(score)]])
    labels = None
    for _ in range(100):
        new = np.argmin(np.abs(_circ_diff(psi[:, None], c[None, :])), axis=1)
        if labels is not None and np.array_equal(new, labels):
            break
        labels = new
        c = np.array([_circ_mean(psi[labels == k]) if np.any(labels == k) else c[k]
                      for k in (0, 1)])
    return labels


def _largest_component(mask, bonds, n):
    """Indices of the largest connected component of the bond graph on `mask`."""
    idx = np.flatnonzero(mask)
    if len(idx) == 0:
        return idx
    b = bonds[mask[bonds[:, 0]] & mask[bonds[:, 1]]]
    g = coo_matrix((np.ones(len(b)), (b[:, 0], b[:, 1])), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    comp = comp[idx]
    return idx[comp == np.argmax(np.bincount(comp))]


def _fit_plane(p):
    """Unit normal (n_z ≥ 0) of the least-squares plane through points p (K, 3)."""
    _, _, vt = np.linalg.svd(p - p.mean(axis=0), full_matrices=False)
    n = vt[-1]
    return n if n[2] >= 0 else -n


def _plane_slopes(p, sz=None):
    """Weighted least-squares plane z = a x + b y + c through p (K, 3):
    the slopes (a, b) and their 2×2 covariance, from the heights' standard
    deviations ``sz`` (K,) where given, else from the residual scatter."""
    X = np.c_[p[:, 0] - p[:, 0].mean(), p[:, 1] - p[:, 1].mean(), np.ones(len(p))]
    w = np.ones(len(p)) if sz is None else 1.0 / np.maximum(np.asarray(sz, float), 1e-3) ** 2
    A = X.T @ (w[:, None] * X)
    coef = np.linalg.solve(A, X.T @ (w * p[:, 2]))
    cov = np.linalg.inv(A)
    if sz is None:
        res = p[:, 2] - X @ coef
        cov = cov * float(res @ res) / max(len(p) - 3, 1)
    return coef[:2], cov[:2, :2]


def _normal_from_slopes(ab):
    n = np.array([-ab[0], -ab[1], 1.0])
    return n / np.linalg.norm(n)


def _kink_sd(planes, n_draws=400, seed=0):
    """Standard deviation (°) of the angle between two fitted planes, by
    drawing their slopes from their covariances (``planes``: two
    :func:`_plane_slopes` results)."""
    rng = np.random.default_rng(seed)
    draws = [rng.multivariate_normal(ab, cov, n_draws) for ab, cov in planes]
    n = [np.c_[-d[:, 0], -d[:, 1], np.ones(n_draws)] for d in draws]
    n = [v / np.linalg.norm(v, axis=1, keepdims=True) for v in n]
    a = np.degrees(np.arccos(np.clip(np.abs(np.sum(n[0] * n[1], axis=1)), 0, 1)))
    return float(np.std(a))


def _rotation(a, b):
    """Rotation matrix taking unit vector a onto b about a × b (identity if parallel)."""
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-12:
        return np.eye(3)
    k = axis / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


def _in_plane_frame(m):
    """Right-handed in-plane axes (e1, e2) of the plane with normal m; e1 is +x
    projected into the plane, so a flat sheet keeps the image frame."""
    for ax in (np.array([1.0, 0, 0]), np.array([0, 1.0, 0])):
        e1 = ax - np.dot(ax, m) * m
        if np.linalg.norm(e1) > 1e-6:
            e1 /= np.linalg.norm(e1)
            return e1, np.cross(m, e1)
    raise AssertionError("unreachable")


def _binned(coord, z, bin_A):
    """Mean z in bins of width bin_A (anchored at coord 0) with ≥ 3 atoms."""
    if len(coord) == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0, int)
    k = np.floor(coord / bin_A).astype(int)
    u, inv, cnt = np.unique(k, return_inverse=True, return_counts=True)
    mean = np.bincount(inv, weights=z) / cnt
    ok = cnt >= _MIN_BIN_ATOMS
    return (u[ok] + 0.5) * bin_A, mean[ok], cnt[ok]


def _profile(coord, z, bin_A):
    c, m, n = _binned(coord, z, bin_A)
    return {"coord_A": np.asarray(coord, float), "z_A": np.asarray(z, float),
            "bin_centre_A": c, "bin_mean_z_A": m, "bin_count": n}


def _validate(positions, network, band_A, exclude_A, min_grain_atoms, bin_A):
    try:
        pos = np.asarray(positions, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"positions must be a numeric (N, 3) array of x, y, z in Å ({e})") \
            from None
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise ValueError(
            f"positions must have shape (N, 3) (x, y, z in Å), got {pos.shape}; for a 2D "
            "model add a zero z column: np.c_[xy, np.zeros(len(xy))]")
    if len(pos) == 0:
        raise ValueError("positions is empty: give at least one atom")
    bad = ~np.all(np.isfinite(pos), axis=1)
    if bad.any():
        raise ValueError(
            f"positions contain NaN or infinite values in {bad.sum()} atom(s) (first: "
            f"{np.flatnonzero(bad)[:5].tolist()}); drop them first, e.g. "
            "positions[np.isfinite(positions).all(axis=1)]")
    for name, v, ok in (("band_A", band_A, band_A > 0), ("bin_A", bin_A, bin_A > 0),
                        ("exclude_A", exclude_A, exclude_A >= 0),
                        ("min_grain_atoms", min_grain_atoms, min_grain_atoms >= 1)):
        if not ok:
            raise ValueError(f"{name} must be {'>= 0' if name == 'exclude_A' else '> 0'}, "
                             f"got {v}")
    if network is None:
        network = bond_network(pos)
    elif not isinstance(network, Network) or network.n_atoms != len(pos):
        n = getattr(network, "n_atoms", "?")
        raise ValueError(f"network must be a Network built on these {len(pos)} atoms "
                         f"(got one for {n}); pass network=None or bond_network(positions)")
    return pos, network


def _hexagonal_atoms(net):
    """(N,) bool: the atom is in at least one hexagon and in no other ring."""
    in_hex = np.zeros(net.n_atoms, bool)
    for r in net.rings:
        if len(r) == 6:
            in_hex[r] = True
    return in_hex & ~net.non_hexagonal()


def _find_grains(pos, net, min_grain_atoms):
    """The grains as atom index arrays, largest first (one or none without a
    boundary), and why there is no boundary (None when two grains were found)."""
    n = len(pos)
    bonds = net.bonds
    xy = pos[:, :2]
    cand = _hexagonal_atoms(net)
    # local orientation: sum of the bonds' lattice phases over the atom and its
    # hexagonal neighbours (3 → ~9 bonds: less noise, boundary atoms left out)
    ph = _lattice_phase(xy[bonds[:, 1]] - xy[bonds[:, 0]]) if len(bonds) else np.zeros(0)
    own = np.zeros(n, complex)
    np.add.at(own, bonds[:, 0], ph)
    np.add.at(own, bonds[:, 1], ph)
    local = own.copy()
    for a, b in ((0, 1), (1, 0)):
        both = cand[bonds[:, a]] & cand[bonds[:, b]]
        np.add.at(local, bonds[both, a], own[bonds[both, b]])
    cand &= np.abs(local) > 1e-9
    psi = np.full(n, np.nan)
    psi[cand] = np.degrees(np.angle(local[cand])) / 6
    grains, why = [], (f"two lattice orientations were looked for among the atoms in "
                       f"hexagons, but only {int(cand.sum())} of {n} atoms are")
    if cand.sum() >= 2:
        grains, why = _two_grains(psi, cand, bonds, n, min_grain_atoms)
    if len(grains) < 2:
        # no boundary: one grain, the largest connected patch of hexagons
        g = _largest_component(cand, bonds, n)
        grains = [g] if len(g) >= max(min_grain_atoms, 3) else []
    return grains, why


def _two_grains(psi, cand, bonds, n, min_grain_atoms):
    """The two orientation clusters' grains (each its largest connected patch),
    or fewer and the reason."""
    lab = np.full(n, -1)
    lab[cand] = _two_clusters(psi[cand])
    grains, found = [], []
    for k in (0, 1):
        g = _largest_component(lab == k, bonds, n)
        found.append((len(g), int((lab == k).sum()), _circ_mean(psi[lab == k])
                      if (lab == k).any() else float("nan")))
        if len(g) >= min_grain_atoms and len(g) >= _MIN_GRAIN_FRACTION * (lab == k).sum():
            grains.append(g)
    grains.sort(key=len, reverse=True)
    if len(grains) == 2:
        d = abs(_circ_diff(_circ_mean(psi[grains[0]]), _circ_mean(psi[grains[1]])))
        if d <= _MIN_DIFF_DEG:
            return [], (f"two patches of lattice, but their orientations differ by {d:.2f}° "
                        f"(≤ {_MIN_DIFF_DEG:g}°: one grain)")
        return grains, None
    parts = "; ".join(f"{c} atoms at {o:.1f}°, its largest connected patch {g}" for g, c, o in found)
    return grains, (f"two lattice orientations were looked for ({parts}); a grain needs a "
                    f"connected patch of ≥ {min_grain_atoms} atoms holding at least "
                    f"{_MIN_GRAIN_FRACTION:.0%} of its orientation's atoms")


def _fit_line(pos, net, grains):
    """Point, direction and atoms of the boundary line between two grains, or None."""
    n = len(pos)
    xy = pos[:, :2]
    d = [cKDTree(xy[g]).query(xy)[0] for g in grains]
    near_both = (d[0] < _NEAR_A) & (d[1] < _NEAR_A)
    atoms = net.non_hexagonal() & near_both
    source = "non-hexagonal rings"
    if atoms.sum() < _MIN_LINE_ATOMS:
        # e.g. a low-angle boundary whose lattices join directly: the grains' contact
        in_g = [np.isin(np.arange(n), g) for g in grains]
        atoms |= (in_g[0] & (d[1] < _NEAR_A)) | (in_g[1] & (d[0] < _NEAR_A))
        source = "grain contact"
    if atoms.sum() < 2:
        return None, None, atoms, "none"
    p = xy[atoms]
    point = p.mean(axis=0)
    w, v = np.linalg.eigh(np.cov((p - point).T))
    direction = v[:, np.argmax(w)]
    if direction[1] < -1e-12 or (abs(direction[1]) <= 1e-12 and direction[0] < 0):
        direction = -direction
    return point, direction, atoms, source


def analyze_boundary(positions, network=None, *, sigma_z_A=None, band_A=10.0, exclude_A=5.0,
                     min_grain_atoms=30, bin_A=2.5) -> BoundaryReport:
    """Misorientation, kink angle and corrugation of a 3D grain boundary.

    Parameters
    ----------
    positions : (N, 3) array_like
        Atom positions (x, y, z) in Å, z out of plane.
    network : Network, optional
        Bonds and rings of the atoms; ``bond_network(positions)`` if None.
    sigma_z_A : (N,) array_like, optional
        Standard deviation of each atom's height (Å), e.g. a 3D model's
        ``uncertainties[:, 2]``: the grains' planes are then fitted weighted
        by 1/σz², and α's standard deviation comes from them.
    band_A : float
        Half width (Å, in projection) of the band around the boundary line
        whose atoms make the profile along the boundary and Δz.
    exclude_A : float
        Atoms closer than this (Å, in projection) to the boundary line are left
        out of the grains' plane fits and of θ (the lattice is strained there).
    min_grain_atoms : int
        A grain needs at least this many atoms.
    bin_A : float
        Bin width (Å) of the binned height profiles.

    Returns
    -------
    BoundaryReport

    Raises
    ------
    ValueError
        If `positions` is not a finite (N, 3) array, a parameter is out of
        range or `network` does not belong to `positions`.

    Notes
    -----
    How grains, the line, θ, α and the heights are found: see the module's
    notes (:mod:`napari_grain3d.core.analysis`).
    """
    pos, net = _validate(positions, network, band_A, exclude_A, min_grain_atoms, bin_A)
    n = len(pos)
    params = {"band_A": float(band_A), "exclude_A": float(exclude_A),
              "min_grain_atoms": int(min_grain_atoms), "bin_A": float(bin_A),
              "network": dict(net.params)}
    sz = _height_sd(sigma_z_A, n)
    params["plane_weights"] = "1/sigma_z^2" if sz is not None else "equal"
    grains, why = _find_grains(pos, net, int(min_grain_atoms))
    point, direction, line_atoms, dist, along, labels, grains = _line_and_grains(
        pos, net, grains, params)
    if why is not None:
        params["no_boundary_because"] = why
    far = np.ones(n, bool) if dist is None else np.abs(dist) > exclude_A
    fit_sets, planes, normals = _grain_planes(pos, grains, far, sz)
    orient = _orientations(pos, net, grains, fit_sets, normals)
    theta = alpha = alpha_sd = None
    if len(grains) == 2:
        theta = float(abs(_circ_diff(orient[0], orient[1])))
        alpha = float(np.degrees(np.arccos(np.clip(abs(normals[0] @ normals[1]), 0, 1))))
        if all(len(f) >= 4 for f in fit_sets):
            alpha_sd = _kink_sd(planes)
    delta, delta_raw, along_p, across_p = _heights(dist, along, pos[:, 2], band_A, bin_A)
    return BoundaryReport(
        theta_deg=theta, kink_angle_deg=alpha, kink_angle_sd_deg=alpha_sd,
        sigma_z_A=float(np.std(pos[:, 2])),
        delta_z_A=delta, delta_z_raw_A=delta_raw, n_atoms=n,
        boundary_point_A=point, boundary_direction=direction, grain_labels=labels,
        grain_orientation_deg=orient, plane_normals=normals,
        profile_along=along_p, profile_across=across_p, line_atoms=line_atoms,
        params=params)


def _height_sd(sigma_z_A, n):
    """``sigma_z_A`` checked: one finite positive height sd per atom, or None."""
    if sigma_z_A is None:
        return None
    sz = np.asarray(sigma_z_A, float).reshape(-1)
    if sz.shape != (n,) or not np.all(np.isfinite(sz) & (sz > 0)):
        raise ValueError(f"sigma_z_A must hold one finite positive height uncertainty (Å) "
                         f"per atom: {n} expected, got shape {np.shape(sigma_z_A)}")
    return sz


def _line_and_grains(pos, net, grains, params):
    """The boundary line (point, direction, its atoms), each atom's distance
    across and along it, and the grain labels (grain 0 on the line's negative
    side; the remaining hexagonal atoms join the grain on their side)."""
    n = len(pos)
    xy = pos[:, :2]
    point = direction = None
    line_atoms = np.zeros(n, bool)
    dist = along = None
    if len(grains) == 2:
        point, direction, line_atoms, params["line_from"] = _fit_line(pos, net, grains)
        if point is not None:
            normal = np.array([direction[1], -direction[0]])
            dist, along = (xy - point) @ normal, (xy - point) @ direction
            if dist[grains[0]].mean() > dist[grains[1]].mean():
                grains = grains[::-1]
    labels = np.full(n, -1)
    for k, g in enumerate(grains):
        labels[g] = k
    if dist is not None:
        # noise puts interior atoms into the other cluster; leaving them out would
        # bias each grain's orientation away from the other's, so the remaining
        # hexagonal-ring atoms join the grain on their side of the line
        rest = (labels < 0) & _hexagonal_atoms(net)
        labels[rest] = (dist[rest] > 0).astype(int)
        grains = [np.flatnonzero(labels == k) for k in (0, 1)]
    return point, direction, line_atoms, dist, along, labels, grains


def _grain_planes(pos, grains, far, sz):
    """Each grain's atoms for its plane (those far from the line, or the whole
    grain when fewer than 3 are), the planes' slopes and their normals."""
    fit_sets = []
    for g in grains:
        sel = g[far[g]]
        fit_sets.append(sel if len(sel) >= 3 else g)
    # z regressed on (x, y): a reconstruction's heights are 2-3× less certain
    # than its in-plane positions, and an orthogonal (SVD) fit, which treats
    # them alike, scattered α by 0.54° against 0.30° on a 13° boundary
    planes = [_plane_slopes(pos[f], None if sz is None else sz[f]) if len(f) >= 3 else None
              for f in fit_sets]
    normals = [_fit_plane(pos[f]) if pl is None else _normal_from_slopes(pl[0])
               for f, pl in zip(fit_sets, planes)]
    return fit_sets, planes, normals


def _orientations(pos, net, grains, fit_sets, normals):
    """Each grain's lattice orientation (degrees), its bonds unfolded into the
    plane of the mean normal."""
    orient = []
    if not normals:
        return orient
    n = len(pos)
    m = normals[0] if len(normals) == 1 else normals[0] + normals[1]
    m = m / np.linalg.norm(m)
    e1, e2 = _in_plane_frame(m)
    for k, (g, nk) in enumerate(zip(grains, normals)):
        inside = np.zeros(n, bool)
        inside[fit_sets[k]] = True
        b = net.bonds[inside[net.bonds[:, 0]] & inside[net.bonds[:, 1]]]
        v = (pos[b[:, 1]] - pos[b[:, 0]]) @ _rotation(nk, m).T
        s = _lattice_phase(np.c_[v @ e1, v @ e2]).sum()
        orient.append(float(_circ_diff(np.degrees(np.angle(s)) / 6, 0.0)))
    return orient


def _heights(dist, along, z, band_A, bin_A):
    """Δz (binned along the line), its unbinned twin, and both profiles."""
    delta = delta_raw = None
    empty = _profile(np.zeros(0), np.zeros(0), bin_A)
    along_p, across_p = empty, dict(empty)
    if dist is not None:
        band = np.abs(dist) <= band_A
        along_p = _profile(along[band], z[band], bin_A)
        across_p = _profile(dist, z, bin_A)
        if band.any():
            delta_raw = float(np.ptp(z[band]))
        if len(along_p["bin_mean_z_A"]) >= 2:
            delta = float(np.ptp(along_p["bin_mean_z_A"]))
    return delta, delta_raw, along_p, across_p


#: draws of the atoms' uncertainties behind θ's, Δz's and σz's standard deviations
UNCERTAINTY_DRAWS = 50


def analyze_model(model, *, draws: int = UNCERTAINTY_DRAWS, seed: int = 0,
                  **kwargs) -> BoundaryReport:
    """:func:`analyze_boundary` of a 3D model (a :class:`Model3D`), with
    uncertainties where every atom has finite positive ones
    (``model.uncertainties``, (N, 3) Å): the grains' planes are weighted by
    the heights' (α's standard deviation follows from them), and θ, Δz and σz
    are measured again on ``draws`` copies of the model whose atoms are
    displaced by independent normal draws of their σ (x, y, z), with the
    bond network held, for their standard deviations (see the module notes).

    Parameters
    ----------
    model : Model3D
        The 3D model: its ``positions`` ((N, 3) Å) and, optionally, its
        ``uncertainties`` ((N, 3) Å).
    draws : int, optional
        Number (≥ 0) of displaced copies measured for the standard deviations;
        fewer than 2 gives none (only ``sigma_z_corrected_A``).
    seed : int, optional
        Seed of the random draws.
    **kwargs
        ``network`` (a :class:`Network`, held for all draws; ``bond_network`` of
        the positions if None or absent) and the keywords of :func:`analyze_boundary`
        but ``sigma_z_A`` (``band_A``, ``exclude_A``, ``min_grain_atoms``, ``bin_A``).

    Returns
    -------
    BoundaryReport
        The measurement of the undisplaced model, with ``theta_sd_deg``,
        ``delta_z_sd_A``, ``sigma_z_sd_A`` and ``sigma_z_corrected_A`` filled
        in when the model has uncertainties, and ``params["uncertainty"]``
        describing the draws.

    Raises
    ------
    ValueError
        If `draws` is not a whole number ≥ 0.
    """
    if not (isinstance(draws, (int, np.integer)) and draws >= 0):
        raise ValueError(f"draws must be a whole number ≥ 0, got {draws!r}")
    pos = np.asarray(model.positions, float)
    u = getattr(model, "uncertainties", None)
    sig = None
    if u is not None and np.shape(u) == pos.shape:
        u = np.asarray(u, float)
        if np.all(np.isfinite(u) & (u > 0)):
            sig = u
    net = kwargs.pop("network", None)
    net = bond_network(pos) if net is None else net
    sz = None if sig is None else sig[:, 2]
    rep = analyze_boundary(pos, net, sigma_z_A=sz, **kwargs)
    if sig is None:
        return rep
    rep.sigma_z_corrected_A = float(np.sqrt(max(rep.sigma_z_A**2 - np.mean(sz**2), 0.0)))
    if draws < 2:
        return rep
    rng = np.random.default_rng(seed)
    th, dz, sd_z = [], [], []
    for _ in range(int(draws)):
        r = analyze_boundary(pos + rng.normal(size=pos.shape) * sig, net, sigma_z_A=sz,
                             **kwargs)
        sd_z.append(r.sigma_z_A)
        if rep.has_boundary and r.has_boundary:
            th.append(r.theta_deg)
        if rep.delta_z_A is not None and r.delta_z_A is not None:
            dz.append(r.delta_z_A)

    def sd(v):
        return float(np.std(v, ddof=1)) if len(v) >= max(2, draws // 2) else None

    rep.theta_sd_deg = sd(th) if rep.has_boundary else None
    rep.delta_z_sd_A = sd(dz) if rep.delta_z_A is not None else None
    rep.sigma_z_sd_A = sd(sd_z)
    rep.params["uncertainty"] = {
        "draws": int(draws), "seed": int(seed),
        "from": "the atoms' own sigma (x, y, z), independent draws, network held",
        "rms_sigma_z_A": float(np.sqrt(np.mean(sz**2)))}
    return rep


def plus_minus(sd, unit: str = "") -> str:
    """A standard deviation as text.

    Parameters
    ----------
    sd : float or None
        The standard deviation.
    unit : str, optional
        Its unit, e.g. ``"°"`` or ``" Å"``.

    Returns
    -------
    str
        E.g. ``" ± 0.31°"``; empty when ``sd`` is None or not finite.
    """
    return "" if sd is None or not np.isfinite(sd) else f" ± {sd:.2f}{unit}"
