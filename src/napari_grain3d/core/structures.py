"""Known structures (ground truths): graphene, tilt grain boundaries, kinks, bumps.

All coordinates in Å, ``(x, y, z)`` in the sample frame at zero tilt.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["Structure", "graphene", "grain_boundary", "misorientation_of",
           "add_kink", "add_bump", "add_stone_wales"]

A_GRAPHENE = 2.46          # lattice constant, Å
CC_BOND = A_GRAPHENE / math.sqrt(3)


@dataclass
class Structure:
    """Atoms in 3D: ``positions`` (N, 3) in Å and atomic numbers ``Z`` (N,)."""

    positions: np.ndarray
    Z: np.ndarray
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        self.positions = np.asarray(self.positions, dtype=float).reshape(-1, 3)
        self.Z = np.broadcast_to(np.asarray(self.Z, dtype=int), (len(self.positions),)).copy()

    def __len__(self):
        return len(self.positions)

    def crop(self, xmin, xmax, ymin, ymax) -> "Structure":
        x, y = self.positions[:, 0], self.positions[:, 1]
        keep = (x >= xmin) & (x < xmax) & (y >= ymin) & (y < ymax)
        return Structure(self.positions[keep], self.Z[keep], dict(self.info))

    def to_ase(self):
        """As an :class:`ase.Atoms` (requires ASE)."""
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
    """Flat pristine graphene filling ``size = (width_x, height_y)`` Å from the origin."""
    pts = _lattice(angle_deg, 0.0, size[0], 0.0, size[1], origin)
    return Structure(np.c_[pts, np.zeros(len(pts))], 6, {"kind": "graphene"})


def misorientation_of(n: int, m: int) -> float:
    """Misorientation (deg, folded into [0, 30]) of the symmetric tilt boundary
    whose boundary vector is ``n a1 + m a2`` in one grain and ``m a1 + n a2`` in the other."""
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
    at ``kink_deg`` (a roof, raised at the line); bond lengths are preserved."""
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
    """Add a Gaussian bump ``z += h exp(−r²/2w²)`` centred at ``centre`` (x, y)."""
    s = Structure(structure.positions.copy(), structure.Z.copy(), dict(structure.info))
    c = s.positions[:, :2].mean(axis=0) if centre is None else np.asarray(centre, float)
    r2 = np.sum((s.positions[:, :2] - c) ** 2, axis=1)
    s.positions[:, 2] += height_A * np.exp(-r2 / (2 * width_A**2))
    s.info.update(bump_height_A=float(height_A), bump_width_A=float(width_A))
    return s


def add_stone_wales(structure: Structure, centre=None) -> Structure:
    """Rotate the C–C bond nearest ``centre`` (x, y) by 90° in-plane about its
    midpoint: the 55-77 Stone–Wales defect (two pentagons, two heptagons)."""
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
