"""Make LCBOP-relaxed structures for validation (issue 8, item 1).

Writes extended XYZ (ASE) files to ``validation/out/structures/NAME.extxyz``:

* ``gb_<theta>_sharp``: symmetric tilt bicrystal (periodic, two boundaries)
  minimised from a sharp seam, with the in-plane cell relaxed (strain free);
* ``gb_<theta>_annealed``: the same after 3 ps of MD at 2500 K in the plane
  (heights held: the thinnest slab; a 3 Å slab left thermal ripples that the
  minimiser took far longer to remove), cooled to 300 K over 1.5 ps and
  minimised again, heights free, cell relaxed;
* ``gb_<theta>_annealed_kink<alpha>``: the annealed cell folded into a
  triangular wave (the central boundary a roof, its partner a valley) and
  minimised in a 24 Å band about the central boundary, the grains beyond it
  held on their inclined planes (held only in far strips, the sheet spreads
  the fold into an arc and the boundary keeps ≈ 2–3° of it);
* ``gb_<theta>_annealed_kink<alpha>_bump``: for a 512 px field (82 Å): the
  boundary annealed as above in a wide cell (128 Å across, ≥ 80 Å along it;
  the sharp seam minimised only briefly first; the annealed wide cell is kept
  in ``out/structures/parts/``),
  folded as the kinked one, plus a Gaussian bump (2 Å, σ 8 Å) on the left
  grain 15 Å from the boundary and 10 Å along it; minimised free within 12 Å
  of the boundary, heights held within 26 Å of the bump (x, y free), the
  rest held (``make_kink_bump``);
* ``gb_sloped_rippled``: the annealed 13° boundary rippled (pinned at the
  ripple's crests and troughs, minimised), then tilted rigidly by 5° and cut
  to a 60 Å square around the boundary (not periodic);
* ``addimer``, ``vacancy``, ``flower``: single defects in a ≈ 49×51 Å periodic
  cell, minimised with the cell relaxed.

Each file's ``info`` has ``kind``, ``theta_deg``, ``boundary_x`` and
``boundary_angle_deg`` (the central boundary's line ``x = boundary_x`` along
``boundary_angle_deg``), ``kink_deg``, the cell and the relaxation's numbers.
Periodic cells have ``pbc = (True, True, False)`` and all atoms wrapped into the
cell, which starts at the origin.  The feature (central boundary, defect) is at
the cell's centre in x (and the defects in y).

Usage::

    nice -n 10 .venv-validation/bin/python validation/make_relaxed_structures.py [NAME ...]
    # names: addimer vacancy flower gb_<theta>_sharp gb_<theta>_annealed
    #        gb_<theta>_annealed_kink<alpha> gb_<theta>_annealed_kink<alpha>_bump
    #        gb_sloped_rippled, or "all"

Needs the ``relax`` extra (LAMMPS).  An annealed structure reuses the sharp
one's file when it exists.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from napari_grain3d.core.network import bond_network
from napari_grain3d.core.relax import relax_lcbop
from napari_grain3d.core.structures import (Structure, add_dimer, add_flower, add_vacancy,
                                            fold_periodic, graphene_cell, periodic_images,
                                            tilt_bicrystal)

OUT = Path(__file__).resolve().parent / "out" / "structures"
# θ (deg, as in the names) → coincidence lattice vector (n, m)
BOUNDARIES = {"3.1": (11, 10), "5.1": (7, 6), "13.2": (3, 2), "21.8": (2, 1), "27.8": (3, 1)}
ANNEAL = dict(anneal_ps=3.0, temperature_K=2500.0, cool_ps=1.5, slab_half_A=0.0)
WIDTH_A = 64.0      # cell across the boundaries: the partner is 32 Å from the central one


# ---------------------------------------------------------------- file I/O

def write(st: Structure, name: str, folder: Path = OUT) -> Path:
    from ase import Atoms
    from ase.io import write as ase_write

    folder.mkdir(parents=True, exist_ok=True)
    pos = st.positions.copy()
    info = {}
    periodic = "cell_A" in st.info
    if periodic:
        L = np.asarray(st.info["cell_A"], float)
        o = np.asarray(st.info.get("cell_origin_A", [0.0, 0.0]), float)
        pos[:, :2] = np.mod(pos[:, :2] - o, L)
        shift = -o
    else:
        lo = pos[:, :2].min(axis=0)
        pos[:, :2] -= lo
        L = pos[:, :2].max(axis=0)
        shift = -lo
    z0 = pos[:, 2].mean()
    pos[:, 2] -= z0
    for k, v in st.info.items():
        if k in ("image_of", "relax", "cell_origin_A"):
            continue
        if k in ("boundary_x", "kink_line_x"):
            v = float(v + shift[0])
        elif k == "boundaries_x":
            v = [float(b + shift[0]) for b in v]
        elif k in ("defect_centre", "bump_centre_A"):
            v = [float(v[0] + shift[0]), float(v[1] + shift[1])]
        info[k] = np.asarray(v) if isinstance(v, (list, tuple)) else v
    for k, v in (st.info.get("relax") or {}).items():
        if v is not None:
            info[f"relax_{k}"] = np.asarray(v) if isinstance(v, (list, tuple)) else v
    if "boundary_x" in info:
        info.setdefault("boundary_angle_deg", 90.0)
    info.setdefault("kink_deg", 0.0)
    atoms = Atoms(numbers=st.Z, positions=pos, cell=[L[0], L[1], 20.0],
                  pbc=[periodic, periodic, False], info=info)
    path = folder / f"{name}.extxyz"
    ase_write(path, atoms, format="extxyz")
    return path


def read(name: str, folder: Path = OUT) -> Structure | None:
    path = folder / f"{name}.extxyz"
    if not path.exists():
        return None
    from ase.io import read as ase_read

    a = ase_read(path)
    info = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in a.info.items()
            if not k.startswith("relax_")}
    if all(a.pbc[:2]):
        info["cell_A"] = [float(a.cell[0, 0]), float(a.cell[1, 1])]
        info["cell_origin_A"] = [0.0, 0.0]
    return Structure(a.positions, a.numbers, info)


# ---------------------------------------------------------------- measures

def ring_counts(st: Structure, region=None) -> dict:
    """Ring sizes of the 2D projection (bond_network on x, y); for a periodic
    cell, each ring once (by its centre in the cell).  ``region(xy) -> bool``
    keeps rings by their centre."""
    if "cell_A" in st.info:
        L = np.asarray(st.info["cell_A"])
        o = np.asarray(st.info.get("cell_origin_A", [0.0, 0.0]))
        big = periodic_images(st, 8.0)
        net = bond_network(big.positions[:, :2])
        c = net.ring_centres
        keep = np.all((c - o >= 0) & (c - o < L), axis=1)
    else:
        net = bond_network(st.positions[:, :2])
        c = net.ring_centres
        keep = np.ones(len(c), bool)
    if region is not None and len(c):
        keep &= region(c)
    sizes, counts = np.unique(net.ring_sizes[keep], return_counts=True)
    return {int(a): int(b) for a, b in zip(sizes, counts)}


def near_central_boundary(st):
    L = st.info["cell_A"]
    xb = st.info["boundary_x"]
    return lambda c: np.abs((c[:, 0] - xb + L[0] / 2) % L[0] - L[0] / 2) < L[0] / 4


def z_rms_planes(st: Structure) -> float:
    """rms of z about a plane fitted to each grain (the two sides of the
    central boundary, between the boundaries), or about one plane."""
    p = st.positions
    if "boundary_x" not in st.info or "cell_A" not in st.info:
        A = np.c_[p[:, :2], np.ones(len(p))]
        res = p[:, 2] - A @ np.linalg.lstsq(A, p[:, 2], rcond=None)[0]
        return float(np.sqrt(np.mean(res**2)))
    L, xb = st.info["cell_A"], st.info["boundary_x"]
    dx = (p[:, 0] - xb + L[0] / 2) % L[0] - L[0] / 2
    res = []
    for side in (dx < -3, dx > 3):
        side &= np.abs(dx) < L[0] / 2 - 3
        q = p[side]
        A = np.c_[dx[side], q[:, 1], np.ones(len(q))]
        res.append(q[:, 2] - A @ np.linalg.lstsq(A, q[:, 2], rcond=None)[0])
    r = np.concatenate(res)
    return float(np.sqrt(np.mean(r**2)))


def kink_of(st: Structure) -> float:
    """Angle (deg) between planes fitted to the two grains 5–15 Å from the
    central boundary (0 for a flat sheet)."""
    p = st.positions
    L, xb = st.info["cell_A"], st.info["boundary_x"]
    dx = (p[:, 0] - xb + L[0] / 2) % L[0] - L[0] / 2
    normals = []
    for side in (-1, 1):
        sel = (side * dx > 5) & (side * dx < 15)
        q = p[sel]
        A = np.c_[dx[sel], q[:, 1], np.ones(sel.sum())]
        a, b, _ = np.linalg.lstsq(A, q[:, 2], rcond=None)[0]
        nrm = np.array([-a, -b, 1.0])
        normals.append(nrm / np.linalg.norm(nrm))
    return float(np.degrees(np.arccos(np.clip(normals[0] @ normals[1], -1, 1))))


ROWS = []


def report(name, st, region=None, path=None):
    r = st.info.get("relax", {})
    row = dict(name=name, N=len(st), fmax=r.get("fmax_eV_A", float("nan")),
               rings=ring_counts(st, region), zrms=z_rms_planes(st),
               zptp=float(np.ptp(st.positions[:, 2])), wall=r.get("wall_s", float("nan")),
               kink=st.info.get("kink_measured_deg", st.info.get("kink_deg", 0.0)))
    ROWS.append(row)
    print(f"{name:28s} N={row['N']:5d} fmax={row['fmax']:.1e} eV/Å  zrms={row['zrms']:.3f} Å "
          f"zptp={row['zptp']:.2f} Å  kink={row['kink']:.1f}°  wall={row['wall']:.0f} s  "
          f"rings={row['rings']}  -> {path}", flush=True)


# ---------------------------------------------------------------- makers

def progress(msg):
    print("   ", msg, flush=True)


def make_defect(name):
    g = graphene_cell((48.0, 48.0))
    rng = np.random.default_rng(8)
    g.positions[:, 2] += rng.normal(0, 0.01, len(g))     # let symmetric modes go
    s = {"addimer": add_dimer, "vacancy": add_vacancy, "flower": add_flower}[name](g)
    r = relax_lcbop(s, cell=s.info["cell_A"], relax_cell="xy", progress=progress)
    report(name, r, path=write(r, name))
    return r


def make_sharp(theta):
    s = tilt_bicrystal(BOUNDARIES[theta], width_A=WIDTH_A)
    # heights of 0.01 Å rms: an exactly flat start could not leave the plane
    s.positions[:, 2] += np.random.default_rng(8).normal(0, 0.01, len(s))
    r = relax_lcbop(s, cell=s.info["cell_A"], relax_cell="xy", progress=progress)
    name = f"gb_{theta}_sharp"
    report(name, r, near_central_boundary(r), write(r, name))
    return r


def make_annealed(theta, seed=1):
    s = read(f"gb_{theta}_sharp") or make_sharp(theta)
    s.info["seam"] = "annealed"
    s.positions[:, 2] = np.random.default_rng(seed).normal(0, 0.01, len(s))   # planar anneal
    r = relax_lcbop(s, cell=s.info["cell_A"], relax_cell="xy", seed=seed, progress=progress,
                    **ANNEAL)
    name = f"gb_{theta}_annealed"
    report(name, r, near_central_boundary(r), write(r, name))
    return r


def make_kink(theta, alpha):
    s = read(f"gb_{theta}_annealed") or make_annealed(theta)
    f = fold_periodic(s, alpha)
    L, xb = f.info["cell_A"], f.info["boundary_x"]
    dx = (f.positions[:, 0] - xb + L[0] / 2) % L[0] - L[0] / 2
    # the grains held on their inclined planes beyond 12 Å of the central
    # boundary (held only in far strips, the sheet spreads the fold into an arc)
    held = np.abs(dx) > 12.0
    r = relax_lcbop(f, cell=L, fixed=held, progress=progress)
    r.info["kink_measured_deg"] = kink_of(r)
    name = f"gb_{theta}_annealed_kink{alpha:g}"
    report(name, r, near_central_boundary(r), write(r, name))
    return r


# The wide cell of the kinked, bumped boundary (a 512 px field at 0.16 Å, 82 Å
# square, tilted 20°): the partner boundary (the fold's valley, held unrelaxed
# in the far strips) ≥ 60 Å from the central one, outside what the field and
# abTEM's margins see, and the bump's periodic images along y ≥ 30 Å beyond
# the field's edge.
WIDE = dict(width_A=128.0, min_length_A=80.0)
PARTS = OUT / "parts"         # intermediates (heldout_set.py reads only OUT/*.extxyz)


def make_wide_annealed(theta, seed=1):
    """The annealed boundary in the wide cell, kept in ``PARTS``: the sharp
    seam minimised briefly (≤ 3000 CG steps at the built cell, enough to part
    the seam's closest atoms; the full minimisation of the sharp seam that
    :func:`make_annealed` starts from only sets the cell, which the anneal's
    own minimisation relaxes here), then ANNEAL as :func:`make_annealed`."""
    name = f"gb_{theta}_annealed_w{WIDE['width_A']:g}"
    got = read(name, PARTS)
    if got is not None:
        return got
    s = tilt_bicrystal(BOUNDARIES[theta], **WIDE)
    s.positions[:, 2] += np.random.default_rng(8).normal(0, 0.01, len(s))
    pre = relax_lcbop(s, cell=s.info["cell_A"], max_steps=3000, max_rounds=1,
                      progress=progress)
    pre.info["seam"] = "annealed"
    pre.positions[:, 2] = np.random.default_rng(seed).normal(0, 0.01, len(pre))
    r = relax_lcbop(pre, cell=pre.info["cell_A"], relax_cell="xy", seed=seed,
                    progress=progress, **ANNEAL)
    r.info["relax"]["wall_s"] += pre.info["relax"]["wall_s"]
    report(name, r, near_central_boundary(r), write(r, name, PARTS))
    return read(name, PARTS)


def kink_of_outside(st: Structure, centre, radius) -> float:
    """:func:`kink_of` without the atoms within ``radius`` (x, y; periodic in
    y) of ``centre``: the fold's angle beside a bump."""
    p = st.positions
    Ly = st.info["cell_A"][1]
    dy = (p[:, 1] - centre[1] + Ly / 2) % Ly - Ly / 2
    far = np.hypot(p[:, 0] - centre[0], dy) > radius
    return kink_of(Structure(p[far], 6, dict(st.info)))


def make_kink_bump(theta, alpha, height_A=2.0, sigma_A=8.0, from_boundary_A=15.0,
                   along_A=10.0):
    """The wide annealed boundary folded by ``alpha`` (roof at the central
    boundary, as :func:`make_kink`) with a Gaussian bump (``height_A``,
    standard deviation ``sigma_A``) on the left grain, ``from_boundary_A``
    from the boundary and ``along_A`` along it from the cell's middle.

    Minimised with LCBOP as :func:`make_kink`: free within 12 Å of the
    central boundary, the grains beyond it held on their inclined planes —
    except within 3.25 σ of the bump, where the heights are held at the
    bump's (a frictionless support under the sheet: without it a minimiser
    flattens any bump) and x, y are free (the sheet draws in over the bump
    rather than stretching).  The partner boundary (the valley, 64 Å away) is
    held unrelaxed: it is outside the 512 px field (see ``WIDE``)."""
    s = make_wide_annealed(theta)
    f = fold_periodic(s, alpha)
    L, xb = np.asarray(f.info["cell_A"]), f.info["boundary_x"]
    p = f.positions
    dx = (p[:, 0] - xb + L[0] / 2) % L[0] - L[0] / 2
    o = np.asarray(f.info["cell_origin_A"])
    c = np.array([xb - from_boundary_A, o[1] + L[1] / 2 + along_A])
    dy = (p[:, 1] - c[1] + L[1] / 2) % L[1] - L[1] / 2     # periodic in y
    r = np.hypot(p[:, 0] - c[0], dy)
    p[:, 2] += height_A * np.exp(-r**2 / (2 * sigma_A**2))
    band = np.abs(dx) <= 12.0
    near_bump = r <= 3.25 * sigma_A
    held = ~band & ~near_bump
    held_z = ~band & near_bump
    f.info.update(kind="grain_boundary", bump_height_A=height_A, bump_sigma_A=sigma_A,
                  bump_centre_A=[float(c[0]), float(c[1])],
                  bump_from_boundary_A=from_boundary_A, n_held=int(held.sum()),
                  n_held_z=int(held_z.sum()))
    out = relax_lcbop(f, cell=L, fixed=held, fixed_z=held_z, progress=progress)
    out.info["kink_measured_deg"] = kink_of(out)
    out.info["kink_measured_off_bump_deg"] = kink_of_outside(out, c, 3.0 * sigma_A)
    # the bump's height over the left grain's plane (fitted 5–40 Å from the
    # boundary, beyond 3.25 σ of the bump)
    q = out.positions
    dxq = (q[:, 0] - xb + L[0] / 2) % L[0] - L[0] / 2
    dyq = (q[:, 1] - c[1] + L[1] / 2) % L[1] - L[1] / 2
    rq = np.hypot(q[:, 0] - c[0], dyq)
    grain = (dxq < -5) & (dxq > -40) & (rq > 3.25 * sigma_A)
    A = np.c_[q[grain, 0], dyq[grain], np.ones(grain.sum())]
    coef = np.linalg.lstsq(A, q[grain, 2], rcond=None)[0]
    top = rq < 2.0
    out.info["bump_height_measured_A"] = float(np.mean(q[top, 2] - np.c_[
        q[top, 0], dyq[top], np.ones(top.sum())] @ coef))
    name = f"gb_{theta}_annealed_kink{alpha:g}_bump"
    report(name, out, near_central_boundary(out), write(out, name))
    print(f"    kink {out.info['kink_measured_deg']:.2f}° (off the bump "
          f"{out.info['kink_measured_off_bump_deg']:.2f}°); bump {height_A} Å / σ {sigma_A} Å at "
          f"{c.round(1).tolist()}, its top {out.info['bump_height_measured_A']:.2f} Å over the "
          f"grain's plane; "
          f"{held.sum()} atoms held, {held_z.sum()} held in z, {len(out)} in all")
    return out


def make_sloped_rippled(theta="13.2", amplitude_A=0.8, slope_deg=5.0, slope_axis_deg=30.0):
    s = read(f"gb_{theta}_annealed") or make_annealed(theta)
    L = np.asarray(s.info["cell_A"])
    xy = s.positions[:, :2]
    kx, ky = 2 * np.pi / (L[0] / 2), 2 * np.pi / L[1]
    # ripples commensurate with the cell; rms of A cos cos is A/2
    s.positions[:, 2] += amplitude_A * np.cos(kx * (xy[:, 0] - 10.0)) * np.cos(ky * xy[:, 1])
    # pinned within 2 Å of the crests and troughs, as by a rough support
    step = np.array([np.pi / kx, np.pi / ky])
    rel = np.mod(xy - [10.0, 0.0], step)
    rel = np.minimum(rel, step - rel)
    held = np.hypot(rel[:, 0], rel[:, 1]) < 2.0
    r = relax_lcbop(s, cell=L, fixed=held, progress=progress)
    rms = z_rms_planes(r)
    # tile 3×3, tilt rigidly about an in-plane axis, cut a 60 Å square at the boundary
    big = periodic_images(r, max(L) )
    p = big.positions.copy()
    c = np.array([r.info["boundary_x"], L[1] / 2, 0.0])
    p -= c
    u = np.array([math.cos(math.radians(slope_axis_deg)), math.sin(math.radians(slope_axis_deg)), 0])
    t = math.radians(slope_deg)
    K = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    Rm = np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K
    p = p @ Rm.T
    keep = np.all(np.abs(p[:, :2]) < 30.0, axis=1)
    p = p[keep] + [30.0, 30.0, 0.0]
    info = {k: v for k, v in r.info.items() if k not in ("cell_A", "cell_origin_A", "image_of",
                                                         "boundaries_x")}
    info.update(kind="grain_boundary", boundary_x=30.0, slope_deg=slope_deg,
                slope_axis_deg=slope_axis_deg, ripple_rms_A=rms, ripple_amplitude_A=amplitude_A,
                n_pinned=int(held.sum()))
    # the boundary line tilts with the sample: its direction in projection
    d = Rm @ np.array([0.0, 1.0, 0.0])
    info["boundary_angle_deg"] = float(np.degrees(np.arctan2(d[1], d[0])))
    out = Structure(p, 6, info)
    report("gb_sloped_rippled", out, path=write(out, "gb_sloped_rippled"))
    print(f"    grain-plane rms before tilting {rms:.3f} Å, {held.sum()} atoms pinned")
    return out


SAMPLE = Path(__file__).resolve().parents[1] / "src" / "napari_grain3d" / "data"


def save_npz(st: Structure, path: Path):
    """Compact package data: float32 positions (Å), the cell and the info as JSON."""
    import json

    info = {k: v for k, v in st.info.items() if k != "image_of"}
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, positions=st.positions.astype(np.float32),
                        info=np.array(json.dumps(info, default=float)))
    print(f"    wrote {path} ({path.stat().st_size / 1e3:.0f} kB)")


def _load_npz(path: Path) -> Structure:
    import json

    d = np.load(path)
    return Structure(d["positions"].astype(float), 6, json.loads(str(d["info"])))


def make_sample(stage="all"):
    """The bundled sample's structure (core/samples.py): an annealed θ = 21.8°
    bicrystal 100 Å across (the partner boundary 50 Å from the central one),
    flat (``sample_gb_flat.npz``), and the same cell with a Stone–Wales defect
    7 Å left of the boundary, kinked by 10° and minimised in a 24 Å band about
    the boundary with the grains beyond it held on their inclined planes
    (``sample_gb_kink10.npz``).  The cell is
    periodic along y (≈ 52 Å); the sample tiles it."""
    from napari_grain3d.core.structures import add_stone_wales

    flat = SAMPLE / "sample_gb_flat.npz"
    if stage in ("all", "flat") or not flat.exists():
        # the flat sample is relaxed in the plane (heights held at 0): it is
        # imaged in one view only, and a free-standing periodic cell buckles
        s = tilt_bicrystal((2, 1), width_A=100.0, min_length_A=50.0)
        every = np.ones(len(s), bool)
        r = relax_lcbop(s, cell=s.info["cell_A"], relax_cell="xy", fixed_z=every,
                        progress=progress)
        report("sample sharp (planar)", r, near_central_boundary(r))
        r.info["seam"] = "annealed"
        a = relax_lcbop(r, cell=r.info["cell_A"], relax_cell="xy", fixed_z=every,
                        progress=progress, **dict(ANNEAL, anneal_ps=2.0, cool_ps=1.0))
        a.info["heights"] = "held at 0 (relaxed in the plane)"
        report("sample annealed (planar)", a, near_central_boundary(a))
        save_npz(a, flat)
    if stage == "flat":
        return
    a = _load_npz(flat)
    L = np.asarray(a.info["cell_A"])
    p = a.positions.copy()
    p[:, :2] = np.mod(p[:, :2] - a.info.get("cell_origin_A", [0.0, 0.0]), L)
    one = Structure(p, 6, dict(a.info, cell_origin_A=[0.0, 0.0]))
    xb = one.info["boundary_x"]
    one = add_stone_wales(one, centre=(xb - 7.0, L[1] / 2 + 4.0))
    f = fold_periodic(one, 10.0)
    Lf, xb = f.info["cell_A"], f.info["boundary_x"]
    dx = (f.positions[:, 0] - xb + Lf[0] / 2) % Lf[0] - Lf[0] / 2
    # the grains held on their inclined planes beyond 12 Å of the central
    # boundary: held only in strips far away, the sheet spreads the fold over
    # the whole grain (a smooth arc has less bending energy than a kink) and
    # the boundary's own kink comes out ≈ 3° (measured 5–15 Å from it)
    held = np.abs(dx) > 12.0
    k = relax_lcbop(f, cell=Lf, fixed=held, progress=progress)
    k.info["kink_measured_deg"] = kink_of(k)
    report("sample kink10", k, near_central_boundary(k))
    save_npz(k, SAMPLE / "sample_gb_kink10.npz")


TESTDATA = Path(__file__).resolve().parents[1] / "tests" / "data"
# test file → (source structure, centre of the crop: "boundary" or "defect")
TEST_CROPS = {"gb_21.8_sharp_crop": "gb_21.8_sharp", "gb_21.8_annealed_crop": "gb_21.8_annealed", "gb_13.2_annealed_crop": "gb_13.2_annealed",
              "gb_13.2_sharp_crop": "gb_13.2_sharp", "gb_5.1_annealed_crop": "gb_5.1_annealed",
              "addimer_crop": "addimer", "vacancy_crop": "vacancy", "flower_crop": "flower"}


def make_testdata(half_A=20.0, only=None):
    """≈ 40×40 Å crops of relaxed structures for the unit tests (tests/data),
    centred on the central boundary (at the cell's middle in y) or the defect;
    written non-periodic, positions rounded to 1e-4 Å to keep the files small.
    ``only``: the names (keys of ``TEST_CROPS``) to make, default all."""
    from ase import Atoms
    from ase.io import write as ase_write

    TESTDATA.mkdir(parents=True, exist_ok=True)
    for out, src in TEST_CROPS.items():
        if only is not None and out not in only:
            continue
        st = read(src)
        if st is None:
            print(f"    {src} not made yet: {out} skipped")
            continue
        L = np.asarray(st.info["cell_A"])
        if "defect_centre" in st.info:
            c = np.asarray(st.info["defect_centre"], float)
        else:
            c = np.array([st.info["boundary_x"], L[1] / 2])
        big = periodic_images(st, 2 * half_A)
        p = big.positions.copy()
        p[:, :2] -= c
        keep = np.all(np.abs(p[:, :2]) < half_A, axis=1)
        p = np.round(p[keep] + [half_A, half_A, 0.0], 4)
        p[:, 2] -= np.round(p[:, 2].mean(), 4)
        info = {k: v for k, v in st.info.items()
                if k not in ("cell_A", "cell_origin_A", "boundaries_x", "image_of")
                and not isinstance(v, (list, dict))}
        info.update(source=f"{src}.extxyz", crop_half_A=half_A)
        if "boundary_x" in st.info:
            info["boundary_x"] = half_A
        if "defect_centre" in st.info:
            info["defect_centre"] = np.array([half_A, half_A])
        src_path = OUT / f"{src}.extxyz"
        from ase.io import read as ase_read
        a0 = ase_read(src_path)
        for k in ("relax_fmax_eV_A", "relax_energy_eV", "relax_anneal_ps"):
            if k in a0.info:
                info[k] = a0.info[k]
        atoms = Atoms(numbers=np.full(len(p), 6), positions=p, cell=[2 * half_A, 2 * half_A, 20.0],
                      pbc=False, info=info)
        path = TESTDATA / f"{out}.extxyz"
        ase_write(path, atoms, format="extxyz", columns=["symbols", "positions"])
        # the network of the crop (its rim opens rings; count the inner ones)
        cr = Structure(p, 6, {})
        rc = ring_counts(cr, lambda q: np.all(np.abs(q - half_A) < half_A - 4, axis=1))
        print(f"    {path.name}: {len(p)} atoms, {path.stat().st_size / 1e3:.0f} kB, "
              f"inner rings {rc}, z ptp {np.ptp(p[:, 2]):.2f} Å")


def make(name):
    if name == "testdata":
        return make_testdata()
    if name in TEST_CROPS:             # one crop: e.g. gb_13.2_sharp_crop
        return make_testdata(only={name})
    if name.startswith("sample"):
        return make_sample({"sample": "all", "sample_flat": "flat", "sample_kink": "kink"}[name])
    if name in ("addimer", "vacancy", "flower"):
        return make_defect(name)
    if name == "gb_sloped_rippled":
        return make_sloped_rippled()
    parts = name.split("_")
    theta = parts[1]
    if parts[0] != "gb" or theta not in BOUNDARIES:
        raise SystemExit(f"unknown structure {name!r}; θ must be one of {list(BOUNDARIES)}")
    if parts[2] == "sharp":
        return make_sharp(theta)
    if len(parts) == 3:
        return make_annealed(theta)
    if parts[-1] == "bump":
        return make_kink_bump(theta, float(parts[3].removeprefix("kink")))
    return make_kink(theta, float(parts[3].removeprefix("kink")))


ALL = (["addimer", "gb_21.8_sharp", "gb_21.8_annealed", "vacancy", "flower"]
       + [f"gb_{t}_{k}" for t in ("13.2", "27.8", "5.1") for k in ("sharp", "annealed")]
       + ["gb_21.8_annealed_kink8", "gb_13.2_annealed_kink6", "gb_sloped_rippled",
          "gb_13.2_annealed_kink14_bump"])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("names", nargs="*", default=["all"])
    args = ap.parse_args(argv)
    names = ALL if args.names in (["all"], []) else args.names
    t0 = time.perf_counter()
    for nm in names:
        print(f"== {nm}", flush=True)
        make(nm)
    print(f"\n{'name':28s} {'N':>5s} {'fmax eV/Å':>9s} {'z rms Å':>7s} {'wall s':>6s}  rings")
    for r in ROWS:
        print(f"{r['name']:28s} {r['N']:5d} {r['fmax']:9.1e} {r['zrms']:7.3f} {r['wall']:6.0f}  "
              f"{r['rings']}")
    print(f"total {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
