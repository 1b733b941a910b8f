"""Known structures (ground truths): graphene, tilt grain boundaries, kinks, bumps.

All coordinates in Å, ``(x, y, z)`` in the sample frame at zero tilt.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .constants import A_GRAPHENE_A, HONEYCOMB_BOND_A

__all__ = ["Structure", "graphene", "grain_boundary", "misorientation_of",
           "add_ripple_and_slope", "add_kink", "add_bump", "add_stone_wales", "graphene_cell", "tilt_bicrystal",
           "fold_periodic", "periodic_images", "add_dimer", "add_vacancy", "add_flower"]

A_GRAPHENE = A_GRAPHENE_A        # lattice constant, Å (core.constants)
CC_BOND = HONEYCOMB_BOND_A


@dataclass
class Structure:
    """Atoms in 3D.

    Parameters
    ----------
    positions : (N, 3) array_like
        ``(x, y, z)`` in Å (reshaped to (N, 3)).
    Z : int or (N,) array_like
        Atomic numbers (a scalar is broadcast to every atom).
    info : dict, optional
        How the structure was built (``"kind"``, angles, cell ...).
    """

    positions: np.ndarray
    Z: np.ndarray
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        self.positions = np.asarray(self.positions, dtype=float).reshape(-1, 3)
        self.Z = np.broadcast_to(np.asarray(self.Z, dtype=int), (len(self.positions),)).copy()

    def __len__(self):
        return len(self.positions)

    def crop(self, xmin, xmax, ymin, ymax) -> "Structure":
        """The atoms with ``xmin <= x < xmax`` and ``ymin <= y < ymax``.

        Parameters
        ----------
        xmin, xmax, ymin, ymax : float
            The rectangle in Å.

        Returns
        -------
        Structure
            A new structure with a copy of :attr:`info`.
        """
        x, y = self.positions[:, 0], self.positions[:, 1]
        keep = (x >= xmin) & (x < xmax) & (y >= ymin) & (y < ymax)
        return Structure(self.positions[keep], self.Z[keep], dict(self.info))

    def to_ase(self):
        """The structure as ASE atoms (requires ASE).

        Returns
        -------
        ase.Atoms
            Atoms with these atomic numbers and positions (Å), no cell.
        """
        from ase import Atoms

        return Atoms(numbers=self.Z, positions=self.positions)


def _lattice(angle_deg, xmin, xmax, ymin, ymax, origin=(0.0, 0.0)):
    """Graphene atoms (2D) rotated by ``angle_deg`` covering the rectangle."""
    a = A_GRAPHENE
    a1 = np.array([a, 0.0])
    a2 = np.array([a / 2, a * math.sqrt(3) / 2])
    basis = np.array([[0.0, 0.0], (a1 + a2) / 3])
    c, s = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    rot = np.array([[c, -s], [s, c]])
    half = math.hypot(xmax - xmin, ymax - ymin)
    n = int(half / (a * math.sqrt(3) / 2)) + 3
    i, j = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1), indexing="ij")
    cells = i.reshape(-1, 1) * a1 + j.reshape(-1, 1) * a2
    pts = (cells[:, None, :] + basis[None]).reshape(-1, 2)
    centre = np.array([(xmin + xmax) / 2, (ymin + ymax) / 2])
    pts = pts @ rot.T + centre + np.asarray(origin)
    keep = (pts[:, 0] >= xmin) & (pts[:, 0] < xmax) & (pts[:, 1] >= ymin) & (pts[:, 1] < ymax)
    return pts[keep]


def graphene(size=(80.0, 80.0), angle_deg: float = 0.0, origin=(0.0, 0.0)) -> Structure:
    """Flat pristine graphene filling a rectangle from the origin.

    Parameters
    ----------
    size : tuple of float, optional
        ``(width_x, height_y)`` of the rectangle in Å.
    angle_deg : float, optional
        Lattice rotation in degrees, +x toward +y.
    origin : tuple of float, optional
        Shift of the lattice in Å.

    Returns
    -------
    Structure
        Carbon atoms at z = 0, ``info["kind"] = "graphene"``.
    """
    pts = _lattice(angle_deg, 0.0, size[0], 0.0, size[1], origin)
    return Structure(np.c_[pts, np.zeros(len(pts))], 6, {"kind": "graphene"})


def misorientation_of(n: int, m: int) -> float:
    """Misorientation of the symmetric tilt boundary whose boundary vector is
    ``n a1 + m a2`` in one grain and ``m a1 + n a2`` in the other.

    Parameters
    ----------
    n, m : int
        The boundary vector's lattice coordinates.

    Returns
    -------
    float
        The misorientation θ in degrees, folded into [0, 30].
    """
    ang = math.degrees(math.atan2(m * math.sqrt(3) / 2, n + m / 2))
    theta = abs(2 * (30.0 - ang)) % 60.0
    return min(theta, 60.0 - theta)


def _merge_close(pts, d_min):
    """Replace pairs closer than ``d_min`` by their midpoint until none is left."""
    pts = np.asarray(pts, float)
    while True:
        tree = cKDTree(pts)
        pairs = tree.query_pairs(d_min, output_type="ndarray")
        if len(pairs) == 0:
            return pts
        used = np.zeros(len(pts), bool)
        merged, drop = [], []
        for i, j in pairs:
            if used[i] or used[j]:
                continue
            used[i] = used[j] = True
            merged.append((pts[i] + pts[j]) / 2)
            drop += [i, j]
        pts = np.vstack([np.delete(pts, drop, axis=0), merged])


def grain_boundary(theta_deg: float | None = None, lattice_vector=None,
                   size=(80.0, 80.0), boundary_x: float | None = None,
                   merge_below_A: float = 1.2, shift_along_A: float = 0.0) -> Structure:
    """Flat symmetric tilt grain boundary along y at ``x = boundary_x``.

    Give either the misorientation ``theta_deg`` or a ``lattice_vector = (n, m)``
    (the boundary runs along ``n a1 + m a2`` in the left grain and
    ``m a1 + n a2`` in the right one, see :func:`misorientation_of`).  The left
    grain is rotated by ``+θ/2``, the right one by ``−θ/2``; atoms closer than
    ``merge_below_A`` across the seam are merged.

    Parameters
    ----------
    theta_deg : float, optional
        Misorientation θ in degrees, in [0, 60].
    lattice_vector : tuple of int, optional
        ``(n, m)``, instead of ``theta_deg``.
    size : tuple of float, optional
        ``(width_x, height_y)`` in Å.
    boundary_x : float, optional
        x of the boundary in Å (default the middle of the width).
    merge_below_A : float, optional
        Atoms closer than this (Å) are replaced by their midpoint.
    shift_along_A : float, optional
        Rigid shift of the right grain along y in Å.

    Returns
    -------
    Structure
        Flat (z = 0) carbon atoms; ``info`` holds ``theta_deg``,
        ``boundary_x`` and the two grains' angles.

    Raises
    ------
    ValueError
        Unless exactly one of ``theta_deg`` and ``lattice_vector`` is given,
        or if θ is outside [0, 60].
    """
    if (theta_deg is None) == (lattice_vector is None):
        raise ValueError("give exactly one of theta_deg or lattice_vector")
    if lattice_vector is not None:
        theta_deg = misorientation_of(*lattice_vector)
    if not 0 <= theta_deg <= 60:
        raise ValueError(f"theta_deg must be in [0, 60], got {theta_deg}")
    W, H = size
    xb = W / 2 if boundary_x is None else boundary_x
    left = _lattice(theta_deg / 2, 0.0, xb, 0.0, H)
    right = _lattice(-theta_deg / 2, xb, W, 0.0, H, origin=(0.0, shift_along_A))
    pts = _merge_close(np.vstack([left, right]), merge_below_A)
    info = {"kind": "grain_boundary", "theta_deg": float(theta_deg), "boundary_x": float(xb),
            "angle_left_deg": theta_deg / 2, "angle_right_deg": -theta_deg / 2}
    return Structure(np.c_[pts, np.zeros(len(pts))], 6, info)


def add_kink(structure: Structure, kink_deg: float, line_x: float | None = None) -> Structure:
    """Fold the sheet along the line ``x = line_x`` so that the two halves meet
    at ``kink_deg`` (a roof, raised at the line); bond lengths are preserved.

    Parameters
    ----------
    structure : Structure
        The sheet (not modified).
    kink_deg : float
        The kink angle in degrees.
    line_x : float, optional
        x of the fold line in Å (default ``info["boundary_x"]``, else the
        atoms' mean x).

    Returns
    -------
    Structure
        The folded copy, mean height 0, with ``kink_deg`` and ``kink_line_x``
        in ``info``.
    """
    s = Structure(structure.positions.copy(), structure.Z.copy(), dict(structure.info))
    xb = s.info.get("boundary_x", s.positions[:, 0].mean()) if line_x is None else line_x
    half = math.radians(kink_deg) / 2
    dx = s.positions[:, 0] - xb
    s.positions[:, 0] = xb + dx * math.cos(half)
    s.positions[:, 2] += -np.abs(dx) * math.sin(half)
    s.positions[:, 2] -= s.positions[:, 2].mean()
    s.info.update(kink_deg=float(kink_deg), kink_line_x=float(xb))
    return s


def add_bump(structure: Structure, height_A: float, width_A: float, centre=None) -> Structure:
    """Add a Gaussian bump ``z += h exp(−r²/2w²)`` centred at ``centre``.

    Parameters
    ----------
    structure : Structure
        The sheet (not modified).
    height_A : float
        The bump's height h in Å.
    width_A : float
        Its standard deviation w in Å.
    centre : (2,) array_like, optional
        ``(x, y)`` of the centre in Å (default the atoms' mean).

    Returns
    -------
    Structure
        The bumped copy.
    """
    s = Structure(structure.positions.copy(), structure.Z.copy(), dict(structure.info))
    c = s.positions[:, :2].mean(axis=0) if centre is None else np.asarray(centre, float)
    r2 = np.sum((s.positions[:, :2] - c) ** 2, axis=1)
    s.positions[:, 2] += height_A * np.exp(-r2 / (2 * width_A**2))
    s.info.update(bump_height_A=float(height_A), bump_width_A=float(width_A))
    return s


def add_stone_wales(structure: Structure, centre=None) -> Structure:
    """Rotate the C–C bond nearest ``centre`` by 90° in-plane about its
    midpoint: the 55-77 Stone–Wales defect (two pentagons, two heptagons).

    Parameters
    ----------
    structure : Structure
        The sheet (not modified).
    centre : (2,) array_like, optional
        ``(x, y)`` in Å (default the atoms' mean).

    Returns
    -------
    Structure
        The copy with the bond rotated; the bond's midpoint is appended to
        ``info["stone_wales"]``.

    Raises
    ------
    ValueError
        If the structure has no C–C bond.
    """
    s = Structure(structure.positions.copy(), structure.Z.copy(), dict(structure.info))
    xy = s.positions[:, :2]
    c = xy.mean(axis=0) if centre is None else np.asarray(centre, float)
    tree = cKDTree(xy)
    pairs = tree.query_pairs(CC_BOND * 1.1, output_type="ndarray")
    if len(pairs) == 0:
        raise ValueError("no C–C bond to rotate")
    mid = (xy[pairs[:, 0]] + xy[pairs[:, 1]]) / 2
    i, j = pairs[np.argmin(np.sum((mid - c) ** 2, axis=1))]
    m = (xy[i] + xy[j]) / 2
    for k in (i, j):
        d = xy[k] - m
        s.positions[k, :2] = m + np.array([-d[1], d[0]])
    s.info.setdefault("stone_wales", []).append([float(m[0]), float(m[1])])
    return s


# --------------------------------------------------------------------------
# Periodic starting geometries for relaxation (see core/relax.py)
# --------------------------------------------------------------------------

def periodic_images(structure: Structure, margin_A: float, cell=None) -> Structure:
    """The atoms of a cell periodic in x and y plus their images within
    ``margin_A`` outside it (so that rings across the cell's faces close).

    Parameters
    ----------
    structure : Structure
        The atoms of one periodic cell.
    margin_A : float
        How far outside the cell images are kept, in Å.
    cell : (2,) array_like, optional
        ``[Lx, Ly]`` in Å, from the cell's low corner
        ``info["cell_origin_A"]`` (default the atoms' minimum); defaults to
        ``structure.info["cell_A"]``.

    Returns
    -------
    Structure
        The atoms and their images; ``info["image_of"]`` gives, for every
        atom, the index of its original.
    """
    L = np.asarray(structure.info["cell_A"] if cell is None else cell, float)
    pos = structure.positions
    o = np.asarray(structure.info.get("cell_origin_A", pos[:, :2].min(axis=0)), float)
    reps, idx = [], []
    for i in (-1, 0, 1):
        for j in (-1, 0, 1):
            p = pos.copy()
            p[:, :2] += [i * L[0], j * L[1]]
            rel = p[:, :2] - o
            keep = np.all((rel >= -margin_A) & (rel < L + margin_A), axis=1)
            reps.append(p[keep])
            idx.append(np.flatnonzero(keep))
    info = dict(structure.info, image_of=np.concatenate(idx).tolist())
    return Structure(np.vstack(reps), structure.Z[np.concatenate(idx)], info)


def _wrapped_unique(pts, L, origin, d_min):
    """Wrap 2D points into the cell and drop one of every pair closer than
    ``d_min`` (periodic minimum image); later points are dropped first."""
    rel = np.mod(pts - origin, L)
    tree = cKDTree(rel, boxsize=L)
    drop = np.zeros(len(rel), bool)
    for i, j in sorted(tree.query_pairs(d_min), key=lambda p: -max(p)):
        if not (drop[i] or drop[j]):
            drop[max(i, j)] = True
    return rel[~drop] + origin, int(drop.sum())


def graphene_cell(min_size=(48.0, 48.0), angle_deg: float = 0.0,
                  lattice_A: float = A_GRAPHENE) -> Structure:
    """Flat graphene in a rectangular cell periodic in x and y (zigzag along x).

    Parameters
    ----------
    min_size : tuple of float, optional
        The cell is at least this large, ``(Lx, Ly)`` in Å.
    angle_deg : float, optional
        Only 0 is supported.
    lattice_A : float, optional
        Lattice constant in Å.

    Returns
    -------
    Structure
        Carbon atoms at z = 0; ``info["cell_A"]`` is the cell, from
        ``info["cell_origin_A"] = [0, 0]``.

    Raises
    ------
    NotImplementedError
        If ``angle_deg`` is not 0.
    """
    if angle_deg != 0.0:
        raise NotImplementedError("only angle_deg=0 gives a rectangular periodic cell")
    a, h = lattice_A, lattice_A * math.sqrt(3)
    nx, ny = math.ceil(min_size[0] / a), math.ceil(min_size[1] / h)
    basis = np.array([[0, 0], [a / 2, h / 6], [a / 2, h / 2], [0, 2 * h / 3]]) + [a / 4, h / 12]
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    cells = np.c_[i.ravel() * a, j.ravel() * h]
    pts = (cells[:, None, :] + basis[None]).reshape(-1, 2)
    info = {"kind": "graphene", "cell_A": [nx * a, ny * h], "cell_origin_A": [0.0, 0.0]}
    return Structure(np.c_[pts, np.zeros(len(pts))], 6, info)


def tilt_bicrystal(lattice_vector=(2, 1), width_A: float = 80.0, min_length_A: float = 48.0,
                   shift_along_A: float = 0.0, remove_below_A: float = 1.1) -> Structure:
    """Periodic symmetric tilt bicrystal with sharp seams, for relaxation.

    The cell is periodic in x and y.  The left grain (rotated by +θ/2) fills
    ``[0, W/2)``, the right grain (−θ/2) ``[W/2, W)``; so the cell holds two
    boundaries along y: the central one at ``x = W/2`` (``info["boundary_x"]``)
    and its partner at ``x = 0 ≡ W``, half a cell away.  Two boundaries in a
    periodic cell avoid free edges (which reconstruct and bend) and fixed ones
    (which strain the grains); the partner is far from the central one.

    Parameters
    ----------
    lattice_vector : tuple of int, optional
        ``(n, m)``: the boundary runs along ``n a1 + m a2`` of the left grain
        and ``m a1 + n a2`` of the right one; both have the length
        ``|v| = a √(n² + nm + m²)``, the period along y; θ is
        :func:`misorientation_of`.
    width_A : float, optional
        W, the cell's length across the boundaries, in Å.
    min_length_A : float, optional
        The cell's length along y is the smallest multiple of ``|v|`` that is
        at least this (Å).
    shift_along_A : float, optional
        Rigid shift of the right grain along y in Å (another seam).
    remove_below_A : float, optional
        Of two atoms closer than this (Å) across a seam, one is removed.

    Returns
    -------
    Structure
        Flat carbon atoms; ``info`` holds ``theta_deg``, ``cell_A``,
        ``boundary_x``, ``boundaries_x`` and ``removed_atoms`` among others.

    Raises
    ------
    ValueError
        If ``(n, m)`` are not two different non-negative integers.
    """
    n, m = (int(v) for v in lattice_vector)
    if n < 0 or m < 0 or n + m == 0 or n == m:
        raise ValueError(f"lattice_vector must be two different non-negative integers, got "
                         f"{lattice_vector!r} ((n, n) is no boundary)")
    theta = misorientation_of(n, m)
    ang = math.degrees(math.atan2(m * math.sqrt(3) / 2, n + m / 2))
    rot = 30.0 - ang           # brings n a1 + m a2 onto y (mod 60°) in the left grain
    period = A_GRAPHENE * math.sqrt(n * n + n * m + m * m)
    Ly = period * max(1, math.ceil(min_length_A / period - 1e-9))
    W = float(width_A)
    # a generic offset keeps atoms off the cell faces
    left = _lattice(rot, 0.0, W / 2, -Ly, 2 * Ly, origin=(0.0137, 0.0291))
    right = _lattice(-rot, W / 2, W, -Ly, 2 * Ly, origin=(0.0137, 0.0291 + shift_along_A))
    left = left[(left[:, 1] >= 0) & (left[:, 1] < Ly)]
    right = right[(right[:, 1] >= 0) & (right[:, 1] < Ly)]
    pts, removed = _wrapped_unique(np.vstack([left, right]), np.array([W, Ly]),
                                   np.zeros(2), remove_below_A)
    info = {"kind": "grain_boundary", "theta_deg": float(theta),
            "lattice_vector": [n, m], "boundary_x": W / 2, "boundaries_x": [0.0, W / 2],
            "boundary_direction_deg": 90.0, "angle_left_deg": rot, "angle_right_deg": -rot,
            "period_along_A": period, "cell_A": [W, Ly], "cell_origin_A": [0.0, 0.0],
            "seam": "sharp", "removed_atoms": removed}
    return Structure(np.c_[pts, np.zeros(len(pts))], 6, info)


def fold_periodic(structure: Structure, kink_deg: float) -> Structure:
    """Fold a periodic bicrystal into a triangular wave along x, a roof at the
    central boundary (``info["boundary_x"]``) and a valley at its partner half a
    cell away, so each boundary is kinked by ``kink_deg``; isometric.  The
    cell shrinks along x by cos(α/2).

    Parameters
    ----------
    structure : Structure
        A periodic bicrystal with ``info["cell_A"]`` and ``info["boundary_x"]``
        (as :func:`tilt_bicrystal` makes); not modified.
    kink_deg : float
        The kink angle α in degrees.

    Returns
    -------
    Structure
        The folded copy, mean height 0; ``info``'s cell, boundaries and
        defect positions follow the fold.
    """
    s = Structure(structure.positions.copy(), structure.Z.copy(), dict(structure.info))
    W, Ly = s.info["cell_A"]
    xb = s.info["boundary_x"]
    half = math.radians(kink_deg) / 2
    dx = (s.positions[:, 0] - xb + W / 2) % W - W / 2      # in [-W/2, W/2)
    s.positions[:, 0] = xb + dx * math.cos(half)
    s.positions[:, 2] += -np.abs(dx) * math.sin(half)
    s.positions[:, 2] -= s.positions[:, 2].mean()
    o = s.info.get("cell_origin_A", [0.0, 0.0])

    def fold_x(x):
        return float(xb + ((x - xb + W / 2) % W - W / 2) * math.cos(half))

    if "stone_wales" in s.info:
        s.info["stone_wales"] = [[fold_x(x), float(y)] for x, y in s.info["stone_wales"]]
    if "defect_centre" in s.info:
        s.info["defect_centre"] = [fold_x(s.info["defect_centre"][0]), s.info["defect_centre"][1]]
    s.info.update(kink_deg=float(kink_deg), kink_line_x=float(xb),
                  cell_A=[W * math.cos(half), Ly],
                  cell_origin_A=[xb - (xb - o[0]) * math.cos(half), o[1]],
                  boundaries_x=[float(xb - W / 2 * math.cos(half)), float(xb)])
    return s


def _hexagon_centre_near(xy, point):
    """Centre of the hexagon nearest ``point`` in a pristine lattice."""
    tree = cKDTree(xy)
    _, near = tree.query(point, 3)
    # the centre of a hexagon is CC_BOND from six atoms; try candidates around the nearest atom
    p = xy[near[0]]
    best, bd = None, np.inf
    for k in range(6):
        ang = math.radians(30 + 60 * k)
        c = p + CC_BOND * np.array([math.cos(ang), math.sin(ang)])
        d, _ = tree.query(c)
        if d > 0.9 * CC_BOND and np.linalg.norm(c - point) < bd:
            best, bd = c, np.linalg.norm(c - point)
    return best


def add_dimer(structure: Structure, centre=None, seed: int = 0) -> Structure:
    """Integrate a C₂ ad-dimer into the lattice (the inverse Stone–Wales
    defect, I₂(7557)): two atoms inserted across the hexagon nearest ``centre``,
    bonded to each other and to the two ends of two opposite bonds, which are
    opened; the hexagon becomes two pentagons sharing the dimer, the two
    hexagons beyond the opened bonds heptagons.  The start is slightly raised
    (it buckles out of plane when relaxed).

    Parameters
    ----------
    structure : Structure
        Pristine graphene around ``centre`` (not modified).
    centre : (2,) array_like, optional
        ``(x, y)`` in Å (default the atoms' mean).
    seed : int, optional
        Seed of the small random heights.

    Returns
    -------
    Structure
        The copy with two more atoms; ``info["defect_centre"]`` is the
        hexagon's centre.

    Raises
    ------
    ValueError
        If there is no pristine hexagon at ``centre``.
    """
    s = Structure(structure.positions.copy(), structure.Z.copy(), dict(structure.info))
    xy = s.positions[:, :2]
    c = _hexagon_centre_near(xy, xy.mean(axis=0) if centre is None else np.asarray(centre))
    d = xy - c
    r = np.hypot(d[:, 0], d[:, 1])
    ring = np.flatnonzero(np.abs(r - CC_BOND) < 0.1)
    if len(ring) != 6:
        raise ValueError("no pristine hexagon at the requested centre for the ad-dimer")
    # dimer along the direction of a bond midpoint of this hexagon
    ang = np.arctan2(d[ring, 1], d[ring, 0])
    mids = np.sort(ang)
    axis_ang = (mids[0] + mids[1]) / 2
    u = np.array([math.cos(axis_ang), math.sin(axis_ang)])
    v = np.array([-u[1], u[0]])
    for i in ring:
        along = d[i] @ u
        if abs(abs(along) - CC_BOND * math.sqrt(3) / 2) < 0.1:
            # ends of the two bonds that open: pushed apart across the axis
            s.positions[i, :2] += 0.5 * np.sign(d[i] @ v) * v
    rng = np.random.default_rng(seed)
    new = np.array([np.r_[c + 0.72 * u, 0.3], np.r_[c - 0.72 * u, 0.3]])
    s.positions[:, 2] += 0.3 * np.exp(-r**2 / (2 * 3.0**2)) + rng.normal(0, 0.01, len(s))
    s.positions = np.vstack([s.positions, new])
    s.Z = np.r_[s.Z, 6, 6]
    s.info.update(kind="addimer", defect_centre=[float(c[0]), float(c[1])])
    return s


def add_vacancy(structure: Structure, centre=None, seed: int = 0) -> Structure:
    """Remove the atom nearest ``centre``; small random heights break the
    mirror symmetry so the relaxation can find the 5–9 reconstruction.

    Parameters
    ----------
    structure : Structure
        The sheet (not modified).
    centre : (2,) array_like, optional
        ``(x, y)`` in Å (default the atoms' mean).
    seed : int, optional
        Seed of the small random displacements.

    Returns
    -------
    Structure
        The copy with one atom fewer; ``info["defect_centre"]`` is the
        removed atom's site.
    """
    s = Structure(structure.positions.copy(), structure.Z.copy(), dict(structure.info))
    xy = s.positions[:, :2]
    c = xy.mean(axis=0) if centre is None else np.asarray(centre, float)
    k = int(np.argmin(np.sum((xy - c) ** 2, axis=1)))
    rng = np.random.default_rng(seed)
    site = s.positions[k, :2].copy()
    keep = np.ones(len(s), bool)
    keep[k] = False
    s = Structure(s.positions[keep], s.Z[keep], s.info)
    near = np.linalg.norm(s.positions[:, :2] - site, axis=1) < 2.0
    s.positions[near, :2] += rng.normal(0, 0.05, (near.sum(), 2))
    s.positions[:, 2] += rng.normal(0, 0.01, len(s))
    s.info.update(kind="vacancy", defect_centre=[float(site[0]), float(site[1])])
    return s


def add_flower(structure: Structure, centre=None) -> Structure:
    """Rotate the 24 atoms of the coronene unit around the hexagon nearest
    ``centre`` by 30° (the flower defect of Cockayne et al. 2011: a central
    hexagon ringed by six pentagon–heptagon pairs once relaxed).

    Parameters
    ----------
    structure : Structure
        Pristine graphene around ``centre`` (not modified).
    centre : (2,) array_like, optional
        ``(x, y)`` in Å (default the atoms' mean).

    Returns
    -------
    Structure
        The rotated copy; ``info["defect_centre"]`` is the hexagon's centre.

    Raises
    ------
    ValueError
        If there is no pristine coronene unit at ``centre``.
    """
    s = Structure(structure.positions.copy(), structure.Z.copy(), dict(structure.info))
    xy = s.positions[:, :2]
    c = _hexagon_centre_near(xy, xy.mean(axis=0) if centre is None else np.asarray(centre))
    d = xy - c
    r = np.hypot(d[:, 0], d[:, 1])
    core = r < CC_BOND * math.sqrt(7) + 0.1            # 6 + 6 + 12 atoms
    if core.sum() != 24:
        raise ValueError("no pristine coronene unit at the requested centre for the flower")
    t = math.radians(30.0)
    R = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    s.positions[core, :2] = c + d[core] @ R.T
    s.info.update(kind="flower", defect_centre=[float(c[0]), float(c[1])])
    return s


def add_ripple_and_slope(structure: Structure, slope_deg: float, ripple_rms_A: float,
                         slope_axis_deg: float = 0.0, seed: int = 0) -> Structure:
    """A rippled, sloped field of view, as real samples are.

    Adds four plane-wave ripples (wavelengths 15–30 Å, random directions and
    phases) scaled to ``ripple_rms_A`` rms in z, then rotates the whole sheet
    by ``slope_deg`` about the in-plane axis at ``slope_axis_deg`` (degrees
    from +x toward +y), so that bond lengths are kept; mean height 0.

    Parameters
    ----------
    structure : Structure
        The sheet (not modified).
    slope_deg : float
        Rotation of the whole sheet in degrees.
    ripple_rms_A : float
        rms height of the ripples in Å (0 for none).
    slope_axis_deg : float, optional
        Direction of the rotation axis in degrees, +x toward +y.
    seed : int, optional
        Seed of the ripples' directions, wavelengths and phases.

    Returns
    -------
    Structure
        The rippled, sloped copy.
    """
    from .geometry import rotation_about_axis

    s = Structure(structure.positions.copy(), structure.Z.copy(), dict(structure.info))
    rng = np.random.default_rng(seed)
    xy = s.positions[:, :2]
    z = np.zeros(len(xy))
    for _ in range(4):
        k = rng.normal(size=2)
        k *= 2 * np.pi / rng.uniform(15.0, 30.0) / np.linalg.norm(k)
        z += np.cos(xy @ k + rng.uniform(0, 2 * np.pi))
    if ripple_rms_A > 0:
        s.positions[:, 2] += z * ripple_rms_A / z.std()
    c = s.positions.mean(axis=0)
    s.positions[:] = (s.positions - c) @ rotation_about_axis(slope_deg, slope_axis_deg).T + c
    s.positions[:, 2] -= s.positions[:, 2].mean()
    s.info.update(slope_deg=float(slope_deg), ripple_rms_A=float(ripple_rms_A))
    return s
