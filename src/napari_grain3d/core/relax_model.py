"""The paper's energy-minimised comparison: a reconstructed model relaxed with
LCBOP in a large pristine supercell, and the two side by side.

:func:`iter_relax_model` embeds the model (:mod:`.embedding`), minimises the
supercell with LAMMPS LCBOP (:func:`.relax.iter_relax_lcbop_mpi`: free in z,
the periodic cell relaxed so the borders are strain free, forces below
``fmax_eV_A``), takes the model's atoms back into the model's frame and order,
aligns them rigidly onto the reconstruction (the sheet's overall position and
tilt are free in the relaxation) and measures the per-atom deviations
(reconstructed − relaxed) and θ, α, Δz, σz of both.  Needs the ``relax``
extra (LAMMPS).
"""

from __future__ import annotations

import csv
import io as _io
import json
import math
import re
from dataclasses import dataclass, field

import numpy as np

from .analysis import BoundaryReport, analyze_boundary
from .embedding import PAPER_SUPERCELL_NM, embed_model
from .progress import Progress, drive
from .relax import iter_relax_lcbop_mpi

__all__ = ["RelaxedModel", "iter_relax_model", "relax_model", "relax_files",
           "parse_supercell_nm", "DEFECT_RADIUS_A"]

_FORCE = re.compile(r"max force ([0-9.eE+-]+)")
# LAMMPS's thermo line: step, energy (eV), largest force (eV/Å), pressure (bar)
_NUM = r"(-?[0-9.]+(?:[eE][+-]?\d+)?)"
_THERMO = re.compile(rf"^\s*(\d+)\s+{_NUM}\s+{_NUM}\s+{_NUM}\s*$")
_THERMO_EVERY = 100       # LAMMPS reports every this many minimiser steps
DEFECT_RADIUS_A = 8.0     # the defect's region, around the atom furthest from the plane
_SHELL_A = 15.0           # pristine-like sheet kept around the model between the stages
_SMALL_MARGIN_A = 25.0    # the first stage's sheet beyond the model on every side


def _small_cell_nm(pos):
    """A first-stage supercell (nm) holding the model, whichever its in-plane
    orientation, with ``_SMALL_MARGIN_A`` of sheet around it."""
    xy = pos[:, :2] - pos[:, :2].mean(axis=0)
    side = 2 * float(np.linalg.norm(xy, axis=1).max()) + 2 * _SMALL_MARGIN_A
    return side / 10, side / 10


def _shell(model_xyz, sheet_xyz, width_A):
    """Sheet atoms within ``width_A`` of a model atom (in-plane)."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(model_xyz[:, :2]).query(sheet_xyz[:, :2], distance_upper_bound=width_A)
    return np.isfinite(d)


def _rebonded(a, b):
    """Atoms whose bonded neighbours differ between two versions of a model."""
    from .network import bond_network

    def nbrs(p):
        out = [set() for _ in range(len(p))]
        for i, j in bond_network(p).bonds:
            out[i].add(int(j))
            out[j].add(int(i))
        return out
    return [i for i, (x, y) in enumerate(zip(nbrs(a), nbrs(b))) if x != y]


def _relax_stage(emb, n_ranks, fmax_eV_A, max_steps, max_rounds, span, label):
    """Relax one embedding (generator: yields Progress, returns the Structure).

    The cell stays at LCBOP's lattice (the sheet was built at it): the
    defect's own stress over a large cell is what remains, and is reported;
    a box relaxation on top slows CG's convergence several times."""
    gen = iter_relax_lcbop_mpi(emb.structure, emb.cell_A, n_ranks=n_ranks, relax_cell="none",
                               fmax_eV_A=fmax_eV_A, max_steps=max_steps, max_rounds=max_rounds,
                               thermo_every=_THERMO_EVERY)
    f0, step = None, 0
    try:
        while True:
            try:
                line = next(gen)
            except StopIteration as stop:
                return stop.value
            t = _THERMO.match(line)
            if t:                      # LAMMPS's own line: step, energy, largest force
                line = (f"step {int(t.group(1))}: max force {float(t.group(3)):.2e} eV/Å, "
                        f"energy {float(t.group(2)):.3f} eV")
            elif "max force" not in line:
                continue               # LAMMPS's other chatter
            step += 1
            m = _FORCE.search(line)
            frac = float("nan")
            if m:
                f = float(m.group(1))
                f0 = f0 or max(f, fmax_eV_A * 10)
                done = min(1.0, max(0.0, math.log(f0 / f) / math.log(f0 / fmax_eV_A)))
                frac = span[0] + (span[1] - span[0]) * done
            yield Progress("relax", step, float("nan"), emb.info["n_atoms"], frac,
                           f"{label}: {line}")
    finally:
        gen.close()                    # a cancelled run stops LAMMPS


@dataclass
class RelaxedModel:
    """A reconstruction and its LCBOP-relaxed twin, atom for atom.

    Parameters
    ----------
    reconstructed, relaxed : (N, 3) ndarray
        Positions (Å) in the model's frame and order (the relaxed atoms
        rigidly aligned onto the reconstructed ones).
    deviations : (N, 3) ndarray
        Reconstructed − relaxed (Å).
    uncertainties : (N, 3) ndarray or None
        The reconstruction's σx, σy, σz (Å).
    report_reconstructed, report_relaxed : BoundaryReport
        θ, α, Δz, σz of each.
    summary : dict, optional
        The numbers of ``relax.json`` (mean / max deviations, …).
    relax_info, embedding_info, alignment : dict, optional
        How it was done.
    supercell : Structure or None, optional
        The whole relaxed supercell (cell frame), where kept.
    """

    reconstructed: np.ndarray
    relaxed: np.ndarray
    deviations: np.ndarray
    uncertainties: np.ndarray | None
    report_reconstructed: BoundaryReport
    report_relaxed: BoundaryReport
    summary: dict = field(default_factory=dict)
    relax_info: dict = field(default_factory=dict)
    embedding_info: dict = field(default_factory=dict)
    alignment: dict = field(default_factory=dict)
    supercell: object = None

    def to_dict(self) -> dict:
        """The record of ``relax.json``.

        Returns
        -------
        dict
            ``summary``, both boundary reports, ``relax``, ``embedding`` and
            ``alignment``.
        """
        return {"summary": self.summary,
                "reconstructed": self.report_reconstructed.to_dict(),
                "relaxed": self.report_relaxed.to_dict(),
                "relax": self.relax_info, "embedding": self.embedding_info,
                "alignment": self.alignment}


def parse_supercell_nm(text) -> tuple[float, float]:
    """Read a supercell's size.

    Parameters
    ----------
    text : str
        Width × height in nm, e.g. ``"72x62"``.

    Returns
    -------
    tuple of float
        ``(width, height)`` in nm, e.g. ``(72.0, 62.0)``.
    """
    parts = re.split(r"[x×X*, ]+", str(text).strip())
    try:
        w, h = (float(p) for p in parts if p)
    except ValueError:
        raise ValueError(f"supercell must be WIDTHxHEIGHT in nm (e.g. 72x62), got {text!r}") \
            from None
    if not (w > 0 and h > 0 and math.isfinite(w) and math.isfinite(h)):
        raise ValueError(f"supercell sides must be positive nm, got {text!r}")
    return w, h


def _kabsch(moving, target):
    """Rotation R and translation t minimising Σ|R m + t − x|²."""
    mc, tc = moving.mean(axis=0), target.mean(axis=0)
    H = (moving - mc).T @ (target - tc)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, tc - R @ mc


def _stats(d, sigma):
    a = np.abs(d)
    out = {"mean_abs_dx_A": float(a[:, 0].mean()), "mean_abs_dy_A": float(a[:, 1].mean()),
           "mean_abs_dz_A": float(a[:, 2].mean()),
           "mean_in_plane_A": float(np.linalg.norm(d[:, :2], axis=1).mean()),
           "mean_3d_A": float(np.linalg.norm(d, axis=1).mean()),
           "max_abs_dz_A": float(a[:, 2].max()),
           "max_3d_A": float(np.linalg.norm(d, axis=1).max()),
           "rms_dz_A": float(np.sqrt(np.mean(d[:, 2] ** 2)))}
    if sigma is not None and np.all(np.isfinite(sigma)):
        # what the reconstruction's own noise alone gives, were the relaxed
        # structure the truth: E|N(0, σ²)| = σ √(2/π), averaged over atoms
        exp = float(np.sqrt(2 / np.pi) * np.mean(sigma[:, 2]))
        out.update(expected_mean_abs_dz_from_sigma_A=exp,
                   mean_abs_dz_over_expected=out["mean_abs_dz_A"] / exp if exp > 0 else None)
    return out


def iter_relax_model(positions, uncertainties=None, *, supercell_nm=PAPER_SUPERCELL_NM,
                     n_ranks: int = 1, fmax_eV_A: float = 1e-3, keep_supercell: bool = False,
                     max_steps_per_round: int = 100000, max_rounds: int = 6):
    """Relax a reconstructed model in a pristine supercell and compare (generator).

    Parameters
    ----------
    positions : (N, 3) array_like
        The model (Å; ``Model3D.positions`` or a model.extxyz's).
    uncertainties : (N, 3) array_like, optional
        Each atom's σ (Å, the reconstruction's), to say how much of the
        deviation its noise explains.
    supercell_nm : tuple of float, optional
        ``(width, height)`` in nm; the paper's 72 × 62 nm by default.
    n_ranks : int, optional
        MPI ranks for LAMMPS (the cores to use).
    fmax_eV_A : float, optional
        The minimiser's force target (eV/Å; the paper's 1e-3).
    keep_supercell : bool, optional
        Keep the whole relaxed supercell in the result.
    max_steps_per_round, max_rounds : int, optional
        Caps of the minimiser (it reports every 100 steps).

    Yields
    ------
    Progress
        Phases ``embed``, ``relax``, ``compare``.

    Returns
    -------
    RelaxedModel
        The relaxed model and the comparison.
    """
    pos = np.asarray(positions, float)
    sig = None if uncertainties is None else np.asarray(uncertainties, float)
    if sig is not None and sig.shape != pos.shape:
        raise ValueError(f"uncertainties must have the positions' shape {pos.shape}, got "
                         f"{sig.shape}")
    # Two stages: the model first in a small supercell (its own defect relaxed
    # cheaply), then that patch with a pristine-like shell in the large one,
    # where only the long-range strain is left to relax.
    small_nm = _small_cell_nm(pos)
    two_stage = small_nm[0] < supercell_nm[0] - 10 or small_nm[1] < supercell_nm[1] - 10
    stages = [small_nm, supercell_nm] if two_stage else [supercell_nm]
    frames, runs, current, n_model = [], [], pos, len(pos)
    for k, nm in enumerate(stages, 1):
        emb = embed_model(current, nm)
        frames.append(emb)
        last = k == len(stages)
        yield Progress("embed", 0, float("nan"), emb.info["n_atoms"], 0.02 if k == 1 else 0.3,
                       f"stage {k}/{len(stages)}: model of {len(pos)} atoms"
                       f"{' (pre-relaxed, with a shell)' if k > 1 else ''} embedded in a "
                       f"{emb.info['supercell_nm'][0]:.1f} × {emb.info['supercell_nm'][1]:.1f} "
                       f"nm supercell of {emb.info['n_atoms']} atoms (lattice at "
                       f"{emb.info['lattice_angle_deg']:.2f}°, scale {emb.info['scale']:.4f})")
        span = (0.3, 0.95) if (two_stage and last) else ((0.05, 0.3) if two_stage else (0.05, 0.95))
        relaxed_cell = yield from _relax_stage(emb, n_ranks, fmax_eV_A, max_steps_per_round,
                                               max_rounds, span, f"stage {k}/{len(stages)}")
        runs.append(dict(relaxed_cell.info.get("relax", {}), n_atoms=emb.info["n_atoms"],
                         supercell_nm=emb.info["supercell_nm"]))
        if not last:
            # the model's atoms (first, in order) and the sheet around them
            cp = relaxed_cell.positions
            shell = _shell(cp[:emb.n_model], cp[emb.n_model:], _SHELL_A)
            current = np.r_[cp[:emb.n_model], cp[emb.n_model:][shell]]
    out = relaxed_cell.positions[:n_model]
    for emb in reversed(frames):
        out = emb.to_model(out)
    info_stages = [e.info for e in frames]
    emb_info = dict(frames[-1].info, stages=info_stages)
    rel, d, rep_a, rep_b, summary, t, angle = _compare(pos, out, sig)
    info = dict(runs[-1], stages=runs, wall_s_total=float(sum(r.get("wall_s", 0.0)
                                                              for r in runs)))
    yield Progress("compare", 0, float("nan"), len(pos), 1.0,
                   f"mean |Δz| {summary['mean_abs_dz_A']:.3f} Å, in-plane "
                   f"{summary['mean_in_plane_A']:.3f} Å (reconstructed − relaxed)")
    return RelaxedModel(pos, rel, d, sig, rep_a, rep_b, summary, info, emb_info,
                        {"rotation_deg": angle, "translation_A": t.tolist(),
                         "what": "relaxed atoms rigidly aligned onto the reconstructed ones"},
                        relaxed_cell if keep_supercell else None)


def _compare(pos, relaxed, sig):
    """The relaxed model rigidly aligned onto the reconstructed one, and their
    differences: (aligned, deviations, both boundary reports, the summary,
    the alignment's translation and rotation angle)."""
    rel = relaxed
    R, t = _kabsch(rel, pos)
    rel = rel @ R.T + t
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2))))
    d = pos - rel
    rep_a, rep_b = analyze_boundary(pos), analyze_boundary(rel)
    summary = _stats(d, sig)
    summary["n_atoms"] = int(len(pos))
    # the defect's own region: around the atom furthest from the relaxed
    # plane.  Farther out, a relaxed sheet's gentle ripples depend on its
    # boundary (cell size, what surrounded it when it was made), not on the
    # defect: even the exact structure, relaxed again in another cell, moves
    # there (tests/test_relax_model.py measures it)
    zr = rel[:, 2] - np.median(rel[:, 2])
    centre = rel[int(np.argmax(np.abs(zr))), :2]
    near = np.linalg.norm(rel[:, :2] - centre, axis=1) <= DEFECT_RADIUS_A
    summary["defect_region"] = dict(
        _stats(d[near], None if sig is None else sig[near]), radius_A=DEFECT_RADIUS_A,
        centre_A=centre.tolist(), n_atoms=int(near.sum()))
    for key in ("theta_deg", "kink_angle_deg", "delta_z_A", "sigma_z_A"):
        summary[f"{key}_reconstructed"] = getattr(rep_a, key)
        summary[f"{key}_relaxed"] = getattr(rep_b, key)
    # the atoms furthest from the relaxed plane (an ad-dimer's two extra atoms)
    for key, p in (("reconstructed", pos), ("relaxed", rel)):
        z = p[:, 2] - np.median(p[:, 2])
        summary[f"furthest_from_plane_{key}"] = np.argsort(-np.abs(z))[:4].tolist()
    # a relaxation that rebonds atoms found the model far from a minimum there
    changed = _rebonded(pos, rel)
    summary["rebonded_atoms"] = changed
    if changed:
        summary["warning"] = (f"the relaxation changed the bonds of {len(changed)} atoms "
                              f"(first: {changed[:8]}): there the reconstruction is not near an "
                              "LCBOP minimum, or its bonds were misassigned")
    return rel, d, rep_a, rep_b, summary, t, angle


def relax_model(positions, uncertainties=None, *, progress=None, **kwargs) -> RelaxedModel:
    """:func:`iter_relax_model` run to the end.

    Parameters
    ----------
    positions, uncertainties : array_like
        As for :func:`iter_relax_model` (``uncertainties`` optional).
    progress : callable, optional
        Receives each :class:`Progress`.
    **kwargs
        Passed to :func:`iter_relax_model` (``supercell_nm``, ``n_ranks``, …).

    Returns
    -------
    RelaxedModel
        The relaxed model and the comparison.
    """
    return drive(iter_relax_model(positions, uncertainties, **kwargs), progress)


def relax_files(result: RelaxedModel, extra: dict | None = None) -> dict:
    """The files of ``grain3d relax``'s output folder, formatted, not yet written.

    Parameters
    ----------
    result : RelaxedModel
        The relaxation.
    extra : dict, optional
        More entries for ``relax.json``.

    Returns
    -------
    dict
        ``{key: (name, bytes)}`` for ``relaxed.extxyz`` (the relaxed atoms,
        the model's frame and order), ``deviations.csv`` and ``relax.json``
        (and ``supercell_relaxed.extxyz`` if kept).
    """
    from ase import Atoms
    from ase.io import write

    from .io import jsonable

    atoms = Atoms(numbers=np.full(len(result.relaxed), 6), positions=result.relaxed)
    atoms.new_array("deviation_xyz", result.deviations)
    if result.uncertainties is not None:
        atoms.new_array("sigma_xyz_reconstructed", result.uncertainties)
    atoms.info.update(frame="the model's (x, y of view 1, z on its best-fit plane), its order",
                      potential="LCBOP, LAMMPS")
    buf = _io.StringIO()
    write(buf, atoms, format="extxyz")
    out = {"relaxed": ("relaxed.extxyz", buf.getvalue().encode())}
    s = _io.StringIO()
    w = csv.writer(s, lineterminator="\n")
    w.writerow(["index", "x_A", "y_A", "z_A", "x_relaxed_A", "y_relaxed_A", "z_relaxed_A",
                "dx_A", "dy_A", "dz_A", "sigma_x_A", "sigma_y_A", "sigma_z_A"])
    sig = result.uncertainties if result.uncertainties is not None else \
        np.full_like(result.relaxed, np.nan)
    for i, (a, b, d, e) in enumerate(zip(result.reconstructed, result.relaxed,
                                         result.deviations, sig)):
        w.writerow([i, *(f"{v:.4f}" for v in (*a, *b, *d)),
                    *("" if not np.isfinite(v) else f"{v:.4f}" for v in e)])
    out["deviations"] = ("deviations.csv", s.getvalue().encode())
    rec = jsonable(result.to_dict())
    if extra:
        rec.update(jsonable(extra))
    out["report"] = ("relax.json", json.dumps(rec, indent=2, allow_nan=False).encode())
    if result.supercell is not None:
        sc = Atoms(numbers=result.supercell.Z, positions=result.supercell.positions,
                   cell=[*result.supercell.info.get("cell_A", [0, 0]), 0], pbc=[True, True, False])
        b2 = _io.StringIO()
        write(b2, sc, format="extxyz")
        out["supercell"] = ("supercell_relaxed.extxyz", b2.getvalue().encode())
    return out
