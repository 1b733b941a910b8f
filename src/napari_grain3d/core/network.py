"""The bond network of a 2D (or 3D) atom model and its rings.

The paper's rules: atoms closer than 2 Å are bonded, no atom has more than
three neighbours and there are no three-membered rings; where the rules
conflict the shorter bond wins.  In projection two bonds may also cross (a
spurious atom, a strongly tilted patch): the shorter one wins there too, so
the network is planar and its rings are the faces of the embedding.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .constants import MAX_BOND_A

__all__ = ["MAX_BOND_A", "Network", "bond_network", "network_from_bonds"]



@dataclass
class Network:
    """Bonds and rings of an atom model.

    Parameters
    ----------
    positions : (N, 2) or (N, 3) ndarray
        The atoms the network was built on, in Å.
    bonds : (M, 2) int ndarray
        Atom index pairs ``i < j``.
    rings : list of int ndarray, optional
        Each ring's atoms in order around it.
    params : dict, optional
        The rules used.
    """

    positions: np.ndarray
    bonds: np.ndarray
    rings: list = field(default_factory=list)
    params: dict = field(default_factory=dict)

    @property
    def n_atoms(self) -> int:
        """Number of atoms."""
        return len(self.positions)

    @property
    def coordination(self) -> np.ndarray:
        """(N,) number of bonds of each atom."""
        return np.bincount(self.bonds.ravel(), minlength=self.n_atoms)

    @property
    def ring_sizes(self) -> np.ndarray:
        """(R,) number of atoms in each ring."""
        return np.array([len(r) for r in self.rings], int)

    @property
    def ring_centres(self) -> np.ndarray:
        """(R, 2) centroid (x, y) of each ring in Å."""
        if not self.rings:
            return np.zeros((0, 2))
        return np.array([self.positions[r, :2].mean(axis=0) for r in self.rings])

    @property
    def atom_rings(self) -> list:
        """For each atom, the indices of the rings it belongs to."""
        out = [[] for _ in range(self.n_atoms)]
        for k, r in enumerate(self.rings):
            for i in r:
                out[i].append(k)
        return out

    def atom_ring_sizes(self) -> list:
        """For each atom, the sorted sizes of its rings.

        Returns
        -------
        list of tuple of int
            One tuple per atom (empty for an atom in no ring).
        """
        sizes = self.ring_sizes
        return [tuple(sorted(sizes[r])) for r in self.atom_rings]

    def non_hexagonal(self) -> np.ndarray:
        """Atoms that belong to at least one ring that is not a hexagon.

        Returns
        -------
        (N,) bool ndarray
            True for those atoms.
        """
        bad = np.zeros(self.n_atoms, bool)
        for r in self.rings:
            if len(r) != 6:
                bad[r] = True
        return bad

    def neighbours(self) -> list:
        """Adjacency lists.

        Returns
        -------
        list of list of int
            For each atom, the indices of its bonded neighbours.
        """
        adj = [[] for _ in range(self.n_atoms)]
        for i, j in self.bonds:
            adj[i].append(int(j))
            adj[j].append(int(i))
        return adj

    def to_networkx(self):
        """The network as a :mod:`networkx` graph.

        Returns
        -------
        networkx.Graph
            Undirected; node attributes ``pos`` (Å), ``coordination`` and
            ``ring_sizes``; edge attribute ``length`` (Å).
        """
        import networkx as nx

        g = nx.Graph()
        coord = self.coordination
        rs = self.atom_ring_sizes()
        for i, p in enumerate(self.positions):
            g.add_node(i, pos=tuple(float(c) for c in p), coordination=int(coord[i]),
                       ring_sizes=rs[i])
        for i, j in self.bonds:
            g.add_edge(int(i), int(j),
                       length=float(np.linalg.norm(self.positions[i] - self.positions[j])))
        return g

    def bond_vectors(self) -> np.ndarray:
        """Start and end position of each bond (for drawing).

        Returns
        -------
        (M, 2, D) ndarray
            For each bond its two atoms' positions in Å (D = 2 or 3, as
            :attr:`positions`).
        """
        return np.stack([self.positions[self.bonds[:, 0]], self.positions[self.bonds[:, 1]]],
                        axis=1)

    def ring_size_counts(self) -> dict:
        """How many rings of each size.

        Returns
        -------
        dict of int to int
            ``{ring size: count}``.
        """
        u, c = np.unique(self.ring_sizes, return_counts=True)
        return {int(a): int(b) for a, b in zip(u, c)}


def _crosses(p, q, a, b) -> bool:
    """Do the open segments pq and ab cross (sharing an end is not crossing)?"""
    def orient(o, s, t):
        return (s[0] - o[0]) * (t[1] - o[1]) - (s[1] - o[1]) * (t[0] - o[0])
    d1, d2 = orient(a, b, p), orient(a, b, q)
    d3, d4 = orient(p, q, a), orient(p, q, b)
    return d1 * d2 < 0 and d3 * d4 < 0


def bond_network(positions, max_bond_A: float = MAX_BOND_A, max_neighbours: int = 3,
                 max_ring: int = 12) -> Network:
    """Bonds and rings of an atom model by the paper's rules.

    Parameters
    ----------
    positions : (N, 2) or (N, 3) array_like
        Atom positions in Å.  Bonds and rings are found in projection on (x, y).
    max_bond_A : float, optional
        Atoms closer than this (Å) are bond candidates.
    max_neighbours : int, optional
        At most this many bonds per atom.
    max_ring : int, optional
        Faces with more atoms than this are holes or the outside, not rings.

    Returns
    -------
    Network
        The kept bonds, the rings and the rules used.

    Notes
    -----
    Candidate bonds are taken shortest first; one is kept unless an atom
    already has ``max_neighbours`` bonds, the two atoms share a neighbour
    (a three-membered ring) or it crosses a kept bond.
    """
    pos = np.asarray(positions, dtype=float)
    if pos.ndim != 2 or pos.shape[1] not in (2, 3):
        raise ValueError(f"positions must have shape (N, 2) or (N, 3), got {pos.shape}")
    if not np.all(np.isfinite(pos)):
        raise ValueError("positions contain NaN or infinite values; drop those atoms first")
    if not max_bond_A > 0:
        raise ValueError(f"max_bond_A must be > 0 Å, got {max_bond_A}")
    xy = pos[:, :2]
    n = len(pos)
    params = dict(max_bond_A=float(max_bond_A), max_neighbours=int(max_neighbours),
                  max_ring=int(max_ring))
    if n < 2:
        return Network(pos, np.zeros((0, 2), int), [], params)
    tree = cKDTree(xy)
    cand = tree.query_pairs(max_bond_A, output_type="ndarray")
    if len(cand) == 0:
        return Network(pos, np.zeros((0, 2), int), [], params)
    length = np.linalg.norm(xy[cand[:, 0]] - xy[cand[:, 1]], axis=1)
    cand = cand[np.argsort(length, kind="stable")]
    adj = [set() for _ in range(n)]
    kept = []
    for i, j in cand:
        i, j = int(i), int(j)
        if len(adj[i]) >= max_neighbours or len(adj[j]) >= max_neighbours:
            continue
        if adj[i] & adj[j]:
            continue
        # a crossing bond has an atom within max_bond_A of this bond's midpoint
        mid = (xy[i] + xy[j]) / 2
        crossing = False
        for a in tree.query_ball_point(mid, max_bond_A):
            for b in adj[a]:
                if a in (i, j) or b in (i, j):
                    continue
                if _crosses(xy[i], xy[j], xy[a], xy[b]):
                    crossing = True
                    break
            if crossing:
                break
        if crossing:
            continue
        adj[i].add(j)
        adj[j].add(i)
        kept.append((min(i, j), max(i, j)))
    bonds = np.array(sorted(kept), int).reshape(-1, 2)
    rings = _faces(xy, adj, max_ring)
    return Network(pos, bonds, rings, params)


def network_from_bonds(positions, bonds, max_ring: int = 12) -> Network:
    """The :class:`Network` of bonds found already, with its rings.

    Parameters
    ----------
    positions : (N, 2) or (N, 3) array_like
        Atom positions in Å.
    bonds : (M, 2) int array_like
        Atom index pairs (e.g. a 3D model's, from view 1's network).
    max_ring : int, optional
        Faces with more atoms than this are holes or the outside, not rings.

    Returns
    -------
    Network
        The rings are the faces of the bonds in projection on (x, y), as in
        :func:`bond_network`.
    """
    pos = np.asarray(positions, dtype=float)
    b = np.asarray(bonds, int).reshape(-1, 2)
    b = np.sort(b, axis=1)
    adj = [set() for _ in range(len(pos))]
    for i, j in b:
        adj[i].add(int(j))
        adj[j].add(int(i))
    rings = _faces(pos[:, :2], adj, max_ring) if len(b) else []
    return Network(pos, b, rings, {"max_ring": int(max_ring), "bonds": "given"})


def _faces(xy, adj, max_ring):
    """Faces of the planar embedding with at most ``max_ring`` atoms, each a
    simple cycle, all traversed with the same orientation (the outer face and
    holes come out with the other one and are dropped)."""
    order = {}
    for v, nb in enumerate(adj):
        nb = list(nb)
        ang = [np.arctan2(xy[w, 1] - xy[v, 1], xy[w, 0] - xy[v, 0]) for w in nb]
        order[v] = [nb[k] for k in np.argsort(ang)]
    pos_in = {v: {w: k for k, w in enumerate(o)} for v, o in order.items()}
    seen = set()
    rings = []
    for u in range(len(adj)):
        for v in order[u]:
            if (u, v) in seen:
                continue
            face = []
            a, b = u, v
            ok = True
            while (a, b) not in seen:
                seen.add((a, b))
                face.append(a)
                if len(face) > max_ring:
                    ok = False
                # next edge: the neighbour of b just before a in angular order
                ob = order[b]
                c = ob[(pos_in[b][a] - 1) % len(ob)]
                a, b = b, c
            if not ok or len(face) < 3 or len(set(face)) != len(face):
                continue
            f = np.array(face)
            x, y = xy[f, 0], xy[f, 1]
            area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
            if area > 0:
                rings.append(f)
    return rings
